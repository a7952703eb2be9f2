"""The neighbours' stage's forms judged out of sample: fitted on one SUMO seed, tested on another.

For each scenario, from the calibration runs ``benchmarks/fidelity.py`` keeps in ``--cache``
(``cdec-sumo calibrate``'s exploration policies on fit seeds 0 and 1; made where missing), each
form of :data:`cdec_sumo.calibration.OFFERS` (equal, demand, pooled) is fitted as ``calibrate``
fits it (every other parameter chosen by the fit) on one seed's runs and judged on the other
seed's, both ways round: the squared error of the passengers served per period and zone on the
held-out seed (the number the fit minimises, on runs it never saw), and the served total's
error by exploration policy ((model - SUMO) / SUMO), whose spread across policies is what
misranks them. Per scenario and direction, the form the fit would keep (least in-sample error)
is marked ``*`` and the held-out winner ``<``.

    python benchmarks/service_forms.py [--scenarios grid4-event grid9 lux lux-busy] [--cache DIR]

Last line: ``choice_is_held_out_best=<k>/<n>`` (how often the in-sample choice was the best
out of sample) and ``held_out_sse_<form>=<x>`` (summed over scenarios and directions).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cdec_sumo.calibration import OFFERS, fit, neighbour_shares, predict  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.sumo.calibrate import DEFAULT_POLICIES, collect, observations  # noqa: E402


def judged(name: str, cache: Path, seeds: tuple[int, int], workers: int) -> list[dict]:
    """One row per (direction, form): in-sample and held-out squared error, bias by policy."""
    scen = load_scenario(ROOT / "scenarios" / name)
    zones = list(scen.zone_ids)
    W = neighbour_shares(scen.neighbors, len(zones))
    rows = collect(scen, list(DEFAULT_POLICIES), list(seeds), cache / name / "calibration-runs", workers=workers)
    out = []
    for fit_seed, test_seed in (seeds, seeds[::-1]):
        for form in OFFERS:
            t0 = time.process_time()
            cal = fit(observations(rows[rows.seed == fit_seed], zones), scen.horizon, W, zones, offer=form)
            held, bias = 0.0, {}
            for policy in DEFAULT_POLICIES:
                obs = observations(rows[(rows.seed == test_seed) & (rows.policy == policy)], zones)
                seen = obs.own + obs.cross
                served = predict(cal, obs, W).served
                held += float(((served - seen) ** 2).sum())
                bias[policy] = float(served.sum() / seen.sum() - 1.0)
            out.append(dict(fit=fit_seed, test=test_seed, form=form, fit_sse=cal.meta["fit_sse"], held=held, bias=bias,
                            cpu=time.process_time() - t0))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=["grid4-event", "grid9", "lux", "lux-busy"])
    ap.add_argument("--seeds", type=int, nargs=2, default=[0, 1], help="the two seeds, each fitted and tested on the other")
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "fidelity"))
    ap.add_argument("--workers", type=int, default=1, help="SUMO runs in parallel where a calibration run is missing")
    args = ap.parse_args(argv)
    picked = cases = 0
    totals = dict.fromkeys(OFFERS, 0.0)
    for name in args.scenarios:
        rows = judged(name, Path(args.cache), tuple(args.seeds), args.workers)
        for fit_seed in args.seeds:
            part = [r for r in rows if r["fit"] == fit_seed]
            choice = min(part, key=lambda r: r["fit_sse"])["form"]  # (fit's own choice: the least in-sample error)
            best = min(part, key=lambda r: r["held"])["form"]
            picked, cases = picked + (choice == best), cases + 1
            for r in part:
                totals[r["form"]] += r["held"]
                spread = max(r["bias"].values()) - min(r["bias"].values())
                print(f"{name} fit seed {r['fit']} -> test seed {r['test']}  {r['form']:7s}"
                      f"{'*' if r['form'] == choice else ' '}{'<' if r['form'] == best else ' '} "
                      f"in-sample SSE {r['fit_sse']:9.0f}  held-out SSE {r['held']:9.0f}  bias spread {spread:.3f}  "
                      + " ".join(f"{p} {b:+.3f}" for p, b in r["bias"].items()) + f"  ({r['cpu']:.0f} CPU s)", flush=True)
    print("(* the form the fit keeps: least in-sample error; < the least held-out error)")
    print(f"choice_is_held_out_best={picked}/{cases} " + " ".join(f"held_out_sse_{f}={v:.0f}" for f, v in totals.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
