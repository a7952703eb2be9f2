"""fAfC and its variants: actor-critic with local rewards (thesis chapter 5, Algorithm 3).

The critic is the factored ``f_w(i, j, o)``, trained on the individual values of Thm 5.2
(``fC``, eq. 5.35) or on the period totals (``C``, Alg. 3 line 7); see :mod:`.loop`. The
actors, with ``f`` the PopArt-normalised critic and ``b(i) = sum_j' pi(j'|i,o) f(i,j',o)``:

- ``fA`` (eq. 4.47):  ascend ``sum_t sum_ij n_sa[i,j] log pi(j|i,o) [f(i,j,o) - b(i)]``
- ``A``  (line 10):   ascend ``sum_t [sum_ij n_sa log pi] [sum_ij n_sa f]``  (unfactored)
- ``gA`` (line 12, eq. 5.54, gradient-ascent dynamics): ascend ``sum_t sum_ij n_s[i] pi(j|i,o) f``
- ``rA`` (line 13, eq. 5.55, replicator dynamics): ``theta += sum n_s pi [f - b] grad pi``

Algorithms: ``fafc`` = fA + fC, ``fafc-0`` = fA + fC with the open-loop policy ``pi(j|i,t)``,
``ac`` = A + C, ``afc`` = A + fC, ``fac`` = fA + C, ``ga`` = gA + fC, ``ra`` = rA + fC.
All learn from the local rewards only: a global reward such as the QoS penalty is part of the
reported objective but not of their critics (the chapter 6 algorithms learn from it).
"""

from __future__ import annotations

import torch

from .loop import Batch, Learner


class FactoredActorCritic(Learner):
    """Algorithm 3; ``actor`` picks the update of lines 10-13, ``critic_update`` that of 7-8."""

    actor = "fA"

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        logp = self.policy(batch.obs, batch.t)  # log pi(j | i, o), [B, H, S, A]
        pi = logp.exp()
        with torch.no_grad():
            f = self.f_w(batch)  # f_w rescaled by PopArt: advantages in units of sigma
            adv = f - (pi * f).sum(-1, keepdim=True)  # f_w - b(i, n_s, d) (eq. 4.47)
        n_sa, n_s = batch.n_sa, batch.n_s.unsqueeze(-1)
        if self.actor == "fA":
            gain = (n_sa * logp * adv).sum()  # eq. 4.47
        elif self.actor == "A":
            log_p_counts = (n_sa * logp).sum((-2, -1))  # log P(n_sa | n_s) up to a constant (eq. 6.4)
            gain = (log_p_counts * (n_sa * f).sum((-2, -1)) / batch.M).sum()  # Alg. 3 line 10
        elif self.actor == "gA":
            gain = (n_s * pi * f).sum()  # Alg. 3 line 12, eq. 5.54
        elif self.actor == "rA":
            gain = (n_s * pi.detach() * adv * pi).sum()  # eq. 5.55 (line 13 with the baseline)
        else:
            raise ValueError(f"unknown actor {self.actor!r}")
        return -gain / (batch.B * batch.M)


class FAfC(FactoredActorCritic):
    """fAfC: factored actor, factored critic (the chapter 5 algorithm)."""

    name, actor, critic_update = "fafc", "fA", "fC"


class FAfC0(FactoredActorCritic):
    """fAfC-0: fAfC with the open-loop policy ``pi(j | i, t)`` (no count observation)."""

    name, actor, critic_update, open_loop = "fafc-0", "fA", "fC", True


class AC(FactoredActorCritic):
    """AC: unfactored actor, critic trained on period totals."""

    name, actor, critic_update = "ac", "A", "C"


class AfC(FactoredActorCritic):
    """AfC: unfactored actor, factored critic."""

    name, actor, critic_update = "afc", "A", "fC"


class FAC(FactoredActorCritic):
    """fAC: factored actor, critic trained on period totals."""

    name, actor, critic_update = "fac", "fA", "C"


class GA(FactoredActorCritic):
    """gA: gradient-ascent dynamics with the factored critic."""

    name, actor, critic_update = "ga", "gA", "fC"


class RA(FactoredActorCritic):
    """rA: replicator dynamics with the factored critic.

    It starts from the uniform policy, not near "stay" (``HyperParams.init_noop_logit`` is not
    applied): eq. 5.55 weights each action's update by its own probability, so from a start
    where the moves have probability ~0.04 they grow slowly. On thesis81 (MaxVar 1, 5 CPU
    minutes) rA reached 1.14e6 from the near-stay start against fAfC's 1.23e6, and 1.20e6
    after 2.2 minutes from the uniform start.
    """

    name, actor, critic_update = "ra", "rA", "fC"
    noop_start = False
