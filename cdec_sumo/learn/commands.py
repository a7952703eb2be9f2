"""`cdec-sumo train` and `cdec-sumo evaluate`: the learning side of the command line.

``train SCENARIO --algo NAME [--iters N] [--minutes M] [--seed S] [--out DIR] [--resume]``
trains one algorithm of :mod:`.algorithms` and writes to ``--out`` (default
``runs/train-<scenario>-<algo>-s<seed>``): ``checkpoint.pt`` (atomically, every
``--checkpoint-every`` iterations and at the end), ``metrics.parquet`` / ``metrics.csv`` (one
row per iteration: objective, losses, entropy, times), ``learning_curve.png`` and ``run.json``.
Checkpoint and metrics are committed together with Ctrl-C held back (the checkpoint first, so
the metrics files are never ahead of it); Ctrl-C keeps the last finished iteration's
checkpoint and metrics and exits 130. A fresh run first removes an earlier run's metrics,
curve and run.json from ``--out`` (a checkpoint there is refused: ``--resume`` it).

``evaluate SCENARIO --policy CKPT|stay|uniform|greedy|plus-one|min-cost-flow|oaa`` samples
``--episodes`` episodes and prints mean ± 95% CI of objective, revenue, served rate and QoS
penalty per episode.

The CLI (:mod:`cdec_sumo.cli`) calls ``add_train_args``, ``run_train``, ``add_evaluate_args``
and ``run_evaluate``. Torch and the learners are imported only when a command runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..outputs import atomic_write, make_out_dir, sigint_deferred, write_json, write_table
from ..stats import t_halfwidth

DEFAULT_ITERS = 100
# The names of .algorithms.ALGORITHMS, repeated so that building the CLI does not import torch
# (a test keeps the two equal).
ALGORITHM_NAMES = ("fafc", "fafc-0", "fafc-g", "ac", "afc", "fac", "ga", "ra", "mcac", "ccac", "vanilla-ac",
                   "fa-avg-flow", "smfu")
SCENARIO_HELP = "scenario .toml, directory with scenario.toml, or builtin:NAME (default: builtin:tiny)"
SUMMARY_KPIS = ("objective", "revenue", "served_rate", "qos_penalty", "move_cost", "served", "unserved")
TRAIN_OUTPUTS = ("metrics.parquet", "metrics.csv", "learning_curve.png", "run.json")


# --------------------------------------------------------------------------- train

def add_train_args(p: argparse.ArgumentParser) -> None:
    from ..cli import DEFAULT_SCENARIO, add_scenario_overrides

    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=SCENARIO_HELP)
    p.add_argument("--algo", required=True, help=f"algorithm: {', '.join(ALGORITHM_NAMES)}")
    p.add_argument("--iters", type=int, default=None,
                   help=f"train until this iteration (default {DEFAULT_ITERS} unless --minutes is given)")
    p.add_argument("--minutes", type=float, default=None, help="wall-clock training budget in minutes")
    p.add_argument("--out", default=None,
                   help="output directory (default runs/train-<scenario>-<algo>-s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--checkpoint-every", type=int, default=10, metavar="N",
                   help="write the checkpoint and metrics every N iterations (default 10)")
    p.add_argument("--batch", type=int, default=None, help="episodes per iteration (hyper-parameter batch)")
    p.add_argument("--lr", type=float, default=None, help="learning rate of actor and critic")
    p.add_argument("--hp", action="append", default=[], metavar="KEY=VALUE",
                   help="set a hyper-parameter (see cdec_sumo.learn.hparams), repeatable")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: the networks are small, the sampler is numpy)")
    add_scenario_overrides(p)


def _set_threads(n: int) -> None:  # n >= 1: checked with every flag (cli.check_flags)
    import torch

    torch.set_num_threads(n)


def _cli_hparams(args) -> dict:
    from .hparams import parse_assignments

    values: dict = parse_assignments(args.hp)
    if args.batch is not None:
        values["batch"] = args.batch
    if args.lr is not None:
        values["lr_actor"] = values["lr_critic"] = args.lr
    return values


def run_train(args) -> int:
    from tqdm import tqdm

    from ..cli import load_with_overrides
    from ..domains import make_domain
    from .algorithms import canonical_name, make_learner
    from .checkpoint import load_learner, save_checkpoint
    from .hparams import from_scenario
    from .loop import run

    algo = canonical_name(args.algo)
    _set_threads(args.threads)
    scen, seed = load_with_overrides(args)
    domain = make_domain(scen)
    out = Path(args.out) if args.out else Path("runs") / f"train-{scen.name}-{algo}-s{seed}"
    ckpt = out / "checkpoint.pt"
    cli_hp = _cli_hparams(args)
    if args.resume:
        if not ckpt.exists():
            raise InputError(ckpt, None, "nothing to resume: no checkpoint here")
        if cli_hp:
            raise InputError("--hp", None, "a resumed run keeps its checkpoint's hyper-parameters")
        learner, meta = load_learner(ckpt, scen, domain)
        if meta["algo"] != algo:
            raise InputError("--algo", None, f"{ckpt} is a {meta['algo']} run, not {algo}")
        history, wall = list(meta["metrics"]), float(meta["wall_s"])
    else:
        if ckpt.exists():
            raise InputError(out, "--out", "already holds a checkpoint; pass --resume to continue it "
                                           "or choose another --out")
        hp = from_scenario(scen, cli_hp)
        scen.check_memory(hp.batch, "batch")
        try:
            learner = make_learner(algo, domain, hp, seed)
        except ValueError as err:  # an algorithm that cannot model this domain
            raise InputError("--algo", None, str(err)) from None
        history, wall = [], 0.0
        for name in TRAIN_OUTPUTS:  # an earlier run's files, never mixed with this one's
            (out / name).unlink(missing_ok=True)
    iters = args.iters if args.iters is not None or args.minutes is not None else DEFAULT_ITERS
    make_out_dir(out)
    write_json(out / "run.json", {"algo": algo, "scenario": scen.name, "source": scen.source, "seed": seed,
                                   **scenario_settings(scen), "hparams": learner.hp.to_dict()})

    # The last finished iteration: what Ctrl-C saves (an interrupted update is dropped).
    done = (learner.state_dict(), learner.rng_state(), learner.iteration, wall)

    def save(snapshot) -> None:
        state, rng, iteration, wall_s = snapshot
        rows = [h for h in history if h["iteration"] <= iteration]
        with sigint_deferred():  # checkpoint first: the metrics are never ahead of it
            save_checkpoint(ckpt, learner, scen, state=state, metrics=rows, wall_s=wall_s,
                            iteration=iteration, rng_state=rng)
            write_metrics(rows, out)

    bar = tqdm(total=iters, initial=learner.iteration, desc=f"train {algo}", unit="it",
               disable=args.no_progress, dynamic_ncols=True)
    interrupted = False
    try:
        for m in run(learner, iters, args.minutes, wall_s=wall):
            history.append(m)
            done = (learner.state_dict(), learner.rng_state(), learner.iteration, m["wall_s"])
            bar.update(1)
            bar.set_postfix_str(f"it {m['iteration']} objective {m['objective']:.5g} "
                                f"critic loss {m['critic_loss']:.3g}")
            if learner.iteration % args.checkpoint_every == 0:
                save(done)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    history[:] = [h for h in history if h["iteration"] <= done[2]]  # no row of an unsaved iteration
    with sigint_deferred():
        save(done)
        plot_learning_curve(history, out / "learning_curve.png", f"{algo} on {scen.name}")
    tail = [h["objective"] for h in history[-10:]]
    last = f", mean objective of the last {len(tail)} iterations {np.mean(tail):.6g}" if tail else ""
    state = "interrupted at" if interrupted else "trained to"
    print(f"{algo} on {scen.name}: {state} iteration {done[2]} ({done[3]:.0f} s of training){last}")
    print(f"outputs: {out}")
    return 130 if interrupted else 0


def write_metrics(history: list[dict], out: Path) -> None:
    df = pd.DataFrame(history)
    write_table(df, out / "metrics.parquet")
    write_table(df, out / "metrics.csv")


def plot_learning_curve(history: list[dict], path: Path, title: str) -> None:
    """Objective (with its 95% CI over the iteration's episodes) and critic loss per iteration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    df = pd.DataFrame(history)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    if len(df):
        it, obj = df["iteration"], df["objective"]
        ax1.plot(it, obj, lw=1, label="sampled episodes")
        ax1.fill_between(it, obj - df["objective_ci95"], obj + df["objective_ci95"], alpha=0.25, lw=0)
        if "flow_objective" in df:
            ax1.plot(it, df["flow_objective"], lw=1, ls="--", label="average-flow estimate")
        ax1.legend(loc="lower right")
        if df["critic_loss"].notna().any():
            ax2.plot(it, df["critic_loss"], lw=1, color="C1")
            ax2.set_yscale("log")
    ax1.set_ylabel("objective per episode")
    ax1.set_title(title)
    ax2.set_ylabel("critic loss (normalised)")
    ax2.set_xlabel("iteration")
    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)


