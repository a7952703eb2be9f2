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
    """Every taxi stays in its zone (slot 0)."""

    name = "stay"

    def probs(self, domain, obs, n_s, d_t, t):
        pi = np.zeros((n_s.shape[0], domain.n_states, domain.n_actions))
        pi[..., 0] = 1.0
        return pi


class Uniform(Policy):
    """Uniform over the valid actions of each state."""

    name = "uniform"

    def probs(self, domain, obs, n_s, d_t, t):
        pi = domain.valid / domain.valid.sum(1, keepdims=True)
        return np.broadcast_to(pi, (n_s.shape[0],) + pi.shape).copy()


class Greedy(Policy):
    """Send a zone's surplus taxis to the reachable zone with the highest demand per free taxi.

    Taxis look at this period's zone demand ``d_t[z]`` and free taxis ``n_s`` of the zones they
    may reach. If a neighbour's ratio beats the own zone's, the share of taxis the own zone
    cannot employ, ``max(0, 1 - d[z] / n[z])``, moves there; the others stay. (Sending every
    taxi to the best zone would just move the glut.)
    """

    name = "greedy"

    def probs(self, domain, obs, n_s, d_t, t):
        Z = domain.n_zones
        dz = domain.zone_demand(d_t).astype(float)  # [B, Z]
        free = np.maximum(n_s[:, :Z].astype(float), 1.0)
        ratio = dz / free
        score = np.where(domain.valid, ratio[:, domain.slot_zone], -np.inf)  # [B, S, A]
        score[..., 0] = -np.inf
        best = score.argmax(-1)  # [B, S]
        own = ratio[:, domain.slot_zone[:, 0]]  # [B, S]
        gain = np.take_along_axis(score, best[..., None], -1)[..., 0] > own
        move = np.where(gain, np.clip(1.0 - own, 0.0, 1.0), 0.0)
        move[:, Z:] = 0.0  # busy taxis cannot move
        pi = np.zeros(score.shape)
        np.put_along_axis(pi, best[..., None], move[..., None], axis=-1)
        pi[..., 0] += 1.0 - move
        return pi


HEURISTICS = {"stay": Stay, "uniform": Uniform, "greedy": Greedy}


def heuristic(name: str) -> Policy:
    return HEURISTICS[name]()
