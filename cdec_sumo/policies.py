"""Policies usable wherever a policy is: the samplers, the learners' baselines, the SUMO bridge.

A decentralised policy maps each state's observation to action probabilities::

    probs(domain, obs [B, S, D], n_s [B, S], d_t [B, ...], t) -> pi [B, S, A]

(all agents in a state share an observation, so the policy is evaluated once per state). A
centralised policy (``centralised = True``) instead returns the action counts ``n_sa``
directly from ``counts(rng, domain, n_s, d_t, t)``.

The heuristics here: ``stay``, ``uniform`` over valid actions, and ``greedy`` (move to the
valid zone with the highest demand-to-supply ratio). Imports numpy only.
"""

from __future__ import annotations

import numpy as np


class Policy:
    """Base of decentralised policies: subclasses implement :meth:`probs`."""

    name = "policy"
    centralised = False

    def probs(self, domain, obs, n_s, d_t, t) -> np.ndarray:
        raise NotImplementedError


class Stay(Policy):
    """Every agent takes the domain's noop slot (a taxi stays in its zone)."""

    name = "stay"

    def probs(self, domain, obs, n_s, d_t, t):
        if domain.noop_action is None:
            raise ValueError(f"{type(domain).__name__} has no noop action to stay with")
        pi = np.zeros((n_s.shape[0], domain.n_states, domain.n_actions))
        pi[..., domain.noop_action] = 1.0
        return pi


class Uniform(Policy):
    """Uniform over the valid actions of each state."""

    name = "uniform"

    def probs(self, domain, obs, n_s, d_t, t):
        pi = domain.valid / domain.valid.sum(1, keepdims=True)
        return np.broadcast_to(pi, (n_s.shape[0],) + pi.shape).copy()


class Mixture(Policy):
    """Stay with probability ``1 - eps``, else a uniform valid action: exploration between the two
    (``cdec-sumo calibrate``'s ``mix<eps>`` policies, e.g. ``mix0.3``)."""

    def __init__(self, eps: float):
        if not 0.0 <= eps <= 1.0:
            raise ValueError(f"eps must be in [0, 1] (got {eps})")
        self.eps = float(eps)
        self.name = f"mix{eps:g}"

    def probs(self, domain, obs, n_s, d_t, t):
        return (1.0 - self.eps) * Stay().probs(domain, obs, n_s, d_t, t) + self.eps * Uniform().probs(domain, obs, n_s, d_t, t)


class Greedy(Policy):
    """Send a zone's surplus taxis towards reachable zones that lack taxis.

    Taxis look at this period's zone demand ``d_t[z]`` and the free taxis ``n_s`` of the zones
    they may reach. The share a zone cannot employ, ``max(0, 1 - d[z] / n[z])``, moves; it is
    split over the valid neighbours in proportion to their shortfall ``max(0, d - n)``, the
    rest stays. (Sending the surplus to the single best zone moves the glut along: every
    neighbour of a busy zone would pick the same one.)
    """

    name = "greedy"

    def probs(self, domain, obs, n_s, d_t, t):
        Z = domain.n_zones
        dz = domain.zone_demand(d_t).astype(float)  # [B, Z]
        free = n_s[:, :Z].astype(float)
        short = np.maximum(dz - free, 0.0)  # [B, Z]
        weight = np.where(domain.valid, short[:, domain.slot_zone], 0.0)  # [B, S, A]
        weight[..., 0] = 0.0
        weight[:, Z:] = 0.0  # busy taxis cannot move
        total = weight.sum(-1, keepdims=True)
        own_free = np.maximum(free[:, domain.slot_zone[:, 0]], 1.0)  # [B, S]
        surplus = np.clip(1.0 - dz[:, domain.slot_zone[:, 0]] / own_free, 0.0, 1.0)[..., None]
        with np.errstate(divide="ignore", invalid="ignore"):
            pi = np.where(total > 0, surplus * weight / total, 0.0)
        pi[..., 0] = 1.0 - pi[..., 1:].sum(-1)
        return pi


HEURISTICS = {"stay": Stay, "uniform": Uniform, "greedy": Greedy}


def heuristic(name: str) -> Policy:
    return HEURISTICS[name]()
