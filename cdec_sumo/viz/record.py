"""Rerun recordings of the count model and of SUMO runs (entity tree: :mod:`cdec_sumo.viz.layout`).

A :class:`FleetRecording` is one ``.rrd`` file: the static map, the blueprint, and one root per
simulator ("side"). :class:`ModelRecorder` logs sampled episodes of the count model (the
``on_batch`` hook of :func:`~cdec_sumo.simulate.run_simulation`); :class:`SumoRecorder` is an
observer of the SUMO bridge (:class:`~cdec_sumo.sumo.bridge.Observer`: ``on_step`` /
``on_period``). Validation puts both into one recording::

    rec = FleetRecording(path, scenario, domain, "validate", sides=("model", "sumo"))
    run_in_sumo(setup, ..., observer=SumoRecorder(rec))   # under sumo/...
    ModelRecorder(rec).log_prediction(model_rollout(...))  # under model/...: the mean over episodes
    rec.close()                                            # flushes every side, writes the footer

The recorders only hand their arrays on, a period (or a batch of episodes) at a time, to a
:class:`~cdec_sumo.viz.writer.Writer`, which turns them into rerun calls (per-zone scalars,
colours, flows and the vehicle point batches of a period's observed steps in one
``send_columns`` call per entity). Where the platform forks (Linux), more than one core is
usable and rerun is not imported yet, the writer runs in a worker process forked when the
recording opens: importing rerun (about a quarter second), drawing the map and encoding the data
then run beside the simulation on a free core instead of adding to it, and the recording
process never imports rerun. (Where no core is free, the work costs what it costs in-process,
plus a few hundredths of a second for the fork and the pipe.) Otherwise, or with
``CDEC_SUMO_RERUN_WORKER=0``, the writer runs in this process. Both write the same data;
:meth:`FleetRecording.close` returns once the file is complete, and raises if the writer failed.

Imports numpy and :mod:`cdec_sumo.viz.layout` (the map geometry, computed here so that a bad
zones or network file stops the run at once); rerun only through the writer. Not the SUMO
bridge (the observer protocol is duck-typed) nor torch.
"""

from __future__ import annotations

import os
import pickle
import sys
import threading
from pathlib import Path

import numpy as np

from ..errors import InputError
from .layout import APPLICATION_PREFIX, map_geometry
WORKER_ENV = "CDEC_SUMO_RERUN_WORKER"  # "0": write in this process


def use_worker() -> bool:
    """Whether a new recording gets a forked writer process (see the module docstring)."""
    if os.environ.get(WORKER_ENV, "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    if not hasattr(os, "fork") or sys.platform in ("darwin", "win32"):
        return False
    if hasattr(os, "sched_getaffinity") and len(os.sched_getaffinity(0)) < 2:
        return False  # one core: nothing to overlap with
    # rerun's native state does not survive a fork; once it is loaded here, writing here is as cheap.
    return "rerun" not in sys.modules and "rerun_bindings" not in sys.modules


class FleetRecording:
    """One ``.rrd`` file: static map, blueprint, and a root per simulator in ``sides``."""

    def __init__(self, path: str | Path, scenario, domain, application: str, sides=("model",)):
        if not domain.zoned:
            raise InputError("--rerun", None, f"records a taxi city's zones; the {scenario.domain} domain has none")
        self.path = Path(path)
        self.scenario, self.domain = scenario, domain
        self.sides = list(sides)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "wb"):
                pass
        except OSError as err:
            raise InputError(self.path, None, f"cannot write the recording: {err.strerror or err}") from None
        # The map here, before any worker starts: a bad zones or network file stops the run now.
        self.geo = map_geometry(scenario)
        args = (self.path, scenario, domain, application, self.sides, self.geo)
        self._sink = None
        if use_worker():
            try:
                self._sink = _WorkerSink(args)
            except (OSError, AssertionError, ValueError):  # no process to be had (e.g. inside a daemon process)
                self._sink = None
        if self._sink is None:
            self._sink = _LocalSink(args)
        self._recorders: list[_Side] = []
        self.closed = False

    @property
    def in_worker(self) -> bool:
        """Whether a forked worker process writes the file."""
        return isinstance(self._sink, _WorkerSink)

    def send(self, method: str, *args) -> None:
        """Hand a command to the writer (:class:`~cdec_sumo.viz.writer.Writer` ``.method(*args)``).

        The arguments are taken as they are now: the caller may change its arrays afterwards.
        """
        if self.closed:
            raise ValueError(f"recording {self.path} is closed")
        self._sink.put((method, *args))

    def close(self) -> None:
        """Send what the recorders still buffer and write the file footer: the file is complete."""
        if not self.closed:
            for side in self._recorders:
                side.flush()
            self.closed = True
            self._sink.close()

    def __enter__(self) -> "FleetRecording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _LocalSink:
    """The writer in this process: commands run at once."""

    def __init__(self, args):
        from .writer import Writer

        self.writer = Writer(*args)

    def put(self, cmd) -> None:
        getattr(self.writer, cmd[0])(*cmd[1:])

    def close(self) -> None:
        self.writer.close()


