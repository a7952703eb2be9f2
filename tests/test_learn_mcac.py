"""MCAC's closed-form policy gradient (thesis Thm 6.1, Cor. 6.1) against Monte-Carlo estimates."""

import numpy as np
import pytest
import torch

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.learn.critics import TaxiGlobalCritic
from cdec_sumo.learn.loop import count_gradient
from cdec_sumo.learn.mcac import mcac_surrogate
from cdec_sumo.learn.policy import PolicyNet, obs_layout
from cdec_sumo.scenario import load_scenario

from conftest import scenario_toml

torch.set_num_threads(1)


def _setup(write_scenario, fleet, seed=0):
    domain = TaxiDomain(load_scenario(write_scenario(scenario_toml(fleet=fleet, trips=0.6 * fleet))))
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    net = PolicyNet(obs_layout(domain), domain.valid, domain.horizon).double()
    with torch.no_grad():  # a policy far from uniform
        net.net[-1].weight.mul_(20.0)
    t = 2
    n_s = rng.multinomial(fleet, domain.initial_distribution())[None]  # [1, S]
    d_t = domain.sample_global(rng, 1)[:, t]
    obs = torch.as_tensor(domain.observation(n_s, d_t, t))
    return domain, rng, net, n_s, d_t, obs, t


def _grad(scalar, net):
    grads = torch.autograd.grad(scalar, list(net.parameters()), retain_graph=True)
    return torch.cat([g.ravel() for g in grads])


def _sample_action_counts(rng, n_s, pi, K):
    """K draws of n_sa [K, S, A] ~ prod_i Mul(n_s[i], pi[i]) (eq. 6.1)."""
    pi = pi / pi.sum(-1, keepdims=True)
    return rng.multinomial(n_s, pi, size=(K, len(n_s))).astype(float)


def _score_function_gradient(net, logp, n_sa, q):
    """grad E[Q] = E[(Q - mean Q) sum_ij n_sa grad log pi] (eq. 6.3-6.5) over the draws."""
    weight = torch.as_tensor(((q - q.mean())[:, None, None] * n_sa).mean(0))
    return _grad((weight * logp).sum(), net)


def _assert_same_direction_and_size(g_cf, g_mc, tol):
    cos = float(g_cf @ g_mc / (g_cf.norm() * g_mc.norm()))
    ratio = float(g_mc.norm() / g_cf.norm())
    assert cos > 1 - tol and abs(ratio - 1) < 3 * tol, (cos, ratio)


def test_theorem_6_1_closed_form_equals_monte_carlo_for_a_linear_critic(write_scenario):
    domain, rng, net, n_s, _, obs, t = _setup(write_scenario, fleet=20)
    logp = net(obs, torch.tensor([t]))[0]  # [S, A]
    f = torch.as_tensor(rng.normal(0, 1, logp.shape) * domain.valid)  # Q = sum n_sa f + b(n_s)
    g_cf = _grad(mcac_surrogate(logp.exp(), torch.as_tensor(n_s[0], dtype=torch.double), f), net)  # eq. 6.9
    n_sa = _sample_action_counts(rng, n_s[0], logp.exp().detach().numpy(), 200_000)
    q = (n_sa * f.numpy()).sum((1, 2)) + 7.0
    _assert_same_direction_and_size(g_cf, _score_function_gradient(net, logp, n_sa, q), tol=0.01)


def test_theorem_6_1_fails_with_a_wrong_critic(write_scenario):
    # The same comparison can fail: the closed form with another f is not the MC gradient of Q.
    domain, rng, net, n_s, _, obs, t = _setup(write_scenario, fleet=20)
    logp = net(obs, torch.tensor([t]))[0]
    f = torch.as_tensor(rng.normal(0, 1, logp.shape) * domain.valid)
    g_wrong = _grad(mcac_surrogate(logp.exp(), torch.as_tensor(n_s[0], dtype=torch.double), -f), net)
    n_sa = _sample_action_counts(rng, n_s[0], logp.exp().detach().numpy(), 50_000)
    g_mc = _score_function_gradient(net, logp, n_sa, (n_sa * f.numpy()).sum((1, 2)))
    assert float(g_wrong @ g_mc) < 0


@pytest.mark.parametrize("fleet", [5000])
def test_corollary_6_1_mcac_gradient_matches_monte_carlo_of_the_global_critic(write_scenario, fleet):
    domain, rng, net, n_s, d_t, obs, t = _setup(write_scenario, fleet=fleet)
    torch.manual_seed(1)
    critic = TaxiGlobalCritic(domain).double()
    with torch.no_grad():  # an arbitrary, clearly non-linear critic
        for p in critic.parameters():
            p.add_(torch.randn_like(p))
        critic.fare_scale.fill_(5.0)
        critic.value_scale.fill_(2.0)
    dz = torch.as_tensor(domain.zone_demand(d_t), dtype=torch.double)  # [1, Z]
    tt = torch.tensor([t])
    logp = net(obs, tt)[0]
    pi = logp.exp()
    n_s_t = torch.as_tensor(n_s[0], dtype=torch.double)
    n_star = (n_s_t[:, None] * pi).detach()  # Prop. 6.2
    g_q = count_gradient(critic, n_star[None], dz, tt)[0]
    g_cf = _grad(mcac_surrogate(pi, n_s_t, g_q), net)  # Cor. 6.1
    n_sa = _sample_action_counts(rng, n_s[0], pi.detach().numpy(), 100_000)
    with torch.no_grad():
        q = critic(torch.as_tensor(n_sa), dz.expand(len(n_sa), -1), tt.expand(len(n_sa))).numpy()
    _assert_same_direction_and_size(g_cf, _score_function_gradient(net, logp, n_sa, q), tol=0.02)
