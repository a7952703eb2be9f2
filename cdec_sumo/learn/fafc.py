"""fAfC and its variants: actor-critic with local rewards (thesis chapter 5, Algorithm 3).

The critic is the factored ``f_w(i, j, o)``, trained on the individual values of Thm 5.2
(``fC``, eq. 5.35) or on the period totals (``C``, Alg. 3 line 7); see :mod:`.loop`. The
actors, with ``f`` the PopArt-normalised critic and ``b(i) = sum_j' pi(j'|i,o) f(i,j',o)``:

- ``fA`` (eq. 4.47):  ascend ``sum_t sum_ij n_sa[i,j] log pi(j|i,o) [f(i,j,o) - b(i)]``
- ``A``  (line 10):   ascend ``sum_t [sum_ij n_sa log pi] [sum_ij n_sa f]``  (unfactored)
- ``gA`` (line 12, eq. 5.54, gradient-ascent dynamics): ascend ``sum_t sum_ij n_s[i] pi(j|i,o) f``
- ``rA`` (line 13, eq. 5.55, replicator dynamics): ``theta += sum n_s pi [f - b] grad pi``

Algorithms: ``fafc`` = fA + fC, ``fafc-0`` = fA + fC with the open-loop policy ``pi(j|i,t)``,
``fafc-g`` = fA + fC on rewards that include an equal share of the global reward,
``ac`` = A + C, ``afc`` = A + fC, ``fac`` = fA + C, ``ga`` = gA + fC, ``ra`` = rA + fC.
All learn from the local rewards only: a global reward such as the QoS penalty is part of the
reported objective but not of their critics (the chapter 6 algorithms learn from it).
"""

from __future__ import annotations

import torch

from .loop import Batch, IndividualValues, Learner, PeriodTotals, SharedGlobalValues


class Actor:
    """One of Algorithm 3's actor updates (lines 10-13): the policy-gradient gain to ascend."""

    label = ""

    def gain(self, batch: Batch, logp: torch.Tensor, f: torch.Tensor, adv: torch.Tensor) -> torch.Tensor:
        """From ``log pi`` [B, H, S, A], the normalised critic ``f`` and ``adv = f - b(i)``."""
        raise NotImplementedError


class FactoredActor(Actor):
    """``fA`` (eq. 4.47): ``sum_t sum_ij n_sa[i,j] log pi(j|i,o) [f(i,j,o) - b(i)]``."""

    label = "fA"

    def gain(self, batch, logp, f, adv):
        return (batch.n_sa * logp * adv).sum()


class UnfactoredActor(Actor):
    """``A`` (line 10): ``sum_t [sum_ij n_sa log pi] [sum_ij n_sa f]``."""

    label = "A"

    def gain(self, batch, logp, f, adv):
        n_sa = batch.n_sa
        log_p_counts = (n_sa * logp).sum((-2, -1))  # log P(n_sa | n_s) up to a constant (eq. 6.4)
        return (log_p_counts * (n_sa * f).sum((-2, -1)) / batch.M).sum()


class GradientAscent(Actor):
    """``gA`` (line 12, eq. 5.54, gradient-ascent dynamics): ``sum_t sum_ij n_s[i] pi(j|i,o) f``."""

    label = "gA"

    def gain(self, batch, logp, f, adv):
        return (batch.n_s.unsqueeze(-1) * logp.exp() * f).sum()


class Replicator(Actor):
    """``rA`` (line 13, eq. 5.55, replicator dynamics): ``theta += sum n_s pi [f - b] grad pi``."""

    label = "rA"

    def gain(self, batch, logp, f, adv):
        pi = logp.exp()
        return (batch.n_s.unsqueeze(-1) * pi.detach() * adv * pi).sum()  # with the baseline


class FactoredActorCritic(Learner):
    """Algorithm 3; ``actor`` picks the update of lines 10-13, ``critic_update`` that of 7-8."""

    actor: Actor = FactoredActor()

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        logp = self.policy(batch.obs, batch.t)  # log pi(j | i, o), [B, H, S, A]
        with torch.no_grad():
            f = self.f_w(batch)  # f_w rescaled by PopArt: advantages in units of sigma
            adv = f - (logp.exp() * f).sum(-1, keepdim=True)  # f_w - b(i, n_s, d) (eq. 4.47)
        return -self.actor.gain(batch, logp, f, adv) / (batch.B * batch.M)


class FAfC(FactoredActorCritic):
    """fAfC: factored actor, factored critic (the chapter 5 algorithm)."""

    name, actor, critic_update = "fafc", FactoredActor(), IndividualValues()


class FAfC0(FactoredActorCritic):
    """fAfC-0: fAfC with the open-loop policy ``pi(j | i, t)`` (no count observation)."""

    name, actor, critic_update, open_loop = "fafc-0", FactoredActor(), IndividualValues(), True


class FAfCG(FactoredActorCritic):
    """fAfC-g: fAfC whose critic also learns from the global reward, shared equally by the agents
    (the thesis's 'fAfC' of chapter 6, Fig. 6.2-6.3). With no global reward it is fAfC."""

    name, actor, critic_update = "fafc-g", FactoredActor(), SharedGlobalValues()


class AC(FactoredActorCritic):
    """AC: unfactored actor, critic trained on period totals."""

    name, actor, critic_update = "ac", UnfactoredActor(), PeriodTotals()


class AfC(FactoredActorCritic):
    """AfC: unfactored actor, factored critic."""

    name, actor, critic_update = "afc", UnfactoredActor(), IndividualValues()


class FAC(FactoredActorCritic):
    """fAC: factored actor, critic trained on period totals."""

    name, actor, critic_update = "fac", FactoredActor(), PeriodTotals()


class GA(FactoredActorCritic):
    """gA: gradient-ascent dynamics with the factored critic."""

    name, actor, critic_update = "ga", GradientAscent(), IndividualValues()


class RA(FactoredActorCritic):
    """rA: replicator dynamics with the factored critic.

    It starts from the uniform policy, not near "stay" (``HyperParams.init_noop_logit`` is not
    applied): eq. 5.55 weights each action's update by its own probability, so from a start
    where the moves have probability ~0.04 they grow slowly. On thesis81 (MaxVar 1, 5 CPU
    minutes) rA reached 1.14e6 from the near-stay start against fAfC's 1.23e6, and 1.20e6
    after 2.2 minutes from the uniform start.
    """

    name, actor, critic_update = "ra", Replicator(), IndividualValues()
    noop_start = False
