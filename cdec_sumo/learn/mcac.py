"""MCAC, the mean collective actor-critic (thesis §6.2, Cor. 6.1, Algorithm 4).

The global critic ``Q_w(n_sa, d)`` learns the global return (local plus global rewards, see
:mod:`.loop`). The actor linearises it at the mean action counts
``n*_sa[i, j] = n_s[i] pi(j | i, o)`` (Prop. 6.2) and takes the expectation over the action
counts in closed form (Thm 6.1)::

    grad J ~= sum_t sum_ij n_s[i] grad pi(j | i, o) * dQ_w/dn_sa[i, j] (n*_sa, d_t)     (eq. 6.11)

No baseline is needed: ``sum_j grad pi(j | i, o) = 0``.
"""

from __future__ import annotations

import torch

from .loop import Batch, GlobalReturn, Learner, count_gradient


def mcac_surrogate(pi: torch.Tensor, n_s: torch.Tensor, grad_q: torch.Tensor) -> torch.Tensor:
    """``sum n_s pi dQ/dn_sa`` whose gradient in the policy parameters is eq. 6.11.

    ``pi [..., S, A]``, ``n_s [..., S]``, ``grad_q [..., S, A]`` (treated as a constant).
    """
    return (n_s.unsqueeze(-1) * pi * grad_q.detach()).sum()


class MCAC(Learner):
    """Mean collective actor-critic."""

    name, critic_update = "mcac", GlobalReturn()

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        pi = self.policy(batch.obs, batch.t).exp()  # [B, H, S, A]
        n_star = batch.n_s.unsqueeze(-1) * pi.detach()  # n*_sa = E[n_sa | n_s] (Prop. 6.2)
        # dQ_w/dn_sa at n*, in units of one agent's return (B.1)
        grad_q = count_gradient(self.critic, n_star, batch.global_input, batch.t) / self.value_scale()
        return -mcac_surrogate(pi, batch.n_s, grad_q) / (batch.B * batch.M)  # Cor. 6.1