class _WorkerSink:
    """The writer in a forked process; commands go through a pipe.

    A command is pickled at once (so later changes to its arrays do not reach the file) and
    written to the pipe by a feeder thread, so that the recording process never waits for the
    worker (still importing rerun, say). :meth:`close` waits for the complete file.
    """

    def __init__(self, args):
        import multiprocessing as mp
        import queue

        ctx = mp.get_context("fork")
        self.path = args[0]
        recv, self._conn = ctx.Pipe(duplex=False)
        self._status, status_send = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_run_worker, args=(recv, self._conn, status_send, args), daemon=True,
                                name="cdec-sumo-rerun-writer")
        self.proc.start()
        recv.close()
        status_send.close()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._feed, name="cdec-sumo-rerun-feeder", daemon=True)
        self._thread.start()

    def put(self, cmd) -> None:
        self._queue.put(pickle.dumps(cmd, protocol=pickle.HIGHEST_PROTOCOL))

    def _feed(self) -> None:
        conn = self._conn
        while True:
            data = self._queue.get()
            if data is None:
                break
            try:
                conn.send_bytes(data)
            except OSError:  # the worker is gone; close() says why
                pass
        conn.close()

    def close(self) -> None:
        self._queue.put(pickle.dumps(("close",)))
        self._queue.put(None)
        self._thread.join()
        try:
            failure = self._status.recv()
        except (EOFError, OSError):
            self.proc.join()
            failure = f"the writer process ended without finishing the file (exit code {self.proc.exitcode})"
        self._status.close()
        self.proc.join()
        if failure:
            raise RuntimeError(f"writing the Rerun recording {self.path} failed:\n{failure}")


def _run_worker(recv, send_end, status, args) -> None:
    import gc

    gc.freeze()  # what came with the fork stays out of this process's collections (and its pages shared)
    send_end.close()  # the recording process's end: its closing is our end of file
    from .writer import serve

    serve(recv, status, args)


class _Side:
    """One simulator's part of a recording, under ``root``."""

    def __init__(self, target, scenario, domain, application: str, root: str):
        if isinstance(target, FleetRecording):
            self.recording, self._own = target, False
            if root not in target.sides:
                raise ValueError(f"recording has no side {root!r} (sides: {target.sides})")
        else:
            if scenario is None or domain is None:
                raise ValueError("a new recording needs the scenario and the domain")
            self.recording, self._own = FleetRecording(target, scenario, domain, application, sides=(root,)), True
        self.root = root
        self.scenario, self.domain = self.recording.scenario, self.recording.domain
        self.period_s = float(self.scenario.period_s)
        self.horizon = int(self.scenario.horizon)
        self.recording._recorders.append(self)

    def flush(self) -> None:
        """Send anything buffered (nothing, unless a subclass buffers)."""

    def log_periods(self, periods: np.ndarray, n_sa: np.ndarray, series: dict[str, np.ndarray],
                    kpis: dict[str, np.ndarray]) -> None:
        """Periods ``periods`` [T] (timeline values): ``n_sa`` [T, S, A], ``series`` [T, Z], ``kpis`` [T]."""
        self.recording.send("periods", self.root, np.asarray(periods), n_sa, series, kpis)

    def close(self) -> None:
        """Send what is buffered; close the recording if this recorder opened it (else its owner does)."""
        self.flush()
        if self._own:
            self.recording.close()


