"""Rerun recordings (cdec_sumo.viz.record): read back with Rerun's own reader, they hold the runs' counts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import rerun as rr

from cdec_sumo.cli import main
from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.scenario import load_scenario
from cdec_sumo.viz.layout import KPIS, SERIES, STATE_NAMES
from cdec_sumo.viz.readback import entity_paths, read_component

ROOT = Path(__file__).resolve().parents[1]

MODEL_ENTITIES = ["/map/borders", "/map/zone_labels", "/model/zones/fill", "/model/flows"] + \
    [f"/model/zones/{s}" for s in SERIES] + [f"/model/kpis/{k}" for k in KPIS]


def free_per_zone(counts_s: pd.DataFrame, domain: TaxiDomain, episodes: int, horizon: int) -> np.ndarray:
    """Free taxis per zone [episodes, horizon, Z] from a ``counts_s.parquet`` table."""
    zone = {label: k for k, label in enumerate(domain.state_labels[: domain.n_zones])}
    out = np.zeros((episodes, horizon, domain.n_zones))
    rows = counts_s[counts_s["zone"].isin(zone) & (counts_s["period"] < horizon)]
    np.add.at(out, (rows["episode"].to_numpy(), rows["period"].to_numpy(), rows["zone"].map(zone).to_numpy()),
              rows["count"].to_numpy())
    return out


def recorded(path, entity: str, component: str = "Scalars:scalars", timeline: str = "period") -> pd.DataFrame:
    df = read_component(path, entity, component, timeline)
    assert df[timeline].is_monotonic_increasing
    return df


@pytest.fixture(scope="module")
def simulate_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    rrd = out / "run.rrd"
    assert main(["simulate", "--episodes", "2", "--batch", "1", "--seed", "4", "--out", str(out / "run"),
                 "--rerun", str(rrd)]) == 0
    return out / "run", rrd


def test_simulate_recording_has_the_map_series_flows_and_a_blueprint(simulate_run):
    _, rrd = simulate_run
    assert set(MODEL_ENTITIES) <= entity_paths(rrd)
    reader = rr.chunk.RrdReader(rrd)
    assert len(reader.blueprints()) == 1
    timelines = {t for c in reader.stream().to_chunks() for t in c.timeline_names}
    assert timelines == {"period", "sim_time_s"}  # no wall-clock log_time / log_tick


def test_simulate_recording_free_taxis_equal_counts_on_disk(simulate_run, capsys):
    out, rrd = simulate_run
    scen = load_scenario("builtin:tiny")
    dom = TaxiDomain(scen)
    H = scen.horizon
    df = recorded(rrd, "model/zones/free")
    assert df["period"].tolist() == list(range(2 * H))  # episode e, period t at e * H + t
    logged = np.stack(df["value"].to_numpy()).reshape(2, H, dom.n_zones)
    want = free_per_zone(pd.read_parquet(out / "counts_s.parquet"), dom, 2, H)
    np.testing.assert_array_equal(logged, want)


def test_simulate_recording_kpis_and_flows_equal_outputs_on_disk(simulate_run):
    out, rrd = simulate_run
    kpis = pd.read_parquet(out / "kpis.parquet").sort_values(["episode", "period"])
    for name in ("revenue", "served", "unserved", "qos_penalty"):
        logged = np.concatenate(recorded(rrd, f"model/kpis/{name}")["value"].to_numpy())
        np.testing.assert_allclose(logged, kpis[name].to_numpy())
    demand = np.stack(recorded(rrd, "model/zones/demand")["value"].to_numpy())
    np.testing.assert_allclose(demand.sum(1), kpis["requests"].to_numpy())
    # Arrow labels are the movers of each (zone, slot): their sum is every taxi that changed zone.
    sas = pd.read_parquet(out / "counts_sas.parquet")
    moved = sas[sas["action"] != sas["zone"]].groupby(["episode", "period"])["count"].sum()
    labels = recorded(rrd, "model/flows", "Arrows3D:labels")
    per_period = np.array([sum(int(x) for x in v) for v in labels["value"]])
    want = moved.reindex(pd.MultiIndex.from_product([range(2), range(len(per_period) // 2)]), fill_value=0)
    np.testing.assert_array_equal(per_period, want.to_numpy())


def _content(path) -> dict:
    """Every logged value by (entity, component, static), in time then logging order, without row ids."""
    out: dict = {}
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        rb = chunk.to_record_batch()
        names = [n for n in rb.schema.names if n != "rerun.controls.RowId"]
        index = [n for n in names if n in chunk.timeline_names]
        rows = rb.to_pylist()
        for name in names:
            if name in index:
                continue
            key = (chunk.entity_path, name, chunk.is_static)
            out.setdefault(key, []).extend(
                (tuple(str(r[i]) for i in index), r["rerun.controls.RowId"], r[name]) for r in rows)
    return {k: [(i, v) for i, _, v in sorted(rows, key=lambda r: (r[0], r[1]))] for k, rows in out.items()}


def test_same_seed_records_the_same_data(tmp_path):
    paths = []
    for name in ("a", "b"):
        rrd = tmp_path / f"{name}.rrd"
        assert main(["simulate", "--episodes", "2", "--seed", "11", "--out", str(tmp_path / name),
                     "--rerun", str(rrd)]) == 0
        paths.append(rrd)
    a, b = (_content(p) for p in paths)
    assert a.keys() == b.keys()
    for key in a:
        assert a[key] == b[key], key


@pytest.mark.parametrize("name", [None, "folder.rrd"])
def test_recording_to_an_unwritable_path_is_one_line_input_error(tmp_path, capsys, name):
    target = tmp_path if name is None else tmp_path / name
    target.mkdir(exist_ok=True)
    assert main(["simulate", "--episodes", "1", "--out", str(tmp_path / "o"), "--rerun", str(target)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--rerun" in err and str(target) in err
    assert not (tmp_path / "o").exists()  # refused before the run


# --------------------------------------------------------------------------- SUMO side

GRID3 = ROOT / "scenarios" / "grid3"


@pytest.fixture(scope="module")
def validate_run(tmp_path_factory):
    """`cdec-sumo validate --rerun` on grid3: a real SUMO run and the model's prediction in one file."""
    pytest.importorskip("libsumo")
    out = tmp_path_factory.mktemp("val")
    rrd = out / "val.rrd"
    assert main(["validate", str(GRID3), "--episodes", "3", "--out", str(out / "run"), "--rerun", str(rrd)]) == 0
    return load_scenario(GRID3), out / "run", rrd


