"""Issue 12, class by class: bad input, absurd sizes, output paths, stale files and modes.

Every refusal is exit 2 with one line on stderr naming the file or the flag and the field,
decided before a run starts or allocates anything of the refused size.
"""

import hashlib
import json
import os
import re
import shutil
import stat
import textwrap

import pandas as pd
import pytest

from cdec_sumo.cli import main
from cdec_sumo.scenario import load_scenario
from conftest import EXPLICIT, ROOT, scenario_toml

DEMAND = "period,origin,destination,count\n0,a,c,4\n1,c,a,2\n"


PROGRESS = re.compile(r"\d+/\d+ \[")  # a tqdm bar, cleared on a terminal before the message


def error_lines(err: str) -> list[str]:
    return [line for line in re.split(r"[\r\n]", err) if line.strip() and not PROGRESS.search(line)]


def one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = error_lines(err)
    assert len(lines) == 1, err
    return lines[0]


def simulate(capsys, *argv, code=2) -> str:
    got = main(["simulate", *map(str, argv)])
    line = one_line(capsys) if code == 2 else capsys.readouterr().err
    assert got == code, line
    return line


# --------------------------------------------------------------------------- wrong numbers, exit 0

@pytest.mark.parametrize("section, key, value", [
    ("fares", "base", "inf"), ("fares", "per_km", "nan"), ("costs", "move_per_km", "inf"),
    ("qos", "weight", "inf"), ("demand", "max_var", "nan"), ("busy", "speed_kmh", "inf"),
])
def test_non_finite_money_and_rates_in_a_scenario_are_refused(write_scenario, capsys, tmp_path, section, key, value):
    text = scenario_toml().replace(f"[{section}]\n", f"[{section}]\n{key} = {value}\n", 1)
    if f"[{section}]" not in text:
        text += f"\n[{section}]\n{key} = {value}\n"
    text = text.replace("max_var = 1.0\n", "") if key == "max_var" else text
    text = text.replace("weight = 0.0\n", "") if key == "weight" else text
    text = text.replace("speed_kmh = 25.0\n", "") if key == "speed_kmh" else text
    path = write_scenario(text)
    line = simulate(capsys, path, "--episodes", 1, "--out", tmp_path / "o")
    assert str(path) in line and f"{section}.{key}: must be a finite number" in line


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--max-var", "nan"], "--max-var: must be a finite number (got nan)"),
    (["simulate", "--qos-weight", "inf"], "--qos-weight: must be a finite number (got inf)"),
    (["train", "--algo", "fafc", "--minutes", "nan"], "--minutes: must be a finite number (got nan)"),
    (["train", "--algo", "fafc", "--minutes", "inf"], "--minutes: must be a finite number (got inf)"),
    (["train", "--algo", "fafc", "--hp", "lr_actor=nan"], "lr_actor: must be a finite number"),
    (["evaluate", "--policy", "stay", "--max-var=-inf"], "--max-var: must be a finite number"),
])
def test_non_finite_flags_are_refused_before_the_run(capsys, tmp_path, argv, message):
    assert main([*argv, "--out", str(tmp_path / "o")] if argv[0] != "evaluate" else argv) == 2
    assert message in one_line(capsys)
    assert not (tmp_path / "o" / "checkpoint.pt").exists()


# --------------------------------------------------------------------------- absurd sizes

@pytest.mark.parametrize("text, field", [
    (scenario_toml(horizon=1_000_000_000), "1000000000 periods"),
    (scenario_toml(max_busy=100_000_000), "900000009 states"),
    (scenario_toml(nx=100_000, ny=100_000), "10000000000 states"),
])
def test_absurd_sizes_are_refused_with_the_estimate_and_the_limit(write_scenario, capsys, tmp_path, text, field):
    path = write_scenario(text)
    line = simulate(capsys, path, "--episodes", 1, "--out", tmp_path / "o")  # refused, not attempted
    assert str(path) in line and field in line and "would need" in line and "the limit is" in line


