"""Property: whatever a user hands the CLI, the outcome is exit 0 with finite KPIs, or exit 2
with one line naming the file or the flag, never a traceback.

Hypothesis mutates valid inputs, one or a few edits at a time: scenario TOML (every table,
incl. events, [learning] and [calibration]), demand tables, zones sidecar files, checkpoint
metadata and flags; then ``cdec_sumo.cli.main(["simulate", ...])`` runs in-process on a tiny
scenario (2 episodes). Numpy warnings count as failures (a silent inf or NaN shows up as one).
"""

import contextlib
import io
import json
import math
import re
import tempfile
import textwrap
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from cdec_sumo.cli import main
from cdec_sumo.simulate import KPI_COLUMNS
from conftest import EXPLICIT as CONFTEST_EXPLICIT, ROOT, scenario_toml

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
BAD = [-1, 0, 1, 3, 2.5, -0.5, 1e9, 1e300, 2**31, 2**63, math.nan, math.inf, -math.inf, "x", "", True,
       [], ["z1"], {}, {"a": 1}]
PROGRESS = re.compile(r"\d+/\d+ \[")

GRID = tomllib.loads(scenario_toml(horizon=3, fleet=20, extra="""
    [initial]
    distribution = { z0 = 2, z4 = 1 }
    [fares]
    base = 3.0
    per_km = 1.5
    [costs]
    move_per_km = 0.3
    [[demand.events]]
    zone = "z4"
    periods = [1]
    trips = 10
    [learning]
    lr_actor = 0.001
    [calibration]
    file = "cal.toml"
"""))
EXPLICIT = tomllib.loads(CONFTEST_EXPLICIT)  # conftest's three-zone line, with more to mutate
EXPLICIT["zones"]["intra_km"] = 0.5
EXPLICIT["demand"]["max_var"] = 0.5
EXPLICIT["qos"] = {"weight": 1.0, "zones": ["a"]}
SIDECAR = tomllib.loads(textwrap.dedent("""
    fleet_size = 20
    horizon = 2
    [zones]
    [network]
    zones_file = "city.zones.json"
    [demand]
    trips_per_period = 10
    business_zones = ["z4"]
"""))
DEMAND = [{"period": 0, "origin": "a", "destination": "c", "count": 4},
          {"period": 1, "origin": "c", "destination": "b", "count": 2.5}]
ZONES = json.loads((ROOT / "networks" / "grid3.zones.json").read_text())


# --------------------------------------------------------------------------- writing inputs

def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, (int, str)):
        return str(v) if isinstance(v, int) else json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"


def dump_toml(doc: dict) -> str:
    """Every table inline: valid TOML for any nesting the mutations make."""
    return "".join(f"{json.dumps(k)} = {toml_value(v)}\n" for k, v in doc.items())