def test_validate_recording_has_both_sides(validate_run):
    *_, rrd = validate_run
    paths = entity_paths(rrd)
    assert set(MODEL_ENTITIES) <= paths
    assert {"/map/roads", "/sumo/vehicles", "/sumo/zones/fill", "/sumo/flows"} <= paths
    assert {f"/sumo/zones/{s}" for s in SERIES} | {f"/sumo/kpis/{k}" for k in KPIS} <= paths


def test_validate_recording_sumo_free_taxis_equal_counts_on_disk(validate_run):
    scen, out, rrd = validate_run
    H = scen.horizon
    df = recorded(rrd, "sumo/zones/free")
    assert df["period"].tolist() == list(range(H))
    logged = np.stack(df["value"].to_numpy())
    want = free_per_zone(pd.read_parquet(out / "counts_s.parquet"), TaxiDomain(scen), 1, H)[0]
    np.testing.assert_array_equal(logged, want)


def test_validate_recording_kpis_per_period_match_the_run(validate_run):
    scen, out, rrd = validate_run
    kpis = pd.read_parquet(out / "kpis.parquet")
    logged = np.concatenate(recorded(rrd, "sumo/kpis/qos_penalty")["value"].to_numpy())
    np.testing.assert_allclose(logged, kpis["qos_penalty"].to_numpy())
    requests = np.stack(recorded(rrd, "sumo/zones/demand")["value"].to_numpy()).sum(1)
    np.testing.assert_allclose(requests, kpis["requests"].to_numpy())


def test_validate_recording_model_side_is_the_prediction(validate_run):
    from cdec_sumo.registry import make_policy
    from cdec_sumo.sumo.validate import model_rollout, prepare

    scen, _, rrd = validate_run
    setup = prepare(scen, scen.seed)
    rollout = model_rollout(setup, make_policy("greedy", scen, setup.domain), 3)  # as validate ran it
    logged = np.stack(recorded(rrd, "model/zones/free")["value"].to_numpy())
    np.testing.assert_allclose(logged, rollout.counts.n_s[:, : scen.horizon, : scen.n_zones].mean(0))


def test_validate_recording_vehicles_every_step_and_at_each_period_start(validate_run):
    scen, _, rrd = validate_run
    H, N = scen.horizon, scen.fleet_size
    at_start = recorded(rrd, "sumo/vehicles", "Points3D:class_ids", "period")
    assert at_start["period"].tolist() == list(range(H))
    steps = recorded(rrd, "sumo/vehicles", "Points3D:class_ids", "sim_time_s")
    # every 10 simulated seconds through the horizon and the drain
    assert len(steps) >= H * scen.period_s / 10
    codes = np.concatenate(steps["value"].to_numpy())
    assert set(codes) <= set(range(len(STATE_NAMES))) and len(set(codes)) >= 2
    assert max(len(v) for v in steps["value"]) == N
    context = read_component(rrd, "sumo/vehicles", "AnnotationContext:context", None)["value"][0][0]
    assert [c["class_description"]["info"]["label"] for c in context] == list(STATE_NAMES)


def test_state_names_match_the_bridge():
    from cdec_sumo.sumo import fleet

    assert tuple(fleet.STATE_NAMES) == STATE_NAMES


