"""The thesis's two grid domains: robot navigation (§5.6.2, appendix A.2) and robot patrolling
(§6.4.3, appendix A.3).

Both: an L x L grid of cells, state index ``y * L + x``; action slots stay, left, right, up,
down (a move off the grid is not a valid slot); an agent observes the counts of its own cell
and of the cells its moves lead to.

- :class:`GridNavigation` (local rewards): agents enter at the left column ``(0, y)``, head
  for the goal ``(L-1, L-1)``; a move along a corridor succeeds with probability 0.8 while at
  most ``capacity`` (2) agents take it together, ``0.8 * capacity / n`` when n > capacity
  (A.8), else the agent stays; crossing a congested corridor costs -1 (A.9), reaching the goal
  earns +1 and sends the agent back to a uniformly drawn entry cell. Staying crosses no
  corridor: it is never congested (A.9 is written for moves).
- :class:`GridPatrol` (a global reward only): all robots start at the centre; one target at a
  time, placed uniformly; when at least one robot moves onto (or stays on) the target's cell,
  the team earns 1 and a new target is placed uniformly (A.3); moves are deterministic. The
  target is the global component ``d_t`` and depends on the agents (its next place is drawn
  only once it is reached): :meth:`GridPatrol.advance_global` is the model's ``P_g``.

Imports numpy only.
"""

from __future__ import annotations

import numpy as np

from ..domain import Domain

MOVES = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))  # stay, left, right, up, down as (dx, dy)
MOVE_NAMES = ("stay", "left", "right", "up", "down")


