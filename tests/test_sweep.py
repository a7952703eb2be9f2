"""Tests for ``cdec-sumo sweep``: a real grid of overrides x policies x seeds, serial and on Ray."""

from __future__ import annotations

import pandas as pd

from cdec_sumo.cli import main


def sweep(tmp_path, name: str, *extra: str) -> pd.DataFrame:
    out = tmp_path / name
    code = main(["sweep", "builtin:tiny", "--policies", "stay", "greedy", "mcac", "--seeds", "0", "1",
                 "--set", "max_var=0.5,2", "--iters", "3", "--episodes", "6", "--out", str(out), *extra])
    assert code == 0
    return pd.read_parquet(out / "sweep.parquet")


def test_sweep_on_two_ray_workers_writes_the_serial_table(tmp_path, local_ray):
    serial = sweep(tmp_path, "serial")
    assert len(serial) == 2 * 3 * 2
    assert set(serial["policy"]) == {"stay", "greedy", "mcac"} and set(serial["max_var"]) == {0.5, 2.0}
    assert (serial.loc[serial["policy"] == "mcac", "train_iterations"] == 3).all()
    # a sanity baseline: greedy beats stay on every cell of this grid (tiny's demand moves)
    piv = serial.pivot_table(index=["max_var", "seed"], columns="policy", values="objective")
    assert (piv["greedy"] > piv["stay"]).all()
    parallel = sweep(tmp_path, "ray", "--workers", "2")
    cols = [c for c in serial.columns if c != "train_cpu_s"]
    pd.testing.assert_frame_equal(serial[cols], parallel[cols])


def test_sweep_resumes_from_its_cells_and_refuses_bad_axes(tmp_path, capsys):
    first = sweep(tmp_path, "s")
    cells = tmp_path / "s" / "cells"
    kept = sorted(p.name for p in cells.glob("*.json"))
    assert len(kept) == len(first)
    (cells / kept[0]).unlink()
    again = sweep(tmp_path, "s")
    assert "11 from" in capsys.readouterr().out
    pd.testing.assert_frame_equal(first.drop(columns="train_cpu_s"), again.drop(columns="train_cpu_s"))
    for bad in (["--set", "speed=1"], ["--set", "max_var=a"], ["--policies", "nonsense"], ["--address", "127.0.0.1:1"]):
        args = ["sweep", "builtin:tiny", "--policies", "stay", "--out", str(tmp_path / "x"), *bad]
        assert main(args) == 2
        assert "cdec-sumo" in capsys.readouterr().err
