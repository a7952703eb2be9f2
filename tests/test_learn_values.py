"""Individual values by dynamic programming on count samples (thesis Thm 5.2, Lemma 5.1)."""

import numpy as np
import pytest

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.learn.values import individual_values, mean_local_rewards, returns_to_go
from cdec_sumo.policies import Greedy, Uniform
from cdec_sumo.sampler import sample_episodes
from cdec_sumo.scenario import load_scenario

from conftest import ROOT, scenario_toml


@pytest.mark.parametrize("policy", [Uniform(), Greedy()], ids=lambda p: p.name)
def test_lemma_5_1_return_to_go_is_sum_of_counts_times_individual_values(policy):
    domain = TaxiDomain(load_scenario(ROOT / "scenarios" / "tiny"))
    ro = sample_episodes(domain, policy, 6, np.random.default_rng(1))
    c = ro.counts
    Q, V = individual_values(c.n_s, c.n_sa, c.n_sas, mean_local_rewards(domain, c.n_sa, ro.demand))
    R = returns_to_go(ro.reward_local)  # the empirical return from t of each sampled episode
    np.testing.assert_allclose((c.n_sa * Q).sum((2, 3)), R, rtol=1e-12, atol=1e-8)
    np.testing.assert_allclose((c.n_s[:, :-1] * V[:, :-1]).sum(-1), R, rtol=1e-12, atol=1e-8)
    assert np.all(V[:, -1] == 0)


def test_lemma_5_1_holds_with_busy_states(write_scenario):
    domain = TaxiDomain(load_scenario(write_scenario(scenario_toml(max_busy=2, period_s=600, trips=60))))
    ro = sample_episodes(domain, Uniform(), 4, np.random.default_rng(2))
    c = ro.counts
    assert c.n_s[:, :, domain.n_zones:].sum() > 0  # some taxis are busy for more than one period
    Q, _ = individual_values(c.n_s, c.n_sa, c.n_sas, mean_local_rewards(domain, c.n_sa, ro.demand))
    R = returns_to_go(ro.reward_local)
    np.testing.assert_allclose((c.n_sa * Q).sum((2, 3)), R, rtol=1e-12, atol=1e-8)


def test_individual_values_follow_the_recursion_of_theorem_5_2():
    # One period, two states, one action: Q_0 = r_0 + sum_i' phi V_1 with V_1 = pihat-weighted Q_1.
    n_s = np.array([[[3, 1], [2, 2], [0, 0]]])
    n_sa = n_s[:, :2, :, None]
    n_sas = np.zeros((1, 2, 2, 1, 2), int)
    n_sas[0, 0, 0, 0] = [2, 1]  # of 3 agents in state 0, 2 stay and 1 moves to state 1
    n_sas[0, 0, 1, 0] = [0, 1]
    r = np.array([[[[1.0], [5.0]], [[10.0], [20.0]]]])
    Q, V = individual_values(n_s, n_sa, n_sas, r)
    assert Q[0, 1, :, 0].tolist() == [10.0, 20.0]  # eq. 5.16: the last period is its reward
    assert Q[0, 0, 0, 0] == pytest.approx(1.0 + (2 * 10.0 + 1 * 20.0) / 3)
    assert Q[0, 0, 1, 0] == pytest.approx(5.0 + 20.0)
    assert V[0, 0].tolist() == pytest.approx([Q[0, 0, 0, 0], Q[0, 0, 1, 0]])


def test_returns_to_go_sums_the_future():
    np.testing.assert_array_equal(returns_to_go(np.array([[1.0, 2.0, 3.0]])), [[6.0, 5.0, 3.0]])


def test_fafc_g_values_add_up_to_the_total_return_with_the_global_reward(write_scenario):
    """fAfC-g's targets share each period's global reward (the QoS penalty) equally among the
    agents: their counts-weighted sum is the return of local and global rewards together."""
    from cdec_sumo.learn.loop import Batch

    domain = TaxiDomain(load_scenario(write_scenario(scenario_toml(qos_weight=1.0))))
    ro = sample_episodes(domain, Uniform(), 4, np.random.default_rng(3))
    assert np.abs(ro.reward_global).sum() > 0  # the QoS penalty binds somewhere
    batch = Batch(domain, ro)
    shared = batch.q_individual_shared.double().numpy()
    local = batch.q_individual.double().numpy()
    n_sa = ro.counts.n_sa
    np.testing.assert_allclose((n_sa * shared).sum((2, 3)), returns_to_go(ro.reward), rtol=1e-5)
    np.testing.assert_allclose((n_sa * local).sum((2, 3)), returns_to_go(ro.reward_local), rtol=1e-5)
