"""Average-flow propagation (D-SPAIT, thesis §2.2) against the collective sampler."""

import numpy as np

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.learn.avgflow import average_flow, expected_global, flow_values
from cdec_sumo.policies import Greedy, Uniform
from cdec_sumo.sampler import sample_episodes
from cdec_sumo.scenario import load_scenario

from conftest import ROOT

EPISODES = 400


def _tiny():
    return TaxiDomain(load_scenario(ROOT / "scenarios" / "tiny"))


def _sampled_means(domain, policy, demand):
    ro = sample_episodes(domain, policy, EPISODES, np.random.default_rng(5),
                         demand=np.broadcast_to(demand, (EPISODES,) + demand.shape[1:]).copy())
    return ro.counts.n_s.astype(float), ro.reward.sum(1)


def test_average_flow_equals_sampler_mean_where_the_model_is_linear():
    # Every zone has more passengers than the fleet: each taxi is picked up (probability 1), so
    # P_l and r do not depend on the counts and E[n_s(t)] is exactly the mean flow.
    domain = _tiny()
    Z, H, M = domain.n_zones, domain.horizon, domain.fleet_size
    demand = np.full((1, H, Z, Z), 10, np.int32)  # 90 passengers per zone and period > M = 50
    flow = average_flow(domain, Uniform(), demand)
    n_s, objective = _sampled_means(domain, Uniform(), demand)
    se = n_s.std(0, ddof=1) / np.sqrt(EPISODES) + 1e-9
    assert np.all(np.abs(n_s.mean(0) - flow.x_s[0]) < 4.5 * se + 1e-9)
    np.testing.assert_allclose(flow.x_s[0].sum(-1), M)
    se_obj = objective.std(ddof=1) / np.sqrt(EPISODES)
    assert abs(objective.mean() - flow.objective[0]) < 4.5 * se_obj


def test_average_flow_is_biased_where_the_model_is_not_linear():
    # Under the real demand min(d / nhat, 1) is concave in the counts: the flow overestimates.
    domain = _tiny()
    demand = np.rint(expected_global(domain)).astype(np.int32)
    flow = average_flow(domain, Uniform(), demand)
    _, objective = _sampled_means(domain, Uniform(), demand)
    assert flow.objective[0] > 1.05 * objective.mean()


def test_flow_values_sum_to_the_flow_objective():
    domain = _tiny()
    flow = average_flow(domain, Greedy(), expected_global(domain))
    Q, V = flow_values(flow)
    # Lemma 5.1 on the flow: sum_ij x_sa Q_t is the flow's reward from t on.
    to_go = np.flip(np.cumsum(np.flip((flow.x_sa * flow.r).sum((2, 3)), -1), -1), -1)
    np.testing.assert_allclose((flow.x_sa * Q).sum((2, 3)), to_go, rtol=1e-10)
    np.testing.assert_allclose((flow.x_s[:, 0] * V[:, 0]).sum(), flow.objective[0], rtol=1e-10)
