"""Training speed of fAfC and MCAC on the thesis-scale city (81 zones, 8000 taxis, H = 48).

Times whole training iterations (sampling a batch of episodes with the current policy, the
critic and actor updates) after one warm-up iteration, and prints iterations per second and
simulated agent-steps per second (batch x horizon x fleet per iteration). The last line is
``fafc_iters_per_s=<a> mcac_iters_per_s=<b>``.

    python benchmarks/train_speed.py [--iters 3] [--batch 16] [--threads 1] [--scenario DIR]

``--batch`` defaults to the training default (16 episodes); the thesis's B.1 uses 48.
``--calibration FILE`` trains on the scenario calibrated with FILE (a ``cdec-sumo calibrate``
output) and times it again in the same process: without the calibrated model's cache of its
last answers (``TaxiDomain._pickup``), with where its taxis' trips end summed over all zone
pairs (``np.matmul``, the form before session 17) instead of over each zone's own and
neighbour zones (``TaxiDomain._trip_ends``), and on the thesis model (the scenario without
its calibration); then the last line also holds ``<algo>_cache_speedup=`` (with the cache /
without), ``<algo>_slots_speedup=`` (over the zone's slots / all pairs) and ``<algo>_cal_cost=``
(seconds per iteration calibrated / thesis model).

    python benchmarks/train_speed.py --scenario scenarios/grid9 --calibration benchmarks/_cache/fidelity/grid9/calibration.toml

``--busy N`` keeps N other processes busy (a Python loop each) while it times: how training
fares beside other work on the machine (SUMO workers, another benchmark), where numpy's
multi-threaded BLAS products wait for a core.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from cdec_sumo.domains import make_domain
from cdec_sumo.domains import taxi
from cdec_sumo.learn.algorithms import make_learner
from cdec_sumo.learn.hparams import HyperParams
from cdec_sumo.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def iters_per_second(domain, algo: str, hp: HyperParams, iters: int) -> tuple[float, dict]:
    learner = make_learner(algo, domain, hp, seed=0)
    learner.step()  # warm-up: first allocations, PopArt / critic calibration
    sample_s = update_s = 0.0
    start = time.perf_counter()
    for _ in range(iters):
        m = learner.step()
        sample_s += m["sample_s"]
        update_s += m["update_s"]
    elapsed = time.perf_counter() - start
    return iters / elapsed, {"sample_s": sample_s / iters, "update_s": update_s / iters}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "thesis81"))
    ap.add_argument("--iters", type=int, default=3, help="timed iterations per algorithm (default 3)")
    ap.add_argument("--batch", type=int, default=None,
                    help=f"episodes per iteration (default {HyperParams().batch}, as in training; the thesis uses 48)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--calibration", default=None, help="a calibration file for the scenario (see above)")
    ap.add_argument("--busy", type=int, default=0, help="other processes kept busy while timing (default 0)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    try:
        measure(args)
    finally:
        for p in busy:
            p.kill()


def measure(args) -> None:
    scen = load_scenario(args.scenario)
    if args.calibration:
        scen = dataclasses.replace(scen, calibration=Path(args.calibration).resolve())
    domain = make_domain(scen)
    hp = HyperParams() if args.batch is None else HyperParams(batch=args.batch)
    steps = hp.batch * scen.horizon * scen.fleet_size
    print(f"{scen.name}: {scen.n_zones} zones, {domain.n_states} states x {domain.n_actions} slots, "
          f"{scen.fleet_size} taxis, H = {scen.horizon}, batch {hp.batch}, torch threads {args.threads}, "
          f"{args.busy} other processes busy")
    rates = {}
    for algo in ("fafc", "mcac"):
        rate, parts = iters_per_second(domain, algo, hp, args.iters)
        rates[algo] = rate
        print(f"{algo:<5} {rate:8.3f} iterations/s  {rate * steps:12.4g} agent-steps/s  "
              f"(per iteration: sampling {parts['sample_s']:.2f} s, learning {parts['update_s']:.2f} s)")
    last = f"fafc_iters_per_s={rates['fafc']:.4f} mcac_iters_per_s={rates['mcac']:.4f}"
    if args.calibration:
        keep, taxi.CACHE_BYTES = taxi.CACHE_BYTES, 0  # the same model answering every call afresh
        for algo in ("fafc", "mcac"):
            rate, parts = iters_per_second(make_domain(scen), algo, hp, args.iters)
            print(f"{algo:<5} {rate:8.3f} iterations/s without the calibrated model's cache (per iteration: "
                  f"sampling {parts['sample_s']:.2f} s, learning {parts['update_s']:.2f} s): "
                  f"the cache makes it x{rates[algo] / rate:.2f}")
            last += f" {algo}_cache_speedup={rates[algo] / rate:.3f}"
        taxi.CACHE_BYTES = keep
        every_pair = taxi.TaxiDomain._trip_ends
        taxi.TaxiDomain._trip_ends = lambda self, trips, q, local: np.matmul(trips, q)
        for algo in ("fafc", "mcac"):
            rate, _ = iters_per_second(make_domain(scen), algo, hp, args.iters)
            print(f"{algo:<5} {rate:8.3f} iterations/s with the trips' ends summed over every zone pair: "
                  f"summing over each zone's slots makes it x{rates[algo] / rate:.2f}")
            last += f" {algo}_slots_speedup={rates[algo] / rate:.3f}"
        taxi.TaxiDomain._trip_ends = every_pair
        thesis = make_domain(dataclasses.replace(scen, calibration=None))
        for algo in ("fafc", "mcac"):
            rate, _ = iters_per_second(thesis, algo, hp, args.iters)
            print(f"{algo:<5} {rate:8.3f} iterations/s on the thesis model: the calibrated one costs "
                  f"x{rate / rates[algo]:.2f} per iteration")
            last += f" {algo}_cal_cost={rate / rates[algo]:.3f}"
    print(last)


if __name__ == "__main__":
    main()
