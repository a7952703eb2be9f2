"""SUMO in a worker process (cdec_sumo.sumo.worker): the SUMO side killed mid-run.

A policy runs inside the worker, next to libsumo; at the start of period 2 of a grid3 run it
sends the worker SIGSEGV, what a segmentation fault inside libsumo does (SUMO 1.28's
``person.remove`` of a passenger whose taxi has left did that on real networks, see
``Fleet.give_up``; it is undefined behaviour, not a reliable way to crash a test).
"""

from __future__ import annotations

import faulthandler
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cdec_sumo.cli import main
from cdec_sumo.errors import InputError
from cdec_sumo.policies import Policy
from cdec_sumo.scenario import load_scenario
from cdec_sumo.sumo.validate import EXIT_CRASHED, prepare, run_in_sumo
from cdec_sumo.sumo.worker import run_in_child

ROOT = Path(__file__).resolve().parents[1]
GRID3 = ROOT / "scenarios" / "grid3"
CRASH_PERIOD = 2


class CrashesSumo(Policy):
    """Stays put; at the start of period 2 the SUMO worker it runs in dies of a segmentation
    fault (in the process that made it, e.g. for the count model's rollout, it only stays)."""

    def __init__(self):
        self.parent = os.getpid()

    def probs(self, domain, obs, n_s, d_t, t):
        if t == CRASH_PERIOD and os.getpid() != self.parent:
            os.kill(os.getpid(), signal.SIGSEGV)
        pi = np.zeros((n_s.shape[0], domain.n_states, domain.n_actions))
        pi[..., 0] = 1.0
        return pi


@pytest.fixture(autouse=True)
def no_fault_dump():
    """The worker inherits pytest's faulthandler, whose dump of the killed worker is only noise here."""
    was = faulthandler.is_enabled()
    faulthandler.disable()
    yield
    if was:
        faulthandler.enable()


@pytest.fixture(scope="module")
def setup():
    return prepare(load_scenario(GRID3), seed=0)


def test_a_segfault_in_sumo_keeps_the_finished_periods(setup, tmp_path):
    out = run_in_sumo(setup, "crashes", tmp_path, policy=CrashesSumo())
    res = out.result
    assert res.status == "crashed"
    assert "signal 11" in res.message and f"in period {CRASH_PERIOD}" in res.message
    assert res.periods_done == CRASH_PERIOD
    assert out.exit_code == EXIT_CRASHED
    kpis = pd.read_parquet(tmp_path / "kpis.parquet")
    assert list(kpis["period"]) == list(range(CRASH_PERIOD))
    s = pd.read_parquet(tmp_path / "counts_s.parquet")
    assert sorted(s["period"].unique()) == list(range(CRASH_PERIOD + 1))
    assert (s.groupby("period")["count"].sum() == setup.domain.fleet_size).all()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "crashed" and summary["periods_done"] == CRASH_PERIOD
    trips = pd.read_parquet(tmp_path / "trips.parquet")
    assert len(trips) == len(setup.passengers)


def test_validate_reports_a_sumo_segfault_with_exit_3(tmp_path, capsys, monkeypatch):
    import cdec_sumo.registry as registry

    monkeypatch.setattr(registry, "make_policy", lambda *a, **k: CrashesSumo())
    out = tmp_path / "crash"
    code = main(["validate", str(GRID3), "--policy", "stay", "--out", str(out), "--episodes", "2"])
    err = capsys.readouterr().err
    assert code == EXIT_CRASHED == 3
    assert f"SUMO crashed (signal 11, SIGSEGV) in period {CRASH_PERIOD}" in err
    assert f"the {CRASH_PERIOD} finished periods are saved" in err
    assert len(pd.read_parquet(out / "compare.parquet")) == CRASH_PERIOD
    assert json.loads((out / "summary.json").read_text())["status"] == "crashed"


def test_input_errors_and_results_come_back_from_the_worker():
    def bad(_observer, _report):
        raise InputError("net.xml", "edges", "broken")

    with pytest.raises(InputError, match="net.xml: edges: broken"):
        run_in_child(bad)

    def good(_observer, report):
        report("half")
        return "all"

    out = run_in_child(good)
    assert (out.final, out.last, out.died) == ("all", "half", False)


# A parent that runs ``run_in_child`` on a worker streaming large snapshots (a run of a big city
# sends its whole count tables after every period) and gets Ctrl-C while it reads them. The
# interrupt goes to the parent alone, as ``kill -INT`` does; it prints what came back.
_STREAM = r'''
import json, os, signal, sys, threading
import numpy as np
from cdec_sumo.sumo.worker import run_in_child

swallow = sys.argv[1] == "stuck"  # the work ignores the first Ctrl-C, as a hung SUMO would

def work(observer, report):
    i = 0
    while i < 20_000:  # ends by itself (~a minute) whatever happens to the parent
        try:
            report((i, np.full(500_000, i, dtype=np.int32)))
            observer.on_period(i)
            i += 1
        except KeyboardInterrupt:
            if not swallow:
                raise

class Trigger:
    step_stride_s = 1.0
    calls = 0
    def on_period(self, i):
        self.calls += 1
        if self.calls in (3, 40):  # the second only matters to a worker that did not stop
            threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGINT)).start()

out = run_in_child(work, Trigger())
i, arr = out.last
print(json.dumps({"interrupted": out.interrupted, "whole": bool((arr == i).all()) and arr.size == 500_000,
                  "signal": out.signal, "final": out.final}))
'''


@pytest.mark.parametrize("worker", ["stops", "stuck"])
def test_ctrl_c_while_reading_the_worker_ends_with_the_last_whole_snapshot(worker):
    """Ctrl-C lands inside the parent's read of a snapshot: the parent neither loses the pipe's
    framing nor waits for a worker that never heard of it; a worker that will not stop is killed
    by a second Ctrl-C. Either way the caller gets ``interrupted`` and a whole snapshot."""
    proc = subprocess.run([sys.executable, "-c", _STREAM, worker], capture_output=True, text=True, timeout=120,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["interrupted"] and got["whole"] and got["final"] is None
    if worker == "stuck":
        assert got["signal"] == signal.SIGKILL
    else:
        assert got["signal"] is None  # it stopped by itself and reported


def test_a_worker_whose_parent_is_killed_does_not_outlive_it(tmp_path):
    """``kill -9`` of the CLI while its worker streams: the worker's next send fails (the fork's
    copy of the read end is closed) and it exits, instead of blocking forever on a full pipe."""
    pid_file = tmp_path / "worker.pid"
    script = f'''
import os, time
import numpy as np
from cdec_sumo.sumo.worker import run_in_child

def work(observer, report):
    open({str(pid_file)!r}, "w").write(str(os.getpid()))
    for i in range(100_000):
        report(np.full(100_000, i))
    return "done"

run_in_child(work)
'''
    proc = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.monotonic() + 60
    while not pid_file.exists() or not pid_file.read_text():
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    worker = int(pid_file.read_text())
    time.sleep(0.5)
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 30
    while _alive(worker):
        if time.monotonic() > deadline:
            os.kill(worker, signal.SIGKILL)
            pytest.fail("the worker outlived its killed parent by 30 s")
        time.sleep(0.1)


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, exited but not reaped, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
