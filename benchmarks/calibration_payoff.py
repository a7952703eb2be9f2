"""Does calibration pay? Learners trained on the calibrated count model, against every rule, in SUMO.

For one scenario: calibrate it (``cdec-sumo calibrate``'s runs on ``--fit-seeds``, those
``benchmarks/fidelity.py`` left in ``--cache`` where it has them, fitted again as fidelity.py fits
them, so both benchmarks use the current code's fit), train fAfC, MCAC and CCAC
``--train-minutes`` CPU minutes (or ``--train-iters`` iterations: the same checkpoints on any
machine and load) each on the calibrated model and on the thesis model (the uncalibrated one), then run in SUMO, on each of ``--seeds`` (never used for fitting): stay,
greedy, plus-one, min-cost-flow, SUMO's own dispatch (fleets of at most 500 taxis) and the six
learned policies, all on the same passengers and initial fleet.

    python benchmarks/calibration_payoff.py --scenario grid9 [--seeds 2 3 4] [--train-minutes 5 | --train-iters N]
                                            [--rounds 1] [--workers 2] [--cache benchmarks/_cache/fidelity]

``--rounds R`` (on-policy rounds): a learner trained on a model finds the policies that model
over-predicts (the optimiser's curse), and the exploration policies' runs cannot show the fit
those policies' states. So round r > 1 runs every earlier round's calibrated learners in SUMO on
the fit seeds (kept with the calibration runs, by checkpoint digest), fits the calibration again
on all those runs (``cache/<scenario>/calibration-round<r>.toml``) and trains fAfC, MCAC and CCAC
afresh on it; each round's learners run in SUMO on ``--seeds`` beside the others, the model
column of the last round is shown beside the first's, and the verdict is the last round's.

Prints served passengers per seed and policy, means with 95% t-intervals over the seeds, and
whether the best learned policy trained on the calibrated model beats every non-learned one in
every seed and the same learner trained on the thesis model, and how many passengers the best
non-learned policy leaves unserved in each seed (the most any policy can gain over it), and
beside SUMO's figures what the calibrated count model says each policy serves on the same
demand (is it the learner that falls short, or the model that misleads it?), and the same verdict
on the objective the learners maximise (fares less empty driving, from SUMO's runs). Last line:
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
from cdec_sumo.sumo.bridge import move_cost_per_km  # noqa: E402
from cdec_sumo.sumo.validate import NATIVE  # noqa: E402
import fidelity  # noqa: E402
import sumo_validate  # noqa: E402
from cdec_sumo.stats import mean_ci  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, run_jobs  # noqa: E402

RULES = ("stay", "greedy", "plus-one", "min-cost-flow")
LEARNERS = ("fafc", "mcac", "ccac")


def explore_policies(scen) -> list[str]:
    """The exploration policies of the first fit (fidelity.py's)."""
    return list(DEFAULT_POLICIES) + ([NATIVE] if scen.fleet_size <= NATIVE_MAX_TAXIS else [])


def calibrated_scenario(name: str, scen, args, cache: Path) -> Path:
    """A copy of the scenario's TOML naming its calibration, fitted (again) to the cached runs
    as ``benchmarks/fidelity.py`` fits it (:func:`fidelity.fit_cached`)."""
    _, cal_path = fidelity.fit_cached(name, scen, explore_policies(scen), args.fit_seeds, cache, args.workers,
                                      args.address, args.fleet_stage)
    return sumo_validate.scenario_naming(scen, cal_path, cache / name / f"{name}-calibrated.toml")


def refitted_scenario(name: str, scen, args, cache: Path, learners: list[str], round_: int) -> Path:
    """Round ``round_`` of the on-policy loop: the calibration fitted to the first fit's runs and
    to the SUMO runs, on the fit seeds, of every earlier round's calibrated learners
    (``learners``: their checkpoints), made where missing and kept
    with the first fit's in ``cache/<name>/calibration-runs``; a copy of the scenario naming it.
    A checkpoint explores whichever calibration it was trained on (its moves read the counts and
    demand), so every run is made for the plain scenario, as ``cdec-sumo calibrate`` makes it."""
    from cdec_sumo.sumo.calibrate import collect

    runs = cache / name / "calibration-runs"
    explore = explore_policies(scen)
    rows = collect(scen, explore + list(learners), list(args.fit_seeds), runs, workers=args.workers, address=args.address)
    path = cache / name / f"calibration-round{round_}.toml"
    cal = fidelity.fitted(path, rows, scen, args.fleet_stage, {"scenario": name, "policies": explore + [
        Path(c).name for c in learners], "fit_seeds": list(args.fit_seeds), "round": round_})
    print(f"round {round_}: calibration fitted to {len(explore)} exploration policies and {len(learners)} learned ones "
          f"on seeds {' '.join(map(str, args.fit_seeds))}: kappa {cal.kappa.min():.2f}..{cal.kappa.max():.2f}, "
          f"beta {cal.beta.min():.2f}..{cal.beta.max():.2f}, rho {cal.rho:.2f}, offer {cal.offer} ({sumo_validate.shown(path)})",
          flush=True)
    return sumo_validate.scenario_naming(scen, path, cache / name / f"{name}-calibrated-round{round_}.toml")


def model_served(cal_toml: Path, spec: str, seed: int, episodes: int) -> float:
    """What the calibrated count model says policy ``spec`` (a name, a checkpoint of any
    calibration of the city, or sumo-native: its stand-in) serves on seed ``seed``'s demand and
    initial fleet: the mean over ``episodes`` (:func:`~cdec_sumo.sumo.calibrate.modelled_served`)."""
    from cdec_sumo.sumo.calibrate import modelled_served
    from cdec_sumo.sumo.validate import prepare

    scen = load_scenario(cal_toml)
    return modelled_served(scen, spec, prepare(scen, seed), episodes)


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
    ap.add_argument("--rounds", type=int, default=1,
                    help="on-policy rounds (default 1): round r > 1 fits the calibration again with the SUMO runs, on "
                         "the fit seeds, of every earlier round's calibrated learners added, and trains the learners "
                         "afresh on it; the verdict is the last round's")
    add_parallel_args(ap, default=2)
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "fidelity"))
    fidelity.add_fleet_arg(ap)
    args = ap.parse_args(argv)
    if set(args.seeds) & set(args.fit_seeds):
        ap.error("--seeds must differ from --fit-seeds")
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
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
    plain_path = str(ROOT / "scenarios" / name)  # the scenario the thesis-model learners were trained for
    trained_for: dict[str, str] = {}  # each learner's own scenario (its checkpoint loads for it only)

    def train(tag: str, scen, dom, scen_path: str) -> None:
        for algo in LEARNERS:
            ckpt = cache / name / f"payoff{tag}-{algo}-{budget}-seed{args.train_seed}.pt"
            sumo_validate.cached_learner(algo, algo + tag, scen, dom, ckpt, args.train_minutes, args.train_seed,
                                         args.train_iters)
            specs[algo + tag] = str(ckpt)
            trained_for[algo + tag] = scen_path

    train("", plain, dom_plain, plain_path)
    train("-cal", cal, dom_cal, str(cal_toml))
    rounds = [("-cal", cal_toml)]  # (a learner's tag, the scenario it was trained for), by round
    for r in range(2, args.rounds + 1):
        earlier = [specs[a + tag] for tag, _ in rounds for a in LEARNERS]
        toml = refitted_scenario(name, plain, args, cache, earlier, r)
        scen_r = load_scenario(toml)
        train(f"-cal{r}", scen_r, make_domain(scen_r), str(toml))
        rounds.append((f"-cal{r}", toml))
    order = list(RULES) + [a + tag for a in LEARNERS for tag in [""] + [t for t, _ in rounds]]
    names = order + ([NATIVE] if plain.fleet_size <= NATIVE_MAX_TAXIS else [])
    jobs = [(str(cal_toml), seed, n, specs.get(n, n), args.episodes, False, trained_for.get(n))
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

    models = [("model", cal_toml)] + ([(f"round {len(rounds)}", rounds[-1][1])] if len(rounds) > 1 else [])
    modelled = {label: {n: np.mean([model_served(toml, specs.get(n, n), s, args.episodes)
                                    for s in args.seeds]) for n in names}
                for label, toml in models}

    print()
    print(f"served passengers in SUMO ({name}, seeds {' '.join(map(str, args.seeds))}), and what the calibrated "
          f"count model says the same policy serves there (its mean over the seeds"
          + (f"; model: the first fit, round {len(rounds)}: the last round's" if len(rounds) > 1 else "") + "):")
    print(f"{'policy':<19}" + "".join(f"{'seed ' + str(s):>10}" for s in args.seeds) + f"{'mean':>10}{'95% CI':>10}"
          + "".join(f"{label:>10}" for label, _ in models))

    def label_of(n: str) -> str:
        for k, (tag, _) in enumerate(rounds):
            if n.endswith(tag) and n[: -len(tag)] in LEARNERS:
                return n[: -len(tag)] + (" (calibrated)" if k == 0 else f" (round {k + 1})")
        return n

    for n in names:
        m, h = mean_ci(served[n])
        print(f"{label_of(n):<19}" + "".join(f"{v:>10.0f}" for v in served[n]) + f"{m:>10.1f}{'±' + format(h, '.1f'):>10}"
              + "".join(f"{modelled[label][n]:>10.1f}" for label, _ in models))
    peers = [n for n in names if n in RULES or n == NATIVE]

    def mean_of(n: str) -> float:  # over the seeds whose runs all finished
        return float(np.mean([served[n][k] for k in whole])) if whole else math.nan

    print(f"{'requests':<19}" + "".join(f"{v:>10.0f}" for v in requests))
    left = [requests[k] - max(served[p][k] for p in peers) for k in range(len(args.seeds))]
    print(f"the best non-learned policy of each seed leaves {', '.join(f'{v:.0f}' for v in left)} passengers unserved: "
          f"the most a learned policy can gain there" + (" (none: it cannot beat it in that seed)" if min(left) < 0.5 else ""))
    best_rule = max(peers, key=mean_of)
    n_whole = len(whole)
    over = "" if n_whole == len(args.seeds) else f" (means over the {n_whole} seeds whose runs all finished)"
    for k, (tag, toml) in enumerate(rounds):
        best_cal = max([a + tag for a in LEARNERS], key=mean_of)
        same = best_cal[: -len(tag)]
        wins = sum(served[best_cal][i] > max(served[p][i] for p in peers) for i in whole)
        over_same = sum(served[best_cal][i] > served[same][i] for i in whole)
        m, h = mean_ci([served[best_cal][i] - served[best_rule][i] for i in whole])
        what = "on the calibrated model" if k == 0 else f"in round {k + 1} (the model fitted again with round {k}'s learners' runs)"
        print(f"best learned {what}: {best_cal} ({mean_of(best_cal):.1f}); best non-learned: "
              f"{best_rule} ({mean_of(best_rule):.1f}); gain {m:+.1f} ± {h:.1f} passengers (95% CI over seeds){over}")
        print(f"{best_cal} beats every non-learned policy ({', '.join(peers)}) in {wins}/{n_whole} seeds, "
              f"and {same} trained on the thesis model ({mean_of(same):.1f}) in {over_same}/{n_whole}")
        own = models[0][0] if k == 0 else models[-1][0] if k == len(rounds) - 1 else None
        if own is not None:
            errs = ", ".join(f"{a + tag} {(modelled[own][a + tag] - mean_of(a + tag)) / mean_of(a + tag):+.1%}"
                             for a in LEARNERS)
            print(f"the model they were trained on against SUMO (its error on them, mean over the seeds): {errs}; "
                  f"on {best_rule} {(modelled[own][best_rule] - mean_of(best_rule)) / mean_of(best_rule):+.1%}")
    # the objective the learners maximise (fares less empty driving), as SUMO's runs earned it
    per_km = move_cost_per_km(plain)
    earned = {n: [next(r["revenue"] - per_km * r["empty_km"] for r in rows if r["policy"] == n and r["seed"] == s)
                  for s in args.seeds] for n in names}
    top_rule = max(peers, key=lambda n: np.mean([earned[n][k] for k in whole]) if whole else -math.inf)
    top_cal = max([a + rounds[-1][0] for a in LEARNERS],
                  key=lambda n: np.mean([earned[n][k] for k in whole]) if whole else -math.inf)
    richer = sum(earned[top_cal][i] > max(earned[p][i] for p in peers) for i in whole)
    print(f"on the objective the learners maximise (fares less empty driving at {per_km:g} a km; SUMO's runs, mean "
          f"over the seeds): best learned {top_cal} {np.mean([earned[top_cal][k] for k in whole]):.1f}, best "
          f"non-learned {top_rule} {np.mean([earned[top_rule][k] for k in whole]):.1f}; it earns more than every "
          f"non-learned policy in {richer}/{n_whole} seeds")
    label = models[-1][0]
    best_model = max(names, key=lambda n: modelled[label][n])
    print(f"the {'calibrated model' if len(rounds) == 1 else 'last round' + chr(39) + 's model'} ranks {best_model} "
          f"first ({modelled[label][best_model]:.1f}); {best_cal} {modelled[label][best_cal]:.1f}, {best_rule} "
          f"{modelled[label][best_rule]:.1f}")
    print(f"scenario={name} cal_wins={wins}/{n_whole} best_cal={mean_of(best_cal):.1f} "
          f"best_rule={mean_of(best_rule):.1f} uncal_same={mean_of(same):.1f}"
          + (f" rounds={len(rounds)}" if len(rounds) > 1 else ""))
    return 0


if __name__ == "__main__":
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo  # noqa: F401  (its import prints a pyarrow version note)
    sys.exit(main())
