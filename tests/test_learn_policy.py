"""The shared torch policy: masked soft-max, layer norm on counts, open loop, numpy wrapper."""

import numpy as np
import torch

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.learn.policy import PolicyNet, TorchPolicy, obs_layout
from cdec_sumo.sampler import sample_episodes
from cdec_sumo.scenario import load_scenario

from conftest import scenario_toml

torch.set_num_threads(1)


def _domain(write_scenario, **kw):
    return TaxiDomain(load_scenario(write_scenario(scenario_toml(**kw))))


def _obs(domain, t=1, scale=1, seed=0):
    rng = np.random.default_rng(seed)
    n_s = rng.multinomial(domain.fleet_size, domain.initial_distribution(), size=2) * scale
    d_t = domain.sample_global(rng, 2)[:, t] * scale
    return n_s, d_t, domain.observation(n_s, d_t, t)


def test_layout_names_the_taxi_observation_columns(write_scenario):
    domain = _domain(write_scenario, max_busy=2)
    layout = obs_layout(domain)
    _, _, obs = _obs(domain, t=3)
    s0, s1 = layout.state
    p0, p1 = layout.period
    assert layout.dim == domain.obs_dim and s0 == 0 and p1 == domain.obs_dim
    np.testing.assert_array_equal(obs[..., s0:s1].sum(-1), 2.0)  # zone one-hot + busy one-hot
    np.testing.assert_array_equal(obs[..., p0:p1].argmax(-1), 3)
    assert layout.counts == (s1, p0)


def test_policy_puts_no_probability_on_invalid_slots(write_scenario):
    domain = _domain(write_scenario, max_busy=1)
    torch.manual_seed(0)
    policy = TorchPolicy(PolicyNet(obs_layout(domain), domain.valid, domain.horizon))
    n_s, d_t, obs = _obs(domain)
    pi = policy.probs(domain, obs, n_s, d_t, 1)
    np.testing.assert_allclose(pi.sum(-1), 1.0)
    assert np.all(pi[:, ~domain.valid] == 0) and np.all(pi[:, domain.valid] > 0)
    np.testing.assert_array_equal(pi[:, domain.n_zones:, 0], 1.0)  # a busy taxi keeps driving


def test_layer_norm_makes_the_policy_blind_to_the_scale_of_counts(write_scenario):
    domain = _domain(write_scenario)
    net = PolicyNet(obs_layout(domain), domain.valid, domain.horizon)
    t = torch.tensor([1, 1])
    _, _, small = _obs(domain)
    _, _, large = _obs(domain, scale=10)
    a, b = (net(torch.as_tensor(o, dtype=torch.float32), t) for o in (small, large))
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    _, _, other = _obs(domain, seed=1)
    assert not torch.allclose(a, net(torch.as_tensor(other, dtype=torch.float32), t))


def test_open_loop_policy_depends_on_state_and_period_only(write_scenario):
    domain = _domain(write_scenario)
    net = PolicyNet(obs_layout(domain), domain.valid, domain.horizon, open_loop=True)
    _, _, a = _obs(domain, seed=0)
    _, _, b = _obs(domain, seed=1)
    t = torch.tensor([1, 1])
    la, lb = (net(torch.as_tensor(o, dtype=torch.float32), t) for o in (a, b))
    torch.testing.assert_close(la, lb)
    assert not torch.allclose(la, net(torch.as_tensor(a, dtype=torch.float32), torch.tensor([2, 2])))


def test_a_learned_policy_drives_the_sampler_within_omega(write_scenario):
    domain = _domain(write_scenario, max_busy=1)
    policy = TorchPolicy(PolicyNet(obs_layout(domain), domain.valid, domain.horizon))
    ro = sample_episodes(domain, policy, 3, np.random.default_rng(0))
    ro.counts.validate(domain.fleet_size, domain.valid)
