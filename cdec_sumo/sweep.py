"""``cdec-sumo sweep``: a grid of scenario overrides x policies x seeds on the count model.

Every cell is one job (:mod:`cdec_sumo.parallel`): a rule or planner is evaluated, a learner
is trained for ``--minutes`` CPU minutes (or ``--iters`` iterations: then every run of the
sweep gives the same table) with the cell's seed (its checkpoint kept) and then
evaluated, each on ``--episodes`` model episodes drawn from the cell's seed (every policy of a
seed sees the same demand draws). Cells run one at a time, or ``--workers N`` at once on a
local Ray (``--address``: a Ray cluster). Each finished cell is kept under ``OUT/cells/`` (and a
learner's checkpoint under ``OUT/checkpoints/``), so an interrupted sweep resumes; the table
``OUT/sweep.parquet`` is written once every cell is in, one row per cell: the overrides, policy, seed, episodes, the mean and 95% half-width (t quantile) of
the objective and the served share per episode, revenue, move cost, and for learners the
iterations and CPU seconds of training.

    cdec-sumo sweep SCENARIO --policies stay min-cost-flow mcac --seeds 0 1 2 \\
        --set max_var=1,10 --set qos_weight=0,1 --minutes 2 --out runs/sweep

Sits on top of the model and the learners; nothing below imports it.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time
from pathlib import Path

from .errors import InputError
from .parallel import add_parallel_args, job_name, run_jobs

OVERRIDES = {"max_var": float, "qos_weight": float, "fleet_size": int}  # what load_scenario can override


def add_sweep_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario .toml, directory with scenario.toml, or builtin:NAME")
    p.add_argument("--policies", nargs="+", required=True,
                   help="rules, planners (stay, greedy, min-cost-flow, oaa, ...) and learners (fafc, mcac, ...)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds of training and evaluation (default 0)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=V1,V2",
                   help=f"a scenario override and its values, one axis of the grid ({', '.join(OVERRIDES)}); repeatable")
    p.add_argument("--minutes", type=float, default=2.0, help="CPU minutes of training per learner cell (default 2)")
    p.add_argument("--iters", type=int, default=None,
                   help="train each learner this many iterations instead (the same cells on any machine)")
    p.add_argument("--episodes", type=int, default=32, help="evaluation episodes per cell (default 32)")
    p.add_argument("--out", required=True, help="output folder: sweep.parquet, cells/ (one JSON per cell), checkpoints/")
    add_parallel_args(p)


def parse_axes(items: list[str]) -> dict[str, list]:
    """``["max_var=1,10", ...]`` -> ``{"max_var": [1.0, 10.0], ...}``, checked."""
    axes: dict[str, list] = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in OVERRIDES:
            raise InputError("--set", None, f"{item!r}: expected KEY=V1,V2 with KEY one of {', '.join(OVERRIDES)}")
        if key in axes:
            raise InputError("--set", None, f"{key} given twice")
        try:
            vals = [OVERRIDES[key](v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise InputError("--set", None, f"{item!r}: values of {key} must be {OVERRIDES[key].__name__}s") from None
        if not vals or any(not math.isfinite(v) or v < 0 for v in vals) or (key == "fleet_size" and min(vals) < 1):
            raise InputError("--set", None, f"{item!r}: needs non-negative finite values (fleet_size at least 1)")
        axes[key] = vals
    return axes


def cell(scenario: str, overrides_json: str, policy: str, seed: int, minutes: float, iters: int | None,
         episodes: int, ckpt_dir: str) -> dict:
    """One cell: train ``policy`` if it is a learner, then evaluate it; a row of the table."""
    from .domains import make_domain
    from .registry import make_policy
    from .scenario import load_scenario
    from .simulate import episode_totals, run_simulation
    from .stats import mean_ci

    overrides = json.loads(overrides_json)
    scen = load_scenario(scenario, **overrides)
    domain = make_domain(scen)
    row: dict = {**overrides, "policy": policy, "seed": seed, "episodes": episodes,
                 "train_iterations": 0, "train_cpu_s": 0.0}
    from .learn.algorithms import ALGORITHMS

    if policy in ALGORITHMS:
        import torch

        from .learn.algorithms import make_learner
        from .learn.checkpoint import save_checkpoint
        from .learn.hparams import from_scenario
        from .learn.loop import run

        torch.set_num_threads(1)  # one CPU per cell: cells share the machine fairly
        learner = make_learner(policy, domain, from_scenario(scen), seed)
        cpu0 = time.process_time()
        for _ in run(learner, iters=iters, minutes=None if iters else minutes, clock="cpu"):
            pass
        cpu = time.process_time() - cpu0
        name = job_name((Path(scenario).stem, *[f"{k}{v:g}" for k, v in overrides.items()], policy, seed))
        save_checkpoint(Path(ckpt_dir) / f"{name}.pt", learner, scen)
        row.update(train_iterations=int(learner.iteration), train_cpu_s=float(cpu))
        pol = learner.as_policy()
    else:
        pol = make_policy(policy, scen, domain)
    per_ep = episode_totals(run_simulation(domain, pol, episodes, seed, progress=False).kpis)
    if "served_rate" in per_ep:  # a taxi city's KPIs (other domains: the objective)
        per_ep["served_share"] = per_ep["served_rate"]
    for col in [c for c in ("objective", "served_share", "revenue", "move_cost") if c in per_ep]:
        row[col], row[f"{col}_ci95"] = mean_ci(per_ep[col])
    return row


def run_sweep(args) -> int:
    import pandas as pd

    from .learn.algorithms import ALGORITHMS
    from .outputs import make_out_dir, write_table
    from .registry import POLICY_NAMES
    from .scenario import load_scenario

    axes = parse_axes(args.set)
    for p in args.policies:
        if p not in POLICY_NAMES and p not in ALGORITHMS:
            raise InputError("--policies", None, f"unknown policy {p!r} (rules and planners: {', '.join(POLICY_NAMES)}; "
                                                 f"learners: {', '.join(ALGORITHMS)})")
    if any(s < 0 for s in args.seeds):
        raise InputError("--seeds", None, "seeds are non-negative integers")
    scenario = str(Path(args.scenario).resolve()) if not str(args.scenario).startswith("builtin:") else args.scenario
    grid = [dict(zip(axes, values)) for values in itertools.product(*axes.values())] or [{}]
    for overrides in grid:  # a bad scenario or override fails here, before any cell runs
        load_scenario(scenario, **overrides)
    out = make_out_dir(args.out)
    cells, ckpts = out / "cells", out / "checkpoints"
    ckpts.mkdir(parents=True, exist_ok=True)
    jobs = [(scenario, json.dumps(o), p, s, args.minutes, args.iters, args.episodes, str(ckpts))
            for o in grid for p in args.policies for s in args.seeds]

    def name(job: tuple) -> str:
        over = json.loads(job[1])
        return job_name((*[f"{k}{v:g}" for k, v in over.items()], job[2], job[3]))

    rows = run_jobs(cell, jobs, cells, workers=args.workers, address=args.address, name=name, label="cells",
                    progress=not args.no_progress, describe=lambda r: f"objective {r['objective']:.1f}"
                                       + (f", served {r['served_share']:.1%}" if "served_share" in r else ""))
    table = pd.DataFrame(rows)
    write_table(table, out / "sweep.parquet")
    show = [c for c in (*axes, "policy", "seed", "objective", "objective_ci95", "served_share") if c in table]
    print(table[show].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(f"outputs: {out / 'sweep.parquet'} ({len(table)} cells; checkpoints in {ckpts})")
    return 0


__all__ = ["add_sweep_args", "run_sweep", "cell", "parse_axes"]
