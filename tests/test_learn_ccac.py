"""CCAC's counterfactual advantage (thesis Lemma 6.1/6.2) against finite differences of Q_w."""

import numpy as np
import torch

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.learn.ccac import counterfactual_advantage
from cdec_sumo.learn.critics import TaxiGlobalCritic
from cdec_sumo.learn.loop import count_gradient
from cdec_sumo.scenario import load_scenario

from conftest import scenario_toml

torch.set_num_threads(1)


def _counterfactual_by_differences(critic, n_sa, pi, dz, t, valid):
    """COMA / aristocratic utility: Q(n) - sum_j' pi(j'|i) Q(n - e_ij + e_ij') (eq. 6.17)."""
    S, A = n_sa.shape
    moves = [(i, j, k) for i in range(S) for j in range(A) for k in range(A)
             if valid[i, j] and valid[i, k] and n_sa[i, j] > 0]
    tables = n_sa.expand(len(moves), S, A).clone()
    for m, (i, j, k) in enumerate(moves):
        tables[m, i, j] -= 1
        tables[m, i, k] += 1
    with torch.no_grad():
        q0 = critic(n_sa[None], dz, t)[0]
        q = critic(tables, dz.expand(len(moves), -1), t.expand(len(moves)))
    adv = torch.full((S, A), float("nan"), dtype=torch.double)
    for i in range(S):
        for j in range(A):
            if valid[i, j] and n_sa[i, j] > 0:
                adv[i, j] = q0 - sum(pi[i, k] * q[moves.index((i, j, k))] for k in range(A) if valid[i, k])
    return adv


def _critic_and_counts(write_scenario, fleet, seed=0):
    domain = TaxiDomain(load_scenario(write_scenario(scenario_toml(fleet=fleet))))
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    critic = TaxiGlobalCritic(domain).double()
    with torch.no_grad():  # an arbitrary non-linear critic
        for p in critic.parameters():
            p.add_(torch.randn_like(p))
        critic.fare_scale.fill_(5.0)
        critic.value_scale.fill_(2.0)
    pi = rng.dirichlet(np.ones(domain.n_actions), domain.n_states) * domain.valid
    pi /= pi.sum(-1, keepdims=True)
    n_s = rng.multinomial(fleet, domain.initial_distribution())
    n_sa = torch.as_tensor(rng.multinomial(n_s, pi).astype(float))
    nhat = n_sa.flatten() @ critic.arrive.double()
    # Demand well away from the incoming taxis, so no unit move crosses the kink of min(d, nhat).
    dz = (nhat * torch.as_tensor(rng.choice([0.5, 1.7], domain.n_zones)))[None]
    return domain, critic, torch.as_tensor(pi), n_sa, dz


def test_lemma_6_2_advantage_equals_finite_differences_for_large_m(write_scenario):
    domain, critic, pi, n_sa, dz = _critic_and_counts(write_scenario, fleet=200_000)
    t = torch.tensor([1])
    adv = counterfactual_advantage(pi, count_gradient(critic, n_sa[None], dz, t)[0])
    fd = _counterfactual_by_differences(critic, n_sa, pi, dz, t, domain.valid)
    ok = ~torch.isnan(fd)
    assert ok.sum() > 20
    scale = adv[ok].abs().max()
    assert scale > 0.1
    torch.testing.assert_close(adv[ok], fd[ok], rtol=0, atol=1e-4 * float(scale))


def test_counterfactual_advantage_has_zero_policy_mean():
    pi = torch.tensor([[0.2, 0.8], [1.0, 0.0]], dtype=torch.double)
    g = torch.tensor([[3.0, -1.0], [2.0, 5.0]], dtype=torch.double)
    adv = counterfactual_advantage(pi, g)
    torch.testing.assert_close((pi * adv).sum(-1), torch.zeros(2, dtype=torch.double))
    torch.testing.assert_close(adv[0], torch.tensor([3.2, -0.8], dtype=torch.double))
