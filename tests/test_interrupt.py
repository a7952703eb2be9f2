"""Ctrl-C in the middle of a real run: the output set agrees with itself afterwards.

Each test starts the command as a subprocess, waits until its first output is committed,
sends SIGINT, and checks exit code 130 and that every file tells the same story (the same
batches / iterations in every table, the manifest's counts, no file of an earlier run).
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

from conftest import ROOT


def _start(*argv: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TQDM_DISABLE": "1"}
    # SIGINT back to its default in the child: a suite started in the background by a
    # non-interactive shell (`bash .ci/run &`) inherits it ignored, and so would the command.
    return subprocess.Popen([sys.executable, "-m", "cdec_sumo.cli", *argv], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _interrupt_when(proc: subprocess.Popen, ready, timeout_s: float = 60.0) -> tuple[int, str]:
    deadline = time.monotonic() + timeout_s
    while not ready():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no output appeared"
        time.sleep(0.05)
    time.sleep(0.2)  # into the next batch / iteration
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err


def test_simulate_interrupted_leaves_tables_manifest_and_summary_that_agree(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text(json.dumps({"episodes": 4}))  # an earlier run's, to be removed
    (out / "kpis.csv").write_text("stale\n")
    proc = _start("simulate", "--episodes", "100000", "--batch", "1", "--out", str(out))

    def committed() -> bool:
        try:
            return json.loads((out / "manifest.json").read_text())["batches"] >= 1
        except (OSError, ValueError, KeyError):
            return False

    code, err = _interrupt_when(proc, committed)
    assert code == 130, err
    assert "Traceback" not in err and "interrupted after" in err
    manifest = json.loads((out / "manifest.json").read_text())
    batches, episodes, periods = manifest["batches"], manifest["episodes"], manifest["periods"]
    assert manifest["status"] == "interrupted" and 1 <= batches == episodes < 100000
    kpis, csv = pd.read_parquet(out / "kpis.parquet"), pd.read_csv(out / "kpis.csv")
    s, sas = pd.read_parquet(out / "counts_s.parquet"), pd.read_parquet(out / "counts_sas.parquet")
    for name in ("kpis.parquet", "counts_s.parquet", "counts_sas.parquet"):
        parts = sorted(p.name for p in (out / name).iterdir())
        assert parts == [f"part-{k:08d}.parquet" for k in range(batches)]
        assert manifest["tables"][name]["rows"] == len(pd.read_parquet(out / name))
    assert len(kpis) == len(csv) == episodes * periods == manifest["csv"]["kpis.csv"]["rows"]
    assert (out / "kpis.csv").stat().st_size == manifest["csv"]["kpis.csv"]["bytes"]
    pd.testing.assert_frame_equal(kpis, csv, check_dtype=False)
    for table in (kpis, s, sas):
        assert set(table["episode"]) == set(range(episodes))
    assert s["period"].nunique() == periods + 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == episodes and summary["complete"] is False
    assert manifest["files"] == ["summary.json"]
    assert not [p for p in out.rglob(".*")]  # no temporary file left


def test_train_interrupted_keeps_a_checkpoint_and_metrics_of_the_same_iteration(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.csv").write_text("iteration\n999\n")  # an earlier run's, to be removed
    proc = _start("train", "--algo", "fafc", "--iters", "100000", "--checkpoint-every", "1", "--out", str(out),
                  "--no-progress")
    ckpt = out / "checkpoint.pt"
    code, err = _interrupt_when(proc, ckpt.exists, timeout_s=120)
    assert code == 130, err
    assert "Traceback" not in err

    from cdec_sumo.learn.checkpoint import read_checkpoint

    meta, _ = read_checkpoint(ckpt)
    iters = list(range(1, meta["iteration"] + 1))
    assert meta["iteration"] >= 1 and [m["iteration"] for m in meta["metrics"]] == iters
    assert pd.read_parquet(out / "metrics.parquet")["iteration"].tolist() == iters
    assert pd.read_csv(out / "metrics.csv")["iteration"].tolist() == iters
    assert (out / "learning_curve.png").is_file()
    assert json.loads((out / "run.json").read_text())["algo"] == "fafc"
    assert not [p for p in out.rglob(".*")]
    # and it resumes from there
    proc = subprocess.run([sys.executable, "-m", "cdec_sumo.cli", "train", "--algo", "fafc", "--resume",
                           "--iters", str(meta["iteration"] + 1), "--out", str(out), "--no-progress"],
                          cwd=ROOT, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    assert pd.read_csv(out / "metrics.csv")["iteration"].tolist() == [*iters, meta["iteration"] + 1]


def test_an_interrupt_during_a_commit_waits_for_it(tmp_path):
    """SIGINT inside the commit block is held back and raised only after the whole batch is written."""
    from cdec_sumo.outputs import BatchTables

    tables = BatchTables(tmp_path, ["a.parquet", "b.parquet"], {"a.csv": "a.parquet"}, {"command": "test"})
    df = pd.DataFrame({"x": [1, 2]})
    real = df.to_parquet
    calls = []

    def to_parquet(path, **kw):
        calls.append(path)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)  # between the first and the second table's part
        return real(path, **kw)

    df.to_parquet = to_parquet
    try:
        tables.append({"a.parquet": df, "b.parquet": df})
    except KeyboardInterrupt:
        pass
    else:
        raise AssertionError("the interrupt was lost")
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["batches"] == 1 and len(calls) == 2
    assert len(pd.read_parquet(tmp_path / "b.parquet")) == len(pd.read_csv(tmp_path / "a.csv")) == 2
    assert Path(tmp_path / "a.parquet" / "part-00000000.parquet").is_file()


def test_validate_interrupted_keeps_the_finished_periods_in_every_file(tmp_path):
    """Ctrl-C in a SUMO run (the worker and the CLI both get it): exit 130, every table holds
    the same finished periods, and an earlier run's summary is gone."""
    out = tmp_path / "val"
    out.mkdir()
    (out / "summary.json").write_text(json.dumps({"periods_done": 99}))  # an earlier run's
    proc = _start("validate", "scenarios/grid3", "--policy", "stay", "--out", str(out))

    def one_period() -> bool:
        try:
            return len(pd.read_parquet(out / "kpis.parquet")) >= 1
        except (OSError, ValueError):
            return False

    code, err = _interrupt_when(proc, one_period, timeout_s=120)
    assert code == 130, err
    assert "Traceback" not in err and "interrupted" in err
    assert not (out / "summary.json").exists()
    kpis = pd.read_parquet(out / "kpis.parquet")
    h = len(kpis)
    assert h >= 1 and list(kpis["period"]) == list(range(h))
    sa = pd.read_parquet(out / "counts_sa.parquet")
    s = pd.read_parquet(out / "counts_s.parquet")
    assert sorted(sa["period"].unique()) == list(range(h))
    assert sorted(s["period"].unique()) == list(range(h + 1))  # the state after the last finished period
    assert sa.groupby("period")["count"].sum().nunique() == 1  # the whole fleet every period