def test_a_batch_too_large_for_memory_is_refused(capsys, tmp_path):
    line = simulate(capsys, "--batch", 100_000_000, "--episodes", 1, "--out", tmp_path / "o")
    assert "--batch" in line and "would need" in line


def test_the_memory_limit_can_be_set(write_scenario, monkeypatch):
    path = write_scenario(scenario_toml())
    monkeypatch.setenv("CDEC_SUMO_MEMORY_GB", "0.000001")
    with pytest.raises(Exception, match="the limit is 1.05 KiB"):
        load_scenario(path)


@pytest.mark.parametrize("text, message", [
    (scenario_toml(fleet=2**63 - 1), "fleet_size: must be an integer in [1, 2147483647]"),
    (scenario_toml(trips="1e300"), "demand.trips_per_period: must be in [0, 1e+09]"),
])
def test_counts_beyond_what_the_model_can_hold_are_refused(write_scenario, capsys, tmp_path, text, message):
    assert message in simulate(capsys, write_scenario(text), "--episodes", 1, "--out", tmp_path / "o")


def test_a_fleet_of_2_to_the_63_on_the_command_line_is_refused(capsys, tmp_path):
    assert "--fleet-size: must be an integer in [1, 2147483647]" in simulate(
        capsys, "--fleet-size", 2**63, "--out", tmp_path / "o")


# --------------------------------------------------------------------------- ignored nonsense

@pytest.mark.parametrize("text, message", [
    (scenario_toml().replace("weight = 0.0", "weigth = 10.0"),
     "unknown key 'weigth' in [qos]; did you mean 'weight'?"),
    (scenario_toml(extra="[fare]\nbase = 4.0\n"), "unknown key 'fare' at the top level; did you mean 'fares'?"),
    (scenario_toml().replace("spacing_km", "spacing"), "unknown key 'spacing' in [zones.grid]; did you mean 'spacing_km'?"),
    (scenario_toml(extra="[[demand.events]]\nzone = 'z1'\nperiod = [1]\ntrips = 5\n"),
     "unknown key 'period' in [demand.events[0]]; did you mean 'periods'?"),
    (scenario_toml(extra="[learning]\nlr_actr = 0.1\n"), "learning.lr_actr: unknown hyper-parameter; did you mean 'lr_actor'?"),
    (scenario_toml(extra="[sumo]\npatience = 60\n"), "sumo.patience: unknown setting; did you mean 'patience_s'?"),
    (scenario_toml(horizon="6.0"), "horizon: must be an integer, got float 6.0"),
    (scenario_toml().replace("business_zones = [\"z0\"]", "business_zones = [\"zz0\"]"),
     "demand.business_zones: unknown zone 'zz0'; did you mean 'z0'?"),
])
def test_unknown_keys_and_wrong_kinds_are_refused_with_the_nearest_name(write_scenario, capsys, tmp_path, text,
                                                                         message):
    path = write_scenario(text)
    line = simulate(capsys, path, "--episodes", 1, "--out", tmp_path / "o")
    assert str(path) in line and message in line


def test_a_disconnected_explicit_zone_graph_is_refused(write_scenario, capsys, tmp_path):
    path = write_scenario(EXPLICIT.replace(', b = ["c"]', ""))
    (tmp_path / "demand.csv").write_text(DEMAND)
    line = simulate(capsys, path, "--episodes", 1, "--out", tmp_path / "o")
    assert "zones: the zone graph is not connected: 'c' cannot be reached from 'a'" in line


def _sidecar_scenario(tmp_path, edit) -> tuple:
    doc = json.loads((ROOT / "networks" / "grid3.zones.json").read_text())
    edit(doc)
    zones = tmp_path / "city.zones.json"
    zones.write_text(json.dumps(doc))
    path = tmp_path / "scenario.toml"
    path.write_text(textwrap.dedent("""
        fleet_size = 20
        horizon = 3
        [zones]
        [network]
        zones_file = "city.zones.json"
        [demand]
        trips_per_period = 10
    """))
    return path, zones


