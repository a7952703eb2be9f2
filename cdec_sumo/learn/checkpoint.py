"""Checkpoints of a training run: write atomically, read safely, refuse a foreign scenario.

A checkpoint is one ``torch.save`` file holding ``{"meta": <JSON text>, "state": <tensors>}``:
the state dicts of policy, critic and optimisers, and as metadata the
algorithm, the hyper-parameters, the scenario's fingerprint (zones, adjacency, horizon, busy
states), the observation layout, the iteration, the training time, the numpy RNG state and
the metrics so far. It is read with ``torch.load(..., weights_only=True)`` (no pickled code)
and its metadata strictly (:class:`~cdec_sumo.config.Table`: every field present and of its
type, no unknown ones), so a hand-edited file fails as one line, not deep in a learner. An
unreadable file, or one made for an incompatible scenario, is an
:class:`~cdec_sumo.errors.InputError` naming the file and the field (``scenario.zone_ids``).

Imports torch and the learner registry; never the CLI.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from ..config import Table
from ..errors import InputError
from ..outputs import atomic_write
from .algorithms import ALGORITHMS, make_learner
from .hparams import HyperParams
from .loop import Learner
from .policy import TorchPolicy, obs_layout

FORMAT = 1
META_KEYS = ("format", "algo", "hparams", "seed", "scenario_name", "scenario", "obs_layout", "n_states",
             "n_actions", "iteration", "wall_s", "rng", "metrics")
METRIC_KEYS = ("iteration", "objective", "objective_ci95", "critic_loss", "wall_s")  # what --resume plots


def save_checkpoint(path: str | os.PathLike, learner: Learner, scenario, state: dict | None = None,
                    metrics: list[dict] | None = None, wall_s: float = 0.0,
                    iteration: int | None = None, rng_state: dict | None = None) -> Path:
    """Write ``learner`` (or a snapshot ``state`` of it) to ``path`` atomically (tmp + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    domain = learner.domain
    meta = {
        "format": FORMAT,
        "algo": learner.name,
        "hparams": learner.hp.to_dict(),
        "seed": learner.seed,
        "scenario_name": scenario.name,
        "scenario": domain.fingerprint(),
        "obs_layout": learner.layout.to_dict(),
        "n_states": domain.n_states,
        "n_actions": domain.n_actions,
        "iteration": learner.iteration if iteration is None else iteration,
        "wall_s": wall_s,
        "rng": learner.rng_state() if rng_state is None else rng_state,
        "metrics": metrics or [],
    }
    payload = {"meta": json.dumps(meta), "state": learner.state_dict() if state is None else state}
    return atomic_write(path, lambda tmp: torch.save(payload, tmp))


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, Any], dict]:
    """``(meta, state)`` of a checkpoint; anything unreadable is an InputError."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(path, None, "checkpoint not found") from None
    except Exception as err:  # a truncated file, not a torch file, a pickled object, ...
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(path, None, f"not a readable checkpoint ({reason})") from None
    if not isinstance(payload, dict) or "meta" not in payload or "state" not in payload:
        raise InputError(path, None, "not a cdec-sumo checkpoint (no meta/state)")
    try:
        meta = json.loads(payload["meta"])
    except (TypeError, ValueError) as err:
        raise InputError(path, "meta", f"unreadable metadata: {err}") from None
    if not isinstance(meta, dict):
        raise InputError(path, "meta", "must be a JSON object")
    _check_meta(Table(path, meta, "meta.").keys(META_KEYS))
    if not isinstance(payload["state"], dict):
        raise InputError(path, "state", "must be a table of state dicts")
    return meta, payload["state"]


def _check_meta(m: Table) -> None:
    """Every field a checkpoint's metadata must have, with its type (a hand edit fails here)."""
    if m.any("format") != FORMAT:
        raise m.error("format", f"unsupported checkpoint format {m.any('format')!r} (want {FORMAT})")
    if m.any("algo") not in ALGORITHMS:
        raise m.error("algo", f"unknown algorithm {m.any('algo')!r}")
    for key in ("hparams", "scenario", "obs_layout", "rng"):
        m.sub(key, required=True)
    m.text("scenario_name")
    m.integer("seed", lo=0)
    m.integer("n_states", lo=1)
    m.integer("n_actions", lo=1)
    m.integer("iteration", lo=0)
    m.number("wall_s", lo=0.0)
    metrics = m.items("metrics")
    for k, row in enumerate(metrics):
        if not isinstance(row, dict) or not isinstance(row.get("iteration"), int) or not all(
                isinstance(row.get(key), (int, float)) for key in METRIC_KEYS):
            raise m.error(f"metrics[{k}]", f"must be a row of numbers with {', '.join(METRIC_KEYS)}")


