"""`cdec-sumo simulate` end to end on the built-in tiny scenario."""

import numpy as np
import pytest
import pandas as pd

from cdec_sumo.cli import main
from cdec_sumo.counts import from_long
from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.scenario import load_scenario


def test_simulate_writes_counts_and_kpis_that_agree(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--policy", "uniform", "--episodes", "5", "--batch", "2", "--out", str(out),
                 "--seed", "3"]) == 0
    printed = capsys.readouterr().out
    assert "served_rate" in printed and "objective" in printed
    scen = load_scenario("builtin:tiny")
    dom = TaxiDomain(scen)
    kpis = pd.read_parquet(out / "kpis.parquet")
    assert len(kpis) == 5 * scen.horizon and set(kpis["episode"]) == set(range(5))
    assert (kpis["served"] <= kpis["requests"] + 1e-9).all()
    sas = pd.read_parquet(out / "counts_sas.parquet")
    # Labels back to indices, rebuild the tables, and recompute the move cost KPI from them.
    s_idx = {s: k for k, s in enumerate(dom.state_labels)}
    slot = {(i, a): j for i, row in enumerate(dom.action_labels) for j, a in enumerate(row)}
    idx = pd.DataFrame({"episode": sas["episode"], "period": sas["period"], "zone": sas["zone"].map(s_idx),
                        "action": [slot[(s_idx[z], a)] for z, a in zip(sas["zone"], sas["action"])],
                        "next_zone": sas["next_zone"].map(s_idx), "count": sas["count"]})
    table = from_long(idx, 5, scen.horizon, dom.n_states, dom.n_actions)
    table.validate(scen.fleet_size, dom.valid)
    cost = (table.n_sa * dom.slot_cost).sum((2, 3)).ravel()
    np.testing.assert_allclose(kpis.sort_values(["episode", "period"])["move_cost"].to_numpy(), cost)
    s = pd.read_parquet(out / "counts_s.parquet")
    assert (s.groupby(["episode", "period"])["count"].sum() == scen.fleet_size).all()


def test_same_seed_same_outputs(tmp_path, capsys):
    for name, flags in (("a", []), ("b", ["--no-progress"])):
        capsys.readouterr()
        assert main(["simulate", "--episodes", "3", "--seed", "9", "--out", str(tmp_path / name), *flags]) == 0
        bar = "/3 [" in capsys.readouterr().err  # the episodes' progress bar (drawn from 0/3 on), on stderr
        assert bar == (not flags), (name, flags)
    for f in ("counts_sas.parquet", "kpis.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "a" / f), pd.read_parquet(tmp_path / "b" / f))


def test_unknown_policy_is_a_one_line_error(tmp_path, capsys):
    assert main(["simulate", "--policy", "nonsense", "--out", str(tmp_path)]) == 2
    assert "--policy" in capsys.readouterr().err


@pytest.mark.parametrize("victim", ["scenario.toml", "checkpoint.pt", "net.xml.rrd"])
def test_rerun_never_writes_over_a_file_that_is_not_a_recording(tmp_path, capsys, victim):
    target = tmp_path / victim
    target.write_text("precious")
    code = main(["simulate", "--episodes", "1", "--out", str(tmp_path / "o"), "--rerun", str(target)])
    err = capsys.readouterr().err
    assert code == 2 and "--rerun" in err and len(err.strip().splitlines()) == 1
    assert target.read_text() == "precious"
    assert not (tmp_path / "o").exists()  # refused before the run


def test_rerun_replaces_an_existing_recording(tmp_path):
    rec = tmp_path / "run.rrd"
    assert main(["simulate", "--episodes", "1", "--out", str(tmp_path / "a"), "--rerun", str(rec)]) == 0
    first = rec.stat().st_size
    assert main(["simulate", "--episodes", "1", "--out", str(tmp_path / "b"), "--rerun", str(rec)]) == 0
    assert rec.read_bytes()[:3] == b"RRF" and rec.stat().st_size > 0 and first > 0
