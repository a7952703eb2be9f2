"""How much any repositioning policy can gain in SUMO: stay against the best rules, by demand level
and dispatch scope.

A learned policy can only beat the rules in SUMO where policies differ at all. For a scenario
(default grid9), each demand level (``trips_per_period``) and each dispatch scope
(``neighbours``: a passenger with no free taxi in their zone gets one from a neighbour zone;
``zone``: only from their own zone, as in the count model), one bridged SUMO run of every
policy per seed, on the same passengers and fleet; printed: the served share of stay and the
gain of the others over stay (mean over seeds and its 95% t-interval, paired by seed).

    python benchmarks/headroom.py [--scenario grid9] [--levels 400 480 560 700]
                                  [--scopes neighbours zone] [--policies stay min-cost-flow oaa]
                                  [--seeds 2 3 4] [--workers 2] [--cache benchmarks/_cache/headroom]

Last line ``headroom_neighbours=<g> headroom_zone=<h>``: the largest mean gain over stay of any
policy, over the levels, for each scope (as a fraction of stay's served passengers).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cdec_sumo.stats import mean_ci  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, run_jobs  # noqa: E402
from cdec_sumo.registry import make_policy  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.sumo.validate import prepare, run_in_sumo  # noqa: E402


def variant(src: Path, level: int, scope: str, folder: Path) -> Path:
    """A copy of scenario ``src`` with ``trips_per_period = level`` and ``dispatch_scope = scope``
    (its relative paths made absolute), checked by reading it back."""
    text = src.read_text()
    for rel in ("../../networks", "../networks"):
        text = text.replace(f'"{rel}', f'"{(src.parent / rel).resolve()}')
    text, n = re.subn(r"(?m)^trips_per_period\s*=\s*\d+", f"trips_per_period = {level}", text)
    text, m = re.subn(r'(?m)^dispatch_scope\s*=\s*"\w+"', f'dispatch_scope = "{scope}"', text)
    if n != 1 or m != 1:
        raise SystemExit(f"{src}: needs one trips_per_period and one dispatch_scope line to vary")
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"{src.parent.name}-{level}-{scope}.toml"
    out.write_text(text)
    scen = load_scenario(out)
    assert scen.sumo["dispatch_scope"] == scope
    return out


def one_run(scenario: str, policy: str, seed: int) -> dict:
    scen = load_scenario(scenario)
    setup = prepare(scen, seed)
    with tempfile.TemporaryDirectory() as tmp:
        out = run_in_sumo(setup, policy, Path(tmp), policy=make_policy(policy, scen, setup.domain), write=False)
    tot = out.totals()
    return dict(policy=policy, seed=seed, status=out.result.status, served=tot["served"], requests=tot["requests"])




def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="grid9", help="scenario folder under scenarios/")
    ap.add_argument("--levels", type=int, nargs="+", default=[400, 480, 560, 700])
    ap.add_argument("--scopes", nargs="+", default=["neighbours", "zone"], choices=["neighbours", "zone"])
    ap.add_argument("--policies", nargs="+", default=["stay", "min-cost-flow", "oaa"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "headroom"))
    add_parallel_args(ap, default=2)
    args = ap.parse_args(argv)
    if "stay" not in args.policies:
        ap.error("--policies must include stay (the baseline every gain is measured against)")
    cache = Path(args.cache)
    src = ROOT / "scenarios" / args.scenario / "scenario.toml"
    cells = [(lv, sc, variant(src, lv, sc, cache / "scenarios")) for sc in args.scopes for lv in args.levels]
    jobs = [(str(path), p, seed) for _, _, path in cells for p in args.policies for seed in args.seeds]
    rows = run_jobs(one_run, jobs, cache / "runs", workers=args.workers, address=args.address,
                    describe=lambda r: f"served {r['served']:.0f} of {r['requests']:.0f}")
    by = {(j[0], j[1], j[2]): r for j, r in zip(jobs, rows)}

    print()
    print(f"{args.scenario}: served passengers in SUMO, gain over stay paired by seed (seeds "
          f"{' '.join(map(str, args.seeds))}; mean ± 95% CI)")
    others = [p for p in args.policies if p != "stay"]
    print(f"{'scope':<12}{'trips/period':>13}{'stay served':>13}" + "".join(f"{p:>22}" for p in others))
    best = {sc: -math.inf for sc in args.scopes}
    for lv, sc, path in cells:
        stay = [by[(str(path), "stay", s)]["served"] for s in args.seeds]
        share = np.mean([by[(str(path), "stay", s)]["served"] / by[(str(path), "stay", s)]["requests"]
                         for s in args.seeds])
        line = f"{sc:<12}{lv:>13}{share:>13.1%}"
        for p in others:
            gain = [by[(str(path), p, s)]["served"] / st - 1 for s, st in zip(args.seeds, stay)]
            m, h = mean_ci(gain)
            best[sc] = max(best[sc], m)
            line += f"{m:>+14.1%} ± {h:>5.1%}"
        print(line)
    print(" ".join(f"headroom_{sc}={best[sc]:.3f}" for sc in args.scopes))
    return 0


if __name__ == "__main__":
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo  # noqa: F401  (its import prints a pyarrow version note)
    sys.exit(main())
