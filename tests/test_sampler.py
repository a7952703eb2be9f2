"""The collective sampler against the agent-based oracle, and its exact multinomial draws."""

import numpy as np
import pytest
from scipy import stats

from cdec_sumo.agent_based import simulate_agents
from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.policies import Greedy, Uniform
from cdec_sumo.sampler import multinomial_rows, sample_episodes
from cdec_sumo.scenario import load_scenario


@pytest.mark.parametrize("n", [3, 40, 500])  # categorical path, conditional-binomial path, both
def test_multinomial_rows_matches_the_multinomial_distribution(n):
    rng = np.random.default_rng(1)
    p = np.array([[0.5, 0.2, 0.0, 0.3], [0.1, 0.1, 0.1, 0.7], [0.0, 0.0, 1.0, 0.0]])
    R = 4000
    draws = multinomial_rows(rng, np.full(3 * R, n), p, np.tile(np.arange(3), R)).reshape(R, 3, 4)
    assert (draws.sum(-1) == n).all()
    assert (draws[:, 0, 2] == 0).all() and (draws[:, 2, 2] == n).all()
    ref = rng.multinomial(n, p[:2], size=(R, 2))
    for row in range(2):
        for k in range(4):
            if p[row, k] in (0.0, 1.0):
                continue
            # Same mean and variance as numpy's multinomial, and the same distribution (KS).
            ours, theirs = draws[:, row, k], ref[:, row, k]
            assert abs(ours.mean() - n * p[row, k]) < 5 * np.sqrt(n * p[row, k] * (1 - p[row, k]) / R)
            assert stats.ks_2samp(ours, theirs).pvalue > 1e-4
            assert stats.levene(ours, theirs).pvalue > 1e-4


def _statistics(rollout, domain):
    """Per-episode statistics compared between simulators: n_s per zone at three periods,
    served trips and local and global rewards."""
    counts = rollout.counts
    H = counts.horizon
    cols = []
    for t in (1, H // 2, H):
        cols.append(counts.n_s[:, t, :].astype(float))
    served = np.stack([domain.period_kpis(counts.n_sa[:, t], rollout.demand[:, t])["served"]
                       for t in range(H)], 1).sum(1)
    cols += [served[:, None], rollout.reward_local.sum(1)[:, None], rollout.reward_global.sum(1)[:, None]]
    return np.concatenate(cols, 1)


def _agreement_pvalues(domain, policy, episodes, seed, other_domain=None):
    rng = np.random.default_rng(seed)
    demand = np.repeat(domain.sample_global(rng, 1), episodes, 0)  # one demand, many episodes
    coll = _statistics(sample_episodes(domain, policy, episodes, np.random.default_rng(seed + 1), demand), domain)
    agent_dom = other_domain or domain
    agent = _statistics(simulate_agents(agent_dom, policy, episodes, np.random.default_rng(seed + 2), demand),
                        agent_dom)
    pvals = []
    for k in range(coll.shape[1]):
        a, b = coll[:, k], agent[:, k]
        if a.std() == 0 and b.std() == 0:
            assert a[0] == b[0]
            continue
        pvals.append(stats.ttest_ind(a, b, equal_var=False).pvalue)  # means
        pvals.append(stats.levene(a, b, center="median").pvalue)  # variances (Brown-Forsythe)
    return np.array(pvals)


def _tiny(**kw):
    return TaxiDomain(load_scenario("scenarios/tiny", **kw))


@pytest.mark.parametrize("busy", [0, 2], ids=["C=0", "C=2"])
@pytest.mark.parametrize("policy", [Uniform(), Greedy()], ids=["uniform", "greedy"])
def test_sampler_matches_agent_based_in_distribution(busy, policy):
    # Short periods make trips last several periods, so C = 2 really uses the busy states.
    domain = _tiny(max_busy_periods=busy, period_s=240.0) if busy else _tiny()
    if busy:
        assert domain.scenario.max_busy_periods == 2 and domain.busy_next.max() == 2
    pvals = _agreement_pvalues(domain, policy, episodes=600, seed=11)
    # Bonferroni over all comparisons at a family-wise level of 0.1%.
    assert pvals.min() > 1e-3 / len(pvals), f"min p = {pvals.min():.2g} over {len(pvals)} tests"


def test_agreement_test_detects_a_wrong_simulator():
    """The same test has power: an agent-based model with another fleet distribution fails it."""
    domain = _tiny()
    wrong = _tiny(initial=np.r_[np.full(8, 0.1), 0.2])
    pvals = _agreement_pvalues(domain, Uniform(), episodes=600, seed=11, other_domain=wrong)
    assert pvals.min() < 1e-3 / len(pvals)


def test_same_seed_gives_same_counts():
    domain = _tiny()
    a = sample_episodes(domain, Uniform(), 4, np.random.default_rng(5))
    b = sample_episodes(domain, Uniform(), 4, np.random.default_rng(5))
    np.testing.assert_array_equal(a.counts.n_sas, b.counts.n_sas)
    np.testing.assert_array_equal(a.demand, b.demand)
