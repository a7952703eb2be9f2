"""Critics: PopArt-rescaled factored critic f_w (B.2.1) and the global taxi critic Q_w (B.2.2)."""

import math

import numpy as np
import pytest
import torch

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.learn.critics import FactoredCritic, TaxiGlobalCritic
from cdec_sumo.learn.loop import count_gradient
from cdec_sumo.learn.policy import obs_layout
from cdec_sumo.scenario import load_scenario

from conftest import scenario_toml

torch.set_num_threads(1)


def _domain(write_scenario, **kw):
    return TaxiDomain(load_scenario(write_scenario(scenario_toml(**kw))))


def _obs(domain, batch=4, seed=0):
    rng = np.random.default_rng(seed)
    n_s = rng.multinomial(domain.fleet_size, domain.initial_distribution(), size=batch)
    d_t = domain.sample_global(rng, batch)[:, 1]
    return torch.as_tensor(domain.observation(n_s, d_t, 1), dtype=torch.float32)


@pytest.mark.parametrize("kind", ["per_state", "shared"])
def test_popart_moves_the_statistics_but_preserves_the_critic_values(write_scenario, kind):
    domain = _domain(write_scenario)
    critic = FactoredCritic(obs_layout(domain), domain.n_states, domain.n_actions, kind=kind)
    obs = _obs(domain)
    critic.update_targets(torch.tensor([1.0, 3.0]), torch.ones(2))  # first batch sets the statistics
    before = critic.values(obs)
    critic.update_targets(torch.tensor([100.0, 300.0]), torch.ones(2))
    assert critic.popart.mu > 2.0
    torch.testing.assert_close(critic.values(obs), before, rtol=1e-4, atol=1e-4)


def test_per_state_critic_has_one_network_per_state(write_scenario):
    domain = _domain(write_scenario)
    critic = FactoredCritic(obs_layout(domain), domain.n_states, domain.n_actions, kind="per_state")
    obs = _obs(domain)
    with torch.no_grad():
        before = critic(obs)
        critic.net[-1].bias[3].add_(5.0)  # change state 3's network only
        diff = (critic(obs) - before).abs().sum((0, 2))
    assert diff[3] > 0 and diff.sum() == diff[3]


def test_global_critic_follows_the_taxi_structure(write_scenario):
    domain = _domain(write_scenario, fleet=100)
    critic = TaxiGlobalCritic(domain).double()
    S, A, Z, H = domain.n_states, domain.n_actions, domain.n_zones, domain.horizon
    rng = np.random.default_rng(0)
    pi = domain.valid / domain.valid.sum(1, keepdims=True)
    n_s = rng.multinomial(100, domain.initial_distribution())
    n_sa = torch.as_tensor(rng.multinomial(n_s, pi), dtype=torch.double)
    dz = torch.full((1, Z), 4.0, dtype=torch.double)
    last = torch.tensor([H - 1])
    # In the last period only f_reward counts: fare * min(d, nhat) per zone minus the move costs.
    nhat = torch.as_tensor(domain.incoming(n_sa.numpy()[None]))
    move_cost = domain.period_kpis(n_sa.numpy()[None], np.full((1, Z, Z), 4.0 / Z))["move_cost"][0]
    expected = (critic.fare_scale * torch.minimum(dz, nhat)).sum() - move_cost
    torch.testing.assert_close(critic(n_sa[None], dz, last)[0], expected, rtol=1e-6, atol=1e-5)
    # The gradient of a zone with more taxis than passengers has no fare part.
    g = count_gradient(critic, n_sa[None], dz, last)[0]
    full = nhat[0] > dz[0]
    for i in range(S):
        for j in range(A):
            if domain.valid[i, j]:
                z = domain.target[i, j]
                want = (0.0 if full[z] else float(critic.fare_scale)) - domain.move_cost[i, z]
                assert float(g[i, j]) == pytest.approx(want, abs=1e-6)
    # Earlier periods add (H - 1 - t) times the per-zone value networks.
    with torch.no_grad():
        assert critic(n_sa[None], dz, torch.tensor([0]))[0] > expected + 1.0


def test_global_critic_calibration_puts_parameters_at_unit_scale(write_scenario):
    domain = _domain(write_scenario)
    critic = TaxiGlobalCritic(domain)
    n_sa = torch.zeros(2, 3, domain.n_states, domain.n_actions)
    n_sa[..., 0] = 5.0
    dz = torch.full((2, 3, domain.n_zones), 2.0)
    reward = torch.full((2, 3), 90.0)
    critic.calibrate(n_sa, dz, reward)
    assert float(critic.fare_scale) == pytest.approx(90.0 * 6 / (6 * 2.0 * domain.n_zones))
    assert float(critic.value_scale) == pytest.approx(90.0 / domain.n_zones)


@pytest.mark.parametrize("smooth,sharpness,fleet,offer,explored",
                         [("all", 0.75, None, "equal", None), ("arrivals", 1.5, None, "equal", None),
                          ("all", 1.5, (0.7, 0.4, 4.0), "equal", None), ("arrivals", 0.75, None, "demand", None),
                          ("all", 1.5, None, "pooled", None), ("all", 0.75, (0.7, 0.4, 4.0), "pooled", None),
                          ("arrivals", 1.5, (0.7, 0.4, 4.0), "pooled", 5.0), ("all", 0.75, None, "demand", 5.0)])
