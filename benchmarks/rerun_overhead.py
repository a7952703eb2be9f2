"""What a Rerun recording costs a SUMO validation: wall time with / without ``--rerun``, file size.

Runs ``cdec-sumo validate SCENARIO`` (default: the benchmark grid ``scenarios/grid9``) as a
fresh process, ``--repeats`` times without and with ``--rerun``, in alternating order so that
load on the machine hits both alike, and compares the fastest run of each (CPU time of the
child processes is printed beside it: it is steadier than wall time on a busy machine). The
recording's size is divided by the simulated time of the run (horizon plus drain, from
``summary.json``). The recording is written by a forked writer process (importing rerun and
encoding overlap the simulation; its CPU time counts in the children's CPU time), or with
``--in-process`` by the validate process itself (``CDEC_SUMO_RERUN_WORKER=0``). Last line::

    rerun_overhead=<wall with / wall without> rrd_mb_per_sim_hour=<MB>

Target: rerun_overhead <= 1.10.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_validate(scenario: str, out: Path, rrd: Path | None, episodes: int, seed: int | None,
                 env: dict | None = None) -> tuple[float, float]:
    """Wall and CPU seconds of one ``cdec-sumo validate`` process (and its children)."""
    cmd = [sys.executable, "-m", "cdec_sumo.cli", "validate", scenario, "--out", str(out), "--episodes", str(episodes)]
    if seed is not None:
        cmd += ["--seed", str(seed)]
    if rrd is not None:
        cmd += ["--rerun", str(rrd)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode not in (0, 1):  # 1: finished, with teleports
        sys.exit(f"validate failed ({done.returncode}): {done.stderr.strip().splitlines()[-1:] or done.stdout[-300:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default=str(ROOT / "scenarios" / "grid9"))
    p.add_argument("--repeats", type=int, default=2, help="runs per mode (default 2)")
    p.add_argument("--episodes", type=int, default=16, help="count-model episodes of validate (default 16)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--keep", default=None, help="keep outputs and recordings in this directory")
    p.add_argument("--in-process", action="store_true", help="write the recording in the validate process itself")
    args = p.parse_args(argv)
    env = dict(os.environ, CDEC_SUMO_RERUN_WORKER="0") if args.in_process else None

    with tempfile.TemporaryDirectory(prefix="rerun-overhead-") as tmp:
        base = Path(args.keep) if args.keep else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        times: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
        sizes, sim_s = [], None
        # off, on, on, off, off, on, ...: neither mode always runs first
        order = [rec for i in range(args.repeats) for rec in ((False, True) if i % 2 == 0 else (True, False))]
        for k, record in enumerate(order):
            out = base / f"run{k}-{'rerun' if record else 'plain'}"
            rrd = out.with_suffix(".rrd") if record else None
            wall, cpu = run_validate(args.scenario, out, rrd, args.episodes, args.seed, env)
            times[record].append((wall, cpu))
            summary = json.loads((out / "summary.json").read_text())
            sim_s = float(summary["sim_s"])
            line = f"run {k}: {'with' if record else 'without'} --rerun  wall {wall:7.2f} s  cpu {cpu:7.2f} s"
            if record:
                sizes.append(rrd.stat().st_size / 1e6)
                line += f"  rrd {sizes[-1]:.2f} MB"
            print(line, flush=True)
        wall_off, wall_on = (min(w for w, _ in times[r]) for r in (False, True))
        cpu_off, cpu_on = (min(c for _, c in times[r]) for r in (False, True))
        mb_per_h = max(sizes) / (sim_s / 3600.0)
        print(f"scenario {args.scenario}: simulated {sim_s:.0f} s per run; recording written "
              f"{'in the validate process' if args.in_process else 'by a writer process'}")
        print(f"fastest wall: {wall_off:.2f} s without, {wall_on:.2f} s with --rerun; "
              f"cpu {cpu_off:.2f} s / {cpu_on:.2f} s (ratio {cpu_on / cpu_off:.3f})")
        print(f"rerun_overhead={wall_on / wall_off:.3f} rrd_mb_per_sim_hour={mb_per_h:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
