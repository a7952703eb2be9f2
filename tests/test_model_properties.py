"""Property-based checks (hypothesis): every sampled episode is in Omega, conserves the fleet,
serves no more than requested, and its rewards are SPEC §2's formulas recomputed from counts."""

import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.policies import Greedy, Stay, Uniform
from cdec_sumo.sampler import sample_episodes
from cdec_sumo.scenario import load_scenario
from conftest import scenario_toml


def _recomputed_rewards(scen, n_sa, d, target, valid):
    """SPEC §2 by plain loops over zones: served x mean fare - move cost, and the QoS term."""
    Z = scen.n_zones
    nhat = np.zeros(Z)
    cost = 0.0
    for i in range(Z):  # free states are the first Z
        for j in range(n_sa.shape[1]):
            if valid[i, j] and n_sa[i, j]:
                nhat[target[i, j]] += n_sa[i, j]
                cost += n_sa[i, j] * scen.move_cost[i, target[i, j]]
    local, qos, served = -cost, 0.0, 0.0
    for z in range(Z):
        dz = d[z].sum()
        if dz > 0 and nhat[z] > 0:
            mean_fare = sum(d[z, k] / dz * scen.fare[z, k] for k in range(Z))
            local += nhat[z] * min(dz / nhat[z], 1.0) * mean_fare
            served += nhat[z] * min(dz / nhat[z], 1.0)
        if scen.qos_zones[z]:
            # w_z = w x the average fare of a trip from z over the day (thesis §6.4.1)
            trips = sum(scen.demand_mean[t, z, k] for t in range(scen.horizon) for k in range(Z))
            day_fare = sum(scen.demand_mean[t, z, k] * scen.fare[z, k]
                           for t in range(scen.horizon) for k in range(Z)) / trips if trips > 0 else 0.0
            qos += scen.qos_weight * day_fare * min(0.0, nhat[z] - scen.qos_alpha * dz)
    return local, qos, served


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    nx=st.integers(1, 3), ny=st.integers(1, 3), fleet=st.integers(1, 80), horizon=st.integers(1, 4),
    busy=st.integers(0, 2), period_s=st.sampled_from([240.0, 1800.0]), trips=st.floats(0.0, 60.0),
    max_var=st.floats(0.0, 10.0), qos=st.sampled_from([0.0, 1.0, 10.0]), seed=st.integers(0, 2**16),
    policy=st.sampled_from([Stay(), Uniform(), Greedy()]),
)
def test_sampled_episodes_satisfy_omega_and_reward_formulas(nx, ny, fleet, horizon, busy, period_s, trips,
                                                            max_var, qos, seed, policy):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "s.toml"
        path.write_text(scenario_toml(nx, ny, fleet, horizon, period_s, busy, max_var, trips, qos, seed))
        scen = load_scenario(path)
    dom = TaxiDomain(scen)
    ro = sample_episodes(dom, policy, 2, np.random.default_rng(seed))
    ro.counts.validate(fleet, dom.valid)  # Omega, integrality, non-negativity and the action mask
    assert (ro.counts.n_s.sum(-1) == fleet).all()  # fleet conserved in every period
    for b in range(2):
        for t in range(horizon):
            n_sa, d = ro.counts.n_sa[b, t], ro.demand[b, t]
            local, glob, served = _recomputed_rewards(scen, n_sa, d, dom.target, dom.valid)
            assert np.isclose(ro.reward_local[b, t], local, rtol=1e-9, atol=1e-9)
            assert np.isclose(ro.reward_global[b, t], glob, rtol=1e-9, atol=1e-9)
            kpi = dom.period_kpis(n_sa[None], d[None])
            assert kpi["served"][0] <= kpi["requests"][0] + 1e-9
            assert np.isclose(kpi["served"][0], served)
            # Busy taxis make no choice: all of them take slot 0.
            assert (n_sa[scen.n_zones:, 1:] == 0).all()
