"""Count tables of a collective model and the consistency set Omega (thesis §2.2, eq. 2.6-2.8).

Thesis names: ``n_s[i]`` agents in local state i, ``n_sa[i, j]`` agents in i taking action j,
``n_sas[i, j, i']`` agents in i taking j that are in i' at the next period. One
:class:`CountTable` holds them for a batch of episodes and all periods::

    n_s    # [B, H + 1, S]   (the last period is the state after the horizon)
    n_sa   # [B, H, S, A]
    n_sas  # [B, H, S, A, S]

It imports only numpy and pandas (never SUMO, Rerun or torch), so both simulators and the
SUMO bridge write the same tables.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd

COUNT_DTYPE = np.int32


class OmegaViolation(ValueError):
    """A count table breaks one of the consistency constraints of Omega."""


@dataclass
class CountTable:
    """Counts of a batch of episodes; see the module docstring for the shapes."""

    n_s: np.ndarray  # [B, H + 1, S]
    n_sa: np.ndarray  # [B, H, S, A]
    n_sas: np.ndarray  # [B, H, S, A, S]; [B, H, 0, 0, 0] where not kept (has_transitions)

    @classmethod
    def zeros(cls, batch: int, horizon: int, n_states: int, n_actions: int,
              transitions: bool = True) -> "CountTable":
        """Zero tables; ``transitions=False`` leaves n_sas out (S x A x S per period: the learners
        on global rewards never read it, and for a large S it is most of the memory)."""
        shape = (n_states, n_actions, n_states) if transitions else (0, 0, 0)
        return cls(
            n_s=np.zeros((batch, horizon + 1, n_states), COUNT_DTYPE),
            n_sa=np.zeros((batch, horizon, n_states, n_actions), COUNT_DTYPE),
            n_sas=np.zeros((batch, horizon) + shape, COUNT_DTYPE),
        )

    @property
    def has_transitions(self) -> bool:
        return self.n_sas.shape[2:] == (self.n_states, self.n_actions, self.n_states)

    @property
    def batch(self) -> int:
        return self.n_sa.shape[0]

    @property
    def horizon(self) -> int:
        return self.n_sa.shape[1]

    @property
    def n_states(self) -> int:
        return self.n_sa.shape[2]

    @property
    def n_actions(self) -> int:
        return self.n_sa.shape[3]

    def episode(self, b: int) -> "CountTable":
        return CountTable(self.n_s[b : b + 1], self.n_sa[b : b + 1], self.n_sas[b : b + 1])

    def validate(self, fleet_size: int, valid: np.ndarray | None = None) -> None:
        """Raise :class:`OmegaViolation` naming the first violated constraint of Omega."""
        for name, arr in (("n_s", self.n_s), ("n_sa", self.n_sa), ("n_sas", self.n_sas)):
            if not np.issubdtype(arr.dtype, np.integer):
                raise OmegaViolation(f"{name} must be integer, got {arr.dtype}")
            if (arr < 0).any():
                b, t, *_ = np.argwhere(arr < 0)[0]
                raise OmegaViolation(f"{name} >= 0 violated (episode {b}, period {t})")
        checks = (
            ("eq. 2.6: sum_i n_s[i] = M", self.n_s.sum(-1), np.full(self.n_s.shape[:2], fleet_size)),
            ("eq. 2.7: sum_j n_sa[i,j] = n_s[i]", self.n_sa.sum(-1), self.n_s[:, :-1]),
        )
        if self.has_transitions:
            checks += (
                ("eq. 2.8: sum_i' n_sas[i,j,i'] = n_sa[i,j]", self.n_sas.sum(-1), self.n_sa),
                ("eq. 2.8: sum_ij n_sas[i,j,i'] = n_s(t+1)[i']", self.n_sas.sum((2, 3)), self.n_s[:, 1:]),
            )
        for name, got, want in checks:
            bad = np.argwhere(got != want)
            if len(bad):
                b, t = bad[0][:2]
                raise OmegaViolation(f"{name} violated (episode {b}, period {t})")
        if valid is not None:
            bad = np.argwhere((self.n_sa > 0) & ~valid[None, None])
            if len(bad):
                b, t, i, j = bad[0]
                raise OmegaViolation(f"action mask violated: n_sa[{i},{j}] > 0 (episode {b}, period {t})")

    def to_long(
        self,
        level: str = "sas",
        state_labels: Sequence[str] | None = None,
        action_labels: Sequence[Sequence[str]] | None = None,
    ) -> pd.DataFrame:
        """Non-zero cells as a long table.

        ``level="sas"`` gives columns ``episode, period, zone, action, next_zone, count``;
        ``"sa"`` drops ``next_zone`` and ``"s"`` drops ``action`` too (and has H + 1 periods).
        Labels default to indices; ``action_labels[i][j]`` names action j of state i.
        """
        arr = {"s": self.n_s, "sa": self.n_sa, "sas": self.n_sas}[level]
        idx = np.nonzero(arr)
        cols: dict[str, np.ndarray] = {"episode": idx[0], "period": idx[1]}
        states = np.asarray(state_labels, dtype=object) if state_labels is not None else None
        cols["zone"] = states[idx[2]] if states is not None else idx[2]
        if level in ("sa", "sas"):
            if action_labels is not None:
                table = np.asarray(action_labels, dtype=object)
                cols["action"] = table[idx[2], idx[3]]
            else:
                cols["action"] = idx[3]
        if level == "sas":
            cols["next_zone"] = states[idx[4]] if states is not None else idx[4]
        cols["count"] = arr[idx].astype(np.int64)
        return pd.DataFrame(cols)


def from_long(df: pd.DataFrame, batch: int, horizon: int, n_states: int, n_actions: int) -> CountTable:
    """Rebuild a :class:`CountTable` from an index-labelled ``sas`` long table."""
    table = CountTable.zeros(batch, horizon, n_states, n_actions)
    e, t, i, j, k = (df[c].to_numpy() for c in ("episode", "period", "zone", "action", "next_zone"))
    np.add.at(table.n_sas, (e, t, i, j, k), df["count"].to_numpy())
    table.n_sa[:] = table.n_sas.sum(-1)
    table.n_s[:, :-1] = table.n_sa.sum(-1)
    table.n_s[:, -1] = table.n_sas[:, -1].sum((1, 2))
    return table
