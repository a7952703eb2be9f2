"""Policies in SUMO on grid4-event (16 zones, 300 taxis, 6 periods): served, revenue, drift from the model.

For stay, greedy, plus-one, min-cost-flow, SUMO's own dispatch (sumo-native), the learned
fAfC, MCAC and CCAC, and the thesis's anticipatory planner OAA as a reference (it samples the
future from the scenario's demand model, so it is the bar to approach rather than a peer;
``--no-oaa`` skips it), one SUMO run each on the same passengers and the same initial fleet, for
each of ``--seeds`` (the figures are means over the seeds),
printing served rate, revenue, empty km, waiting time and real-time factor, and for every
policy that runs in both simulators the relative error of the count model's prediction
(``sample_episodes`` with the same policy, demand realisation and ``n_s(0)``) against SUMO:
``(model - sumo) / sumo`` of served trips and revenue. The learned policies are trained here
on the scenario's count model for ``--train-minutes`` each, or read from ``--checkpoints DIR``
(``DIR/fafc.pt`` ...; trained ones are saved there, so a rerun skips training).

The default city is grid4-event (scenarios/grid4-event): demand that changes in a way known in
advance (a crowd leaving the corner zone z3 in periods 3 and 4), the case repositioning exists
for. On grid4 (stationary demand, 400 trips per period for 300 taxis) hardly a taxi is free at a
period start after the first period, so every policy serves about the same (all within 2.5% of
each other, min-cost-flow ahead of the learned ones by 0.3 passengers of ~2140).

Bridge overhead = wall time of the bridged stay run / wall time of the sumo-native run (same
fleet, passengers and outputs); also shown: the bridged run's wall time over the time SUMO
spent in its own simulation steps and in routing the taxis it was told to serve or move (the
Python share; ``benchmarks/sumo_soak.py`` reports it for every run).

``--workers N`` runs N SUMO runs at once on Ray (a local Ray, or the cluster at ``--address``);
``--cache DIR`` keeps every finished run, so that an interrupted benchmark resumes (delete it
after changing the code or the scenario). ``--compare-serial`` runs the jobs twice, serially in
this process and on ``--workers`` (at least 2) Ray workers, and ends with
``parallel_speedup=<serial wall / Ray wall> same_results=<yes|no>`` (all but the timings equal).

    python benchmarks/sumo_validate.py [--scenario scenarios/grid4-event] [--seeds 0 1 2] [--train-minutes 3]
                                       [--train-seed 0] [--learned fafc mcac ccac] [--checkpoints DIR]
                                       [--episodes 16] [--no-oaa] [--traci] [--workers N] [--address A]
                                       [--cache DIR] [--compare-serial]

Last line: ``served_gain_vs_sumo_native=<x> bridge_overhead=<y> abs_vs_sumo_served_err=<z>``:
x = mean served by the best learned policy / mean served by sumo-native (nan without learned policies),
z = mean over the bridged policies of |model - SUMO| / SUMO of total served trips.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cdec_sumo.domains.taxi import TaxiDomain  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, job_name, run_jobs  # noqa: E402
from cdec_sumo.registry import make_policy  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.sumo.validate import NATIVE, compare, model_rollout, prepare, run_in_sumo, total_errors  # noqa: E402

HEURISTIC = ("stay", "greedy", "plus-one", "min-cost-flow")
LEARNED = ("fafc", "mcac", "ccac")
# The thesis's anticipatory planner: it samples future demand from the scenario's own demand model
# and solves the horizon's fleet LP each period, so it is the bar the learned policies approach
# (thesis: MCAC ~97% of it), not a rule an operator runs; shown, but not among the peers of x.
REFERENCE = ("oaa",)


def shown(path) -> str:
    """``path`` as a report prints it: relative to the working directory where it lies under it
    (the benchmarks' caches), else as it is."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def learned_policy(algo: str, scenario, domain, checkpoint: str | None, minutes: float, seed: int,
                   save: Path | None = None, iters: int | None = None):
    """A checkpoint's policy, or one trained here on the count model for ``minutes`` CPU minutes,
    or ``iters`` iterations where given (the same policy on any machine and load), saved to ``save``.

    Torch runs on one thread: the policy is used in forked worker processes, and a fork taken
    after torch started its thread pool can hang the child (it did, loading a checkpoint)."""
    import torch

    torch.set_num_threads(1)
    if checkpoint:
        return make_policy(checkpoint, scenario, domain), f"checkpoint {shown(checkpoint)}"
    # Trained in this process on the count model; needs cdec_sumo.learn (torch).
    from cdec_sumo.learn.algorithms import make_learner
    from cdec_sumo.learn.checkpoint import save_checkpoint
    from cdec_sumo.learn.hparams import from_scenario
    from cdec_sumo.learn.loop import run

    learner = make_learner(algo, domain, from_scenario(scenario), seed)
    budget = dict(iters=iters) if iters else dict(minutes=minutes, clock="cpu")  # CPU minutes: alike on a busy machine
    for _ in run(learner, **budget):
        pass
    if save is not None:
        save_checkpoint(save, learner, scenario)
    return learner.as_policy(), f"trained {learner.iteration} iterations" + ("" if iters else f" ({minutes:g} CPU min)")