# --------------------------------------------------------------------------- evaluate

def add_evaluate_args(p: argparse.ArgumentParser) -> None:
    from ..cli import DEFAULT_SCENARIO, add_scenario_overrides
    from ..registry import POLICY_NAMES

    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=SCENARIO_HELP)
    p.add_argument("--policy", required=True, help=f"{'|'.join(POLICY_NAMES)} or a checkpoint path")
    p.add_argument("--episodes", type=int, default=96, help="number of episodes (default 96)")
    p.add_argument("--batch", type=int, default=48, help="episodes sampled together (default 48)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--rerun", default=None, metavar="PATH.rrd", help="also write a Rerun recording")
    add_scenario_overrides(p)


def evaluate_policy(domain, policy, episodes: int, seed: int, batch: int = 48,
                    progress: bool = False, on_batch=None) -> pd.DataFrame:
    """Per-episode KPI totals of ``episodes`` sampled episodes (columns: the period KPIs, served_rate):
    :func:`~cdec_sumo.simulate.run_simulation` keeping the KPIs only (Ctrl-C is raised on).

    ``on_batch(rollout, episode_offset)`` sees every batch before its tables are reused.
    """
    from ..simulate import episode_totals, run_simulation

    res = run_simulation(domain, policy, episodes, seed, batch=batch, progress=progress, on_batch=on_batch,
                         keep=False, label="evaluate")
    if res.interrupted:
        raise KeyboardInterrupt
    return episode_totals(res.kpis)


