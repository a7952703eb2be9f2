"""Tests for cdec_sumo.sumo.background: strict settings, seeded route files from SUMO's own tools.

Real randomTrips/duarouter on the grid3 network over ten minutes; the routes are then loaded in
a real libsumo run in a child process (libsumo holds one simulation per process, and other tests
of this process use it).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from cdec_sumo.errors import InputError
from cdec_sumo.sumo import background
from cdec_sumo.sumo.background import BackgroundSettings, make_background_routes

ROOT = Path(__file__).resolve().parents[1]
NET = ROOT / "networks" / "grid3.net.xml"
BEGIN_S, END_S, RATE = 300.0, 900.0, 600.0  # ten minutes at 600 veh/h: 100 cars


def _vehicles(path: Path) -> list[ET.Element]:
    return list(ET.parse(path).getroot().iter("vehicle"))


def _make(tmp: Path, run_seed: int = 1, begin_s=BEGIN_S, end_s=END_S, period_s=None, **table) -> Path:
    settings = BackgroundSettings.from_table({"vehicles_per_hour": RATE, **table}, "scenario.toml")
    return make_background_routes(settings, NET, tmp, begin_s=begin_s, end_s=end_s, seed=run_seed,
                                  period_s=period_s)


@pytest.fixture(scope="module")
def flat(tmp_path_factory) -> Path:
    return _make(tmp_path_factory.mktemp("flat"))


def test_defaults_when_the_table_is_present_but_empty():
    s = BackgroundSettings.from_table({"vehicles_per_hour": 10}, "s.toml")
    assert (s.enabled, s.profile, s.method, s.min_distance_m, s.fringe_factor, s.seed) == (
        True, None, "randomTrips", 500.0, 1.0, None)
    assert s.vehicles_per_hour == 10.0 and isinstance(s.vehicles_per_hour, float)


def test_route_file_has_background_cars_departing_in_the_window_in_order(flat):
    assert flat.name == "background.rou.xml" and flat.exists()
    root = ET.parse(flat).getroot()
    assert [(t.get("id"), t.get("vClass")) for t in root.iter("vType")] == [("background", "passenger")]
    vehs = _vehicles(flat)
    assert vehs and all(v.get("id").startswith("bg") and v.get("type") == "background" for v in vehs)
    departs = [float(v.get("depart")) for v in vehs]
    assert all(BEGIN_S <= d < END_S for d in departs)
    assert departs == sorted(departs)
    assert all(v.find("route") is not None and v.find("route").get("edges") for v in vehs)
    # no temporary files left behind
    assert sorted(p.name for p in flat.parent.iterdir()) == ["background.rou.xml"]


def test_count_matches_rate_times_duration(flat):
    # randomTrips inserts exactly ceil(duration / (3600 / rate)) trips per interval (only the
    # departure times are random); the 2 % slack is for trips duarouter might fail to route,
    # which on the fully connected grid3 does not happen.
    expected = math.ceil((END_S - BEGIN_S) * RATE / 3600)
    assert abs(len(_vehicles(flat)) - expected) <= 0.02 * expected


def test_same_seed_gives_a_byte_identical_file_and_another_seed_another(flat, tmp_path):
    assert _make(tmp_path / "again").read_bytes() == flat.read_bytes()
    assert _make(tmp_path / "other", run_seed=2).read_bytes() != flat.read_bytes()


def test_an_output_folder_given_relative_to_the_working_directory_gets_the_same_file(flat, tmp_path, monkeypatch):
    """`validate --out runs/x` passes a relative folder; SUMO's tools run inside a folder under
    it, where the relative path would not be found (they failed with "No such file" here)."""
    monkeypatch.chdir(tmp_path)
    _make(Path("runs") / "x")
    assert (tmp_path / "runs" / "x" / "background.rou.xml").read_bytes() == flat.read_bytes()


def test_settings_seed_overrides_the_runs_seed(flat, tmp_path):
    pinned = _make(tmp_path / "pinned", run_seed=99, seed=1)  # the fixture's run seed is 1
    assert pinned.read_bytes() == flat.read_bytes()


def test_a_cached_request_is_copied_without_running_the_tools(flat, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    settings = BackgroundSettings.from_table({"vehicles_per_hour": RATE}, "s.toml")

    def make(out: Path, seed: int) -> Path:
        return make_background_routes(settings, NET, out, begin_s=BEGIN_S, end_s=END_S, seed=seed, cache_dir=cache)

    assert make(tmp_path / "a", 1).read_bytes() == flat.read_bytes()
    assert len(list(cache.iterdir())) == 1

    def no_tools(*args, **kwargs):
        raise AssertionError("randomTrips ran for a cached request")

    monkeypatch.setattr(background, "_random_trips", no_tools)
    assert make(tmp_path / "b", 1).read_bytes() == flat.read_bytes()
    with pytest.raises(AssertionError, match="cached request"):
        make(tmp_path / "c", 2)  # another seed is another request


def test_a_doubled_period_of_the_profile_doubles_its_count(tmp_path):
    path = _make(tmp_path, period_s=300.0, profile=[1.0, 2.0])
    departs = [float(v.get("depart")) for v in _vehicles(path)]
    first = sum(d < BEGIN_S + 300 for d in departs)
    second = len(departs) - first
    assert first == math.ceil(300 * RATE / 3600)  # exact per period, as above
    assert second == 2 * first


def test_a_profile_period_past_the_end_is_cut_at_the_end(tmp_path):
    # three periods of 250 s cover 750 s of the 600 s run: the last one's late cars are dropped
    path = _make(tmp_path, begin_s=0.0, end_s=600.0, period_s=250.0, profile=[1.0, 1.0, 4.0])
    departs = [float(v.get("depart")) for v in _vehicles(path)]
    assert departs and max(departs) < 600.0
    late = sum(d >= 500.0 for d in departs)
    assert 0 < late < math.ceil(250 * 4 * RATE / 3600)


def test_an_all_zero_profile_gives_a_file_without_cars(tmp_path):
    path = _make(tmp_path, period_s=300.0, profile=[0.0])
    assert _vehicles(path) == [] and ET.parse(path).getroot().find("vType").get("id") == "background"


BAD = [
    ("vehicles_per_hour", 0), ("vehicles_per_hour", -5.0), ("vehicles_per_hour", float("nan")),
    ("vehicles_per_hour", float("inf")), ("vehicles_per_hour", "many"), ("vehicles_per_hour", True),
    ("profile", []), ("profile", "flat"), ("profile", [1.0, -1.0]), ("profile", [1.0, "a"]),
    ("profile", [float("nan")]), ("method", "od2trips"), ("method", "duarouter"), ("method", 1),
    ("min_distance_m", -1), ("min_distance_m", float("inf")), ("min_distance_m", "far"),
    ("fringe_factor", -0.5), ("fringe_factor", "max"), ("seed", 1.5), ("seed", -1), ("seed", True),
    ("enabled", "yes"), ("enabled", 1), ("colour", "red"),
]


@pytest.mark.parametrize("key,value", BAD, ids=[f"{k}={v!r}" for k, v in BAD])
def test_every_bad_field_is_an_input_error_naming_it(key, value):
    with pytest.raises(InputError) as err:
        BackgroundSettings.from_table({"vehicles_per_hour": 100, key: value}, "city.toml")
    assert err.value.field == f"sumo.background.{key}"
    msg = str(err.value)
    assert msg.startswith("city.toml: sumo.background.") and "\n" not in msg
    if key == "colour":
        assert "unknown key" in msg and "known:" in msg and "vehicles_per_hour" in msg


def test_a_background_that_is_not_a_table_is_an_input_error():
    with pytest.raises(InputError) as err:
        BackgroundSettings.from_table(1000, "city.toml")
    assert err.value.field == "sumo.background"


def test_a_failing_tool_is_an_input_error_naming_the_network(tmp_path):
    bad_net = tmp_path / "broken.net.xml"
    bad_net.write_text("<net><edge id='a'")  # not even XML
    settings = BackgroundSettings.from_table({"vehicles_per_hour": 100}, "s.toml")
    with pytest.raises(InputError) as err:
        make_background_routes(settings, bad_net, tmp_path / "out", begin_s=0, end_s=60, seed=0)
    assert err.value.source == str(bad_net) and err.value.field == "sumo.background"
    assert "\n" not in str(err.value) and err.value.reason.startswith("randomTrips failed: ")
    assert not (tmp_path / "out" / "background.rou.xml").exists()


def test_a_missing_network_is_an_input_error(tmp_path):
    settings = BackgroundSettings.from_table({"vehicles_per_hour": 100}, "s.toml")
    with pytest.raises(InputError, match="network file not found"):
        make_background_routes(settings, tmp_path / "nope.net.xml", tmp_path, begin_s=0, end_s=60, seed=0)


_LIBSUMO_RUN = """
import contextlib, io, json, sys
with contextlib.redirect_stdout(io.StringIO()):
    import libsumo
net, routes = sys.argv[1:3]
libsumo.start(["sumo", "-n", net, "-r", routes, "--end", "600", "--no-step-log", "--no-warnings",
               "--seed", "0"])
departed = teleports = 0
types = set()
while libsumo.simulation.getTime() < 600:
    libsumo.simulationStep()
    departed += libsumo.simulation.getDepartedNumber()
    teleports += libsumo.simulation.getStartingTeleportNumber()
    types.update(libsumo.vehicle.getTypeID(v) for v in libsumo.simulation.getDepartedIDList())
libsumo.close()
print(json.dumps({"departed": departed, "teleports": teleports, "types": sorted(types)}))
"""


def test_routes_load_and_drive_in_a_real_libsumo_run(tmp_path):
    path = _make(tmp_path, begin_s=0.0, end_s=600.0)
    proc = subprocess.run([sys.executable, "-c", _LIBSUMO_RUN, str(NET), str(path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    assert seen["departed"] > 0 and seen["teleports"] == 0
    assert seen["types"] == ["background"]
