"""Scenario loading, and one-line errors (exit 2, no traceback) for broken scenario files."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cdec_sumo.cli import main
from cdec_sumo.scenario import load_scenario
from conftest import EXPLICIT, ROOT, scenario_toml



def test_builtin_tiny_is_the_shipped_tiny():
    assert (ROOT / "cdec_sumo/data/tiny.toml").read_text() == (ROOT / "scenarios/tiny/scenario.toml").read_text()


def test_shipped_scenarios_load_with_the_documented_sizes():
    tiny, big = load_scenario(ROOT / "scenarios/tiny"), load_scenario(ROOT / "scenarios/thesis81")
    assert (tiny.n_zones, tiny.fleet_size, tiny.horizon) == (9, 50, 12)
    assert (big.n_zones, big.fleet_size, big.horizon) == (81, 8000, 48)
    assert max(len(n) for n in big.neighbors) == 8  # 9x9 grid with diagonals
    # The daily profile has a morning peak above the night level.
    total = big.demand_mean.sum((1, 2))
    assert total[16] > 2 * total[6]
    # The SUMO benchmark: 16 zones of its network, 300 taxis, an event doubling periods 3 and 4.
    event = load_scenario(ROOT / "scenarios/grid4-event")
    assert (event.n_zones, event.fleet_size, event.horizon) == (16, 300, 6)
    per_period = event.demand_mean.sum((1, 2))
    assert np.allclose(per_period[[3, 4]] - 150.0, per_period[[2, 5]], rtol=0.05)
    assert np.isclose(event.demand_mean[3, event.zone_ids.index("z3")].sum()
                      - event.demand_mean[2, event.zone_ids.index("z3")].sum(), 150.0, rtol=0.05)


def test_explicit_zones_and_demand_table(write_scenario):
    path = write_scenario(EXPLICIT)
    (path.parent / "demand.csv").write_text("period,origin,destination,count\n0,a,c,4\n1,c,a,2.5\n")
    scen = load_scenario(path)
    assert scen.neighbors == [[1], [0, 2], [1]]
    assert scen.demand_mean[0, 0, 2] == 4 and scen.demand_mean[1, 2, 0] == 2.5
    assert scen.demand_mean.sum() == 6.5


def test_overrides_change_maxvar_and_keep_the_rest():
    scen = load_scenario(ROOT / "scenarios/tiny", max_var=10.0)
    assert scen.max_var == 10.0 and scen.sigma.max() > 1.0 and scen.fleet_size == 50


def _run(capsys, *argv):
    code = main(["simulate", *map(str, argv), "--episodes", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    return code, err[-1] if err else ""


_EVENT = "\n[[demand.events]]\n{}\n"
BROKEN = {
    "missing field": (scenario_toml().replace("fleet_size = 50\n", ""), "fleet_size: missing field"),
    "negative fleet": (scenario_toml(fleet=-3), "fleet_size: must be an integer in [1, 2147483647] (got -3)"),
    "unknown adjacency": (EXPLICIT.replace('b = ["c"]', 'b = ["x"]'), "zones.adjacency.b: unknown zone 'x'"),
    "not toml": ("fleet_size = = 3", "not valid TOML"),
    "wrong type": (scenario_toml().replace("horizon = 6", 'horizon = "six"'), "horizon: must be an integer, got str 'six'"),
    "event zone": (scenario_toml() + _EVENT.format('zone = "z99"\nperiods = [1]\ntrips = 5'),
                   "demand.events[0].zone: unknown zone 'z99'"),
    "event period": (scenario_toml() + _EVENT.format('zone = "z1"\nperiods = [6]\ntrips = 5'),
                     "demand.events[0].periods: must be a non-empty list of periods in [0, 6)"),
    "event no periods": (scenario_toml() + _EVENT.format('zone = "z1"\nperiods = []\ntrips = 5'),
                         "demand.events[0].periods: must be a non-empty list"),
    "event negative": (scenario_toml() + _EVENT.format('zone = "z1"\nperiods = [1]\ntrips = -5'),
                       "demand.events[0].trips: must be in [0, 1e+09] (got -5.0)"),
    "event no trips": (scenario_toml() + _EVENT.format('zone = "z1"\nperiods = [1]'),
                       "demand.events[0].trips: missing field"),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_broken_scenario_gives_one_line_naming_file_and_field(case, write_scenario, capsys, tmp_path):
    text, expected = BROKEN[case]
    path = write_scenario(text)
    (tmp_path / "demand.csv").write_text("period,origin,destination,count\n0,a,b,1\n")
    code, line = _run(capsys, path, "--out", tmp_path / "out")
    assert code == 2
    assert str(path) in line and expected in line


DEMANDS = {
    "unknown zone": ("period,origin,destination,count\n0,a,zz,1\n", "destination: unknown zone 'zz'"),
    "negative count": ("period,origin,destination,count\n0,a,b,-1\n", "count: must be in [0, 1e+09] in row 2"),
    "bad period": ("period,origin,destination,count\n5,a,b,1\n", "period: must be integers in [0, 2)"),
    "missing column": ("period,origin,count\n0,a,1\n", "destination: missing column"),
    "unreadable": (b"\x00\xff\xfe garbage \x00", "unreadable demand table"),
}


@pytest.mark.parametrize("case", list(DEMANDS))
def test_broken_demand_table_gives_one_line_naming_the_file(case, write_scenario, capsys, tmp_path):
    content, expected = DEMANDS[case]
    path = write_scenario(EXPLICIT)
    demand = tmp_path / "demand.csv"
    demand.write_bytes(content if isinstance(content, bytes) else content.encode())
    code, line = _run(capsys, path, "--out", tmp_path / "out")
    assert code == 2
    assert str(demand) in line and expected in line


def test_missing_demand_file(write_scenario, capsys, tmp_path):
    path = write_scenario(EXPLICIT)
    code, line = _run(capsys, path, "--out", tmp_path / "out")
    assert code == 2 and "demand.csv: demand file not found" in line


def test_cli_error_is_one_line_without_traceback(write_scenario, tmp_path):
    path = write_scenario(scenario_toml(fleet=-1))
    proc = subprocess.run([sys.executable, "-m", "cdec_sumo.cli", "simulate", str(path), "--out", str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    assert "fleet_size" in proc.stderr


def test_demand_file_in_parquet(write_scenario):
    import pandas as pd

    path = write_scenario(EXPLICIT.replace("demand.csv", "demand.parquet"))
    pd.DataFrame({"period": [0], "origin": ["b"], "destination": ["a"], "count": [3.0]}).to_parquet(
        path.parent / "demand.parquet")
    assert np.isclose(load_scenario(path).demand_mean.sum(), 3.0)


def test_demand_events_add_a_crowd_leaving_one_zone(write_scenario):
    base = load_scenario(write_scenario(scenario_toml(max_var=0.0)))
    scen = load_scenario(write_scenario(scenario_toml(max_var=0.0, extra="""
        [[demand.events]]
        zone = "z4"
        periods = [2, 3]
        trips = 40
    """), "event.toml"))
    extra = scen.demand_mean - base.demand_mean
    assert np.allclose(extra[[2, 3]].sum((1, 2)), 40.0)  # 40 more trips in each event period
    assert np.allclose(extra[[0, 1, 4, 5]], 0.0)  # nothing elsewhere in time
    assert np.allclose(extra[2].sum(1)[[0, 1, 2, 3, 5, 6, 7, 8]], 0.0)  # all leave z4
    assert extra[2, 4, 4] == 0.0 and (extra[2, 4, [1, 3, 5, 7]] > extra[2, 4, [0, 2, 6, 8]]).all()  # nearer first


def test_the_readme_scenario_example_loads(tmp_path):
    """The annotated scenario of README's "Scenario format" is a valid scenario."""
    text = (ROOT / "README.md").read_text().split("## Scenario format", 1)[1]
    block = text.split("```toml", 1)[1].split("```", 1)[0]
    (tmp_path / "s.toml").write_text(block)
    scen = load_scenario(tmp_path / "s.toml")
    assert (scen.n_zones, scen.fleet_size, scen.horizon) == (9, 50, 12)
    base = load_scenario(ROOT / "scenarios/tiny")
    extra = (scen.demand_mean - base.demand_mean).sum((1, 2))
    assert np.allclose(extra[[4, 5]], 40.0) and np.allclose(np.delete(extra, [4, 5]), 0.0, atol=1e-9)


def test_a_sumo_prefixed_network_path_resolves_inside_the_installed_sumo(monkeypatch):
    # importing libsumo points SUMO_HOME at a data folder without SUMO's tools: not used
    monkeypatch.setenv("SUMO_HOME", "/nonexistent")
    scen = load_scenario(ROOT / "scenarios" / "drt")
    net = Path(scen.network["net"])
    assert net.is_file() and net.parts[-4:] == ("tools", "game", "DRT", "osm.net.xml")
