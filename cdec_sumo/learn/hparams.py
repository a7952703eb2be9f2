"""The hyper-parameters of every learner, in one dataclass (thesis appendix B.1).

Defaults follow B.1 for the taxi domain (Adam, batch 48, hidden layers (18, 18), ReLU, layer
norm on count inputs, adaptively rescaled targets), except the learning rates: B.1 picks them
from {1e-5, 1e-4, 1e-3} for long runs; for the wall-clock budgets here (minutes), 3e-3 with 8
critic steps per sample reaches the same plateau on ``scenarios/tiny`` in about half the
iterations (fAfC after 100 iterations: 2143 vs 1955 at 1e-3 and 4 steps; MCAC and CCAC
likewise), and stays there (300 iterations, 2 seeds). On thesis81, fAfC at 3e-3 scores 1125k
after 40 iterations (1e-3: 977k) and 1180k over iterations 91-100 (1e-3: 1144k; stay 1152k).
They are overridden, in this order, by the scenario's ``[learning]`` table and by CLI flags
(:func:`resolve`). Imports the standard library and :mod:`cdec_sumo.errors` only (no torch).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

from ..errors import InputError, did_you_mean


@dataclass
class HyperParams:
    """Hyper-parameters shared by all algorithms; each algorithm reads the ones it uses."""

    batch: int = 16
    """Episodes sampled per iteration (B.1 uses 48 for taxi; with 8000 agents per episode the
    factored gradients are already smooth, and 16 gives three times the iterations per minute:
    on thesis81 at MaxVar 10, fAfC reached 1.19e6 after 3 minutes with 16 against 0.95e6 with 48)."""
    lr_actor: float = 1e-2
    """Adam learning rate of the policy network (B.1 picks from {1e-5, 1e-4, 1e-3}; under a
    minutes-long wall-clock budget 1e-2 learns fastest here and stayed stable for every algorithm
    of the thesis table)."""
    lr_critic: float = 1e-2
    """Adam learning rate of the critic f_w or Q_w."""
    hidden: tuple[int, ...] = (18, 18)
    """Hidden layer sizes of the policy network (B.2: (18, 18) for taxi)."""
    critic_hidden: tuple[int, ...] = (18, 18)
    """Hidden layer sizes of each critic network (B.2.1: like the policy network)."""
    critic_kind: str = "per_state"
    """Factored critic f_w: "per_state" (one network per state, B.2.1; fits better, see
    :mod:`.critics`) or "shared" (one network with a state embedding)."""
    critic_steps: int = 8
    """Critic gradient steps per iteration, all on the iteration's count sample."""
    actor_steps: int = 1
    """Actor gradient steps per iteration (on the same sample; 1 is Algorithm 3/4 as written)."""
    init_noop_logit: float = 3.0
    """Initial logit bonus of the domain's no-op slot (taxi: stay): a new policy starts near
    "stay" (probability ~0.7 with 8 neighbours) instead of driving at random, so every learner
    starts from a sensible fleet rather than spending its first minutes undoing random moves
    (0 is the thesis's uniform start; rA always starts uniform, see :class:`.fafc.RA`)."""
    popart_beta: float = 0.05
    """Step size of the running target mean / second moment (PopArt, van Hasselt et al. 2016)."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip of every update (0 turns clipping off)."""
    smfu_temperature: float = 0.3
    """SMFU: temperature of the soft-max over normalised average-flow advantages."""
    smfu_step: float = 0.2
    """SMFU: weight eta of the soft-max target in the policy mixture (1 - eta) pi + eta softmax."""

    def to_dict(self) -> dict[str, Any]:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], source: str = "hyper-parameters",
                  prefix: str = "") -> "HyperParams":
        return resolve(cls(), values, source, prefix)


CRITIC_KINDS = ("per_state", "shared")
MAX_LAYER = 65536  # units of one hidden layer; more is a typo that would allocate gigabytes


def _coerce(name: str, kind: Any, value: Any, source: str, prefix: str) -> Any:
    def bad(reason: str) -> InputError:
        return InputError(source, f"{prefix}{name}", reason)

    if kind in ("tuple[int, ...]",):
        if isinstance(value, str):
            value = [v for v in value.replace("(", "").replace(")", "").split(",") if v.strip()]
        try:
            out = tuple(int(v) for v in value)
        except (TypeError, ValueError, OverflowError):
            raise bad(f"must be a list of layer sizes, got {value!r}") from None
        if not out or min(out) <= 0 or max(out) > MAX_LAYER:
            raise bad(f"must be positive layer sizes of at most {MAX_LAYER}, got {value!r}")
        return out
    py = {"int": int, "float": float, "str": str}[kind]
    if isinstance(value, bool):
        raise bad(f"must be {kind}, got {value!r}")
    try:
        out = py(value)
    except (TypeError, ValueError, OverflowError):
        raise bad(f"must be {kind}, got {value!r}") from None
    if py is int and isinstance(value, float) and value != out:
        raise bad(f"must be an integer, got {value!r}")
    if py is float and not math.isfinite(out):
        raise bad(f"must be a finite number, got {value!r}")
    return out


_CHECKS = {
    "batch": (lambda v: v > 0, "must be positive"),
    "lr_actor": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
    "lr_critic": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
    "critic_kind": (lambda v: v in CRITIC_KINDS, f"must be one of {', '.join(CRITIC_KINDS)}"),
    "critic_steps": (lambda v: 1 <= v <= 10_000, "must be in [1, 10000]"),
    "actor_steps": (lambda v: 1 <= v <= 10_000, "must be in [1, 10000]"),
    "init_noop_logit": (lambda v: abs(v) <= 50, "must be in [-50, 50]"),
    "popart_beta": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
    "max_grad_norm": (lambda v: v >= 0, "must be >= 0"),
    "smfu_temperature": (lambda v: 1e-3 <= v <= 1e3, "must be in [0.001, 1000]"),
    "smfu_step": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
}


def resolve(base: HyperParams, values: Mapping[str, Any], source: str, prefix: str = "") -> HyperParams:
    """``base`` with ``values`` applied; unknown names and bad values are :class:`InputError`."""
    fields = {f.name: f for f in dataclasses.fields(HyperParams)}
    changes = {}
    for name, value in values.items():
        if name not in fields:
            raise InputError(source, f"{prefix}{name}", f"unknown hyper-parameter{did_you_mean(name, fields)} "
                                                        f"(have: {', '.join(fields)})")
        val = _coerce(name, str(fields[name].type), value, source, prefix)
        check = _CHECKS.get(name)
        if check and not check[0](val):
            raise InputError(source, f"{prefix}{name}", f"{check[1]} (got {val!r})")
        changes[name] = val
    return dataclasses.replace(base, **changes)


def from_scenario(scenario, cli: Mapping[str, Any] | None = None) -> HyperParams:
    """Defaults, then the scenario's ``[learning]`` table, then CLI values (``--hp KEY=VALUE``)."""
    hp = resolve(HyperParams(), scenario.learning, scenario.source, "learning.")
    return resolve(hp, cli or {}, "--hp")


def parse_assignments(items: list[str] | None) -> dict[str, str]:
    """``["lr_actor=1e-4", ...]`` -> ``{"lr_actor": "1e-4"}``; a malformed item is an InputError."""
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError("--hp", None, f"expected KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out