def paths(doc, prefix=()) -> list[tuple]:
    """Every key path into nested dicts and lists."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else []
    for k, v in items:
        out.append(prefix + (k,))
        out.extend(paths(v, prefix + (k,)))
    return out


def mutate(data, doc):
    """One edit of ``doc`` (in place): a value replaced, a key deleted, renamed or added."""
    target = data.draw(st.sampled_from(paths(doc)), label="path")
    parent = doc
    for k in target[:-1]:
        parent = parent[k]
    key = target[-1]
    op = data.draw(st.sampled_from(["perturb", "replace", "replace", "delete", "rename", "add"]), label="op")
    value = parent[key]
    if op == "perturb" and isinstance(value, (int, float)) and not isinstance(value, bool):
        factor = data.draw(st.sampled_from([0, 0.5, 2, 10, -1]), label="factor")
        parent[key] = value * factor if isinstance(value, float) or factor != 0.5 else value // 2
    elif op in ("perturb", "replace") or isinstance(parent, list) and op != "delete":
        parent[key] = data.draw(st.sampled_from(BAD), label="value")
    elif op == "delete":
        del parent[key]
    elif op == "rename":
        parent[str(key)[:-1] or "k"] = parent.pop(key)
    else:
        parent[f"{key}_x"] = data.draw(st.sampled_from(BAD), label="value")


def run_cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's own one-line errors
            code = exc.code
    return code, err.getvalue()


def check_outcome(argv: list[str], out: Path, names: list[str]) -> None:
    code, err = run_cli(argv)
    assert "Traceback" not in err
    if code == 0:
        kpis = pd.read_parquet(out / "kpis.parquet")
        assert len(kpis) and np.isfinite(kpis[list(KPI_COLUMNS)].to_numpy(float)).all()
        summary = json.loads((out / "summary.json").read_text())["summary"]
        for name, row in summary.items():
            assert name == "served_rate" or all(math.isfinite(v) for v in row.values() if v is not None), name
        return
    lines = [line for line in re.split(r"[\r\n]", err) if line.strip() and not PROGRESS.search(line)]
    assert code == 2 and len(lines) == 1, (code, err)
    assert lines[0].startswith("cdec-sumo"), lines[0]
    assert any(n in lines[0] for n in names), lines[0]


def simulate_argv(scenario: Path, out: Path, *extra: str) -> list[str]:
    return ["simulate", str(scenario), "--episodes", "2", "--batch", "2", "--out", str(out), *extra]


def write_case(tmp: Path, scenario: dict, demand: list[dict] | pd.DataFrame | None = None,
               zones: dict | None = None) -> Path:
    path = tmp / "scenario.toml"
    path.write_text(dump_toml(scenario))
    (tmp / "cal.toml").write_text("x = 1\n")
    if demand is not None:
        pd.DataFrame(demand).to_csv(tmp / "demand.csv", index=False)
    if zones is not None:
        (tmp / "city.zones.json").write_text(json.dumps(zones))
    return path


# --------------------------------------------------------------------------- properties

@settings(max_examples=200, **SETTINGS)
@given(st.data())
def test_mutated_scenarios_run_or_fail_in_one_line(data):
    base = data.draw(st.sampled_from(["grid", "explicit"]), label="base")
    doc = json.loads(json.dumps(GRID if base == "grid" else EXPLICIT))
    for _ in range(data.draw(st.integers(1, 2), label="edits")):
        mutate(data, doc)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = write_case(tmp, doc, DEMAND if base == "explicit" else None)
        check_outcome(simulate_argv(path, tmp / "out"), tmp / "out", [str(tmp)])


CELLS = ["", "nan", "inf", "-1", "1.5", "a", "b", "c", "z9", "1e300", "0", "1", "2"]


@settings(max_examples=60, **SETTINGS)
@given(st.data())
def test_mutated_demand_tables_run_or_fail_in_one_line(data):
    df = pd.DataFrame(DEMAND).astype(object)
    op = data.draw(st.sampled_from(["cell", "cell", "drop", "rename", "empty", "extra"]), label="op")
    if op == "cell":
        row, col = data.draw(st.integers(0, len(df) - 1)), data.draw(st.sampled_from(list(df.columns)))
        df.loc[row, col] = data.draw(st.sampled_from(CELLS), label="cell")
    elif op == "drop":
        df = df.drop(columns=data.draw(st.sampled_from(list(df.columns))))
    elif op == "rename":
        col = data.draw(st.sampled_from(list(df.columns)))
        df = df.rename(columns={col: col[:-1]})
    elif op == "empty":
        df = df.iloc[:0]
    else:
        df["note"] = "x"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = write_case(tmp, EXPLICIT, df)
        check_outcome(simulate_argv(path, tmp / "out"), tmp / "out", [str(tmp)])


@settings(max_examples=80, **SETTINGS)
@given(st.data())
def test_mutated_zones_files_run_or_fail_in_one_line(data):
    doc = json.loads(json.dumps(ZONES))
    for _ in range(data.draw(st.integers(1, 2), label="edits")):
        mutate(data, doc)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = write_case(tmp, SIDECAR, zones=doc)
        check_outcome(simulate_argv(path, tmp / "out"), tmp / "out", [str(tmp)])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fuzz-ckpt") / "run"
    assert main(["train", "--algo", "fafc", "--iters", "1", "--out", str(out), "--no-progress"]) == 0
    return out / "checkpoint.pt"


@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_mutated_checkpoints_run_or_fail_in_one_line(checkpoint, data):
    import torch

    payload = torch.load(checkpoint, weights_only=True)
    meta = json.loads(payload["meta"])
    meta.pop("metrics")  # long and only kept for --resume: mutations go where they matter
    meta["metrics"] = []
    mutate(data, meta)
    payload["meta"] = json.dumps(meta)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        torch.save(payload, tmp / "edited.pt")
        argv = ["simulate", "--policy", str(tmp / "edited.pt"), "--episodes", "2", "--out", str(tmp / "out")]
        check_outcome(argv, tmp / "out", [str(tmp)])


FLAG_VALUES = ["nan", "inf", "-inf", "-1", "0", "1", "2", "1e9", "abc", "2.5", str(2**63), "100000000"]


@settings(max_examples=80, **SETTINGS)
@given(st.lists(st.tuples(st.sampled_from(["--seed", "--batch", "--max-var", "--qos-weight", "--fleet-size"]),
                          st.sampled_from(FLAG_VALUES)), min_size=1, max_size=3))
def test_mutated_flags_run_or_fail_in_one_line(flags):
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        argv = ["simulate", "--episodes", "2", "--out", str(out), *(f"{f}={v}" for f, v in flags)]
        check_outcome(argv, out, [f for f, _ in flags])
