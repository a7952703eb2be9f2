"""RL4AMOD's real-city files imported as scenarios: totals against the source files, the
committed folders against a fresh import, the zone-pair tables, and bad input."""

import gzip
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from cdec_sumo.cli import main
from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.scenario import busy_periods, load_scenario
from conftest import EXPLICIT, ROOT

SOURCE = ROOT / "scenarios/_sources/rl4amod"
sys.path.insert(0, str(ROOT / "scenarios"))
from build import CITIES  # noqa: E402

PARAMS = json.loads(gzip.decompress((SOURCE / "calibrated_parameters.json.gz").read_bytes()))


def _source(city):
    return json.loads(gzip.decompress((SOURCE / f"scenario_{city}.json.gz").read_bytes()))


@pytest.mark.parametrize("city", CITIES)
def test_totals_match_the_source_files(city):
    """Trips in the window, fleet and periods, computed here from the JSON the peer reads."""
    doc, par = _source(city), PARAMS[city]
    step = par.get("test_tstep", 3)
    start = par["json_hr"] * 60
    trips = sum(r["demand"] for r in doc["demand"] if start <= r["time_stamp"] < start + 20 * step)
    regions = doc["nlat"] * doc["nlon"]
    mid_hour = par["json_hr"] + round(step / 2 * 20 / 60)
    acc = next(a["acc"] for a in doc["totalAcc"] if a["hour"] == mid_hour)
    scen = load_scenario(ROOT / "scenarios" / city)
    assert scen.horizon == 10 and scen.period_s == 2 * 60 * step and scen.start_hour == par["json_hr"]
    assert scen.n_zones == regions and scen.fleet_size == acc // regions * regions
    assert np.isclose(scen.demand_mean.sum(), trips * par["demand_ratio"], rtol=1e-6)
    # Each minute's trips land in the period of that minute, from the right origin.
    first = [r for r in doc["demand"] if start <= r["time_stamp"] < start + 2 * step]  # two steps a period
    by_origin = np.zeros(regions)
    for r in first:
        by_origin[r["origin"]] += r["demand"] * par["demand_ratio"]
    assert np.allclose(scen.demand_mean[0].sum(1), by_origin, atol=1e-5)
    # Adjacency is the peer's graph, made symmetric.
    edges = {(e["i"], e["j"]) for e in doc["topology_graph"] if e["i"] != e["j"]}
    assert {(i, j) for i, nb in enumerate(scen.neighbors) for j in nb} == edges | {(j, i) for i, j in edges}


def test_committed_scenarios_are_what_the_importer_writes(tmp_path):
    subprocess.run([sys.executable, str(ROOT / "scenarios/build.py"), "--out", str(tmp_path)], check=True,
                   capture_output=True)
    for city in CITIES:
        for name in ("scenario.toml", "zones.json", "demand.csv", "pairs.csv"):
            assert (tmp_path / city / name).read_bytes() == (ROOT / "scenarios" / city / name).read_bytes(), (city, name)


def test_fares_are_prices_net_of_operating_cost_and_trips_keep_taxis_busy():
    city = "nyc_brooklyn"
    doc, par = _source(city), PARAMS[city]
    scen = load_scenario(ROOT / "scenarios" / city)
    start, step = par["json_hr"] * 60, par["test_tstep"]
    window = [r for r in doc["demand"] if start <= r["time_stamp"] < start + 20 * step]
    o, d = max({(r["origin"], r["destination"]) for r in window if r["origin"] != r["destination"]},
               key=lambda od: sum(r["demand"] for r in window if (r["origin"], r["destination"]) == od))
    rows = [r for r in window if (r["origin"], r["destination"]) == (o, d)]
    w = np.array([r["demand"] for r in rows])
    price = (w * [r["price"] for r in rows]).sum() / w.sum()
    minutes = (w * [r["travel_time"] for r in rows]).sum() / w.sum()
    assert np.isclose(scen.fare[o, d], price - par["beta"] * minutes, atol=1e-3)
    assert busy_periods(scen)[o, d] == min(int(np.ceil(minutes * 60 / scen.period_s - 1e-9)) - 1, scen.max_busy_periods)
    assert scen.max_busy_periods >= 2  # Brooklyn's trips last 19 min at the median: 8-min periods
    reb = next(r["reb_time"] for r in doc["rebTime"] if r["time_stamp"] == par["json_hr"] and r["origin"] == 3
               and r["destination"] == 4)
    assert np.isclose(scen.move_cost[3, 4], par["beta"] * reb, rtol=1e-4)


