"""Tests of the centralised planners (cdec_sumo.planners) on the tiny 3x3 city."""

from __future__ import annotations

import numpy as np
import pytest

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.planners import OAA, PLANNERS, MinCostFlow, OAAConfig, PlusOne, make_planner, round_counts
from cdec_sumo.policies import heuristic
from cdec_sumo.sampler import sample_episodes
from cdec_sumo.scenario import load_scenario

from conftest import ROOT

TINY = ROOT / "scenarios" / "tiny"
# Short periods make the longer trips of the tiny city last 1-2 extra periods (busy states).
VARIANTS = {
    "plain": {},
    "busy": {"max_busy_periods": 2, "period_s": 300.0},
    "qos": {"qos_weight": 1.0},
}


def domain(variant: str = "plain") -> TaxiDomain:
    return TaxiDomain(load_scenario(TINY, **VARIANTS[variant]))


def random_counts(dom: TaxiDomain, rng, batch: int) -> np.ndarray:
    """n_s [B, S] with taxis in every kind of state, busy ones included."""
    w = rng.random((batch, dom.n_states)) ** 3
    return np.stack([rng.multinomial(dom.fleet_size, p / p.sum()) for p in w])


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("name", list(PLANNERS))
def test_planner_counts_keep_row_sums_and_masks(name, variant):
    dom = domain(variant)
    rng = np.random.default_rng(1)
    planner = make_planner(name, dom)
    assert planner.centralised and planner.name == name
    n_s = random_counts(dom, rng, 3)
    d = dom.sample_global(rng, 3)
    for t in (0, 5, dom.horizon - 1):
        n_sa = planner.counts(rng, dom, n_s, d[:, t], t)
        assert n_sa.shape == (3, dom.n_states, dom.n_actions)
        assert np.issubdtype(n_sa.dtype, np.integer) and (n_sa >= 0).all()
        np.testing.assert_array_equal(n_sa.sum(-1), n_s)
        assert not (n_sa[:, ~dom.valid] > 0).any()
        np.testing.assert_array_equal(n_sa[:, dom.n_zones :, 0], n_s[:, dom.n_zones :])


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("name", list(PLANNERS))
def test_planner_rollouts_stay_in_omega(name, variant):
    dom = domain(variant)
    rollout = sample_episodes(dom, make_planner(name, dom), 2, np.random.default_rng(2))
    rollout.counts.validate(dom.fleet_size, dom.valid)
    if variant == "busy":
        assert rollout.counts.n_s[:, 1:, dom.n_zones :].sum() > 0


def test_oaa_beats_stay_and_uniform_on_tiny():
    dom = domain()
    objective = {}
    for name in ("stay", "uniform", "oaa"):
        policy = make_planner(name, dom) if name in PLANNERS else heuristic(name)
        # The same seed gives every policy the same demand (it is drawn first).
        rollout = sample_episodes(dom, policy, 16, np.random.default_rng(0))
        objective[name] = rollout.reward.sum(1).mean()
    assert objective["oaa"] > 1.2 * max(objective["stay"], objective["uniform"]), objective


@pytest.mark.parametrize("demand_zone, slots_to", [(1, [1]), (4, [1, 3])])
def test_min_cost_flow_moves_taxis_towards_the_demand(demand_zone, slots_to):
    dom = domain()
    n_s = np.zeros((1, dom.n_states), int)
    n_s[0, 0] = dom.fleet_size  # every taxi in the corner zone z0
    d_t = np.zeros((1, dom.n_zones, dom.n_zones), int)
    d_t[0, demand_zone, 0] = 20  # demand only in z1 (adjacent) or z4 (two hops away)
    n_sa = MinCostFlow(dom).counts(None, dom, n_s, d_t, 0)
    moved = {int(dom.target[0, k]): int(n_sa[0, 0, k]) for k in range(1, dom.n_actions) if dom.valid[0, k]}
    assert sum(moved[z] for z in slots_to) == dom.fleet_size
    assert n_sa[0, 0, 0] == 0


