"""RL4AMOD's baselines and ours, in its macro simulator and in our count model, on its 13 cities.

The peer (StanfordASL/RL4AMOD, MIT) is imported from its checkout at run time (``--peer``), never
copied here; see ``benchmarks/_peer_adapter.py`` for how the cities are built (as its
``testing.py::setup_macro``) and run (as its ``BaseAlgorithm.test``: episode k seeded
``10 + k`` before reset, the same demand draws for every controller), with the free PuLP/CBC
solver. ``mpc`` is the peer's ``MPC.mod`` solved with PuLP (its ``MPC`` class needs CPLEX).

    python benchmarks/peer_rl4amod.py --peer PATH [--cities ...] [--controllers ...] [--ours ...]
                                      [--episodes 10] [--out results/peer_rl4amod.md]
    python benchmarks/peer_rl4amod.py --peer PATH --self-check

Our policies (``--ours``: rules by name, learners as the checkpoints ``benchmarks/cities.py``
trained, ``--minutes`` and ``--seeds`` as there) run in the peer's simulator through
``benchmarks/_peer_ours.py`` (our flows -> its desired distribution, realised by its own
``solveRebFlow``); their count-model figures are ``benchmarks/cities.py``'s evaluations
(read from its cache, or run). One job per (city, controller), cached as JSON under
``--cache`` (a rerun resumes). Writes a Markdown report, first line the command: per city and
controller, mean ± 95% t-interval over episodes of the reward, served demand (the peer's
profit of served trips), served trips and rebalancing cost, and wall seconds per episode; then
ours side by side in both simulators. Learners: the mean over training seeds, interval over
the seeds' means.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import _peer_adapter as peer_adapter  # noqa: E402
from cdec_sumo.stats import mean_ci  # noqa: E402  (the project's one interval formula)

CACHE = ROOT / "benchmarks" / "_cache" / "peer_rl4amod"
DATA_FALLBACK = ROOT.parent / "shared" / "data" / "rl4amod"  # gzipped copies of the city files
METRICS = (  # field, column, scale, decimals
    ("reward", "reward (k$)", 1e-3, 2),
    ("served_demand", "served demand (k$)", 1e-3, 2),
    ("served_trips", "served trips", 1.0, 0),
    ("rebalancing_cost", "rebalancing cost (k$)", 1e-3, 2),
)
CACHE_VERSION = 1  # bump when the adapter's numbers change meaning
OURS = ("stay", "plus-one", "min-cost-flow", "oaa", "fafc", "mcac", "ccac")
LEARNERS = ("fafc", "mcac", "ccac")


def fmt(values, scale: float, decimals: int) -> str:
    """``mean ± half`` of ``values * scale``."""
    m, h = mean_ci(np.asarray(values, dtype=float) * scale)
    return f"{m:.{decimals}f}" + ("" if math.isnan(h) else f" ± {h:.{decimals}f}")


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file, so a crash leaves the old one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def job_key(peer, city: str, controller: str, episodes: int) -> dict:
    """What a cached job's numbers depend on."""
    return dict(version=CACHE_VERSION, peer_commit=peer.commit, city=city, controller=controller,
                episodes=episodes, seed=peer.sim_cfg["seed"], max_steps=peer.sim_cfg["max_steps"],
                time_horizon=peer.sim_cfg["time_horizon"], params=peer_adapter.city_params(peer, city))


def callable_controller(peer, city: str, name: str):
    """``ours:<rule>``, ``ours:<checkpoint>`` (ours) or ``sac:<checkpoint>`` (the peer's SAC) as a
    ``desired(env)`` controller."""
    kind, spec = name.split(":", 1)
    if kind == "sac":
        return peer_adapter.PeerSAC(peer, city, spec)
    from _peer_ours import OurDesired

    return OurDesired(city, spec)


def run_job(peer, city: str, controller: str, episodes: int, cache: Path, bar) -> list[dict]:
    """The job's per-episode results, from ``cache`` when its key matches, else run and cached."""
    key = job_key(peer, city, controller, episodes)
    path = cache / f"{city}__{Path(controller).name if ':' in controller else controller}.json"
    if path.is_file():
        with open(path) as f:
            cached = json.load(f)
        if cached.get("key") == key:
            return cached["episodes"]
    done = []

    def progress(result):
        done.append(result)
        bar.set_postfix_str(f"{city}/{controller} episode {len(done)}/{episodes} "
                            f"{result.wall_s:.1f}s")

    ctrl = callable_controller(peer, city, controller) if ":" in controller else controller
    results = [asdict(r) for r in peer_adapter.run_controller(peer, city, ctrl, episodes,
                                                              on_episode=progress)]
    write_atomic(path, json.dumps(dict(key=key, episodes=results), indent=1) + "\n")
    return results