def test_policies_run_on_an_imported_city(tmp_path):
    assert main(["simulate", str(ROOT / "scenarios/porto"), "--policy", "min-cost-flow", "--episodes", "2",
                 "--out", str(tmp_path / "o")]) == 0
    kpis = pd.read_parquet(tmp_path / "o" / "kpis.parquet") if (tmp_path / "o" / "kpis.parquet").exists() else None
    domain = TaxiDomain(load_scenario(ROOT / "scenarios/porto"))
    assert domain.max_busy > 0 and kpis is not None and (kpis["served"] > 0).all()


PAIRS = EXPLICIT + '[fares]\nfile = "pairs.csv"\n[busy]\nfile = "pairs.csv"\nmax_periods = 3\n[costs]\nmove_per_min = 0.5\n'


def test_zone_pair_table_sets_fares_trip_times_and_per_minute_costs(write_scenario):
    path = write_scenario(PAIRS)
    (path.parent / "demand.csv").write_text("period,origin,destination,count\n0,a,c,4\n")
    (path.parent / "pairs.csv").write_text("origin,destination,fare,time_s\na,c,12.5,2500\n")
    scen = load_scenario(path)
    assert scen.fare[0, 2] == 12.5 and np.isclose(scen.fare[2, 0], 3.0 + 1.5 * scen.dist_km[2, 0])
    assert busy_periods(scen)[0, 2] == 1  # 2500 s in 1800-s periods: one more period busy
    assert np.isclose(scen.move_cost[0, 1], 0.3 * scen.dist_km[0, 1] + 0.5 * scen.time_s[0, 1] / 60)


BAD_PAIRS = {
    "unknown zone": ("origin,destination,fare,time_s\na,q,1,60\n", "destination: unknown zone 'q'"),
    "negative": ("origin,destination,fare,time_s\na,c,-1,60\n", "fare: must be in [0, 1e+09] in row 2"),
    "twice": ("origin,destination,fare,time_s\na,c,1,60\na,c,2,60\n", "given twice (row 3)"),
    "column": ("origin,destination,fares,time_s\na,c,1,60\n", "fares: unknown column; did you mean 'fare'?"),
}


@pytest.mark.parametrize("case", list(BAD_PAIRS))
def test_broken_zone_pair_table_is_one_line_naming_the_file(case, write_scenario, capsys, tmp_path):
    content, expected = BAD_PAIRS[case]
    path = write_scenario(PAIRS)
    (tmp_path / "demand.csv").write_text("period,origin,destination,count\n0,a,c,4\n")
    (tmp_path / "pairs.csv").write_text(content)
    assert main(["simulate", str(path), "--episodes", "1", "--out", str(tmp_path / "o")]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert str(tmp_path / "pairs.csv") in line and expected in line


def test_importer_refuses_broken_source_in_one_line(tmp_path):
    doc = _source("porto")
    del doc["rebTime"]
    (tmp_path / "scenario_porto.json").write_text(json.dumps(doc))
    (tmp_path / "calibrated_parameters.json").write_text(json.dumps(PARAMS))
    proc = subprocess.run([sys.executable, str(ROOT / "scenarios/build.py"), "--source", str(tmp_path),
                           "--cities", "porto", "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "scenario_porto.json: rebTime: missing or empty" in proc.stderr.strip()