def test_evaluate_recording_holds_the_evaluated_episodes(tmp_path, capsys):
    """``evaluate --rerun`` logs the same episodes a ``simulate`` with that seed samples."""
    rrd = tmp_path / "eval.rrd"
    assert main(["evaluate", "--policy", "greedy", "--episodes", "2", "--batch", "2", "--seed", "6",
                 "--no-progress", "--rerun", str(rrd)]) == 0
    assert set(MODEL_ENTITIES) <= entity_paths(rrd)
    assert main(["simulate", "--policy", "greedy", "--episodes", "2", "--batch", "2", "--seed", "6",
                 "--out", str(tmp_path / "sim")]) == 0
    scen = load_scenario("builtin:tiny")
    dom = TaxiDomain(scen)
    logged = np.stack(recorded(rrd, "model/zones/free")["value"].to_numpy()).reshape(2, scen.horizon, -1)
    want = free_per_zone(pd.read_parquet(tmp_path / "sim" / "counts_s.parquet"), dom, 2, scen.horizon)
    np.testing.assert_array_equal(logged, want)


# --------------------------------------------------------------------------- the writer process

WORKER_CHECK = """
import sys
from cdec_sumo.cli import main
rc = main(sys.argv[1:])
assert "rerun" not in sys.modules, "the recording process imported rerun"
sys.exit(rc)
"""


def _cli(args, tmp_path, worker: bool):
    """``cdec-sumo ARGS`` in a fresh process (where rerun is not imported yet), with or without the writer process."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, CDEC_SUMO_RERUN_WORKER="1" if worker else "0")
    done = subprocess.run([sys.executable, "-c", WORKER_CHECK if worker else "from cdec_sumo.cli import main; "
                           "import sys; sys.exit(main(sys.argv[1:]))", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="no fork: recordings are written in-process")
def test_writer_process_and_in_process_writer_record_the_same_data(tmp_path):
    paths = []
    for worker in (True, False):
        rrd = tmp_path / f"{worker}.rrd"
        _cli(["simulate", "--episodes", "2", "--seed", "11", "--out", str(tmp_path / f"o{worker}"),
              "--rerun", str(rrd)], tmp_path, worker)
        paths.append(rrd)
    a, b = (_content(p) for p in paths)
    assert a.keys() == b.keys() and set(MODEL_ENTITIES) <= {k[0] for k in a}
    for key in a:
        assert a[key] == b[key], key
    assert len(rr.chunk.RrdReader(paths[0]).blueprints()) == 1


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="no fork: recordings are written in-process")
def test_validate_recording_from_the_writer_process_equals_the_in_process_one(validate_run, tmp_path):
    """The SUMO side too: vehicles, periods and the prediction, as the in-process writer of ``validate_run`` has them."""
    *_, local = validate_run
    rrd = tmp_path / "val.rrd"
    _cli(["validate", str(GRID3), "--episodes", "3", "--out", str(tmp_path / "run"), "--rerun", str(rrd)],
         tmp_path, worker=True)
    a, b = _content(local), _content(rrd)
    assert a.keys() == b.keys()
    for key in a:
        assert a[key] == b[key], key


FAILING_WRITER = """
import sys
from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.scenario import load_scenario
from cdec_sumo.viz.record import FleetRecording
scen = load_scenario("builtin:tiny")
rec = FleetRecording(sys.argv[1], scen, TaxiDomain(scen), "test")
assert rec.in_worker
rec.send("no_such_command", 1)
try:
    rec.close()
except RuntimeError as err:
    assert "no_such_command" in str(err) and sys.argv[1] in str(err), err
    print("raised")
"""


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="no fork: recordings are written in-process")
def test_a_failure_in_the_writer_process_is_raised_by_close(tmp_path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", FAILING_WRITER, str(tmp_path / "bad.rrd")], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "raised", done.stdout + done.stderr


def test_fleet_positions_mark_taxis_off_the_network_nan():
    """``Fleet.positions``: one call per taxi; SUMO's invalid value (teleporting) and a taxi that left are NaN."""
    from types import SimpleNamespace

    from cdec_sumo.sumo.fleet import INVALID_DOUBLE, Fleet

    where = {"a": (1.0, 2.0), "b": (INVALID_DOUBLE, INVALID_DOUBLE), "c": (5.0, 6.0)}

    def get(v):
        if v not in where:
            raise KeyError(v)  # libsumo / traci raise for an unknown vehicle
        return where[v]

    api = SimpleNamespace(vehicle=SimpleNamespace(getPosition=get, getIDList=lambda: ("a", "c"),
                                                  getTaxiFleet=lambda flag: {1: ("c",), 2: ("a",)}.get(flag, ())))
    fleet = Fleet.__new__(Fleet)
    fleet.api, fleet.ids, fleet.n = api, ["a", "b", "c"], 3
    fleet.index = {v: k for k, v in enumerate(fleet.ids)}
    fleet.target = np.array([-1, 2, -1])
    np.testing.assert_array_equal(fleet.positions(), [[1, 2], [np.nan, np.nan], [5, 6]])
    fleet.ids, fleet.n = ["a", "gone", "c"], 3  # a taxi that left the simulation
    np.testing.assert_array_equal(fleet.positions(), [[1, 2], [np.nan, np.nan], [5, 6]])
    fleet.ids = ["a", "b", "c"]
    np.testing.assert_array_equal(fleet.states(), [2, 3, 1])  # occupied, repositioning (free, target), to pickup