def cached_learner(algo: str, label: str, scenario, domain, ckpt: Path, minutes: float, seed: int = 0,
                   iters: int | None = None):
    """The policy in ``ckpt``, or ``algo`` trained ``minutes`` CPU minutes (``iters`` iterations
    where given) and saved there; says which. A cached checkpoint made for another version of the scenario (e.g. before its
    calibration was refitted) is trained again."""
    have = ckpt.exists()
    if have:
        from cdec_sumo.errors import InputError
        from cdec_sumo.learn.checkpoint import check_compatible, read_checkpoint

        try:
            check_compatible(read_checkpoint(ckpt)[0], scenario, domain, ckpt)
        except InputError as err:
            print(f"{label}: {err}: training it again", flush=True)
            have = False
    t0 = time.process_time()
    policy, how = learned_policy(algo, scenario, domain, str(ckpt) if have else None, minutes, seed,
                                 None if have else ckpt, iters)
    print(f"{label}: {how} ({time.process_time() - t0:.0f} CPU s)", flush=True)
    return policy


def scenario_naming(scen, cal_path: Path, out: Path) -> Path:
    """``out``: a copy of the scenario's TOML naming ``cal_path`` as its ``[calibration]`` (its
    relative paths, ``"../..."``, made absolute, so that the copy may live anywhere)."""
    import re

    src = Path(scen.source)
    src = src / "scenario.toml" if src.is_dir() else src
    text = re.sub(r'"(\.\./[^"]*)"', lambda m: f'"{(src.parent / m.group(1)).resolve().as_posix()}"', src.read_text())
    out.write_text(text + f'\n[calibration]\nfile = "{Path(cal_path).resolve().as_posix()}"\n')
    return out


def policy_for(spec: str, scen, domain, policy_scenario: str | None = None):
    """The policy ``spec`` (a name or checkpoint) made for ``policy_scenario`` (default ``scen``,
    whose domain is ``domain``), to run on ``scen``."""
    own = load_scenario(policy_scenario) if policy_scenario else scen
    return make_policy(spec, own, domain if own is scen else TaxiDomain(own))


def run_one(scenario_path: str, seed: int, name: str, spec: str, episodes: int, traci: bool,
            policy_scenario: str | None = None) -> dict:
    """One policy (``spec``: its name or checkpoint, made for ``policy_scenario``, default the
    scenario run; or sumo-native) in SUMO on the passengers and fleet of ``seed``, and the count
    model's prediction of the same run."""
    scen = load_scenario(scenario_path)
    setup = prepare(scen, seed)
    native = name == NATIVE
    policy = None if native else policy_for(spec, scen, setup.domain, policy_scenario)
    with tempfile.TemporaryDirectory() as tmp:
        outcome = run_in_sumo(setup, name, Path(tmp) / "run", native=native, use_traci=traci,
                              policy=policy, write=False)
    res = outcome.result
    tot = outcome.totals()
    served = res.trips[res.trips["status"] == "served"]
    row = dict(policy=name, seed=seed, status=res.status, served=tot["served"], rate=tot["served_rate"],
               revenue=tot["revenue"], empty_km=tot["empty_km"],
               wait_s=float((served["pickup_s"] - served["request_s"]).mean()),
               teleports=res.teleports, wall_s=outcome.wall_s, sumo_s=res.wall_sumo_s + res.wall_routing_s,
               rtf=outcome.real_time_factor, served_err=math.nan, revenue_err=math.nan)
    if not native:
        err = total_errors(compare(setup, outcome.result, model_rollout(setup, policy, episodes)))
        row["served_err"], row["revenue_err"] = err["served_err"], err["revenue_err"]
    return row


