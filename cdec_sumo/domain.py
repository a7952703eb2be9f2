"""The generic interface of a collective (CDec-POMDP) domain, thesis §2.2.

A domain says what the local states and actions are, which actions are valid in which state,
what an agent observes (``o(i, n_s, d_t, t)``), how one agent moves given the counts
(``P_l(i' | i, j, n_sa, d_t)``), how the global component ``d`` evolves (``P_g``), and the
local and global rewards. Everything is vectorised over a batch of episodes B and written for
counts, never for agent identities. Learning code sees only this interface; the sampler
(:mod:`cdec_sumo.sampler`) sees only this interface. Imports numpy only.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class Domain(ABC):
    """A collective domain with S local states, A action slots and a horizon of H periods."""

    n_states: int
    n_actions: int
    horizon: int
    fleet_size: int
    valid: np.ndarray  # [S, A] bool: action slot j is available in state i
    obs_dim: int
    state_labels: list[str]
    action_labels: list[list[str]]  # [S][A]
    noop_action: int | None = None  # the slot that leaves an agent where it is, if there is one
    global_critic = "generic"  # the global critic of MCAC / CCAC / vanilla AC (cdec_sumo.learn.critics)
    slot_target: np.ndarray  # [S, A] the state each slot heads for (-1: invalid), for the generic critic
    agents_label = "agents"  # what the CLI calls the agents ("taxis", "cars", "robots")
    # Zoned domains (taxis) also have n_zones, zone_demand, zone_series: the fleet environments,
    # the Rerun recorders and the zone planners need those.
    zoned = False
    kpi_names: tuple[str, ...] = ("reward_local", "reward_global", "objective")  # what period_kpis gives
    mean_global = True  # E[d] is itself a global component the domain can run (the average-flow learners need it)

    @classmethod
    def parameters(cls) -> dict:
        """The domain's scenario-file parameters and their defaults (its ``[<domain>]`` table;
        default: the keyword arguments of the constructor)."""
        import inspect

        return {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items()
                if k != "self" and p.default is not inspect.Parameter.empty}

    @classmethod
    def from_scenario(cls, scenario, **kwargs):
        """The domain a scenario describes (default: ``cls(**scenario.params)``; taxis: ``cls(scenario)``)."""
        return cls(**scenario.params, **kwargs)

    def period_kpis(self, n_sa: np.ndarray, d_t: np.ndarray, t: int | None = None) -> dict[str, np.ndarray]:
        """The KPIs of one period, each [B] (named by ``kpi_names``; default: the rewards)."""
        local, glob = self.reward(n_sa, d_t, 0 if t is None else t)
        return {"reward_local": local, "reward_global": glob, "objective": local + glob}

    @abstractmethod
    def initial_distribution(self) -> np.ndarray:
        """``b0`` [S], the distribution of each agent's first state."""

    def initial_counts(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """``n_s(0)`` [B, S]: ``Mul(M, b0)`` (Algorithm 1, line 2); a domain may fix the start."""
        return rng.multinomial(self.fleet_size, self.initial_distribution(), size=batch)

    @abstractmethod
    def sample_global(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """The global component of every period, ``d`` [B, H, ...] (``d_{t+1} ~ P_g``)."""

    @abstractmethod
    def observation(self, n_s: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        """``o(i, n_s, d_t, t)`` for an agent in each state: [B, S, obs_dim] from n_s [B, S]."""

    @abstractmethod
    def transition(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        """``P_l(i' | i, j, n_sa, d_t)`` as [B, S, A, S] (rows of invalid actions may be anything)."""

    @abstractmethod
    def local_reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        """Mean local reward ``r_t(i, j)`` of one agent in (i, j): [B, S, A]."""

    def global_reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        """The non-decomposable part of the reward, [B]; zero unless the domain has one."""
        return np.zeros(n_sa.shape[0])

    def reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(local, global) total rewards of one period, each [B]: ``sum n_sa r`` and the global part."""
        local = (n_sa * self.local_reward(n_sa, d_t, t)).sum((1, 2))
        return local, self.global_reward(n_sa, d_t, t)

    # ------------------------------------------------------------------ with defaults
    def transition_groups(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        """``P_l`` in shared form ``(L [B, G, S], key [S, A])``: ``P_l[b, i, j] = L[b, key[i, j]]``.

        Rows that share a distribution (all taxis driving to one zone) share a group, so the
        sampler draws them together; the default gives every (i, j) its own group.
        """
        P = self.transition(n_sa, d_t, t)
        B, S, A, _ = P.shape
        return P.reshape(B, S * A, S), np.arange(S * A).reshape(S, A)

    def obs_layout(self) -> dict:
        """Where the parts of an observation lie: ``dim`` and the ``[start, end)`` slices of the
        agent's own ``state`` code, the ``counts`` (scaled), the ``period`` one-hot; the policy
        network embeds each. Default: all of it counts."""
        D = self.obs_dim
        return {"dim": D, "state": (0, 0), "counts": (0, D), "period": (D, D)}

    def advance_global(self, rng: np.random.Generator, d: np.ndarray, n_sa: np.ndarray, t: int) -> None:
        """``P_g`` where it depends on the agents: rewrite ``d[:, t + 1:]`` in place after period t
        (``n_sa`` [B, S, A]). Default: ``d`` is exogenous, drawn whole by :meth:`sample_global`."""

    def global_input(self, d: np.ndarray) -> np.ndarray:
        """What the global critic sees of ``d`` [B, H, ...]: [B, H, F] float (default: d itself)."""
        return d.reshape(d.shape[0], d.shape[1], -1).astype(np.float32)

    def fingerprint(self) -> dict:
        """What a trained policy depends on (checkpoints store it and refuse another); default: the sizes."""
        return {"domain": type(self).__name__, "n_states": int(self.n_states), "n_actions": int(self.n_actions),
                "horizon": int(self.horizon)}

    def expected_global(self, samples: int = 256, seed: int = 0) -> np.ndarray:
        """``E[d]`` [1, H, ...] (average-flow learners and planners); default: a Monte-Carlo mean."""
        return self.sample_global(np.random.default_rng(seed), samples).mean(0, keepdims=True)


def check_domain(domain: Domain, batch: int = 4, seed: int = 0) -> None:
    """Check ``domain`` against the interface on random counts (Gymnasium's ``env_checker`` for a
    collective domain): shapes, probability rows, masks, the noop slot, and Omega (counts are
    conserved through a period). Raises ``AssertionError`` naming what is wrong."""
    from .sampler import sample_policy_counts, sample_transitions

    S, A, H, M = domain.n_states, domain.n_actions, domain.horizon, domain.fleet_size
    valid = np.asarray(domain.valid)
    assert valid.shape == (S, A) and valid.dtype == bool, f"valid must be bool [S, A] = [{S}, {A}]"
    assert valid.any(1).all(), f"states with no valid action: {np.flatnonzero(~valid.any(1))[:5].tolist()}"
    if domain.noop_action is not None:
        assert valid[:, domain.noop_action].all(), "the noop slot must be valid in every state"
    assert len(domain.state_labels) == S and len(domain.action_labels) == S, "one label per state and slot"
    b0 = domain.initial_distribution()
    assert b0.shape == (S,) and np.isclose(b0.sum(), 1.0) and (b0 >= 0).all(), "b0 must be a distribution over S"
    lay = domain.obs_layout()
    assert lay["dim"] == domain.obs_dim and all(0 <= a <= b <= lay["dim"] for a, b in
                                                (lay["state"], lay["counts"], lay["period"])), "bad obs_layout"
    rng = np.random.default_rng(seed)
    d = domain.sample_global(rng, batch)
    assert d.shape[:2] == (batch, H) and np.isfinite(d).all(), f"d must be [B, H, ...] finite (got {d.shape})"
    n_s = rng.multinomial(M, b0, size=batch)

    class _Random:  # uniform over the valid slots
        def probs(self, domain, obs, n_s, d_t, t):
            return np.broadcast_to(valid / valid.sum(1, keepdims=True), (n_s.shape[0], S, A))

    for t in range(H):
        d_t = d[:, t]
        obs = domain.observation(n_s, d_t, t)
        assert obs.shape == (batch, S, domain.obs_dim) and np.isfinite(obs).all(), f"observation at t={t}"
        n_sa = sample_policy_counts(rng, domain, _Random(), n_s, d_t, t)
        assert (n_sa[:, ~valid] == 0).all(), "agents in invalid slots"
        L, key = domain.transition_groups(n_sa, d_t, t)
        assert L.ndim == 3 and L.shape[0] == batch and L.shape[2] == S and key.shape == (S, A), "transition_groups"
        rows = L[:, key][:, valid]  # [B, valid, S]
        assert (rows >= -1e-12).all() and np.allclose(rows.sum(-1), 1.0), f"P_l rows are not distributions at t={t}"
        P = domain.transition(n_sa, d_t, t)
        assert np.allclose(P[:, valid], rows), "transition and transition_groups disagree"
        r = domain.local_reward(n_sa, d_t, t)
        assert r.shape == (batch, S, A) and np.isfinite(r[:, valid]).all(), f"local_reward at t={t}"
        g = domain.global_reward(n_sa, d_t, t)
        assert g.shape == (batch,) and np.isfinite(g).all(), f"global_reward at t={t}"
        _, n_next = sample_transitions(rng, domain, n_sa, d_t, t)
        assert (n_next.sum(1) == M).all() and (n_next >= 0).all(), f"counts not conserved (Omega) at t={t}"
        n_s = n_next
