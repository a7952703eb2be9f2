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
snapshot and how the worker died. Ctrl-C: while it waits on the worker the parent never
raises inside a read (that would cut a message in two and leave the pipe unreadable); it
passes the interrupt on to the worker, which stops SUMO cleanly and sends what it has; a
second Ctrl-C kills the worker, and the parent keeps the last whole snapshot. Either way the
caller gets ``interrupted`` and saves ``last``. Whatever else ends the wait (an error in the
parent's observer), the worker is killed and reaped before the error goes on, so no worker
is left blocked on a full pipe.

Fork (Linux) keeps everything the parent built (policy, torch modules, demand) without
pickling it; where fork is not available the work runs in this process.
Imports only the standard library.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import threading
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
        _send(self._conn, ("on_step", args))

    def on_period(self, *args) -> None:
        _send(self._conn, ("on_period", args))


_sending = False  # the worker is inside a send: its Ctrl-C handler holds the interrupt back
_held = False  # a Ctrl-C came during the send


def _send(conn, message) -> None:
    """Send one whole message: a Ctrl-C that comes meanwhile is raised after it, not inside it
    (a message cut in two would leave the parent unable to read the pipe)."""
    global _sending, _held
    _sending = True
    try:
        conn.send(message)
    finally:
        _sending = False
    if _held:
        _held = False
        raise KeyboardInterrupt


def can_fork() -> bool:
    return hasattr(os, "fork") and sys.platform.startswith("linux")


def run_in_child(work: Callable[[Any, Callable[[Any], None]], Any], observer=None,
                 on_snapshot: Callable[[Any], None] | None = None) -> ChildOutcome:
    """Run ``work(observer, report)`` in a forked worker and return what came back.

    ``work`` gets an observer (a proxy of ``observer``, or None) and ``report(snapshot)``, to
    call after each finished period; ``on_snapshot(snapshot)`` is called here, in the parent,
    as each arrives (a progress bar). Exceptions raised by ``work`` are raised here again; a
    Ctrl-C comes back as ``interrupted`` (the caller saves ``last`` and stops).
    """
    if not can_fork():
        last: list = [None]

        def keep(snap) -> None:
            last[0] = snap
            if on_snapshot is not None:
                on_snapshot(snap)

        final = work(observer, keep)
        return ChildOutcome(final=final, last=last[0], exitcode=0)
    if "torch" in sys.modules:
        # A torch policy runs in the worker: a fork taken while torch's thread pool is up can
        # hang the child in its first parallel op; one thread is plenty for a zone policy.
        sys.modules["torch"].set_num_threads(1)
    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(work, send, recv, None if observer is None else observer.step_stride_s),
                       daemon=True)
    proc.start()
    send.close()  # the parent's copy: EOF on recv once the worker is gone
    out = ChildOutcome()
    error = None
    interrupts: list[int] = []

    def on_sigint(_signum, _frame) -> None:
        # Never raise here: an exception inside ``recv`` loses the pipe's framing. The first
        # Ctrl-C asks the worker to stop (a terminal sends it one too; the worker takes one),
        # the second ends it.
        interrupts.append(1)
        with_signal = signal.SIGINT if len(interrupts) == 1 else signal.SIGKILL
        try:
            os.kill(proc.pid, with_signal)
        except ProcessLookupError:
            pass

    previous = None
    try:
        if threading.current_thread() is threading.main_thread():  # elsewhere Python delivers no signals
            previous = signal.signal(signal.SIGINT, on_sigint)
        while True:
            try:
                kind, payload = recv.recv()
            except (EOFError, OSError):  # the worker is gone (killed mid-message: OSError)
                break
            if kind in ("on_step", "on_period"):
                if observer is not None:
                    getattr(observer, kind)(*payload)
            elif kind == "snapshot":
                out.last = payload
                if on_snapshot is not None:
                    on_snapshot(payload)
            elif kind == "final":
                out.final = payload
            elif kind == "error":
                error = payload
        proc.join()
    except BaseException:
        _end(proc)  # the worker may be blocked writing to a pipe nobody reads
        raise
    finally:
        recv.close()
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    out.exitcode = proc.exitcode
    if proc.exitcode is not None and proc.exitcode < 0:
        out.signal = -proc.exitcode
    if interrupts or (error is not None and error[0] == "interrupt"):
        out.interrupted = True
        return out
    if error is not None:
        kind, exc = error
        if kind == "exception":
            raise exc
        raise RuntimeError(f"the SUMO worker failed:\n{exc}")
    return out


def _end(proc) -> None:
    """Kill the worker and reap it."""
    if proc.is_alive():
        proc.kill()
    proc.join(timeout=10)


def _child(work, conn, parent_end, stride) -> None:
    # The fork copied the parent's read end: closed here, so a parent that dies (kill -9) takes
    # the pipe with it and the worker's next send fails, instead of blocking forever on a full pipe.
    parent_end.close()
    observer = _ProxyObserver(conn, stride) if stride is not None else None

    def stop_once(_signum, _frame) -> None:
        # A Ctrl-C at a terminal reaches the worker twice (its own, and the parent's): the
        # first stops the work, later ones must not cut the worker's report short.
        global _held
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if _sending:
            _held = True  # raised once the message is whole (_send)
            return
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, stop_once)
    try:
        final = work(observer, lambda snap: _send(conn, ("snapshot", snap)))
        _send(conn, ("final", final))
    except KeyboardInterrupt:
        _send(conn, ("error", ("interrupt", None)))
    except BaseException as err:  # noqa: BLE001 - everything goes back to the parent
        try:
            _send(conn, ("error", ("exception", err)))
        except Exception:  # not picklable: send its traceback
            _send(conn, ("error", ("traceback", traceback.format_exc())))
    finally:
        conn.close()


__all__ = ["ChildOutcome", "run_in_child", "can_fork"]
