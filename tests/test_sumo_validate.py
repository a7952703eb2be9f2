"""`cdec-sumo validate` end to end on grid3 (real libsumo): outputs, comparison, bad input, crashes."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cdec_sumo.cli import main
from cdec_sumo.scenario import load_scenario
from cdec_sumo.sumo.validate import EXIT_CRASHED, compare, model_rollout, prepare, run_in_sumo, total_errors

ROOT = Path(__file__).resolve().parents[1]
GRID3 = ROOT / "scenarios" / "grid3" / "scenario.toml"
NETWORKS = ROOT / "networks"


def grid3_variant(tmp_path: Path, net=None, taz=None, zones=None, extra: str = "") -> Path:
    """A copy of the grid3 scenario whose [network] files may be replaced."""
    text = GRID3.read_text()
    paths = {"zones_file": zones or NETWORKS / "grid3.zones.json", "net": net or NETWORKS / "grid3.net.xml",
             "taz": taz or NETWORKS / "grid3.taz.xml"}
    for key, path in paths.items():
        text = re.sub(rf'^{key} = ".*"$', f'{key} = "{Path(path).resolve()}"', text, flags=re.M)
    path = tmp_path / "scenario.toml"
    path.write_text(text + extra)
    return path


def test_validate_writes_model_schema_tables_and_prints_the_comparison(tmp_path, capsys):
    out = tmp_path / "v"
    assert main(["validate", str(GRID3), "--policy", "plus-one", "--out", str(out), "--episodes", "4"]) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "SUMO vs count model" in printed and "total" in printed and "n_s TV" in printed
    shares = re.search(r"fleet time: free (\d+)%, to pickup (\d+)%, occupied (\d+)%, repositioning (\d+)%", printed)
    assert shares and abs(sum(map(int, shares.groups())) - 100) <= 2, printed  # the fleet's time, by state
    # the progress bar (stderr): periods finished and passengers delivered so far
    assert re.search(r"SUMO plus-one: .*\d/5 .*period.*delivered=\d+/\d+", captured.err), captured.err[-500:]
    for name in ("counts_s", "counts_sa", "counts_sas", "kpis", "trips", "compare"):
        assert (out / f"{name}.parquet").exists(), name
    sas = pd.read_parquet(out / "counts_sas.parquet")
    assert list(sas.columns) == ["episode", "period", "zone", "action", "next_zone", "count"]
    kpis = pd.read_parquet(out / "kpis.parquet")
    for col in ("episode", "period", "requests", "served", "unserved", "revenue", "move_cost", "qos_penalty",
                "objective", "lost", "empty_km", "teleports", "free_share", "to_pickup_share", "occupied_share",
                "repositioning_share"):
        assert col in kpis.columns, col
    trips = pd.read_parquet(out / "trips.parquet")
    for col in ("person", "origin", "destination", "request_s", "pickup_s", "dropoff_s", "taxi", "fare",
                "route_length_m"):
        assert col in trips.columns, col
    cmp = pd.read_parquet(out / "compare.parquet")
    assert len(cmp) == 5 and (cmp["ns_tv"].iloc[0] == 0.0)  # both start from the same n_s(0)


def test_comparison_uses_the_same_demand_and_initial_counts(tmp_path):
    setup = prepare(load_scenario(GRID3), seed=2)
    from cdec_sumo.registry import make_policy

    pol = make_policy("stay", setup.scenario, setup.domain)
    ro = model_rollout(setup, pol, episodes=3)
    assert (ro.demand == setup.demand[None]).all() and (ro.counts.n_s[:, 0] == setup.n_s0[None]).all()
    outcome = run_in_sumo(setup, "stay", tmp_path, write=False)
    cmp = compare(setup, outcome.result, ro)
    np.testing.assert_allclose(cmp["served_sumo"], outcome.result.kpis["served"])
    err = total_errors(cmp)
    assert np.isfinite(err["served_err"]) and np.isfinite(err["revenue_err"])


def test_sumo_native_peer_runs_through_the_cli(tmp_path, capsys):
    assert main(["validate", str(GRID3), "--sumo-native", "--out", str(tmp_path / "n"), "--episodes", "2",
                 "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "sumo-native" in captured.out
    assert "period" not in captured.err and "delivered=" not in captured.err  # --no-progress: no bar


def _one_line_exit_2(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_unparsable_network_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "broken.net.xml"
    bad.write_text("<net><edge id='a' from=")
    err = _one_line_exit_2(capsys, ["validate", str(grid3_variant(tmp_path, net=bad)), "--out", str(tmp_path / "o")])
    assert "broken.net.xml" in err


def test_taz_naming_unknown_edges_is_one_line_exit_2(tmp_path, capsys):
    taz = tmp_path / "unknown.taz.xml"
    taz.write_text((NETWORKS / "grid3.taz.xml").read_text().replace('edges="A0A1 ', 'edges="NO_SUCH_EDGE '))
    err = _one_line_exit_2(capsys, ["validate", str(grid3_variant(tmp_path, taz=taz)), "--out", str(tmp_path / "o")])
    assert "NO_SUCH_EDGE" in err and "unknown.taz.xml" in err


def test_scenario_zones_not_matching_the_taz_is_one_line_exit_2(tmp_path, capsys):
    taz = tmp_path / "renamed.taz.xml"
    taz.write_text((NETWORKS / "grid3.taz.xml").read_text().replace('id="z8"', 'id="downtown"'))
    err = _one_line_exit_2(capsys, ["validate", str(grid3_variant(tmp_path, taz=taz)), "--out", str(tmp_path / "o")])
    assert "do not match" in err


def test_taz_edges_differing_from_the_zones_file_is_one_line_exit_2(tmp_path, capsys):
    text = (NETWORKS / "grid3.taz.xml").read_text()
    # move edge A0A1 from zone z0 to zone z1: same zone ids, different zones
    text = text.replace('edges="A0A1 ', 'edges="', 1)
    text = re.sub(r'(<taz id="z1" [^>]*edges=")', r"\1A0A1 ", text)
    taz = tmp_path / "moved.taz.xml"
    taz.write_text(text)
    err = _one_line_exit_2(capsys, ["validate", str(grid3_variant(tmp_path, taz=taz)), "--out", str(tmp_path / "o")])
    assert "zones file" in err and "taz[z0].edges" in err


def test_checkpoint_for_another_scenario_is_one_line_exit_2(tmp_path, capsys):
    checkpoint = pytest.importorskip("cdec_sumo.learn.checkpoint")
    from cdec_sumo.domains.taxi import TaxiDomain
    from cdec_sumo.learn.algorithms import make_learner

    other = load_scenario("builtin:tiny")  # zones of its own, not grid3's network zones
    path = tmp_path / "tiny.pt"
    checkpoint.save_checkpoint(path, make_learner("fafc", TaxiDomain(other)), other)
    err = _one_line_exit_2(capsys, ["validate", str(GRID3), "--policy", str(path), "--out", str(tmp_path / "o")])
    assert "tiny.pt" in err and "scenario." in err
    assert not (tmp_path / "o").exists()  # refused before SUMO started


def test_a_sumo_crash_keeps_the_finished_periods_and_exits_non_zero(tmp_path, capsys, monkeypatch):
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo
    real = libsumo.simulationStep
    steps = {"n": 0}

    def dies_in_period_2(*args):
        steps["n"] += 1
        if steps["n"] > 1500:  # periods 0 and 1 (1200 s) are done, period 2 is not
            raise RuntimeError("simulated SUMO crash")
        return real(*args)

    monkeypatch.setattr(libsumo, "simulationStep", dies_in_period_2)
    out = tmp_path / "crash"
    assert main(["validate", str(GRID3), "--policy", "greedy", "--out", str(out), "--episodes", "2"]) == EXIT_CRASHED
    monkeypatch.undo()
    assert "simulated SUMO crash" in capsys.readouterr().err
    kpis = pd.read_parquet(out / "kpis.parquet")
    assert list(kpis["period"]) == [0, 1]
    s = pd.read_parquet(out / "counts_s.parquet")
    assert sorted(s["period"].unique()) == [0, 1, 2]  # n_s at the start of the broken-off period
    assert (s.groupby("period")["count"].sum() == 60).all()
    assert pd.read_json(out / "summary.json", typ="series")["status"] == "crashed"
