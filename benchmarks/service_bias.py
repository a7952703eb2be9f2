"""The calibrated service given SUMO's own counts, policy by policy: is the model's error in what
one period serves (the service) or in where the taxis go from period to period (the drift)?

For each scenario: fidelity.py's calibration (fitted again from its kept calibration runs, as
fidelity.py fits it) and its learners (trained on the thesis model, the same checkpoints); every
policy runs in SUMO on the test seeds (kept as ``cdec-sumo calibrate`` keeps its runs, in
``cache/<name>/service-runs``: a checkpoint's named by its digest), and the service of each
model is given each run's own counts, period by period: the taxis there (a move not made
counts nowhere) and the requests of every zone, as calibrate's fit report does for its
exploration policies. Printed per policy: the served error ``(model - SUMO) / SUMO`` of the
thesis model (``min(d, nhat)``) and of the calibrated service over seeds, periods and zones, the
calibrated one period by period, and the share of the taxis there that moved in that period.

fidelity.py's whole-episode error is this one-period error plus the drift of the counts
(the model's taxis end the period elsewhere than SUMO's). A service whose error grows with the
share of taxis moved credits moves with passengers SUMO does not serve; a sanity baseline:
stay moves none, uniform moves most at random.

    python benchmarks/service_bias.py [--scenarios grid4-event grid9] [--test-seeds 2 3 4]
                                      [--runs test|fit] [--workers 1] [--cache benchmarks/_cache/fidelity]

``--runs fit`` looks at the calibration's own runs instead (the exploration policies on the fit
seeds, no new SUMO run): the fit's residual by policy, for a city whose runs take minutes each
(``--scenarios lux --runs fit``). A form that fits its own data with an error that grows with the
share of taxis moved is wrong in the form, not for want of data.

Last line: ``service_err_min=<a> service_err_max=<b> service_err_spread=<b - a>`` (the
calibrated service's served error over policies and scenarios; spread: the largest difference
between two policies of one scenario).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from cdec_sumo.calibration import Calibration, load_calibration, neighbour_shares, predict  # noqa: E402
from cdec_sumo.domains.taxi import TaxiDomain  # noqa: E402
from cdec_sumo.parallel import add_parallel_args  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.sumo.calibrate import DEFAULT_POLICIES, collect, observations  # noqa: E402
from cdec_sumo.sumo.validate import NATIVE  # noqa: E402
from fidelity import LEARNERS, NATIVE_COMPARED, RULES, add_fleet_arg, add_learner_args, calibrate, policy_specs  # noqa: E402

SCENARIOS = ("grid4-event", "grid9")
POLICIES = ("stay", "uniform") + tuple(p for p in RULES if p != "stay") + LEARNERS


def served_by_period(cal: Calibration, obs, W: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(model, SUMO) served passengers per period [H], summed over the records and zones of ``obs``."""
    t = np.minimum(obs.t, horizon - 1)
    model, sumo = np.zeros(horizon), np.zeros(horizon)
    np.add.at(model, t, predict(cal, obs, W).served.sum(-1))
    np.add.at(sumo, t, (obs.own + obs.cross).sum(-1))
    return model, sumo


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--policies", nargs="+", default=list(POLICIES))
    ap.add_argument("--explore", nargs="+", default=list(DEFAULT_POLICIES), help="calibration's exploration policies")
    ap.add_argument("--fit-seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--test-seeds", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--runs", choices=["test", "fit"], default="test",
                    help="test: every policy run on --test-seeds (default); fit: the calibration's own runs of the "
                         "exploration policies on --fit-seeds (the fit's residual by policy, no new SUMO run: "
                         "e.g. Luxembourg, whose runs take minutes each)")
    add_learner_args(ap)
    add_fleet_arg(ap)
    add_parallel_args(ap, default=1)
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "fidelity"),
                    help="fidelity.py's cache: its calibration runs and checkpoints; these runs go to "
                         "<name>/service-runs")
    args = ap.parse_args(argv)
    if set(args.fit_seeds) & set(args.test_seeds):
        ap.error("--test-seeds must differ from --fit-seeds")
    # fidelity.py's calibration, [native] part included where it fits one (the same file, so
    # that neither benchmark makes the other's calibrated checkpoints stale); SUMO's own dispatch
    # itself is not compared here (its runs have no moves and match city-wide)
    fit_args = argparse.Namespace(**{**vars(args), "policies": [*args.policies, NATIVE], "native_max_taxis": NATIVE_COMPARED})
    cache = Path(args.cache)
    errors: dict[str, dict[str, float]] = {}
    lines = []
    for name in args.scenarios:
        scen = load_scenario(ROOT / "scenarios" / name)
        path = calibrate(name, scen, fit_args, cache)
        if args.runs == "fit":  # the runs the calibration was fitted to (collect finds them all kept)
            policies = list(args.explore)
            specs = {p: p for p in policies}
            rows = collect(scen, policies, list(args.fit_seeds), cache / name / "calibration-runs",
                           workers=args.workers, address=args.address)
        else:
            policies = list(args.policies)
            specs = policy_specs(name, scen, TaxiDomain(scen), args, cache)
            rows = collect(scen, [specs[p] for p in policies], list(args.test_seeds), cache / name / "service-runs",
                           workers=args.workers, address=args.address)
        zones, H = list(scen.zone_ids), scen.horizon
        cal, thesis = load_calibration(path, zones, H), Calibration.thesis(zones, H)
        W = neighbour_shares(scen.neighbors, len(zones))
        errors[name] = {}
        for policy in policies:
            mine = rows[rows["policy"] == specs[policy]]
            if mine.empty:
                continue
            obs = observations(mine, zones)
            model, sumo = served_by_period(cal, obs, W, H)
            plain = served_by_period(thesis, obs, W, H)[0]
            moved = obs.movers().sum() / max(obs.nhat.sum(), 1e-9)
            with np.errstate(divide="ignore", invalid="ignore"):
                per = np.round(np.where(sumo > 0, model / sumo - 1.0, np.nan), 3) + 0.0  # (+ 0.0: no "-0.0%")
            err = model.sum() / sumo.sum() - 1.0
            errors[name][policy] = err
            lines.append(f"{name:<12}{policy:<15}{sumo.sum():>8.0f}{plain.sum() / sumo.sum() - 1.0:>+9.1%}"
                         f"{err:>+9.1%}   {' '.join(f'{v:+6.1%}' for v in per)}   {moved:>5.0%}")
    seeds = args.fit_seeds if args.runs == "fit" else args.test_seeds
    print(f"served in SUMO on {args.runs} seeds {' '.join(map(str, seeds))}, and by each model's service given "
          f"SUMO's own counts of every period (err = (model - SUMO) / SUMO):")
    print(f"{'scenario':<12}{'policy':<15}{'SUMO':>8}{'thesis':>9}{'calibr.':>9}   calibrated, period by period   moved in")
    print("\n".join(lines))
    vals = [e for errs in errors.values() for e in errs.values()]
    spread = max((max(e.values()) - min(e.values()) for e in errors.values() if e), default=float("nan"))
    for name, errs in errors.items():
        if errs:
            lo, hi = min(errs, key=errs.get), max(errs, key=errs.get)
            print(f"{name:<12}least {lo} {errs[lo]:+.1%}, most {hi} {errs[hi]:+.1%}")
    print(f"service_err_min={min(vals):.3f} service_err_max={max(vals):.3f} service_err_spread={spread:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