class _Grid(Domain):
    """What both grid domains share: cells, the five move slots, the local observation."""

    noop_action = 0
    agents_label = "robots"

    def __init__(self, size: int, agents: int, horizon: int):
        if size < 2 or agents < 1 or horizon < 1:
            raise ValueError(f"need size >= 2, agents >= 1, horizon >= 1 (got {size}, {agents}, {horizon})")
        self.size, self.fleet_size, self.horizon = L, _, H = int(size), int(agents), int(horizon)
        self.n_states, self.n_actions = S, A = L * L, len(MOVES)
        x, y = np.arange(S) % L, np.arange(S) // L
        self.slot_target = np.full((S, A), -1, int)
        for j, (dx, dy) in enumerate(MOVES):
            ok = (0 <= x + dx) & (x + dx < L) & (0 <= y + dy) & (y + dy < L)
            self.slot_target[ok, j] = ((y + dy) * L + x + dx)[ok]
        self.valid = self.slot_target >= 0
        self._to = np.where(self.valid, self.slot_target, np.arange(S)[:, None])  # safe gather index
        self.state_labels = [f"({c % L},{c // L})" for c in range(S)]
        self.action_labels = [[MOVE_NAMES[j] if self.valid[i, j] else "-" for j in range(A)] for i in range(S)]
        self.obs_dim = S + A + self.extra_obs + H

    extra_obs = 0  # features of d_t per slot (the patrol's target), after the counts

    def obs_layout(self) -> dict:
        S, A = self.n_states, self.n_actions
        counts = S + A + self.extra_obs
        return {"dim": self.obs_dim, "state": (0, S), "counts": (S, counts), "period": (counts, self.obs_dim)}

    def observation(self, n_s: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        """Own cell (one-hot), the agents in each slot's cell / M, [slot features], period."""
        B, S = n_s.shape
        parts = [np.broadcast_to(np.eye(S), (B, S, S)),
                 np.where(self.valid, n_s[:, self._to], 0.0) / self.fleet_size]
        parts += self._slot_features(d_t)
        period = np.zeros((B, S, self.horizon))
        period[..., min(t, self.horizon - 1)] = 1.0
        parts.append(period)
        return np.concatenate(parts, axis=-1)

    def _slot_features(self, d_t: np.ndarray) -> list[np.ndarray]:
        return []

    def incoming(self, n_sa: np.ndarray) -> np.ndarray:
        """Agents heading to each cell (their intended moves): [B, S]."""
        B, S = n_sa.shape[0], self.n_states
        code = np.arange(B)[:, None] * S + self._to.ravel()[None, :]
        return np.bincount(code.ravel(), weights=n_sa.reshape(B, -1).ravel(), minlength=B * S).reshape(B, S)


class GridNavigation(_Grid):
    """Robot grid navigation (thesis §5.6.2, A.2): reach the far corner through congested corridors."""

    def __init__(self, size: int = 5, agents: int = 20, horizon: int = 100, capacity: int = 2,
                 p_move: float = 0.8):
        if not (capacity >= 1 and 0.0 <= p_move <= 1.0):
            raise ValueError(f"need capacity >= 1 and p_move in [0, 1] (got {capacity}, {p_move})")
        super().__init__(size, agents, horizon)
        self.capacity, self.p_move = int(capacity), float(p_move)
        L = self.size
        self.goal = L * L - 1
        self.entries = np.arange(L) * L  # the left column (0, y)

    def initial_distribution(self) -> np.ndarray:
        b0 = np.zeros(self.n_states)
        b0[self.entries] = 1.0 / len(self.entries)
        return b0

    def sample_global(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        return np.zeros((batch, self.horizon, 1), np.int32)  # no global component

    def _success(self, n_sa: np.ndarray) -> np.ndarray:
        """Chance that a move of (i, j) gets through (A.8): [B, S, A]."""
        n = n_sa.astype(float)
        with np.errstate(divide="ignore", invalid="ignore"):
            p = np.where(n > self.capacity, self.p_move * self.capacity / n, self.p_move)
        p[:, :, 0] = 1.0  # staying always "succeeds"
        return p

    def transition(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        B, S, A = n_sa.shape
        p = self._success(n_sa)
        P = np.zeros((B, S, A, S))
        b, i, j = np.meshgrid(np.arange(B), np.arange(S), np.arange(A), indexing="ij")
        P[b, i, j, self._to[i, j]] += p
        P[b, i, j, i] += 1.0 - p
        P[:, self.goal] = 0.0  # at the goal: back to an entry cell, whatever the action
        P[:, self.goal, :, self.entries] = 1.0 / len(self.entries)
        return P

    def local_reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        congested = (n_sa > self.capacity)
        congested[:, :, 0] = False
        r = -congested.astype(float)
        r[:, self.goal] = 1.0  # A.9: reaching the goal
        return r


class GridPatrol(_Grid):
    """Robot patrolling (thesis §6.4.3, A.3): cover the grid so that targets are reached fast."""

    extra_obs = len(MOVES)  # whether each slot's cell holds the target
    global_critic = "patrol"  # appendix B.2.2: f_reward = sum_i min(nhat(i), v_t(i))

    def __init__(self, size: int = 5, agents: int = 4, horizon: int = 50):
        super().__init__(size, agents, horizon)
        self.centre = (self.size // 2) * self.size + self.size // 2

    def initial_distribution(self) -> np.ndarray:
        b0 = np.zeros(self.n_states)
        b0[self.centre] = 1.0
        return b0

    def sample_global(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """Candidate target cells [B, H, 1]: period 0's is the first target; a later period's
        becomes the target only if the one before was reached (:meth:`advance_global`)."""
        return rng.integers(0, self.n_states, (batch, self.horizon, 1)).astype(np.int32)

    def advance_global(self, rng: np.random.Generator, d: np.ndarray, n_sa: np.ndarray, t: int) -> None:
        """``P_g``: the target stays where it is until an agent reaches it (A.3)."""
        if t + 1 < d.shape[1]:
            keep = self._reached(n_sa, d[:, t]) == 0
            d[keep, t + 1] = d[keep, t]

    def _reached(self, n_sa: np.ndarray, d_t: np.ndarray) -> np.ndarray:
        """Agents heading for the target's cell: [B]."""
        return self.incoming(n_sa)[np.arange(n_sa.shape[0]), d_t[:, 0]]

    def _slot_features(self, d_t: np.ndarray) -> list[np.ndarray]:
        target = d_t[:, 0]
        return [np.where(self.valid, self._to[None] == target[:, None, None], False).astype(float)]

    def transition(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        B, S, A = n_sa.shape
        P = np.zeros((S, A, S))
        P[np.arange(S)[:, None], np.arange(A)[None, :], self._to] = 1.0  # deterministic moves
        return np.broadcast_to(P, (B, S, A, S)).copy()

    def transition_groups(self, n_sa: np.ndarray, d_t: np.ndarray, t: int):
        """Every move to a cell lands there: one group per target cell."""
        B, S = n_sa.shape[0], self.n_states
        return np.broadcast_to(np.eye(S), (B, S, S)).copy(), self._to

    def local_reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        return np.zeros(n_sa.shape)

    def global_reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        return (self._reached(n_sa, d_t) > 0).astype(float)  # A.3: 1 for the team, however many reach it

    def global_input(self, d: np.ndarray) -> np.ndarray:
        """The target as a one-hot over cells: [B, H, S] (the global critic's input)."""
        return np.eye(self.n_states, dtype=np.float32)[d[..., 0]]


__all__ = ["GridNavigation", "GridPatrol", "MOVES"]
