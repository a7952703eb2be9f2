"""The one typed reader of config tables: scenario TOML, the zones sidecar, checkpoint metadata.

A :class:`Table` wraps one parsed table (a TOML table or a JSON object) and reads it field by
field: the type (an integer is never a float or a bool; a float is finite), the range, the
allowed choices, and the keys themselves (:meth:`Table.keys`: an unknown key is refused with
the nearest known one, ``unknown key 'weigth' in [qos]; did you mean 'weight'?``). Every
problem is an :class:`~cdec_sumo.errors.InputError` naming the file and the dotted field.

Why not pydantic or msgspec: TOML and JSON already hand over typed values, so what is left
is ranges, finiteness and the cross-field checks (zone references, connectivity, memory),
which a schema library would not do for us; one small class keeps every message in one form.
Imports the standard library and :mod:`cdec_sumo.errors` only.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

from .errors import InputError, unknown_key

MAX_SEED = 2**31 - 1  # SUMO's --seed is a 32-bit int
MAX_FLEET = 2**31 - 1  # counts are int32 (cdec_sumo.counts.COUNT_DTYPE)

# Every numeric flag of every command, by argparse name: (kind, low, high); a float is finite
# and, with a low bound of 0.0 in a tuple ``(0.0, "open")``, strictly above it.
FLAGS: dict[str, tuple] = {
    "seed": (int, 0, MAX_SEED),
    "episodes": (int, 1, None),
    "batch": (int, 1, None),
    "iters": (int, 1, None),
    "checkpoint_every": (int, 1, None),
    "threads": (int, 1, 1024),
    "workers": (int, 1, 256),
    "fleet_size": (int, 1, MAX_FLEET),
    "minutes": (float, (0.0, "open"), None),
    "lr": (float, (0.0, "open"), 1.0),
    "max_var": (float, 0.0, None),
    "qos_weight": (float, 0.0, 1e9),
}

_MISSING: Any = object()


def _range_text(lo, hi, lo_open: bool) -> str:
    lo, hi = (v if v is None or isinstance(v, int) else f"{v:g}" for v in (lo, hi))
    if hi is None:
        return f"> {lo}" if lo_open else f">= {lo}"
    if lo is None:
        return f"<= {hi}"
    return f"in {'(' if lo_open else '['}{lo}, {hi}]"


class Table:
    """Typed access to one table; errors name ``source`` and the dotted field ``prefix + key``."""

    def __init__(self, source: object, table: dict, prefix: str = ""):
        self.source, self.table, self.prefix = str(source), table, prefix

    def field(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def error(self, key: str, reason: str) -> InputError:
        return InputError(self.source, self.field(key), reason)

    def has(self, key: str) -> bool:
        return key in self.table

    def keys(self, known: Iterable[str]) -> "Table":
        """Refuse any key not in ``known`` (with the nearest known key suggested)."""
        known = list(known)
        for key in self.table:
            if key not in known:
                where = f"in [{self.prefix.rstrip('.')}]" if self.prefix else "at the top level"
                raise unknown_key(self.source, key, known, where)
        return self

    def sub(self, key: str, known: Iterable[str] | None = None, required: bool = False) -> "Table":
        """The sub-table ``key`` (empty if absent and not ``required``), its keys checked against ``known``."""
        if key not in self.table:
            if required:
                raise self.error(key, "missing table")
            return Table(self.source, {}, f"{self.field(key)}.")
        val = self.table[key]
        if not isinstance(val, dict):
            raise self.error(key, f"must be a table, got {type(val).__name__} {val!r}")
        out = Table(self.source, val, f"{self.field(key)}.")
        return out.keys(known) if known is not None else out

    def _raw(self, key: str, default: Any) -> Any:
        if key not in self.table:
            if default is _MISSING:
                raise self.error(key, "missing field")
            return default
        return self.table[key]

    def text(self, key: str, default: Any = _MISSING, choices: Iterable[str] | None = None) -> Any:
        val = self._raw(key, default)
        if key not in self.table:
            return val
        if not isinstance(val, str):
            raise self.error(key, f"must be a string, got {type(val).__name__} {val!r}")
        if choices is not None and val not in (choices := list(choices)):
            raise self.error(key, f"must be one of {', '.join(map(repr, choices))} (got {val!r})")
        return val

    def flag(self, key: str, default: Any = _MISSING) -> Any:
        val = self._raw(key, default)
        if key in self.table and not isinstance(val, bool):
            raise self.error(key, f"must be true or false, got {val!r}")
        return val

    def integer(self, key: str, default: Any = _MISSING, lo: int | None = None, hi: int | None = None) -> Any:
        """An integer in ``[lo, hi]``: ``12.0`` and ``true`` are refused, not rounded."""
        val = self._raw(key, default)
        if key not in self.table:
            return val
        return check_integer(val, lo, hi, lambda reason: self.error(key, reason))

    def number(self, key: str, default: Any = _MISSING, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False) -> Any:
        """A finite float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``); an integer is taken as a float."""
        val = self._raw(key, default)
        if key not in self.table:
            return val
        return check_number(val, lo, hi, lo_open, lambda reason: self.error(key, reason))

    def items(self, key: str, default: Any = _MISSING) -> Any:
        """A list (TOML array / JSON array)."""
        val = self._raw(key, default)
        if key in self.table and not isinstance(val, list):
            raise self.error(key, f"must be a list, got {type(val).__name__} {val!r}")
        return val

    def any(self, key: str, default: Any = _MISSING) -> Any:
        return self._raw(key, default)


def check_integer(val: Any, lo: int | None, hi: int | None, error) -> int:
    if isinstance(val, bool) or not isinstance(val, int):
        raise error(f"must be an integer, got {type(val).__name__} {val!r}")
    if (lo is not None and val < lo) or (hi is not None and val > hi):
        what = "positive" if (lo, hi) == (1, None) else f"an integer {_range_text(lo, hi, False)}"
        raise error(f"must be {what} (got {val!r})")
    return val


def check_number(val: Any, lo: float | None, hi: float | None, lo_open: bool, error) -> float:
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise error(f"must be a number, got {type(val).__name__} {val!r}")
    val = float(val)
    if not math.isfinite(val):
        raise error(f"must be a finite number (got {val!r})")
    if lo is not None and (val < lo or (lo_open and val == lo)) or hi is not None and val > hi:
        what = "positive" if (lo, hi, lo_open) == (0.0, None, True) else _range_text(lo, hi, lo_open)
        raise error(f"must be {what} (got {val!r})")
    return val


__all__ = ["Table", "check_integer", "check_number"]