def run_evaluate(args) -> int:
    from ..cli import load_with_overrides
    from ..domains import make_domain
    from ..registry import make_policy

    _set_threads(args.threads)
    scen, seed = load_with_overrides(args)
    scen.check_memory(args.batch, transitions=False)  # evaluate keeps no n_sas
    domain = make_domain(scen)
    policy = make_policy(args.policy, scen, domain)
    recorder = None
    if args.rerun:
        from ..viz.record import ModelRecorder

        recorder = ModelRecorder(args.rerun, scen, domain, application="evaluate")
    try:
        per_ep = evaluate_policy(domain, policy, args.episodes, seed, args.batch, progress=not args.no_progress,
                                 on_batch=recorder.log_rollout if recorder else None)
    finally:
        if recorder is not None:
            recorder.close()
    settings = "".join(f", {k.replace('_', ' ')} {v:g}" for k, v in scenario_settings(scen).items() if k != "fleet_size")
    print(f"{scen.name}: policy {args.policy}, {args.episodes} episodes of {scen.horizon} periods, "
          f"{scen.fleet_size} {domain.agents_label}{settings}, seed {seed}")
    print(format_ci(per_ep))
    return 0


def scenario_settings(scen) -> dict:
    """What a run's record says of its scenario's settings: fleet size, and for a taxi city
    MaxVar and the QoS weight."""
    out = {"fleet_size": scen.fleet_size}
    if scen.domain == "taxi":
        out.update(max_var=scen.max_var, qos_weight=scen.qos_weight)
    return out


def format_ci(per_ep: pd.DataFrame) -> str:
    """``name  mean ± half-width`` lines (95% t-interval) of per-episode KPIs."""
    lines = [f"{'per episode':<14}{'mean':>14}   {'95% CI':<10}"]
    for name in SUMMARY_KPIS if "served" in per_ep else per_ep.columns:  # a taxi city's, or the domain's
        col = per_ep[name].astype(float)
        half = t_halfwidth(col.to_numpy())
        lines.append(f"{name:<14}{col.mean():>14.6g} ± {half:<10.3g}")
    return "\n".join(lines)
