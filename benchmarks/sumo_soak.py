"""Soak test of the SUMO side: every policy x seeds x cities; crashes, exit codes, teleports, speed.

For each scenario (default: grid4-event, grid9, lux with its background traffic, and drt, a
town from SUMO's own wheel) and each of ``--seeds``, one SUMO run of every policy: stay,
greedy, plus-one, min-cost-flow, a learned MCAC checkpoint (trained ``--train-minutes`` CPU
minutes on the scenario's count model, or ``--checkpoints DIR/<scenario>.pt``) and SUMO's own
dispatch (``sumo-native``, the scenario's ``native_dispatch``; only where the fleet has at most
``--native-max-taxis``, since SUMO's dispatchers compare every idle taxi with every waiting
passenger and with 1000 taxis run slower than real time). Every run goes through
``run_in_sumo`` as ``validate`` does (SUMO in a worker process), so a SUMO crash shows up as
exit 3, not as a dead benchmark. Each finished run is kept in ``--cache`` (one JSON per run),
so an interrupted soak resumes; ``--workers N`` runs N at once on Ray (each SUMO in its own
process; ``--address`` for a Ray cluster).

Per run: exit code (0 ok, 1 teleports, 3 crashed, 4 gridlock), teleports, vehicles helped out
of a place where SUMO would teleport them (``unstuck``, see ``Fleet.unstick``), collisions
(SUMO warns and goes on; a vehicle forcing its way in may cause one), real-time factor
(simulated / wall seconds of the bridged run), taxis that lost their stops in SUMO and were
given them again (``restopped``, see ``Fleet.restop``), the share of the moves SUMO refused (a stop it
would not take, e.g. on a lane taxis may not use, or an edge it cannot reach) and bridge overhead

    y = wall time of the bridged run / (time inside SUMO's simulation steps
                                         + time inside the SUMO commands that route a taxi),

i.e. the run against the same SUMO run with the bridge's own work (reading the fleet,
observations, policy draws, dispatch choices, bookkeeping) taken out: the routes SUMO computes
for a dispatched or repositioned taxi are simulation work every dispatcher pays, SUMO's own
included. The raw ratio against the steps alone is printed beside it.

    python benchmarks/sumo_soak.py [--scenarios grid4-event grid9 lux drt] [--seeds 0 1 2 3 4]
                                   [--policies ...] [--train-minutes 2] [--workers 2] [--cache DIR]

Last line: ``runs=<n> crashes=<c> teleport_runs=<t> moves_refused=<m> lux_rtf=<r> lux_bridge_overhead=<y>``
(m: refused moves over all moves asked for; r: median real-time factor of lux's bridged runs;
y: their mean overhead).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from cdec_sumo.parallel import add_parallel_args, run_jobs  # noqa: E402
from cdec_sumo.registry import make_policy  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.sumo.validate import NATIVE, prepare, run_in_sumo  # noqa: E402
from sumo_validate import cached_learner  # noqa: E402

SCENARIOS = ("grid4-event", "grid9", "lux", "drt")
POLICIES = ("stay", "greedy", "plus-one", "min-cost-flow", "mcac", NATIVE)
LEARNED = "mcac"


def one_run(scenario: str, policy: str, seed: int, spec: str) -> dict:
    """One SUMO run of ``policy`` (``spec``: its name or checkpoint); a row of what it did."""
    import tempfile

    scen = load_scenario(ROOT / "scenarios" / scenario)
    setup = prepare(scen, seed)
    native = policy == NATIVE
    with tempfile.TemporaryDirectory() as out_dir:
        outcome = run_in_sumo(setup, policy, Path(out_dir), native=native,
                              policy=None if native else make_policy(spec, scen, setup.domain), write=False)
    res = outcome.result
    tot = outcome.totals()
    inside = res.wall_sumo_s + res.wall_routing_s
    return dict(scenario=scenario, policy=policy, seed=seed, exit_code=outcome.exit_code, status=res.status,
                message=res.message, periods_done=res.periods_done, teleports=res.teleports,
                unstuck=int(res.kpis["unstuck"].sum()) if len(res.kpis) else 0, collisions=res.collisions,
                moves=int(res.kpis["moves"].sum()) if len(res.kpis) else 0,
                move_failures=int(res.kpis["move_failures"].sum()) if len(res.kpis) else 0,
                restopped=int(res.kpis["restopped"].sum()) if len(res.kpis) else 0,
                served=tot["served"], requests=tot["requests"], sim_s=res.sim_s, wall_s=res.wall_s,
                sumo_step_s=res.wall_sumo_s, routing_s=res.wall_routing_s, rtf=outcome.real_time_factor,
                overhead=res.wall_s / inside if inside > 0 else math.nan,
                overhead_vs_steps=res.wall_s / res.wall_sumo_s if res.wall_sumo_s > 0 else math.nan,
                native_dispatch=setup.settings.native_dispatch if native else "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), help="scenario folders under scenarios/")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--policies", nargs="+", default=list(POLICIES))
    ap.add_argument("--train-minutes", type=float, default=2.0, help="CPU minutes of MCAC training per scenario")
    ap.add_argument("--checkpoints", default=None, help="folder of <scenario>.pt learned checkpoints to use")
    add_parallel_args(ap, default=2)
    ap.add_argument("--native-max-taxis", type=int, default=500,
                    help="run sumo-native only on scenarios with at most this many taxis (default 500: "
                         "SUMO's dispatchers compare every taxi with every waiting passenger)")
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "soak"),
                    help="finished runs (JSON) and trained checkpoints; delete it after changing the code")
    args = ap.parse_args(argv)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)

    todo = []
    for name in args.scenarios:
        scen = load_scenario(ROOT / "scenarios" / name)
        domain = prepare(scen, args.seeds[0]).domain
        spec = {p: p for p in args.policies}
        if LEARNED in args.policies:
            ckpt = Path(args.checkpoints) / f"{name}.pt" if args.checkpoints else cache / f"{name}-{LEARNED}.pt"
            cached_learner(LEARNED, f"{name}: {LEARNED}", scen, domain, ckpt, args.train_minutes)
            spec[LEARNED] = str(ckpt)
        skip_native = NATIVE in args.policies and scen.fleet_size > args.native_max_taxis
        if skip_native:
            print(f"{name}: {NATIVE} skipped: SUMO's own dispatch runs slower than real time with "
                  f"{scen.fleet_size} taxis (--native-max-taxis {args.native_max_taxis}; README)", flush=True)
        for seed in args.seeds:
            for policy in args.policies:
                if not (policy == NATIVE and skip_native):
                    todo.append((name, policy, seed, spec[policy]))

    def describe(row: dict) -> str:
        return (f"exit {row['exit_code']}, teleports {row['teleports']}, RTF {row['rtf']:.0f}, "
                f"overhead {row['overhead']:.3f}{' ' + row['message'] if row['message'] else ''}")

    rows = run_jobs(one_run, todo, cache, workers=args.workers, address=args.address, describe=describe,
                    name=lambda job: "-".join(map(str, job[:3])))

    print()
    print(f"{'scenario':<12}{'policy':<15}{'runs':>5}{'crash':>6}{'exit codes':>12}{'telep.':>7}{'unstuck':>8}{'collis.':>8}"
          f"{'restop':>7}{'served':>8}{'refused':>8}{'RTF':>6}{'y':>7}{'y (steps)':>10}")
    for name in args.scenarios:
        for policy in args.policies:
            rs = [r for r in rows if r["scenario"] == name and r["policy"] == policy and r["seed"] in args.seeds]
            if not rs:
                continue
            codes = "/".join(str(c) for c in sorted({r["exit_code"] for r in rs}))
            extra = f"  ({rs[0]['native_dispatch']} dispatch)" if policy == NATIVE else ""
            print(f"{name:<12}{policy:<15}{len(rs):>5}{sum(r['status'] == 'crashed' for r in rs):>6}{codes:>12}"
                  f"{sum(r['teleports'] for r in rs):>7}{sum(r.get('unstuck', 0) for r in rs):>8}"
                  f"{sum(r.get('collisions', 0) for r in rs):>8}{sum(r.get('restopped', 0) for r in rs):>7}"
                  f"{np.mean([r['served'] for r in rs]):>8.0f}{_refused(rs):>8}"
                  f"{np.median([r['rtf'] for r in rs]):>6.0f}{np.mean([r['overhead'] for r in rs]):>7.3f}"
                  f"{np.mean([r['overhead_vs_steps'] for r in rs]):>10.3f}{extra}")
    for r in rows:
        if r["status"] != "ok" or r["teleports"]:
            print(f"  {r['scenario']} {r['policy']} seed {r['seed']}: exit {r['exit_code']} {r['message']}"
                  f"{' teleports ' + str(r['teleports']) if r['teleports'] else ''}")
    chosen = [r for r in rows if r["scenario"] in args.scenarios and r["policy"] in args.policies
              and r["seed"] in args.seeds]
    lux = [r for r in chosen if r["scenario"] == "lux" and r["policy"] != NATIVE]
    crashes = sum(r["status"] == "crashed" for r in chosen)
    teleport_runs = sum(r["teleports"] > 0 for r in chosen)
    rtf = float(np.median([r["rtf"] for r in lux])) if lux else math.nan
    y = float(np.mean([r["overhead"] for r in lux])) if lux else math.nan
    asked = sum(r.get("moves", 0) + r.get("move_failures", 0) for r in chosen)
    refused = sum(r.get("move_failures", 0) for r in chosen) / asked if asked else math.nan
    print(f"runs={len(chosen)} crashes={crashes} teleport_runs={teleport_runs} moves_refused={refused:.4f} "
          f"lux_rtf={rtf:.1f} lux_bridge_overhead={y:.3f}")
    return 0


def _refused(rows: list[dict]) -> str:
    """Refused moves over moves asked for, in percent ("-" where none was asked for)."""
    asked = sum(r.get("moves", 0) + r.get("move_failures", 0) for r in rows)
    return f"{100 * sum(r.get('move_failures', 0) for r in rows) / asked:.1f}%" if asked else "-"


if __name__ == "__main__":
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo  # noqa: F401  (its import prints a pyarrow version note)
    sys.exit(main())
