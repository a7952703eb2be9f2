"""Where the count model sends the taxis, one period at a time, against SUMO (issue 11's diagnostic).

``benchmarks/fidelity.py``'s n_s error over an episode mixes two things: a wrong transition,
and a right one fed a wrong state. Here the model is given SUMO's own ``n_sa(t)`` and demand
and predicts the expected ``n_s(t+1)``; per scenario and policy (means over ``--seeds`` and
periods):

- one-step n_s TV: the share of the fleet the prediction puts in other zones than SUMO's
  ``n_s(t+1)``, for the thesis model and the calibrated one;
- the share of the fleet that is in another zone at the next period start (SUMO, the models);
- how that follows supply: over zones and periods, the correlation between the share of a
  zone's taxis still there at the next period start and the zone's taxis per request
  (a zone with taxis to spare keeps them where only its own passengers can use them).

    python benchmarks/transitions.py [--scenarios grid4-event grid9 lux] [--policies stay min-cost-flow]
                                     [--seeds 2] [--calibrations benchmarks/_cache/fidelity]
                                     [--workers 2] [--cache benchmarks/_cache/transitions]

The calibrated model is the scenario's ``calibration.toml`` under ``--calibrations`` (what
``benchmarks/fidelity.py`` fitted); without one, the thesis model only. SUMO runs are cached.
Last line: ``one_step_tv_thesis=<a> one_step_tv_calibrated=<b>`` (the largest mean over
scenarios and policies).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cdec_sumo.domains.taxi import TaxiDomain  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, run_jobs  # noqa: E402
from cdec_sumo.registry import make_policy  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.sumo.validate import _zone_counts, ns_tv, prepare, run_in_sumo  # noqa: E402


def one_run(name: str, policy: str, seed: int) -> dict:
    """One bridged SUMO run: its ``n_sas`` of the periods it finished."""
    scen = load_scenario(ROOT / "scenarios" / name)
    setup = prepare(scen, seed)
    with tempfile.TemporaryDirectory() as tmp:
        out = run_in_sumo(setup, policy, Path(tmp), policy=make_policy(policy, scen, setup.domain), write=False)
    res = out.result
    h = res.periods_done
    return dict(scenario=name, policy=policy, seed=seed, status=res.status, periods_done=h,
                n_sas=res.counts.n_sas[0, :h].tolist())


def one_step(domain: TaxiDomain, n_sas: np.ndarray, demand: np.ndarray) -> dict[str, np.ndarray]:
    """Per finished period t (every taxi accounted for at t + 1): the model's expected
    ``n_s(t+1)`` from SUMO's ``n_sa(t)``, SUMO's own, and per zone the share of its taxis
    still there (SUMO, the model) and its taxis per request."""
    Z, M = domain.n_zones, domain.fleet_size
    pred, seen, keep_s, keep_m, supply, at = [], [], [], [], [], []
    for t in range(len(n_sas)):
        flows = n_sas[t].astype(float)  # [S, A, S']
        if flows.sum() < M:  # the period did not close
            continue
        n_sa = flows.sum(-1)
        T = domain.transition(n_sa[None], demand[t][None], t)[0]  # [S, A, S']
        model = np.einsum("sa,sak->sak", n_sa, T)
        pred.append(model.sum((0, 1)))
        seen.append(flows.sum((0, 1)))
        here = _zone_counts(domain, n_sa.sum(-1))  # [Z] taxis in each zone at t
        at.append(here)
        zone_of = np.arange(domain.n_states) % Z
        same = zone_of[:, None, None] == zone_of[None, None, :]
        stay_s = np.bincount(zone_of, weights=(flows * same).sum((1, 2)), minlength=Z)
        stay_m = np.bincount(zone_of, weights=(model * same).sum((1, 2)), minlength=Z)
        with np.errstate(divide="ignore", invalid="ignore"):
            keep_s.append(np.where(here > 0, stay_s / here, np.nan))
            keep_m.append(np.where(here > 0, stay_m / here, np.nan))
            supply.append(np.where(demand[t].sum(-1) > 0, here / demand[t].sum(-1), np.nan))
    return {k: np.asarray(v) for k, v in
            dict(pred=pred, seen=seen, keep_sumo=keep_s, keep_model=keep_m, supply=supply, here=at).items()}


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.std(a[ok]) == 0 or np.std(b[ok]) == 0:
        return math.nan
    return float(np.corrcoef(a[ok], np.log(b[ok]))[0, 1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["grid4-event", "grid9", "lux"])
    ap.add_argument("--policies", nargs="+", default=["stay", "min-cost-flow"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[2])
    ap.add_argument("--calibrations", default=str(ROOT / "benchmarks" / "_cache" / "fidelity"),
                    help="folder of <scenario>/calibration.toml (benchmarks/fidelity.py's)")
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "transitions"))
    add_parallel_args(ap, default=2)
    args = ap.parse_args(argv)
    jobs = [(name, p, s) for name in args.scenarios for p in args.policies for s in args.seeds]
    rows = run_jobs(one_run, jobs, Path(args.cache), workers=args.workers, address=args.address,
                    describe=lambda r: f"{r['periods_done']} periods ({r['status']})")
    print()
    print(f"{'scenario':<12}{'policy':<15}{'one-step n_s TV':>22}{'changes zone':>27}{'keeps ~ log supply':>27}")
    print(f"{'':<27}{'thesis':>11}{'calibr.':>11}{'SUMO':>9}{'thesis':>9}{'calibr.':>9}"
          f"{'SUMO':>9}{'thesis':>9}{'calibr.':>9}")
    worst = {"thesis": 0.0, "calibrated": math.nan}
    for name in args.scenarios:
        scen = load_scenario(ROOT / "scenarios" / name)
        cal_path = Path(args.calibrations) / name / "calibration.toml"
        models = {"thesis": TaxiDomain(scen)}
        if cal_path.exists():
            models["calibrated"] = TaxiDomain(dataclasses.replace(scen, calibration=cal_path))
        demand = {seed: np.asarray(prepare(scen, seed).demand, float) for seed in args.seeds}  # the realisations
        for policy in args.policies:
            runs = [(np.asarray(r["n_sas"]), demand[r["seed"]]) for r in rows
                    if r["scenario"] == name and r["policy"] == policy]
            tv, change, corr = {}, {}, {}
            for side, dom in models.items():
                parts = [one_step(dom, n_sas, d) for n_sas, d in runs]
                tv[side] = float(np.mean(np.concatenate([ns_tv(dom, p["pred"], p["seen"]) for p in parts])))
                keep_m = np.concatenate([p["keep_model"].ravel() for p in parts])  # [periods x Z]
                keep_s = np.concatenate([p["keep_sumo"].ravel() for p in parts])
                supply = np.concatenate([p["supply"].ravel() for p in parts])
                change[side] = _moved_share(parts, "keep_model")
                change["SUMO"] = _moved_share(parts, "keep_sumo")
                corr[side] = _corr(keep_m, supply)
                corr["SUMO"] = _corr(keep_s, supply)
                worst[side] = max(worst[side], tv[side]) if not math.isnan(worst[side]) else tv[side]

            def col(d: dict, k: str, w: int, fmt: str) -> str:
                return f"{format(d[k], fmt):>{w}}" if k in d and not math.isnan(d[k]) else f"{'-':>{w}}"

            print(f"{name:<12}{policy:<15}{col(tv, 'thesis', 11, '.1%')}{col(tv, 'calibrated', 11, '.1%')}"
                  f"{col(change, 'SUMO', 9, '.1%')}{col(change, 'thesis', 9, '.1%')}{col(change, 'calibrated', 9, '.1%')}"
                  f"{col(corr, 'SUMO', 9, '+.2f')}{col(corr, 'thesis', 9, '+.2f')}{col(corr, 'calibrated', 9, '+.2f')}")
    print(f"one_step_tv_thesis={worst['thesis']:.3f} one_step_tv_calibrated={worst['calibrated']:.3f}")
    return 0


def _moved_share(parts: list[dict], key: str) -> float:
    """The share of the fleet in another zone at the next period start (of ``key``'s keep shares)."""
    here = np.concatenate([p["here"] for p in parts])
    keep = np.nan_to_num(np.concatenate([p[key] for p in parts]))
    return float(1 - (here * keep).sum() / here.sum()) if here.sum() else math.nan


if __name__ == "__main__":
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo  # noqa: F401  (its import prints a pyarrow version note)
    sys.exit(main())