def _cut_z0(doc):
    doc["adjacency"] = [[j for j in row if j != 0] if k else [] for k, row in enumerate(doc["adjacency"])]


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["zone_ids"].__setitem__(1, d["zone_ids"][0]), "zone_ids: duplicate zone id 'z0'"),
    (lambda d: d["dist_m"][0].__setitem__(1, -5.0), "dist_m[0][1]: negative value -5"),
    (lambda d: d["centroid_xy"][2].__setitem__(0, "west"), "centroid_xy: must be an array of numbers"),
    (lambda d: d["centroid_xy"][2].__setitem__(0, float("nan")), "centroid_xy: contains non-finite values"),
    (lambda d: d["time_s"][1].__setitem__(1, float("inf")), "time_s: contains non-finite values"),
    (lambda d: d.__setitem__("adjacancy", d.pop("adjacency")), "unknown key 'adjacancy' at the top level; "
                                                                "did you mean 'adjacency'?"),
    (_cut_z0, "zones: the zone graph is not connected"),
    (lambda d: d["adjacency"].__setitem__(0, [1, 99]), "adjacency[0]: must list zone indices in 0..8"),
])
def test_one_strict_reader_of_the_zones_sidecar(tmp_path, capsys, edit, message):
    path, zones = _sidecar_scenario(tmp_path, edit)
    line = simulate(capsys, path, "--episodes", 1, "--out", tmp_path / "o")
    assert str(zones) in line and message in line
    if "connected" in message:  # a property of the model's zone graph, checked by the scenario
        return
    # the SUMO side reads it through the same reader, with the same message
    from cdec_sumo.errors import InputError
    from cdec_sumo.sumo.network import read_zones_json

    with pytest.raises(InputError, match=message.replace("[", r"\[").replace("]", r"\]").replace("?", r"\?")):
        read_zones_json(zones)


def test_a_calibration_file_is_resolved_and_joins_the_fingerprint_only_when_set(write_scenario, tmp_path, capsys):
    plain = load_scenario(write_scenario(scenario_toml()))
    assert plain.calibration is None and "calibration" not in plain.fingerprint()
    (tmp_path / "cal.toml").write_text("x = 1\n")
    scen = load_scenario(write_scenario(scenario_toml(extra='[calibration]\nfile = "cal.toml"\n'), "c.toml"))
    assert scen.calibration == tmp_path / "cal.toml" and scen.fingerprint()["calibration"] == "cal.toml"
    assert scen.fingerprint()["calibration_sha256"] == hashlib.sha256(b"x = 1\n").hexdigest()
    for extra, message in (('[calibration]\nfile = "none.parquet"\n', "calibration.file: "),
                           ('[calibration]\nfile = "cal.csv"\n', "must be the .toml file cdec-sumo calibrate writes"),
                           ('[calibration]\nfile = "cal.toml"\n', "not a cdec-sumo-calibration file"),
                           ('[calibration]\nfiles = "cal.toml"\n', "did you mean 'file'?")):
        path = write_scenario(scenario_toml(extra=extra), "bad.toml")
        assert message in simulate(capsys, path, "--episodes", 1, "--out", tmp_path / "o")


# --------------------------------------------------------------------------- tracebacks -> one line

@pytest.mark.parametrize("argv, message", [
    (["--seed", "-1"], "--seed: must be an integer in [0, 2147483647] (got -1)"),
    (["--batch", "0"], "--batch: must be positive (got 0)"),
    (["--batch", "-3"], "--batch: must be positive (got -3)"),
    (["--episodes", "0"], "--episodes: must be positive (got 0)"),
])
def test_bad_flags_are_one_line(capsys, tmp_path, argv, message):
    assert message in simulate(capsys, *argv, "--out", tmp_path / "o")


