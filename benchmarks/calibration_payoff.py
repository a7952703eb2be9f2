"""Does calibration pay? Learners trained on the calibrated count model, against every rule, in SUMO.

For one scenario: calibrate it (``cdec-sumo calibrate``'s runs on ``--fit-seeds``, those
``benchmarks/fidelity.py`` left in ``--cache`` where it has them, fitted again as fidelity.py fits
them, so both benchmarks use the current code's fit), train fAfC, MCAC and CCAC
``--train-minutes`` CPU minutes (or ``--train-iters`` iterations: the same checkpoints on any
machine and load) each on the calibrated model and on the thesis model (the uncalibrated one), then run in SUMO, on each of ``--seeds`` (never used for fitting): stay,
greedy, plus-one, min-cost-flow, SUMO's own dispatch (fleets of at most 500 taxis) and the six
learned policies, all on the same passengers and initial fleet.

    python benchmarks/calibration_payoff.py --scenario grid9 [--seeds 2 3 4] [--train-minutes 5 | --train-iters N]
                                            [--workers 2] [--cache benchmarks/_cache/fidelity]

Prints served passengers per seed and policy, means with 95% t-intervals over the seeds, and
whether the best learned policy trained on the calibrated model beats every non-learned one in
every seed and the same learner trained on the thesis model, and how many passengers the best
non-learned policy leaves unserved in each seed (the most any policy can gain over it), and
beside SUMO's figures what the calibrated count model says each policy serves on the same
demand (is it the learner that falls short, or the model that misleads it?). Last line:
``scenario=<s> cal_wins=<k>/<n> best_cal=<x> best_rule=<y> uncal_same=<z>`` (x: mean served of
the best calibrated learner; y: of the best non-learned policy; z: the same learner trained on
the thesis model).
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

from cdec_sumo.domains import make_domain  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.sumo.calibrate import DEFAULT_POLICIES, NATIVE_MAX_TAXIS, checkpoint_tag  # noqa: E402
from cdec_sumo.sumo.validate import NATIVE  # noqa: E402
import fidelity  # noqa: E402
import sumo_validate  # noqa: E402
from cdec_sumo.stats import mean_ci  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, run_jobs  # noqa: E402

RULES = ("stay", "greedy", "plus-one", "min-cost-flow")
LEARNERS = ("fafc", "mcac", "ccac")


def calibrated_scenario(name: str, scen, args, cache: Path) -> Path:
    """A copy of the scenario's TOML naming its calibration, fitted (again) to the cached runs
    as ``benchmarks/fidelity.py`` fits it (:func:`fidelity.fit_cached`)."""
    folder = cache / name
    explore = list(DEFAULT_POLICIES) + ([NATIVE] if scen.fleet_size <= NATIVE_MAX_TAXIS else [])
    _, cal_path = fidelity.fit_cached(name, scen, explore, args.fit_seeds, cache, args.workers, args.address,
                                      args.fleet_stage)
    src = Path(scen.source)
    text = src.read_text()
    for rel in ("../../networks", "../networks"):
        text = text.replace(f'"{rel}', f'"{(src.parent / rel).resolve()}')
    out = folder / f"{name}-calibrated.toml"
    out.write_text(text + f'\n[calibration]\nfile = "{cal_path.resolve()}"\n')
    return out




def model_served(cal_toml: Path, name: str, spec: str, seed: int, episodes: int,
                 policy_scenario: str | None = None) -> float:
    """What the calibrated count model says ``name`` (a policy; ``spec``: what make_policy
    reads, made for ``policy_scenario``, default the calibrated one) serves on seed ``seed``'s
    demand and initial fleet: the mean over ``episodes``."""
    import dataclasses

    from cdec_sumo.domains.taxi import TaxiDomain
    from cdec_sumo.sumo.validate import model_rollout, prepare, rollout_served

    scen = load_scenario(cal_toml)
    setup = prepare(scen, seed)
    native = name == NATIVE
    dom = TaxiDomain(scen, native=native) if native else setup.domain
    policy = sumo_validate.policy_for("stay" if native else spec, scen, dom, policy_scenario)  # native: stay
    return rollout_served(dom, model_rollout(dataclasses.replace(setup, domain=dom), policy, episodes))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="grid9", help="scenario folder under scenarios/")
    ap.add_argument("--seeds", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--fit-seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--train-minutes", type=float, default=5.0, help="CPU minutes per learner (default 5)")
    ap.add_argument("--train-iters", type=int, default=None,
                    help="train each learner this many iterations instead (the same checkpoints on any machine)")
    ap.add_argument("--train-seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=8)
    add_parallel_args(ap, default=2)
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "fidelity"))
    fidelity.add_fleet_arg(ap)
    args = ap.parse_args(argv)
    if set(args.seeds) & set(args.fit_seeds):
        ap.error("--seeds must differ from --fit-seeds")
    name = args.scenario
    cache = Path(args.cache)
    plain = load_scenario(ROOT / "scenarios" / name)
    cal_toml = calibrated_scenario(name, plain, args, cache)
    cal = load_scenario(cal_toml)
    dom_plain, dom_cal = make_domain(plain), make_domain(cal)
    c = dom_cal.calibration
    print(f"{name}: {plain.fleet_size} taxis, {plain.horizon} periods; calibration {sumo_validate.shown(cal.calibration)} "
          f"(kappa {c.kappa.min():.2f}..{c.kappa.max():.2f}, beta {c.beta.min():.2f}..{c.beta.max():.2f})")
    specs: dict[str, str] = {r: r for r in RULES}  # what make_policy reads in the job: a name or a checkpoint
    budget = f"{args.train_iters}it" if args.train_iters else f"{args.train_minutes:g}min"
    for algo in LEARNERS:
        for tag, scen, dom in (("", plain, dom_plain), ("-cal", cal, dom_cal)):
            ckpt = cache / name / f"payoff{tag}-{algo}-{budget}-seed{args.train_seed}.pt"
            sumo_validate.cached_learner(algo, algo + tag, scen, dom, ckpt, args.train_minutes, args.train_seed,
                                         args.train_iters)
            specs[algo + tag] = str(ckpt)
    names = list(specs) + ([NATIVE] if plain.fleet_size <= NATIVE_MAX_TAXIS else [])
    plain_path = str(ROOT / "scenarios" / name)  # the scenario the thesis-model learners were trained for
    jobs = [(str(cal_toml), seed, n, specs.get(n, n), args.episodes, False, plain_path if n in LEARNERS else None)
            for seed in args.seeds for n in names]
    def run_name(job: tuple) -> str:  # a learner's runs are its checkpoint's (its training time, seed, bytes)
        tag = checkpoint_tag(job[3])  # a retrained checkpoint's SUMO runs are its own
        return sumo_validate.run_name(job) + (f"-{budget}-seed{args.train_seed}{tag}" if tag else "")

    rows = run_jobs(sumo_validate.run_one, jobs, cache / name / "payoff-runs", workers=args.workers,
                    address=args.address, describe=lambda r: f"served {r['served']:.0f}, status {r['status']}",
                    name=run_name)
    served = {n: [next(r["served"] for r in rows if r["policy"] == n and r["seed"] == s) for s in args.seeds]
              for n in names}
    broken = sorted({(r["seed"], r["policy"], r["status"]) for r in rows if r["status"] != "ok"})
    for seed, policy, status in broken:
        print(f"seed {seed}: {policy}'s SUMO run did not finish ({status}): its served passengers count its "
              f"finished periods only, and seed {seed} is left out of the verdict")
    whole = [k for k, s in enumerate(args.seeds) if s not in {b[0] for b in broken}]  # seeds every run finished
    requests = [next(r["served"] / r["rate"] for r in rows if r["seed"] == s and r["rate"] > 0) for s in args.seeds]

    modelled = {n: np.mean([model_served(cal_toml, n, specs.get(n, n), s, args.episodes,
                                         plain_path if n in LEARNERS else None) for s in args.seeds])
                for n in names}

    print()
    print(f"served passengers in SUMO ({name}, seeds {' '.join(map(str, args.seeds))}), and what the calibrated "
          f"count model says the same policy serves there (its mean over the seeds):")
    print(f"{'policy':<19}" + "".join(f"{'seed ' + str(s):>10}" for s in args.seeds) + f"{'mean':>10}{'95% CI':>10}"
          f"{'model':>10}")
    for n in names:
        m, h = mean_ci(served[n])
        label = n if not n.endswith("-cal") else n.replace("-cal", " (calibrated)")
        print(f"{label:<19}" + "".join(f"{v:>10.0f}" for v in served[n]) + f"{m:>10.1f}{'±' + format(h, '.1f'):>10}"
              f"{modelled[n]:>10.1f}")
    peers = [n for n in names if n in RULES or n == NATIVE]

    def mean_of(n: str) -> float:  # over the seeds whose runs all finished
        return float(np.mean([served[n][k] for k in whole])) if whole else math.nan

    best_rule = max(peers, key=mean_of)
    best_cal = max([a + "-cal" for a in LEARNERS], key=mean_of)
    same = best_cal.replace("-cal", "")
    n_whole = len(whole)
    wins = sum(served[best_cal][k] > max(served[p][k] for p in peers) for k in whole)
    over_same = sum(served[best_cal][k] > served[same][k] for k in whole)
    m, h = mean_ci([served[best_cal][k] - served[best_rule][k] for k in whole])
    print(f"{'requests':<19}" + "".join(f"{v:>10.0f}" for v in requests))
    left = [requests[k] - max(served[p][k] for p in peers) for k in range(len(args.seeds))]
    print(f"the best non-learned policy of each seed leaves {', '.join(f'{v:.0f}' for v in left)} passengers unserved: "
          f"the most a learned policy can gain there" + (" (none: it cannot beat it in that seed)" if min(left) < 0.5 else ""))
    over = "" if n_whole == len(args.seeds) else f" (means over the {n_whole} seeds whose runs all finished)"
    print(f"best learned on the calibrated model: {best_cal} ({mean_of(best_cal):.1f}); best non-learned: "
          f"{best_rule} ({mean_of(best_rule):.1f}); gain {m:+.1f} ± {h:.1f} passengers (95% CI over seeds){over}")
    print(f"{best_cal} beats every non-learned policy ({', '.join(peers)}) in {wins}/{n_whole} seeds, "
          f"and {same} trained on the thesis model ({mean_of(same):.1f}) in {over_same}/{n_whole}")
    best_model = max(names, key=lambda n: modelled[n])
    print(f"the calibrated model ranks {best_model} first ({modelled[best_model]:.1f}); {best_cal} "
          f"{modelled[best_cal]:.1f}, {best_rule} {modelled[best_rule]:.1f}")
    print(f"scenario={name} cal_wins={wins}/{n_whole} best_cal={mean_of(best_cal):.1f} "
          f"best_rule={mean_of(best_rule):.1f} uncal_same={mean_of(same):.1f}")
    return 0


if __name__ == "__main__":
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo  # noqa: F401  (its import prints a pyarrow version note)
    sys.exit(main())
