"""Independent benchmark runs, kept one JSON file each and run a few at a time.

A long benchmark (SUMO runs of a city, minutes each) is a list of jobs; :func:`run_jobs` skips
the jobs whose result file exists (so an interrupted benchmark resumes), runs the others in
``jobs`` forked worker processes (each SUMO run then forks its own worker, see
``cdec_sumo.sumo.worker``), writes each result as soon as it is in, and returns all results in
the order of the jobs. Whatever the function needs beyond its arguments (trained policies)
is inherited through the fork.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Callable


def run_jobs(fn: Callable[..., dict], jobs: list[tuple], cache: Path, jobs_at_once: int = 1,
             describe: Callable[[dict], str] = lambda row: "") -> list[dict]:
    """``fn(*job)`` for every job, cached as ``cache/<job's parts joined by ->.json``."""
    cache.mkdir(parents=True, exist_ok=True)
    path_of = {job: cache / (_name(job) + ".json") for job in jobs}
    done = {job: json.loads(p.read_text()) for job, p in path_of.items() if p.exists()}
    pending = [job for job in jobs if job not in done]
    print(f"{len(jobs)} runs: {len(done)} from {cache}, {len(pending)} to do, {jobs_at_once} at once", flush=True)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, jobs_at_once), mp_context=get_context("fork")) as pool:
        futures = {pool.submit(fn, *job): job for job in pending}
        for k, fut in enumerate(as_completed(futures), 1):
            job = futures[fut]
            row = fut.result()
            tmp = path_of[job].with_suffix(".tmp")
            tmp.write_text(json.dumps(row))
            os.replace(tmp, path_of[job])
            done[job] = row
            print(f"[{k}/{len(pending)} {time.perf_counter() - t0:.0f} s] {' '.join(map(str, job))}: {describe(row)}",
                  flush=True)
    return [done[job] for job in jobs]


def _name(job: tuple) -> str:
    """A file name for a job: its parts joined by '-', a path by its last part."""
    return "-".join(Path(str(x)).name if "/" in str(x) else str(x) for x in job)


__all__ = ["run_jobs"]
