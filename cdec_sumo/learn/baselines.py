"""The baselines the thesis compares against: vanilla AC (§6.4) and the average-flow methods (§5.6).

- ``vanilla-ac``: the global critic ``Q_w(n_sa, d)`` trained on global returns, and the plain
  collective policy gradient ``sum_t Q_w(n_sa, d_t) sum_ij n_sa[i,j] grad log pi(j|i,o)``
  (eq. 4.43 with Q_w, PopArt-normalised as in B.1, for Q^pi): no credit assignment, so it
  fails with thousands of agents.
- ``fa-avg-flow`` (fA+avg-flow): an open-loop policy ``pi(j|i,t)``; the individual values come
  from the average flow (:mod:`.avgflow`) under the expected demand instead of count samples,
  and the actor is fA (eq. 4.47) with the flow ``x_sa`` in place of ``n_sa``.
- ``smfu`` (soft-max based flow update, Varakantham et al. 2012): on the same flow values, the
  open-loop policy moves towards the soft-max of its advantages,
  ``pi <- (1 - eta) pi + eta softmax((Q - V) / (sigma tau))``, fitted by one cross-entropy step
  per iteration and weighted by the flow ``x_s``.

The average-flow learners still sample episodes each iteration, but only to report the true
objective beside the flow's own estimate (``flow_objective``), as in the thesis's Fig. 5.3.
"""

from __future__ import annotations

import numpy as np
import torch

from .avgflow import average_flow, expected_global, flow_values
from .loop import Batch, GlobalReturn, Learner
from .policy import MASKED_LOGIT


class VanillaAC(Learner):
    """Vanilla actor-critic with the global critic."""

    name, critic_update = "vanilla-ac", GlobalReturn()

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        logp = self.policy(batch.obs, batch.t)
        with torch.no_grad():
            q = self.critic.popart.normalise(self.critic(batch.n_sa, batch.global_input, batch.t))  # [B, H]
        log_p_counts = (batch.n_sa * logp).sum((-2, -1))  # log P(n_sa | n_s) up to a constant
        return -(q * log_p_counts).sum() / (batch.B * batch.M)  # eq. 4.43


class _AverageFlowLearner(Learner):
    """Open-loop policy whose individual values come from the average flow, not from samples."""

    critic_update, open_loop = None, True

    def __init__(self, domain, hp, seed: int = 0):
        from ..domain import Domain

        if type(domain).advance_global is not Domain.advance_global:  # thesis §6.4: "unable to model"
            raise ValueError(f"{self.name} propagates a mean flow under E[d]: it cannot model a global "
                             f"component that depends on the agents ({type(domain).__name__})")
        if not domain.mean_global:
            raise ValueError(f"{self.name} propagates a mean flow under E[d]: {type(domain).__name__}'s global "
                             f"component has no mean it could run (thesis §6.4.2: unable to model this domain)")
        super().__init__(domain, hp, seed)

    def flow_advantages(self) -> tuple[np.ndarray, np.ndarray]:
        """The flow ``x_sa [1, H, S, A]`` and advantages ``(Q - V) / sigma`` under E[d]."""
        flow = average_flow(self.domain, self.as_policy(), expected_global(self.domain))
        Q, V = flow_values(flow)
        w = flow.x_sa / flow.x_sa.sum()
        sigma = np.sqrt(max((w * (Q - (w * Q).sum()) ** 2).sum(), 1e-12))  # the flow's value spread
        self.extra["flow_objective"] = float(flow.objective.mean())
        return flow.x_sa, (Q - V[:, :-1, :, None]) / sigma

    def _log_pi(self) -> torch.Tensor:
        H, S = self.domain.horizon, self.domain.n_states
        return self.policy(torch.zeros(1, H, S, 0), torch.arange(H)[None])  # [1, H, S, A]


class FAAvgFlow(_AverageFlowLearner):
    """fA+avg-flow: factored actor on average-flow individual values."""

    name = "fa-avg-flow"

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        x_sa, adv = self.flow_advantages()
        logp = self._log_pi()
        x_sa, adv = torch.from_numpy(x_sa).float(), torch.from_numpy(adv).float()
        return -(x_sa * logp * adv).sum() / batch.M  # eq. 4.47 with the flow for n_sa


class SMFU(_AverageFlowLearner):
    """Soft-max based flow update."""

    name = "smfu"

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        x_sa, adv = self.flow_advantages()
        logp = self._log_pi()
        valid = torch.as_tensor(self.domain.valid)
        with torch.no_grad():
            pi = logp.exp()
            z = (torch.from_numpy(adv).float() / self.hp.smfu_temperature).masked_fill(~valid, MASKED_LOGIT)
            target = (1 - self.hp.smfu_step) * pi + self.hp.smfu_step * torch.softmax(z, -1)
        x_s = torch.from_numpy(x_sa.sum(-1)).float().unsqueeze(-1)
        return -(x_s * target * logp).sum() / batch.M  # cross-entropy towards the soft-max target