class ModelRecorder(_Side):
    """Episodes of the count model under ``model/`` (or ``root``).

    ``target`` is a path (a new recording with this side only, closed by :meth:`close`) or a
    :class:`FleetRecording` shared with other sides.
    """

    def __init__(self, target, scenario=None, domain=None, application: str = "simulate", root: str = "model"):
        super().__init__(target, scenario, domain, application, root)

    def log_rollout(self, rollout, episode_offset: int = 0) -> None:
        """Every episode of a :class:`~cdec_sumo.sampler.Rollout`; episode b is ``episode_offset + b``."""
        c = rollout.counts
        self.recording.send("rollout", self.root, c.n_s, c.n_sa, rollout.demand, int(episode_offset))

    def log_prediction(self, rollout, episode: int = 0) -> None:
        """The count model's prediction: per period the mean over a rollout's episodes.

        Series and KPIs are episode means of the per-episode values (as
        :func:`~cdec_sumo.sumo.validate.compare` takes them); the flows are the mean ``n_sa``.
        """
        c = rollout.counts
        self.recording.send("prediction", self.root, c.n_s, c.n_sa, rollout.demand, int(episode))

    def log_episode(self, n_s: np.ndarray, n_sa: np.ndarray, demand: np.ndarray, episode: int = 0) -> None:
        """One episode's counts ``n_s`` [H(+1), S], ``n_sa`` [H, S, A] and demand ``d`` [H, Z, Z].

        Counts may be expected (float) counts, e.g. a prediction averaged over samples.
        """
        self.recording.send("episode", self.root, n_s, n_sa, demand, int(episode))


class SumoRecorder(_Side):
    """A SUMO run under ``sumo/`` (or ``root``): the bridge's observer.

    ``on_step`` buffers the taxis' positions and states; ``on_period`` sends them with the
    period's counts, series and KPIs. On the ``period`` timeline the vehicles show where they
    were at the period start, on ``sim_time_s`` at every observed step (every
    ``step_stride_s`` simulated seconds).
    """

    def __init__(self, target, scenario=None, domain=None, application: str = "validate", root: str = "sumo",
                 episode: int = 0, step_stride_s: float = 10.0):
        super().__init__(target, scenario, domain, application, root)
        self.episode = int(episode)
        self.step_stride_s = float(step_stride_s)
        self._steps: list[tuple[float, np.ndarray, np.ndarray]] = []

    # ------------------------------------------------------------------ observer hooks
    def on_step(self, time_s: float, vehicle_ids, xy: np.ndarray, state: np.ndarray) -> None:
        """``xy`` [N, 2] metres (NaN: off the network), ``state`` [N] codes of ``STATE_NAMES``."""
        self._steps.append((float(time_s), xy, state))

    def on_period(self, period: int, n_s: np.ndarray, n_sa: np.ndarray, zone_series: dict, kpis: dict) -> None:
        """End of ``period``: its start counts ``n_s`` [S], ``n_sa`` [S, A], ``zone_series`` [Z], ``kpis``."""
        self.flush_steps()
        self.recording.send("sumo_period", self.root, self.episode, int(period), n_sa, zone_series, kpis)

    # ------------------------------------------------------------------ vehicles
    def flush(self) -> None:
        self.flush_steps()

    def flush_steps(self) -> None:
        """Send the buffered vehicle batches: a period's first step also on the ``period`` timeline."""
        if self._steps:
            steps, self._steps = self._steps, []
            self.recording.send("vehicles", self.root, self.episode, steps)


__all__ = ["FleetRecording", "ModelRecorder", "SumoRecorder", "APPLICATION_PREFIX", "use_worker", "WORKER_ENV"]