def test_a_calibrated_critic_serves_what_the_calibrated_domain_serves(tmp_path, smooth, sharpness, fleet, offer,
                                                                      explored):
    """Under calibration the global critic's structure is the domain's own service (capacity per
    taxi, a moved taxi's share of it, the moves made, the smooth saturation, the neighbours'
    stage, no capacity beyond the explored crowds), so MCAC's and CCAC's count gradients follow
    the model they learn on; its slopes stay finite where counts are 0."""
    from test_calibration import _calibrated

    rng = np.random.default_rng(4)
    probe = _calibrated(tmp_path, 1.0, 0.0)
    Z, S, A, H = probe.n_zones, probe.n_states, probe.n_actions, probe.horizon
    domain = _calibrated(tmp_path, rng.uniform(0.8, 2.5, Z), rng.uniform(0.2, 0.9, Z), rho=0.4,
                         sharpness=sharpness, made=rng.uniform(0.3, 1.0, Z), smooth=smooth, fleet=fleet, offer=offer,
                         explored=explored)
    critic = TaxiGlobalCritic(domain).double()
    B = 6
    d = domain.sample_global(rng, B)  # [B, H, Z, Z]
    pi = domain.valid / domain.valid.sum(1, keepdims=True)
    for t in range(H):
        n_sa = np.stack([rng.multinomial(rng.multinomial(40, domain.initial_distribution()), pi) for _ in range(B)])
        n_sa[0, 0] = 0  # a zone with no taxis at all
        want = domain.period_kpis(n_sa.astype(float), d[:, t], t)["served"]
        dz = torch.as_tensor(domain.zone_demand(d[:, t]), dtype=torch.double)
        tt = torch.full((B,), t)
        got = critic.flows(torch.as_tensor(n_sa, dtype=torch.double), dz, tt)[1].sum(-1)
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-6)  # (its parameters are float32)
        g = count_gradient(critic, torch.as_tensor(n_sa, dtype=torch.double), dz, tt)
        assert torch.isfinite(g).all()


def test_a_calibrated_critic_keeps_only_the_fitted_parameters_in_its_state(tmp_path):
    """What the calibrated critic derives from the domain (moves made, slot origins) is not in
    its state, so checkpoints written before it had them still load."""
    from test_calibration import _calibrated

    plain = set(TaxiGlobalCritic(_calibrated(tmp_path, 1.0, 0.0)).state_dict())
    thesis = set(TaxiGlobalCritic(TaxiDomain(load_scenario("scenarios/tiny"))).state_dict())
    assert plain == thesis | {"kappa", "beta", "shares"}


@pytest.mark.parametrize("smooth,sharpness,offer,explored", [("all", 0.75, "equal", None),
                                                             ("arrivals", math.inf, "equal", None),
                                                             ("all", 0.75, "demand", None), ("all", 1.5, "pooled", None),
                                                             ("all", 1.5, "pooled", 6.0)])
def test_a_calibrated_critics_next_counts_are_the_domains_expected_next_counts(tmp_path, smooth, sharpness, offer,
                                                                               explored):
    """With its destination split set to the demand's, the global critic's next free counts are
    the calibrated domain's expected next counts ``sum n_sa P``: its taxis leave the zones the
    domain's drivers leave (idle neighbours drive trips a zone has no taxis for; several trips
    per taxi move it once), so MCAC's and CCAC's value part sees where the model's taxis go.
    On the old rule (taxis leaving the passengers' zone, min(served, nhat) of them) this fails."""
    from test_calibration import _calibrated

    rng = np.random.default_rng(7)
    probe = _calibrated(tmp_path, 1.0, 0.0)
    Z, H = probe.n_zones, probe.horizon
    domain = _calibrated(tmp_path, rng.uniform(1.2, 3.0, Z), rng.uniform(0.3, 0.9, Z), rho=0.5,
                         sharpness=sharpness, made=rng.uniform(0.4, 1.0, Z), smooth=smooth, offer=offer,
                         explored=explored)
    assert domain.max_busy == 0
    critic = TaxiGlobalCritic(domain).double()
    B = 8
    d = domain.sample_global(rng, 1)[0]  # [H, Z, Z], the same demand for the whole batch
    with torch.no_grad():
        dz_all = d.sum(-1, keepdims=True)
        q = np.where(dz_all > 0, d / np.maximum(dz_all, 1), 1.0 / Z)
        critic.trans.copy_(torch.as_tensor(np.log(np.maximum(q, 1e-300))))
    pi = domain.valid / domain.valid.sum(1, keepdims=True)
    worst_old = 0.0
    for t in range(H):
        # a skewed fleet: some zones with far more taxis than passengers, some with few
        weights = rng.dirichlet(np.full(Z, 0.4), size=B)
        n_sa = np.stack([rng.multinomial(rng.multinomial(60, w), pi) for w in weights]).astype(float)
        d_t = np.broadcast_to(d[t], (B, Z, Z))
        want = np.einsum("bsa,bsak->bk", n_sa, domain.transition(n_sa, d_t, t))[:, :Z]
        dz = torch.as_tensor(domain.zone_demand(d_t), dtype=torch.double)
        tt = torch.full((B,), t)
        with torch.no_grad():
            nhat, served, got = critic.next_counts(torch.as_tensor(n_sa), dz, tt)
            _, _, leaving, carried, stuck = critic.flows(torch.as_tensor(n_sa), dz, tt)
            split = torch.softmax(critic.trans, -1)[t]
            old = nhat - torch.minimum(served, nhat) + torch.minimum(served, nhat) @ split + stuck
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-6, atol=1e-6)
        worst_old = max(worst_old, float(np.abs(old.numpy() - want).max()))
    assert worst_old > 0.5  # the test tells the two rules apart
    g = count_gradient(critic, torch.as_tensor(n_sa), dz, tt)
    assert torch.isfinite(g).all()