def _brief(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


HINTS = {"calibration_sha256": " (the calibration file changed after training: train again on it)"}


# What a policy's moves do not depend on, only what it was trained on: the count model's service
# (the observation is the counts and demand either way). A run that only gathers data, such as
# calibrate's exploration, may act with a policy trained on another calibration of the city.
TRAINED_ON = ("calibration", "calibration_sha256")


def check_compatible(meta: dict, scenario, domain, path: str | os.PathLike, ignore: tuple[str, ...] = ()) -> None:
    """Raise an InputError naming the first field where the checkpoint and scenario differ
    (``ignore``: fingerprint fields not checked, e.g. :data:`TRAINED_ON`)."""
    want = domain.fingerprint()
    have = meta.get("scenario", {})
    for key, value in want.items():
        if key not in ignore and have.get(key) != value:
            trained = (f"checkpoint was trained for {_brief(have[key])}" if key in have
                       else "checkpoint does not record it (made before checkpoints did)")
            raise InputError(path, f"scenario.{key}",
                             f"{trained}, scenario {scenario.source} has {_brief(value)}{HINTS.get(key, '')}")
    layout = obs_layout(domain).to_dict()
    if meta.get("obs_layout") != layout:
        raise InputError(path, "obs_layout", f"checkpoint observes {_brief(meta.get('obs_layout'))}, "
                                             f"this domain {_brief(layout)}")
    if (meta.get("n_states"), meta.get("n_actions")) != (domain.n_states, domain.n_actions):
        raise InputError(path, "n_states/n_actions", "do not match the scenario's domain")


def _restored(path, scenario, domain, ignore: tuple[str, ...], actor_only: bool) -> tuple[Learner, dict]:
    """``(learner, meta)``: the checkpoint's learner built for ``domain`` with its saved state
    (``actor_only``: the actor's alone), iteration and random state."""
    meta, state = read_checkpoint(path)
    check_compatible(meta, scenario, domain, path, ignore)
    hp = HyperParams.from_dict(meta["hparams"], source=str(path), prefix="hparams.")
    with torch.random.fork_rng():  # building the networks must not reseed the caller's torch
        learner = make_learner(meta["algo"], domain, hp, int(meta.get("seed", 0)))
    try:
        if actor_only:
            learner.policy.load_state_dict(state["policy"])
        else:
            learner.load_state_dict(state)
    except (KeyError, RuntimeError, ValueError, TypeError, AttributeError, IndexError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(path, "state", f"does not fit {meta['algo']}'s networks ({reason})") from None
    learner.iteration = int(meta["iteration"])
    try:
        learner.set_rng_state(meta["rng"])
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(path, "meta.rng", f"not a numpy generator state ({err})") from None
    return learner, meta


def load_learner(path: str | os.PathLike, scenario, domain, ignore: tuple[str, ...] = ()) -> tuple[Learner, dict]:
    """The learner of a checkpoint, restored to its saved iteration, and the metadata
    (``ignore``: as :func:`check_compatible`)."""
    return _restored(path, scenario, domain, ignore, actor_only=False)


def load_policy(path: str | os.PathLike, scenario, domain, ignore: tuple[str, ...] = ()) -> TorchPolicy:
    """The trained policy of a checkpoint, ready for the sampler or the SUMO bridge (``ignore``:
    as :func:`check_compatible`). Only the actor is restored: acting needs nothing else, and a
    global critic's state holds the calibration it was trained on (MCAC's, CCAC's), so a policy
    trained on a calibrated model may act where the model is another (``ignore=TRAINED_ON``)."""
    learner, meta = _restored(path, scenario, domain, ignore, actor_only=True)
    return TorchPolicy(learner.policy, f"{meta['algo']}@{Path(path).name}")

