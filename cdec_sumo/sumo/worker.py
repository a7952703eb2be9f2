"""SUMO in a child process: a fatal signal inside SUMO costs the run, never the caller.

libsumo runs SUMO inside the Python process, so a segmentation fault in SUMO (SUMO 1.28 has
some, see ``Fleet.give_up``) would kill the CLI with it and lose every result. :func:`run_in_child`
forks a worker that does the SUMO run and streams to the parent, over a pipe,

* a *snapshot* after every finished period (whatever the work chooses to send: the bridge's
  result so far), so the parent always holds the finished periods;
* the observer's calls (``on_step`` / ``on_period``), replayed on the parent's real
  observer, so recordings are written by the parent;
* the final result, or the exception that ended the work.

If the worker dies (a signal, or an exit without a result) the parent gets the last
snapshot and how the worker died. Ctrl-C reaches both: the worker stops SUMO cleanly and
sends what it has; the parent waits for it, then raises ``KeyboardInterrupt``.

Fork (Linux) keeps everything the parent built (policy, torch modules, demand) without
pickling it; where fork is not available the work runs in this process.
Imports only the standard library.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import traceback
from dataclasses import dataclass
from typing import Any, Callable


@dataclass
class ChildOutcome:
    """What came back from the worker."""

    final: Any = None  # the work's return value (None if it did not finish)
    last: Any = None  # the last snapshot the work reported
    signal: int | None = None  # the signal that killed the worker
    exitcode: int | None = None
    interrupted: bool = False  # Ctrl-C: the worker stopped SUMO; ``last`` holds what was finished

    @property
    def died(self) -> bool:
        return self.final is None

    def death(self) -> str:
        """How the worker died, for a message: ``signal 11, SIGSEGV`` or ``exit status 1``."""
        if self.signal is not None:
            try:
                name = signal.Signals(self.signal).name
            except ValueError:
                name = "unknown"
            return f"signal {self.signal}, {name}"
        return f"exit status {self.exitcode}"


class _ProxyObserver:
    """Stands in for the parent's observer inside the worker: forwards each call."""

    def __init__(self, conn, step_stride_s: float):
        self._conn = conn
        self.step_stride_s = step_stride_s

    def on_step(self, *args) -> None:
        self._conn.send(("on_step", args))

    def on_period(self, *args) -> None:
        self._conn.send(("on_period", args))


def can_fork() -> bool:
    return hasattr(os, "fork") and sys.platform.startswith("linux")


def run_in_child(work: Callable[[Any, Callable[[Any], None]], Any], observer=None) -> ChildOutcome:
    """Run ``work(observer, report)`` in a forked worker and return what came back.

    ``work`` gets an observer (a proxy of ``observer``, or None) and ``report(snapshot)``, to
    call after each finished period. Exceptions raised by ``work`` are raised here again; a
    Ctrl-C comes back as ``interrupted`` (the caller saves ``last`` and stops).
    """
    if not can_fork():
        last: list = [None]
        final = work(observer, lambda snap: last.__setitem__(0, snap))
        return ChildOutcome(final=final, last=last[0], exitcode=0)
    if "torch" in sys.modules:
        # A torch policy runs in the worker: a fork taken while torch's thread pool is up can
        # hang the child in its first parallel op; one thread is plenty for a zone policy.
        sys.modules["torch"].set_num_threads(1)
    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(work, send, None if observer is None else observer.step_stride_s),
                       daemon=True)
    proc.start()
    send.close()  # the parent's copy: EOF on recv once the worker is gone
    out = ChildOutcome()
    error = None
    interrupted = False
    while True:
        try:
            kind, payload = recv.recv()
        except EOFError:
            break
        except KeyboardInterrupt:  # the worker got it too: let it stop SUMO and report
            interrupted = True
            continue
        if kind in ("on_step", "on_period"):
            if observer is not None:
                getattr(observer, kind)(*payload)
        elif kind == "snapshot":
            out.last = payload
        elif kind == "final":
            out.final = payload
        elif kind == "error":
            error = payload
    recv.close()
    proc.join()
    out.exitcode = proc.exitcode
    if proc.exitcode is not None and proc.exitcode < 0:
        out.signal = -proc.exitcode
    if interrupted or (error is not None and error[0] == "interrupt"):
        out.interrupted = True
        return out
    if error is not None:
        kind, exc = error
        if kind == "exception":
            raise exc
        raise RuntimeError(f"the SUMO worker failed:\n{exc}")
    return out


def _child(work, conn, stride) -> None:
    observer = _ProxyObserver(conn, stride) if stride is not None else None
    try:
        final = work(observer, lambda snap: conn.send(("snapshot", snap)))
        conn.send(("final", final))
    except KeyboardInterrupt:
        conn.send(("error", ("interrupt", None)))
    except BaseException as err:  # noqa: BLE001 - everything goes back to the parent
        try:
            conn.send(("error", ("exception", err)))
        except Exception:  # not picklable: send its traceback
            conn.send(("error", ("traceback", traceback.format_exc())))
    finally:
        conn.close()


__all__ = ["ChildOutcome", "run_in_child", "can_fork"]