def test_a_negative_seed_in_the_scenario_is_one_line(write_scenario, capsys, tmp_path):
    path = write_scenario(scenario_toml(seed=-4))
    assert "seed: must be an integer in [0, 2147483647] (got -4)" in simulate(capsys, path, "--out", tmp_path / "o")


@pytest.mark.parametrize("content, message", [
    ("period,origin,destination,count\n", "the table has a header and no rows"),
    ("", "empty demand table"),
    ("period,origin,destination,count\n0,a,c,inf\n", "count: not a finite number in row 2"),
    ("period,origin,destination,count,note\n0,a,c,1,x\n", "note: unknown column"),
    ("period,origin,destination,cont\n0,a,c,1\n", "cont: unknown column; did you mean 'count'?"),
    ("period,origin,destination,count\n0.5,a,c,1\n", "period: must be integers in [0, 2)"),
])
def test_broken_demand_tables_are_one_line(write_scenario, capsys, tmp_path, content, message):
    path = write_scenario(EXPLICIT)
    (tmp_path / "demand.csv").write_text(content)
    line = simulate(capsys, path, "--episodes", 1, "--out", tmp_path / "o")
    assert str(tmp_path / "demand.csv") in line and message in line


@pytest.mark.parametrize("xy, message", [
    ('[[0, 0], [1, "x"], [2, 0]]', "zones.xy_km: must give one [x, y] per zone"),
    ("[[0, 0], [1, nan], [2, 0]]", "zones.xy_km: must be finite numbers"),
    ("[[0, 0], [1, inf], [2, 0]]", "zones.xy_km: must be finite numbers"),
])
def test_non_numeric_or_non_finite_coordinates_are_one_line(write_scenario, capsys, tmp_path, xy, message):
    path = write_scenario(EXPLICIT.replace("[[0, 0], [1, 0], [2, 0]]", xy))
    (tmp_path / "demand.csv").write_text(DEMAND)
    assert message in simulate(capsys, path, "--episodes", 1, "--out", tmp_path / "o")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("ckpt") / "run"
    assert main(["train", "--algo", "fafc", "--iters", "1", "--out", str(out), "--no-progress"]) == 0
    return out / "checkpoint.pt"


def _edit_meta(src, dst, edit):
    import torch

    payload = torch.load(src, weights_only=True)
    meta = json.loads(payload["meta"])
    edit(meta)
    payload["meta"] = json.dumps(meta)
    torch.save(payload, dst)
    return dst


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.pop("iteration"), "meta.iteration: missing field"),
    (lambda m: m.__setitem__("iteration", "ten"), "meta.iteration: must be an integer"),
    (lambda m: m.__setitem__("rng", {"state": 1}), "meta.rng: not a numpy generator state"),
    (lambda m: m.__setitem__("hparams", [1]), "meta.hparams: must be a table"),
    (lambda m: m.__setitem__("algos", "fafc"), "unknown key 'algos' in [meta]; did you mean 'algo'?"),
    (lambda m: m["hparams"].__setitem__("batch", -1), "hparams.batch: must be positive"),
    (lambda m: m.__setitem__("n_states", None), "meta.n_states: must be an integer"),
    (lambda m: m["metrics"][0].pop("objective"), "meta.metrics[0]: must be a row of numbers"),
])
def test_hand_edited_checkpoints_are_one_line(checkpoint, tmp_path, capsys, edit, message):
    bad = _edit_meta(checkpoint, tmp_path / "edited.pt", edit)
    line = simulate(capsys, "--policy", bad, "--episodes", 1, "--out", tmp_path / "o")
    assert str(bad) in line and message in line


# --------------------------------------------------------------------------- data loss, output paths

