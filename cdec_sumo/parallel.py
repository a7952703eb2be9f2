"""Independent jobs (a SUMO run, a training seed, an evaluation) run serially or on Ray.

The expensive work of this project is embarrassingly parallel: policies x SUMO seeds in
``validate``'s benchmarks, ``calibrate`` and the soak, learners x seeds x settings in the
thesis table and ``sweep``. :func:`map_jobs` runs ``fn(*job)`` for every job and yields
``(index, result)`` as results come in:

* ``workers <= 1`` and no cluster address: in this process, in order (no Ray at all);
* otherwise as Ray tasks, one CPU each, at most ``workers`` at a time: on a local Ray started
  in this process (nothing to set up), or on the cluster at ``address`` (or ``RAY_ADDRESS``),
  where this package must be installed on every node.

A job's result depends only on its arguments (every job carries its own seeds), so a parallel
run gives the same results as a serial one. Each SUMO run forks its own worker process for
libsumo (one simulation per process, see :mod:`cdec_sumo.sumo.worker`), inside a Ray worker
as in this process. :func:`run_jobs` adds a cache of one JSON file per finished job, so an
interrupted run resumes where it stopped. Arguments and results travel pickled (cloudpickle);
a function defined in a script is shipped by value.

Imports only the package's errors; Ray only when it is used.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from tqdm import tqdm


def add_parallel_args(parser, default: int = 1) -> None:
    """``--workers N`` (also spelt ``--jobs``) and ``--address`` on an argparse parser."""
    parser.add_argument("--workers", "--jobs", dest="workers", type=int, default=default,
                        help=f"jobs at once, on Ray when more than 1 (default {default})")
    parser.add_argument("--address", default=None,
                        help="a Ray cluster to run on (default: RAY_ADDRESS, else a local Ray)")


def ray_wanted(workers: int, address: str | None = None) -> bool:
    """Whether :func:`map_jobs` would run on Ray."""
    return workers > 1 or bool(address or os.environ.get("RAY_ADDRESS"))


def start_ray(workers: int, address: str | None = None) -> bool:
    """Connect to Ray: the cluster at ``address``/``RAY_ADDRESS``, else a local Ray of
    ``workers`` CPUs started here. False if Ray was up already (the caller's to stop)."""
    import ray

    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        _reachable(address)
    if ray.is_initialized():
        return False
    # Workers of a local Ray import what this process can: the scripts' own folders included.
    path = os.pathsep.join(p for p in sys.path if p and Path(p).is_dir())
    kwargs: dict[str, Any] = dict(include_dashboard=False, configure_logging=False, log_to_driver=True,
                                  runtime_env={"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}})
    if address:
        try:
            ray.init(address=address, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as err:
            from .errors import InputError

            raise InputError("--address", None, f"no Ray cluster at {address!r}: {str(err).splitlines()[0]}") from None
    else:
        ray.init(num_cpus=max(1, workers), **kwargs)
    return True


def _reachable(address: str, timeout_s: float = 5.0) -> None:
    """Refuse at once a cluster ``host:port`` nobody answers at (Ray itself retries for minutes)."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if address in ("auto", "local") or not sep or not port.isdigit():
        return
    import socket

    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        from .errors import InputError

        raise InputError("--address", None, f"no Ray cluster answers at {address!r} ({err})") from None


def map_jobs(fn: Callable[..., Any], jobs: list[tuple], *, workers: int = 1, address: str | None = None,
             label: str = "jobs", progress: bool = True) -> Iterator[tuple[int, Any]]:
    """``(k, fn(*jobs[k]))`` for every job, as they finish, with a progress bar (``progress``).

    An exception in a job is raised here (Ray's wrapping removed where it can be), after the
    jobs still running have been cancelled.
    """
    if not jobs:
        return
    bar = tqdm(total=len(jobs), unit="job", desc=label, leave=False, disable=not progress)
    try:
        if not ray_wanted(workers, address):
            for k, job in enumerate(jobs):
                result = fn(*job)
                bar.update()
                yield k, result
            return
        import ray

        started = start_ray(workers, address)
        task = ray.remote(num_cpus=1, max_retries=0)(fn)
        limit = workers if workers > 1 else max(1, int(ray.cluster_resources().get("CPU", 1)))
        pending: dict[Any, int] = {}
        nxt = 0
        try:
            while nxt < len(jobs) or pending:
                while nxt < len(jobs) and len(pending) < limit:
                    pending[task.remote(*jobs[nxt])] = nxt
                    nxt += 1
                ready, _ = ray.wait(list(pending), num_returns=1)
                k = pending.pop(ready[0])
                try:
                    result = ray.get(ready[0])
                except ray.exceptions.RayTaskError as err:
                    raise err.as_instanceof_cause() from None
                bar.update()
                yield k, result
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            if started:
                ray.shutdown()
    finally:
        bar.close()


def run_jobs(fn: Callable[..., dict], jobs: list[tuple], cache: Path | None = None, *, workers: int = 1,
             address: str | None = None, describe: Callable[[dict], str] = lambda row: "",
             label: str = "runs", name: Callable[[tuple], str] | None = None,
             progress: bool = True) -> list[dict]:
    """``fn(*job)`` (a JSON-able dict) for every job, in the order of ``jobs``; with ``cache``,
    each result is kept as ``cache/<name(job)>.json`` (default: the job's parts joined by '-')
    and found there next time."""
    name = name or job_name
    done: dict[int, dict] = {}
    path_of: dict[int, Path] = {}
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        for k, job in enumerate(jobs):
            path_of[k] = cache / (name(job) + ".json")
            if path_of[k].exists():
                done[k] = json.loads(path_of[k].read_text())
    pending = [k for k in range(len(jobs)) if k not in done]
    where = f" from {cache}" if cache is not None else ""
    print(f"{len(jobs)} {label}: {len(done)}{where}, {len(pending)} to do, {_how(workers, address)}", flush=True)
    t0 = time.perf_counter()
    for i, (j, row) in enumerate(map_jobs(fn, [jobs[k] for k in pending], workers=workers, address=address,
                                          label=label, progress=progress), 1):
        k = pending[j]
        if cache is not None:
            tmp = path_of[k].with_suffix(".tmp")
            tmp.write_text(json.dumps(row))
            os.replace(tmp, path_of[k])
        done[k] = row
        tqdm.write(f"[{i}/{len(pending)} {time.perf_counter() - t0:.0f} s] {name(jobs[k])}: "
                   f"{describe(row)}")
    return [done[k] for k in range(len(jobs))]


def job_name(job: tuple) -> str:
    """A file name for a job: its parts joined by '-', a path by its last part."""
    return "-".join(Path(str(x)).name if "/" in str(x) else str(x) for x in job)


def _how(workers: int, address: str | None) -> str:
    if not ray_wanted(workers, address):
        return "one at a time"
    where = address or os.environ.get("RAY_ADDRESS")
    return f"on Ray at {where}" if where else f"{workers} at once on a local Ray"


__all__ = ["map_jobs", "run_jobs", "start_ray", "ray_wanted", "job_name", "add_parallel_args"]
