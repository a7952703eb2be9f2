import numpy as np
import pandas as pd
import pytest

from cdec_sumo.counts import CountTable, OmegaViolation, from_long
from cdec_sumo.outputs import write_table
from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.policies import Uniform
from cdec_sumo.sampler import sample_episodes
from cdec_sumo.scenario import load_scenario


@pytest.fixture(scope="module")
def table():
    scen = load_scenario("scenarios/tiny")
    dom = TaxiDomain(scen)
    return sample_episodes(dom, Uniform(), 3, np.random.default_rng(0)).counts, dom


def test_sampled_table_is_in_omega(table):
    counts, dom = table
    counts.validate(dom.fleet_size, dom.valid)


@pytest.mark.parametrize("breaker, constraint", [
    (lambda c: c.n_s.__setitem__((0, 0, 0), c.n_s[0, 0, 0] + 1), "eq. 2.6"),
    (lambda c: (c.n_sa.__setitem__((0, 1, 0, 0), c.n_sa[0, 1, 0, 0] + 1),
                c.n_sa.__setitem__((0, 1, 1, 0), c.n_sa[0, 1, 1, 0] - 1)), "eq. 2.7"),
    (lambda c: c.n_sas.__setitem__((0, 2, 0, 0, 3), c.n_sas[0, 2, 0, 0, 3] + 1), "eq. 2.8"),
    (lambda c: c.n_s.__setitem__((0, 0, 0), -1), ">= 0"),
])
def test_validator_names_the_violated_constraint(table, breaker, constraint):
    counts, dom = table
    broken = CountTable(counts.n_s.copy(), counts.n_sa.copy(), counts.n_sas.copy())
    breaker(broken)
    with pytest.raises(OmegaViolation, match=constraint.replace(".", r"\.")):
        broken.validate(dom.fleet_size)


def test_validator_rejects_counts_on_invalid_actions(table):
    counts, dom = table
    mask = dom.valid.copy()
    i, j = np.argwhere(counts.n_sa[0].sum(0) > 0)[-1]
    mask[i, j] = False
    with pytest.raises(OmegaViolation, match="action mask"):
        counts.validate(dom.fleet_size, mask)


def test_long_table_round_trips_and_sums_to_the_fleet(table, tmp_path):
    counts, dom = table
    long = counts.to_long("sas")
    assert list(long.columns) == ["episode", "period", "zone", "action", "next_zone", "count"]
    assert (long.groupby(["episode", "period"])["count"].sum() == dom.fleet_size).all()
    back = from_long(long, counts.batch, counts.horizon, counts.n_states, counts.n_actions)
    np.testing.assert_array_equal(back.n_sas, counts.n_sas)
    np.testing.assert_array_equal(back.n_s, counts.n_s)
    for suffix in ("parquet", "csv"):
        path = write_table(long, tmp_path / f"t.{suffix}")
        read = pd.read_parquet(path) if suffix == "parquet" else pd.read_csv(path)
        pd.testing.assert_frame_equal(read, long, check_dtype=False)


def test_labelled_long_table_names_zones_and_targets(table):
    counts, dom = table
    long = counts.to_long("sa", dom.state_labels, dom.action_labels)
    stays = long[long["zone"] == long["action"]]
    assert len(stays) > 0 and set(long["zone"]) <= set(dom.state_labels)