def reference_note(peer, rows: dict) -> list[str]:
    """Our Brooklyn numbers beside the peer's ``nyc_brooklyn_no_control_performance.json``."""
    perf = peer_adapter.no_control_performance(peer, "nyc_brooklyn")
    if perf is None:
        return []
    fields = ("reward", "served_demand", "rebalancing_cost")
    lines = ["", "Peer's reference, `src/envs/data/macro/nyc_brooklyn_no_control_performance.json` "
             "(k$, means rounded as `testing.py` rounds them): "
             + ", ".join(f"{f} {perf[f]}" for f in fields) + "."]
    for controller in ("no_rebalancing", "random"):
        eps = rows.get(("nyc_brooklyn", controller))
        if eps:
            ours = {f: round(float(np.mean([e[f] for e in eps])) / 1000, 2) for f in fields}
            lines.append(f"Ours, `{controller}`: " + ", ".join(f"{f} {ours[f]}" for f in fields) + ".")
    lines.append("That file was written by `testing.py`'s no-control branch, which calls "
                 "`setup_model(cfg, ...)` (not `cfg_copy`) and so re-tests the model under test; "
                 "the peer's `tutorial.ipynb` shows its `random` baseline on Brooklyn at 26.52, "
                 "48.55, 22.03 k$: the file holds a `random` run, not no rebalancing (which "
                 "costs 0).")
    return lines


def table(peer, rows: dict, args, skipped: dict) -> str:
    """The Markdown report."""
    cmd = "python " + " ".join(shlex.quote(a) for a in [os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])
    lines = [
        f"# {cmd}",
        "",
        f"RL4AMOD (StanfordASL, MIT) at commit `{peer.commit}`, its macro simulator and baselines, "
        f"imported from its checkout; PuLP/CBC solvers (`cplexpath='None'`); "
        f"{peer.sim_cfg['max_steps']} steps per episode; episode k seeded {peer.sim_cfg['seed']} + k "
        "before `env.reset()` for every controller (common random numbers). Per city "
        "`demand_ratio`, `json_hr`, `beta`, `test_tstep` (minutes per step, 3 where none is given) "
        "from `calibrated_parameters.json`. Mean ± 95% t-interval over episodes; served demand is "
        "the peer's profit of served trips (price − beta · trip time); reward = served demand − "
        "rebalancing cost. `mpc`: the peer's `src/cplex_mod/MPC.mod` (oracle demand, horizon "
        f"{peer.sim_cfg['time_horizon']}) solved with PuLP here, since its `MPC` class calls CPLEX; "
        "its episodes follow `MPC.test` (19 matchings, no matching at reset, where the others have 20).",
        "",
        "| city | tstep | controller | episodes | " + " | ".join(c for _, c, _, _ in METRICS)
        + " | s/episode |",
        "|---|---:|---|---:|" + "---:|" * (len(METRICS) + 1),
    ]
    for city in args.cities:
        tstep = peer_adapter.city_params(peer, city)["test_tstep"]
        for controller in args.controllers:
            eps = rows.get((city, controller))
            if eps is None:
                reason = skipped.get((city, controller), "not run")
                lines.append(f"| {city} | {tstep} | {controller} | 0 | " + " | ".join(["—"] * len(METRICS))
                             + f" | skipped: {reason} |")
                continue
            cells = [fmt([e[f] for e in eps], scale, dec) for f, _, scale, dec in METRICS]
            wall = float(np.mean([e["wall_s"] for e in eps]))
            lines.append(f"| {city} | {tstep} | {controller} | {len(eps)} | " + " | ".join(cells)
                         + f" | {wall:.2f} |")
    if "nyc_brooklyn" in args.cities:
        lines += reference_note(peer, rows)
    return "\n".join(lines) + "\n"


def our_specs(args) -> dict[str, list[str]]:
    """Per name in ``--ours``: the controller specs (one per training seed for a learner)."""
    ck = Path(args.checkpoints)
    return {name: ([f"ours:{ck}/{{city}}-{name}-s{s}-{args.minutes:g}min.pt" for s in args.seeds]
                   if name in LEARNERS else [f"ours:{name}"]) for name in args.ours}