def same_row(a: dict, b: dict, timing=("wall_s", "sumo_s", "rtf")) -> bool:
    """Whether two runs' rows agree in all but their timings (nan equal to nan)."""
    def same(x, y) -> bool:
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))

    return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a if k not in timing)


def run_name(job: tuple) -> str:
    """The cache file name of a :func:`run_one` job (what its policy is made from left out)."""
    return job_name(job[:3] + job[4:6])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "grid4-event"),
                    help="scenario with a [network] (default: grid4-event)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2],
                    help="SUMO seeds (passengers, fleet placement, demand); figures are means over them")
    ap.add_argument("--episodes", type=int, default=16, help="count-model episodes per prediction")
    ap.add_argument("--train-minutes", type=float, default=3.0, help="training budget per learned policy")
    ap.add_argument("--train-seed", type=int, default=0, help="seed of the learners (default 0)")
    ap.add_argument("--learned", nargs="*", default=list(LEARNED), choices=list(LEARNED),
                    help="learned policies to train and run (default: fafc mcac ccac)")
    ap.add_argument("--checkpoints", default=None,
                    help="directory of ALGO.pt checkpoints: used where present, written where trained")
    ap.add_argument("--traci", action="store_true", help="run SUMO through traci instead of libsumo")
    add_parallel_args(ap)
    ap.add_argument("--compare-serial", action="store_true",
                    help="run the SUMO jobs twice, one at a time in this process and on --workers Ray "
                         "workers (no cache), and end with their speed-up and whether the results agree")
    ap.add_argument("--cache", default=None,
                    help="folder keeping each finished run (JSON), so that a rerun resumes; default: none")
    ap.add_argument("--no-oaa", action="store_true", help="skip the OAA reference planner")
    ap.add_argument("--no-native", action="store_true",
                    help="skip SUMO's own dispatch (at 1000 taxis it runs slower than real time)")
    args = ap.parse_args(argv)

    scen = load_scenario(args.scenario)
    setup = prepare(scen, args.seeds[0])
    dom = setup.domain
    print(f"{scen.name}: {dom.n_zones} zones, {scen.fleet_size} taxis, {scen.horizon} periods of "
          f"{scen.period_s:g} s, ~{len(setup.passengers)} passengers per seed, seeds {args.seeds}, "
          f"dispatch scope {setup.settings.dispatch_scope}, patience {setup.settings.patience_s:g} s")

    # Every job names its policy by what make_policy reads (a name, or a checkpoint file), so
    # a job runs the same in this process, a Ray worker here or one on a cluster.
    specs: dict[str, str] = {name: name for name in HEURISTIC + (() if args.no_oaa else REFERENCE)}
    ckdir = Path(args.checkpoints) if args.checkpoints else Path(tempfile.mkdtemp(prefix="sumo-validate-ck-"))
    ckdir.mkdir(parents=True, exist_ok=True)
    for algo in args.learned:
        ckpt = ckdir / f"{algo}.pt"
        saved = ckpt.exists()
        if args.train_minutes <= 0 and not saved:
            continue
        t0 = time.perf_counter()
        try:
            _, how = learned_policy(algo, scen, dom, str(ckpt) if saved else None,
                                    args.train_minutes, args.train_seed, ckpt)
        except ImportError as err:  # the learning side is not installed
            print(f"{algo}: unavailable ({err})")
            continue
        specs[algo] = str(ckpt)
        print(f"{algo}: {how} in {time.perf_counter() - t0:.0f} s", flush=True)

    names = (*specs,) if args.no_native else (*specs, NATIVE)
    jobs = [(str(Path(args.scenario).resolve()), seed, name, specs.get(name, name), args.episodes, args.traci)
            for seed in args.seeds for name in names]

    def describe(r: dict) -> str:
        return f"served {r['served']:.0f}, RTF {r['rtf']:.0f}, status {r['status']}"

    if args.compare_serial:
        t0 = time.perf_counter()
        serial = run_jobs(run_one, jobs, describe=describe, label="serial runs")
        t_serial = time.perf_counter() - t0
        t0 = time.perf_counter()
        rows_all = run_jobs(run_one, jobs, workers=max(2, args.workers), address=args.address,
                            describe=describe, label="Ray runs")
        t_ray = time.perf_counter() - t0
        same = all(same_row(a, b) for a, b in zip(serial, rows_all))
    else:
        cache = Path(args.cache) if args.cache else None
        rows_all = run_jobs(run_one, jobs, cache, workers=args.workers, address=args.address, describe=describe,
                            name=run_name)
    per_seed = [{r["policy"]: r for r in rows_all if r["seed"] == seed} for seed in args.seeds]
    for seed, r in zip(args.seeds, per_seed):
        print(f"seed {seed}: served " + ", ".join(f"{n} {r[n]['served']:.0f}" for n in names), flush=True)
    numeric = ("served", "rate", "revenue", "empty_km", "wait_s", "teleports", "wall_s", "sumo_s", "rtf",
               "served_err", "revenue_err")
    rows = []
    for n in names:
        row = {"policy": n, "status": "/".join(sorted({r[n]["status"] for r in per_seed}))}
        for k in numeric:
            row[k] = float(np.mean([r[n][k] for r in per_seed]))
        rows.append(row)

    print()
    print(f"means over {len(args.seeds)} seed(s):")
    print(f"{'policy':<15}{'status':>8}{'served':>8}{'rate':>7}{'revenue':>10}{'empty km':>10}{'wait s':>8}"
          f"{'telep.':>7}{'wall s':>8}{'RTF':>7}{'model-SUMO served':>19}{'revenue':>9}")
    for r in rows:
        errs = ("" if math.isnan(r["served_err"]) else f"{r['served_err']:+.1%}",
                "" if math.isnan(r["revenue_err"]) else f"{r['revenue_err']:+.1%}")
        print(f"{r['policy']:<15}{r['status']:>8}{r['served']:>8.1f}{r['rate']:>7.1%}{r['revenue']:>10.1f}"
              f"{r['empty_km']:>10.1f}{r['wait_s']:>8.0f}{r['teleports']:>7.0f}{r['wall_s']:>8.2f}{r['rtf']:>7.0f}"
              f"{errs[0]:>19}{errs[1]:>9}")

    by = {r["policy"]: r for r in rows}
    nan_row = {k: math.nan for k in ("served", "wall_s", "rtf")}
    native = by.get(NATIVE, nan_row)  # absent with --no-native
    learned = [by[a] for a in LEARNED if a in by]
    best = max(learned, key=lambda r: r["served"]) if learned else None
    gain = best["served"] / native["served"] if best and native["served"] else math.nan
    overhead = by["stay"]["wall_s"] / native["wall_s"]
    py_share = by["stay"]["wall_s"] / by["stay"]["sumo_s"]
    errs = [abs(r["served_err"]) for r in rows if not math.isnan(r["served_err"])]
    abs_err = float(np.mean(errs)) if errs else math.nan
    peers = [n for n in names if n not in LEARNED and n not in REFERENCE]  # what an operator runs
    non_learned = [by[n] for n in peers]
    top = max(non_learned, key=lambda r: r["served"])
    print()
    if best:
        wins = sum(r[best["policy"]]["served"] > max(r[n]["served"] for n in peers)
                   for r in per_seed)
        print(f"best learned policy {best['policy']}: served {best['served']:.1f} vs best non-learned "
              f"{top['policy']} {top['served']:.1f} and sumo-native {native['served']:.1f}"
              f"{' (not run)' if args.no_native else ''} (mean); "
              f"it beats every non-learned policy ({', '.join(peers)}) in {wins}/{len(per_seed)} seeds")
        for n in REFERENCE:
            if n in by:
                print(f"reference {n} (samples future demand from the scenario's model, plans the horizon): "
                      f"served {by[n]['served']:.1f}; {best['policy']} / {n} = {best['served'] / by[n]['served']:.3f}")
    print(f"bridge: stay run {by['stay']['wall_s']:.2f} s vs sumo-native {native['wall_s']:.2f} s; "
          f"stay run / its SUMO steps and routing = {py_share:.2f}; SUMO real-time factor {by['stay']['rtf']:.0f} (stay), "
          f"{native['rtf']:.0f} (native)")
    print(f"served_gain_vs_sumo_native={gain:.3f} bridge_overhead={overhead:.3f} abs_vs_sumo_served_err={abs_err:.3f}")
    if args.compare_serial:
        print(f"{len(jobs)} SUMO runs: serial {t_serial:.1f} s, on {max(2, args.workers)} Ray workers "
              f"{t_ray:.1f} s (Ray's start included)")
        print(f"parallel_speedup={t_serial / t_ray:.2f} same_results={'yes' if same else 'no'}")
    return 0


if __name__ == "__main__":
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo  # noqa: F401  (its import prints a pyarrow version note)
    sys.exit(main())
