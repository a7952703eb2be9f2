"""The taxi model does not move under refactoring: a few runs' per-episode KPIs (rules on three
kinds of scenario, three learners after 3 iterations) equal those pinned in
``tests/data/taxi_pins.json``, which the code of the commit it names made."""

import json
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "tests" / "data"))
import make_taxi_pins  # noqa: E402

PINS = json.loads((ROOT / "tests" / "data" / "taxi_pins.json").read_text())


@pytest.mark.parametrize("run", list(PINS["runs"]))
def test_same_seed_gives_the_pinned_kpis(run, tmp_path):
    name, policy = run.split(" ")
    got = make_taxi_pins.run(make_taxi_pins.scenario(name, tmp_path), policy)
    for col, want in PINS["runs"][run].items():
        assert got[col] == pytest.approx(want, rel=1e-9, abs=1e-9), (run, col)