def model_labels(name: str, args) -> list[str]:
    """``benchmarks/cities.py``'s policy labels of ``name``."""
    return [f"{name}-s{s}" for s in args.seeds] if name in LEARNERS else [name]


def model_results(args) -> dict:
    """Our count model's evaluations of ``--ours`` (``benchmarks/cities.py``'s jobs and cache)."""
    from cdec_sumo.parallel import run_jobs

    import cities

    jobs = []
    for city in args.cities:
        for name in args.ours:
            for label in model_labels(name, args):
                spec = (str(Path(args.checkpoints) / f"{city}-{label}-{args.minutes:g}min.pt")
                        if name in LEARNERS else name)
                jobs.append((city, label, spec, args.model_episodes))
    rows = run_jobs(cities.evaluate, jobs, Path(args.cities_cache) / "eval", label="model evaluations",
                    name=lambda j: f"{j[0]}-{j[1]}-{args.minutes:g}min-{j[3]}")
    return {(r["city"], r["policy"]): r for r in rows}


def side_by_side(peer, rows: dict, model: dict, args, specs: dict) -> list[str]:
    """Ours in the peer's simulator and in our count model (same metrics), no_rebalancing beside stay."""
    lines = ["", "## Ours in both simulators", "",
             f"Peer's simulator: {args.episodes} episodes (seeds as above) through `benchmarks/_peer_ours.py`; "
             f"our count model: {args.model_episodes} episodes (seed 0, `benchmarks/cities.py`'s evaluations). "
             "Reward = fares net of the operating cost - rebalancing cost (k$); learners: mean over training "
             f"seeds {' '.join(map(str, args.seeds))} ({args.minutes:g} CPU min each on our count model), "
             "± over the seeds' means. no_rebalancing (the peer's) and stay (ours) are the same controller: "
             "their rows in the peer's simulator must agree.", "",
             "| city | controller | peer sim: reward (k$) | served trips | reb. cost (k$) | our model: reward (k$) "
             "| served trips | reb. cost (k$) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    peer_metrics = (("reward", 1e-3, 2), ("served_trips", 1, 0), ("rebalancing_cost", 1e-3, 2))

    def cell(per_seed: list[list[float]], scale: float, dec: int) -> str:
        return fmt(per_seed[0] if len(per_seed) == 1 else [np.mean(s) for s in per_seed], scale, dec)

    for city in args.cities:
        beta = peer_adapter.city_params(peer, city)["beta"]
        if (city, "no_rebalancing") in rows:
            eps = rows[city, "no_rebalancing"]
            lines.append(f"| {city} | no_rebalancing (peer) | "
                         + " | ".join(fmt([e[f] for e in eps], s, d) for f, s, d in peer_metrics) + " | | | |")
        for name, spec_list in specs.items():
            peer_eps = [rows.get((city, s.format(city=city))) for s in spec_list]
            ours = [model.get((city, label)) for label in model_labels(name, args)]
            if any(e is None for e in peer_eps) or any(o is None for o in ours):
                lines.append(f"| {city} | {name} | missing | | | | | |")
                continue
            peer_cells = [cell([[e[f] for e in eps] for eps in peer_eps], s, d) for f, s, d in peer_metrics]
            reb = [[60.0 * beta * h for h in o["empty_h"]] for o in ours]  # move_per_min = beta
            our_cells = [cell([o["profit"] for o in ours], 1e-3, 2), cell([o["served"] for o in ours], 1, 0),
                         cell(reb, 1e-3, 2)]
            lines.append(f"| {city} | {name} | " + " | ".join(peer_cells + our_cells) + " |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--peer", required=True, help="RL4AMOD checkout (work tree)")
    ap.add_argument("--cities", nargs="+", default=list(peer_adapter.CITIES),
                    choices=peer_adapter.CITIES, metavar="CITY")
    ap.add_argument("--controllers", nargs="+", default=list(peer_adapter.PEER_CONTROLLERS),
                    choices=peer_adapter.PEER_CONTROLLERS + peer_adapter.EXTRA_CONTROLLERS)
    ap.add_argument("--ours", nargs="*", default=list(OURS), choices=OURS,
                    help="our policies, in the peer's simulator and in ours (none: the peer's only)")
    ap.add_argument("--minutes", type=float, default=1.0, help="the learners' budget (benchmarks/cities.py)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="the learners' training seeds")
    ap.add_argument("--model-episodes", type=int, default=32, help="count-model episodes (benchmarks/cities.py)")
    ap.add_argument("--cities-cache", default=str(ROOT / "benchmarks" / "_cache" / "cities"))
    ap.add_argument("--checkpoints", default=None, help="the learners' checkpoints (default: CITIES_CACHE/checkpoints)")
    ap.add_argument("--sac", default=None, metavar="PATH",
                    help="the peer's SAC checkpoint for Brooklyn (default: PEER/ckpt/SAC_nyc_brooklyn_best.pth if there)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--out", default=str(ROOT / "results" / "peer_rl4amod.md"))
    ap.add_argument("--cache", default=str(CACHE), help="per-job JSON results (resume)")
    ap.add_argument("--data-fallback", default=str(DATA_FALLBACK),
                    help="gzipped city files used where the checkout's are missing or LFS pointers")
    ap.add_argument("--self-check", action="store_true",
                    help="check the adapter (identity target == no_rebalancing) and exit")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be at least 1")
    args.checkpoints = args.checkpoints or str(Path(args.cities_cache) / "checkpoints")
    cache = Path(args.cache)
    try:
        peer = peer_adapter.load_peer(args.peer, args.cities, args.data_fallback, cache / "data")
    except peer_adapter.PeerError as e:
        print(f"peer_rl4amod: error: {e}", file=sys.stderr)
        return 2
    if args.self_check:
        t0 = time.perf_counter()
        try:
            lines = peer_adapter.self_check(peer)
            if args.ours:  # our stay through our adapter is the peer's no_rebalancing, episode for episode
                ours = peer_adapter.run_controller(peer, "nyc_brooklyn",
                                                   callable_controller(peer, "nyc_brooklyn", "ours:stay"), 3)
                theirs = peer_adapter.run_controller(peer, "nyc_brooklyn", "no_rebalancing", 3)
                assert [(r.reward, r.served_trips) for r in ours] == [(r.reward, r.served_trips) for r in theirs], \
                    "our stay in the peer's simulator differs from its no_rebalancing"
                lines.append("our stay through _peer_ours == the peer's no_rebalancing (3 episodes, Brooklyn)")
        except AssertionError as e:
            print(f"peer_rl4amod: self-check FAILED: {e}", file=sys.stderr)
            return 1
        print("\n".join(lines))
        print(f"self-check passed in {time.perf_counter() - t0:.1f}s")
        return 0
    specs = our_specs(args)
    jobs = [(c, k) for c in args.cities for k in args.controllers]
    sac = Path(args.sac) if args.sac else peer.root / "ckpt" / "SAC_nyc_brooklyn_best.pth"
    if "nyc_brooklyn" in args.cities and sac.is_file():
        jobs.append(("nyc_brooklyn", f"sac:{sac}"))
    jobs += [(c, s.format(city=c)) for c in args.cities for spec_list in specs.values() for s in spec_list]
    missing = [s[5:] for _, s in jobs if s.startswith("ours:") and s.endswith(".pt") and not Path(s[5:]).exists()]
    if missing:
        print(f"peer_rl4amod: error: {missing[0]}: checkpoint not found ({len(missing)} missing; "
              "benchmarks/cities.py trains them, with the same --minutes and --seeds)", file=sys.stderr)
        return 2
    rows, skipped = {}, {}
    with tqdm(jobs, desc="peer_rl4amod", unit="job", file=sys.stderr) as bar:
        for city, controller in bar:
            bar.set_postfix_str(f"{city}/{controller}")
            try:
                rows[city, controller] = run_job(peer, city, controller, args.episodes, cache, bar)
            except RuntimeError as e:  # a solver that found no solution
                skipped[city, controller] = str(e).splitlines()[0]
    text = table(peer, rows, args, skipped)
    for (city, name), eps in rows.items():
        if name.startswith("sac:"):
            text += (f"\nThe peer's trained SAC ({Path(name[4:]).name}, loaded with weights_only=True) on {city}: "
                     + ", ".join(f"{col} {fmt([e[f] for e in eps], s, d)}" for f, col, s, d in METRICS) + ".\n")
    if specs:
        text += "\n".join(side_by_side(peer, rows, model_results(args), args, specs)) + "\n"
    print(text, end="")
    write_atomic(Path(args.out), text)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
