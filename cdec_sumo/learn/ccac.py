"""CCAC, the collective counterfactual actor-critic (thesis §6.3, Lemma 6.1/6.2, Algorithm 4).

The global critic ``Q_w(n_sa, d)`` learns the global return (see :mod:`.loop`). An agent in
(i, j) is credited with the counterfactual (aristocratic-utility, COMA-style) advantage: how
much better the critic is with its action j than with its policy's average action, from the
critic's first-order Taylor expansion at the *sampled* counts::

    A[i, j] = dQ_w/dn_sa[i, j] - sum_j' pi(j' | i, o) dQ_w/dn_sa[i, j']      (Lemma 6.2, eq. 6.18)
    grad J ~= sum_t sum_ij n_sa[i, j] A[i, j] grad log pi(j | i, o)           (eq. 6.14 with A)

For large M this equals ``Q_w(n_sa) - sum_j' pi(j') Q_w(n_sa - e_ij + e_ij')``.
"""

from __future__ import annotations

import torch

from .loop import Batch, GlobalReturn, Learner, count_gradient


def counterfactual_advantage(pi: torch.Tensor, grad_q: torch.Tensor) -> torch.Tensor:
    """``A[i, j]`` of Lemma 6.2 from ``pi [..., S, A]`` and ``dQ_w/dn_sa [..., S, A]``."""
    return grad_q - (pi * grad_q).sum(-1, keepdim=True)


class CCAC(Learner):
    """Collective counterfactual actor-critic."""

    name, critic_update = "ccac", GlobalReturn()

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        logp = self.policy(batch.obs, batch.t)  # [B, H, S, A]
        # dQ_w/dn_sa at the sampled counts, in units of one agent's return (B.1)
        grad_q = count_gradient(self.critic, batch.n_sa, batch.global_input, batch.t) / self.value_scale()
        adv = counterfactual_advantage(logp.exp().detach(), grad_q)  # eq. 6.18
        return -(batch.n_sa * logp * adv).sum() / (batch.B * batch.M)  # eq. 6.14
