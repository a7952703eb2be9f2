"""fAfC's local rewards on the calibrated model: a zone's fares shared by capacity against equal shares.

Session 15 made the calibrated model share the fares a zone's taxis earn by the capacity each
brings (1 for a taxi that stayed, ``rho`` for one that moved in, times ``made``), where before
every taxi of the zone got the same share. Only fAfC learns from these local rewards. For each
city here (generated with SUMO's ``netgenerate``, neither one a scenario of this repository,
with the demand raised so that the fleet is short), this benchmark partitions the network,
calibrates it (``cdec-sumo calibrate``: stay, min-cost-flow, greedy, mix0.3 on fit seed 0 and
the test seeds), trains fAfC ``--minutes`` CPU minutes on the calibrated model twice, with the
model's shares and with equal shares (:class:`EqualShares`, the rule before), and runs both in
SUMO on the test seeds beside the rules' runs of the calibration (same demand and fleet).

    python benchmarks/local_shares.py [--minutes 3] [--seeds 1 2] [--cache benchmarks/_cache/local_shares]

Everything is kept in ``--cache`` (cities, calibration runs, checkpoints, SUMO runs), so an
interrupted run resumes. Last line: ``capacity_wins=<k>/<n> served_ratio=<r>``: the seeds where
fAfC with capacity shares serves more in SUMO than with equal shares, and the mean ratio of
their served passengers.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from cdec_sumo.domains.taxi import TaxiDomain  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.sumo.network import sumo_binary  # noqa: E402
import sumo_validate  # noqa: E402

RULES = ("stay", "min-cost-flow", "greedy", "mix0.3")
# name: (netgenerate options, zones, trips per period); fleets are the partitioner's starter fleets
CITIES = {
    "spider": (["--spider", "--spider.arm-number", "7", "--spider.circle-number", "6", "--spider.space-radius", "150",
                "--default.lanenumber", "2", "--default-junction-type", "traffic_light", "--sidewalks.guess",
                "--seed", "3"], 7, 500),
    "random": (["--rand", "--rand.iterations", "200", "--rand.min-distance", "100", "--default.lanenumber", "1",
                "--no-internal-links", "--seed", "11"], 6, 520),
}


class EqualShares(TaxiDomain):
    """The calibrated model with the local rewards before session 15: every taxi of a zone gets
    the same share of the fares its zone's taxis earn (a move not made, nothing)."""

    def local_reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        _, nhat, _, _, _, trips = self._pickup(n_sa, d_t, t)
        with np.errstate(divide="ignore", invalid="ignore"):
            per = np.where(nhat > 0, np.einsum("bnz,bz->bn", trips, self.mean_fare(d_t)) / nhat, 0.0)
        e = self.calibration.made_at(t)
        mover = np.broadcast_to(1.0 if e is None else np.asarray(e, float), per.shape)
        mover = np.concatenate([mover, np.ones((per.shape[0], self.n_states - self.n_zones))], axis=1)[:, :, None]
        gain = per[:, self.slot_zone]
        gain = np.concatenate([gain[:, :, :1], mover * gain[:, :, 1:]], axis=2)
        return np.where(self._free_valid, gain, 0.0) - self.slot_cost


def build_city(folder: Path, options: list[str], zones: int, trips: int, fleet: int | None = None) -> Path:
    """``folder/city/scenario.toml`` (made where missing): ``netgenerate options`` partitioned into
    ``zones`` zones, with ``trips`` trips per period and, where given, ``fleet`` taxis (else the
    partitioner's starter fleet)."""
    scen = folder / "city" / "scenario.toml"
    if scen.exists():
        return scen
    folder.mkdir(parents=True, exist_ok=True)
    net = folder / f"{folder.name}.net.xml"
    subprocess.run([str(sumo_binary("netgenerate")), *options, "-o", str(net)], check=True, capture_output=True)
    subprocess.run([sys.executable, "-m", "cdec_sumo.sumo.partition", str(net), "--zones", str(zones),
                    "--out", str(folder / "city")], check=True, capture_output=True)
    set_to = {"trips_per_period": trips, "fleet_size": fleet}
    lines = [f"{key} = {set_to[key]}" if (key := ln.split("=")[0].strip()) in set_to and set_to[key] is not None
             else ln for ln in scen.read_text().splitlines()]
    scen.write_text("\n".join(lines) + "\n")
    return scen