def test_min_cost_flow_leaves_a_balanced_fleet_alone():
    dom = domain()
    n_s = np.zeros((1, dom.n_states), int)
    n_s[0, : dom.n_zones] = 5
    d_t = np.zeros((1, dom.n_zones, dom.n_zones), int)
    d_t[0, np.arange(dom.n_zones), 0] = 3  # equal demand everywhere
    n_sa = MinCostFlow(dom).counts(None, dom, n_s, d_t, 0)
    np.testing.assert_array_equal(n_sa[0, : dom.n_zones, 0], 5)


def test_plus_one_replaces_departures_from_the_neighbour_that_gains():
    dom = domain()
    n_s = np.zeros((1, dom.n_states), int)
    n_s[0, : dom.n_zones] = 5
    d_t = np.zeros((1, dom.n_zones, dom.n_zones), int)
    d_t[0, 0, 1] = 3  # three passengers ride z0 -> z1
    n_sa = PlusOne(dom).counts(None, dom, n_s, d_t, 0)
    k = list(dom.target[1]).index(0)
    assert n_sa[0, 1, k] == 3  # z1 sends back one empty taxi per arrival
    others = n_sa[0, : dom.n_zones].copy()
    others[1, k] = 0
    assert others[:, 1:].sum() == 0


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_oaa_lp_first_period_is_feasible(variant):
    dom = domain(variant)
    rng = np.random.default_rng(3)
    oaa = OAA(dom, OAAConfig(lookahead=3, n_scenarios=2))
    n_s = random_counts(dom, rng, 1)[0]
    d_t = dom.sample_global(rng, 1)[0, 4]
    future = oaa.future_demand(rng, dom, 4, 2)
    assert future.shape == (2, 2, dom.n_zones)
    x0, res = oaa.solve(n_s, d_t, 4, future)
    assert res.status == 0
    Z = dom.n_zones
    assert (x0 >= -1e-9).all()
    out = np.bincount(oaa.fz, x0, minlength=Z)
    np.testing.assert_allclose(out, n_s[:Z], atol=1e-6)  # every free taxi is planned for
    nhat = np.bincount(oaa.fto, x0, minlength=Z)
    y0 = res.x[oaa.nx : oaa.nx + Z]
    assert (y0 <= np.minimum(nhat, d_t.sum(-1)) + 1e-6).all()
    assert (y0 >= -1e-9).all()
    args = oaa.build(n_s, d_t, 4, future)
    np.testing.assert_allclose(args["A_eq"] @ res.x, args["b_eq"], atol=1e-6)
    assert (args["A_ub"] @ res.x <= args["b_ub"] + 1e-6).all()


def test_oaa_mean_scenario_and_last_period():
    dom = domain()
    oaa = OAA(dom, OAAConfig(lookahead=4, sample=False))
    rng = np.random.default_rng(4)
    n_s = random_counts(dom, rng, 1)
    d = dom.sample_global(rng, 1)
    assert oaa.future_demand(rng, dom, 0, 3).shape == (1, 3, dom.n_zones)
    for t in (0, dom.horizon - 1):  # the window shrinks to the current period at the end
        n_sa = oaa.counts(rng, dom, n_s, d[:, t], t)
        np.testing.assert_array_equal(n_sa.sum(-1), n_s)


def test_round_counts_is_exact_and_within_one():
    rng = np.random.default_rng(5)
    valid = rng.random((7, 5)) < 0.6
    valid[:, 0] = True
    n_s = rng.integers(0, 40, (4, 7))
    share = rng.random((4, 7, 5)) * valid
    flow = share / share.sum(-1, keepdims=True) * n_s[..., None]
    n_sa = round_counts(flow, n_s, valid)
    np.testing.assert_array_equal(n_sa.sum(-1), n_s)
    assert (np.abs(n_sa - flow) < 1 + 1e-9).all()
    assert not (n_sa[:, ~valid] > 0).any()


def test_make_planner_rejects_unknown_names():
    with pytest.raises(ValueError, match="unknown planner"):
        make_planner("teleport", domain())
