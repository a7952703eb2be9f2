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

    @abstractmethod
    def initial_distribution(self) -> np.ndarray:
        """``b0`` [S], the distribution of each agent's first state."""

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