def make_city(name: str, cache: Path) -> Path:
    """The city's folder: network, zones, and ``scenario.toml`` with its demand raised."""
    options, zones, trips = CITIES[name]
    return build_city(cache / name, options, zones, trips)


def calibrated(scen: Path, seeds: list[int], cache: Path) -> tuple[Path, pd.DataFrame]:
    """``cdec-sumo calibrate`` on the city (kept in the cache); the calibrated scenario and the
    rules' served passengers per test seed."""
    from cdec_sumo.cli import main as cli

    out = scen.parent.parent / "cal"
    if not (out / "calibration.toml").exists():
        with contextlib.redirect_stdout(io.StringIO()):
            cli(["calibrate", str(scen), "--out", str(out), "--policies", *RULES, "--fit-seeds", "0",
                 "--test-seeds", *map(str, seeds)])
    cal_scen = scen.with_name("calibrated.toml")
    cal_scen.write_text(scen.read_text() + f'\n[calibration]\nfile = "{(out / "calibration.toml").resolve()}"\n')
    obs = pd.read_parquet(out / "observations.parquet")
    obs = obs[obs["seed"].isin(seeds)]
    rules = (obs.assign(served=obs["own"] + obs["cross"]).groupby(["policy", "seed"])["served"].sum().unstack())
    return cal_scen, rules


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cities", nargs="+", default=list(CITIES), choices=list(CITIES))
    ap.add_argument("--minutes", type=float, default=3.0, help="CPU minutes of fAfC training per share rule")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2], help="SUMO test seeds (fit seed: 0)")
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "local_shares"))
    args = ap.parse_args(argv)
    if 0 in args.seeds:
        ap.error("--seeds: 0 is the fit seed")
    cache = Path(args.cache).resolve()
    print(f"# python benchmarks/local_shares.py --minutes {args.minutes:g} --seeds {' '.join(map(str, args.seeds))}")
    wins, ratios = 0, []
    for name in args.cities:
        scen_path, rules = calibrated(make_city(name, cache), args.seeds, cache)
        scen = load_scenario(scen_path)
        cal = TaxiDomain(scen).calibration
        print(f"{name}: {scen.n_zones} zones, {scen.fleet_size} taxis, {scen.horizon} periods; calibrated rho "
              f"{cal.rho:.2f}, kappa {cal.kappa.min():.2f}..{cal.kappa.max():.2f}", flush=True)
        served = {}
        for label, domain_cls in (("capacity", TaxiDomain), ("equal", EqualShares)):
            ckpt = cache / name / f"fafc-{label}-{args.minutes:g}min.pt"
            sumo_validate.cached_learner("fafc", f"{name}: fafc ({label} shares)", scen, domain_cls(scen), ckpt,
                                         args.minutes)
            for seed in args.seeds:
                kept = cache / name / f"run-{label}-{args.minutes:g}min-{seed}.json"
                if not kept.exists():
                    row = sumo_validate.run_one(str(scen_path), seed, f"fafc-{label}", str(ckpt), 8, False)
                    kept.write_text(json.dumps(row))
                row = json.loads(kept.read_text())
                served[(label, seed)] = row["served"]
        head = f"{'policy':<24}" + "".join(f"{'seed ' + str(s):>10}" for s in args.seeds)
        print(head)
        for p in RULES:
            print(f"{p:<24}" + "".join(f"{rules.loc[p, s]:>10.0f}" for s in args.seeds))
        for label in ("equal", "capacity"):
            print(f"{'fafc, ' + label + ' shares':<24}" + "".join(f"{served[(label, s)]:>10.0f}" for s in args.seeds))
        for s in args.seeds:
            a, b = served[("capacity", s)], served[("equal", s)]
            wins += a > b
            ratios.append(a / b)
            best = max(RULES, key=lambda p: rules.loc[p, s])
            print(f"{name} seed {s}: capacity / equal shares {a / b:.3f}; best rule {best} {rules.loc[best, s]:.0f}")
    print(f"capacity_wins={wins}/{len(ratios)} served_ratio={np.mean(ratios):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