def test_out_that_is_a_file_or_under_one_is_refused_and_left_alone(capsys, tmp_path):
    victim = tmp_path / "scenario.toml"
    victim.write_text("precious")
    assert "exists and is not a folder" in simulate(capsys, "--out", victim)
    assert "is a file, not a folder" in simulate(capsys, "--out", victim / "sub")
    assert victim.read_text() == "precious"


def test_out_that_cannot_be_created_is_one_line(capsys, tmp_path):
    line = simulate(capsys, "--out", "/proc/self/no/such/folder")
    assert "--out" in line and "cannot be" in line


def test_a_rerun_into_a_used_out_replaces_every_file_of_the_earlier_run(capsys, tmp_path):
    out = tmp_path / "o"
    simulate(capsys, "--episodes", 6, "--batch", 2, "--out", out, code=0)
    (out / "kpis.parquet" / "part-00000007.parquet").write_bytes(b"stale")  # an earlier, longer run
    simulate(capsys, "--episodes", 2, "--batch", 2, "--out", out, code=0)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["batches"] == 1 and manifest["episodes"] == 2
    for name in ("kpis.parquet", "counts_s.parquet", "counts_sas.parquet"):
        assert sorted(p.name for p in (out / name).iterdir()) == ["part-00000000.parquet"]
    assert len(pd.read_csv(out / "kpis.csv")) == len(pd.read_parquet(out / "kpis.parquet")) == 2 * 12
    assert json.loads((out / "summary.json").read_text())["episodes"] == 2


def test_an_out_folder_with_foreign_files_in_a_table_folder_is_refused(capsys, tmp_path):
    (tmp_path / "o" / "kpis.parquet").mkdir(parents=True)
    (tmp_path / "o" / "kpis.parquet" / "mine.txt").write_text("keep")
    assert "not written by cdec-sumo" in simulate(capsys, "--out", tmp_path / "o")
    assert (tmp_path / "o" / "kpis.parquet" / "mine.txt").read_text() == "keep"


def test_a_full_disk_keeps_the_committed_batches_and_says_so(capsys, tmp_path, monkeypatch):
    import errno

    from cdec_sumo import outputs

    real, calls = outputs.atomic_write, []

    def flaky(path, write):
        calls.append(path)
        if len(calls) == 6:  # the second batch's third part
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, write)

    monkeypatch.setattr(outputs, "atomic_write", flaky)
    line = simulate(capsys, "--episodes", 6, "--batch", 2, "--out", tmp_path / "o")
    assert "No space left on device" in line
    out = tmp_path / "o"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["batches"] == 1 and manifest["status"] == "failed"
    assert len(pd.read_parquet(out / "kpis.parquet")) == len(pd.read_csv(out / "kpis.csv")) == 2 * 12
    assert pd.read_parquet(out / "counts_sas.parquet")["episode"].max() == 1


# --------------------------------------------------------------------------- umask

@pytest.mark.parametrize("mask", [0o022, 0o077])
def test_output_files_follow_the_umask(tmp_path, capsys, mask, monkeypatch):
    from cdec_sumo import outputs

    monkeypatch.setattr(outputs, "_umask", None)
    old = os.umask(mask)
    try:
        sim, run = tmp_path / "sim", tmp_path / "train"
        assert main(["simulate", "--episodes", "2", "--out", str(sim)]) == 0
        assert main(["train", "--algo", "fafc", "--iters", "1", "--out", str(run), "--no-progress"]) == 0
    finally:
        os.umask(old)
        monkeypatch.setattr(outputs, "_umask", None)
    files = [p for p in [*sim.rglob("*"), *run.rglob("*")] if p.is_file()]
    assert {p.name for p in files} >= {"manifest.json", "summary.json", "kpis.csv", "part-00000000.parquet",
                                       "checkpoint.pt", "metrics.csv", "metrics.parquet", "learning_curve.png",
                                       "run.json"}
    for p in files:
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask, p
    shutil.rmtree(tmp_path)
