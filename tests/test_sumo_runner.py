"""Tests for cdec_sumo.sumo.runner: SUMO started in one place, seeded, prefixed, closed; trouble detected.

Real libsumo (and once traci) on the grid3 network; the passenger/taxi route file comes from
cdec_sumo.sumo.demand so the runner is tested with what the bridge really feeds it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cdec_sumo.errors import InputError
from cdec_sumo.scenario import load_scenario
from cdec_sumo.sumo.demand import load_zone_map, make_passengers, place_taxis, write_routes
from cdec_sumo.sumo.runner import SumoRunner, SumoSettings, SumoTrouble

ROOT = Path(__file__).resolve().parents[1]
GRID3 = ROOT / "scenarios" / "grid3"


@pytest.fixture(scope="module")
def routes(tmp_path_factory):
    scen = load_scenario(GRID3)
    zmap = load_zone_map(scen)
    rng = np.random.default_rng(1)
    d = np.zeros((2, zmap.n_zones, zmap.n_zones), np.int64)
    d[0, 0, 8] = d[0, 4, 4] = d[1, 8, 0] = 2
    taxis = place_taxis(zmap, np.full(zmap.n_zones, 2), rng)
    pax = make_passengers(zmap, d, 300.0, rng)
    path = write_routes(tmp_path_factory.mktemp("routes") / "routes.xml", taxis, pax)
    return dict(zmap=zmap, taxis=taxis, pax=pax, path=path)


def test_command_is_microscopic_seeded_prefixed_and_bridged(routes, tmp_path):
    run = SumoRunner(routes["zmap"].net_path, [routes["path"]], tmp_path, "run7", seed=7)
    cmd = run.command()
    assert "--mesosim" not in cmd
    assert cmd[cmd.index("--seed") + 1] == "7"
    assert cmd[cmd.index("--device.taxi.dispatch-algorithm") + 1] == "traci"
    assert cmd[cmd.index("--tripinfo-output") + 1] == str(tmp_path / "run7.tripinfo.xml")
    native = SumoRunner(routes["zmap"].net_path, [routes["path"]], tmp_path, "n", seed=7, native=True,
                        settings=SumoSettings(native_dispatch="greedyClosest", native_idle="randomCircling"))
    ncmd = native.command()
    assert ncmd[ncmd.index("--device.taxi.dispatch-algorithm") + 1] == "greedyClosest"
    assert ncmd[ncmd.index("--device.taxi.idle-algorithm") + 1] == "randomCircling"


def test_libsumo_run_starts_steps_and_closes_cleanly(routes, tmp_path):
    with SumoRunner(routes["zmap"].net_path, [routes["path"]], tmp_path, "r", seed=3) as run:
        assert run.status == "running"
        for _ in range(20):
            run.step()
        assert run.time_s == pytest.approx(20.0)
        assert run.api.vehicle.getIDCount() == len(routes["taxis"])
        with pytest.raises(RuntimeError, match="one per process"):
            SumoRunner(routes["zmap"].net_path, [routes["path"]], tmp_path, "second", seed=3).__enter__()
    assert run.status == "ok" and run.api is None
    assert (tmp_path / "r.tripinfo.xml").read_text().rstrip().endswith("</tripinfos>")
    # a fresh simulation may start in the same process once the first is closed
    with SumoRunner(routes["zmap"].net_path, [routes["path"]], tmp_path, "again", seed=3) as run2:
        run2.step()
    assert run2.status == "ok"


def test_traci_run_is_selectable(routes, tmp_path):
    with SumoRunner(routes["zmap"].net_path, [routes["path"]], tmp_path, "t", seed=3, use_traci=True) as run:
        for _ in range(5):
            run.step()
        assert sorted(run.api.vehicle.getTaxiFleet(0)) == sorted(routes["taxis"]["taxi"])
    assert run.status == "ok"


def test_crash_inside_a_step_becomes_sumo_trouble(routes, tmp_path, monkeypatch):
    def broken():
        raise RuntimeError("simulated segfault")

    with pytest.raises(SumoTrouble) as info:
        with SumoRunner(routes["zmap"].net_path, [routes["path"]], tmp_path, "c", seed=3) as run:
            run.step()
            monkeypatch.setattr(run.api, "simulationStep", broken)  # a dying SUMO, seen from Python
            run.step()
    monkeypatch.undo()
    assert info.value.kind == "crashed" and "simulated segfault" in str(info.value)
    assert run.status == "crashed" and run.api is None


def test_gridlock_when_busy_taxis_stop_moving(routes, tmp_path):
    settings = SumoSettings(gridlock_s=30.0)
    with pytest.raises(SumoTrouble, match="gridlock"):
        with SumoRunner(routes["zmap"].net_path, [routes["path"]], tmp_path, "g", seed=3, settings=settings) as run:
            ids = list(routes["taxis"]["taxi"])
            for _ in range(5):
                run.step()
            for v in ids:
                run.api.vehicle.setSpeed(v, 0.0)  # everyone stands still...
            for _ in range(80):
                run.step()
                run.check_progress(ids, busy=True)  # ...while some have work
    assert run.status == "gridlock"


def test_idle_taxis_standing_still_are_no_gridlock(routes, tmp_path):
    settings = SumoSettings(gridlock_s=30.0)
    with SumoRunner(routes["zmap"].net_path, [routes["path"]], tmp_path, "i", seed=3, settings=settings) as run:
        ids = list(routes["taxis"]["taxi"])
        for _ in range(100):
            run.step()
            run.check_progress(ids, busy=False)
    assert run.status == "ok"


def test_unstartable_input_is_an_input_error(tmp_path):
    bad = tmp_path / "bad.rou.xml"
    bad.write_text('<routes><vehicle id="v" depart="0"><route edges="no_such_edge"/></vehicle></routes>')
    net = ROOT / "networks" / "grid3.net.xml"
    with pytest.raises(InputError, match="SUMO did not start"):
        with SumoRunner(net, [bad], tmp_path, "x", seed=0):
            pass


@pytest.mark.parametrize("table, field", [
    ({"patience_s": -5}, "sumo.patience_s"),
    ({"native_dispatch": "teleport"}, "sumo.native_dispatch"),
    ({"dispatch_scope": "city"}, "sumo.dispatch_scope"),
    ({"no_such_setting": 1}, "sumo.no_such_setting"),
    ({"seed": 1.5}, "sumo.seed"),
])
def test_bad_sumo_settings_name_the_field(table, field):
    scen = load_scenario(GRID3)
    scen.sumo = table
    with pytest.raises(InputError, match=field.replace(".", r"\.")):
        SumoSettings.from_scenario(scen)
