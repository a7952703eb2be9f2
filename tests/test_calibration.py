"""The calibrated count model (cdec_sumo.calibration): a count model still, the thesis model at
kappa = 1 and beta = 0, and ``fit`` recovers parameters from data the model made itself."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest

from cdec_sumo.calibration import (Calibration, Observations, drivers, fit, fit_made, fleet_factor, load_calibration,
                                   neighbour_shares, predict, present, save_calibration, service, smooth_min)
from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.errors import InputError
from cdec_sumo.policies import Greedy, Mixture, Uniform
from cdec_sumo.sampler import sample_episodes
from cdec_sumo.scenario import load_scenario

from test_sampler import _agreement_pvalues


def _calibrated(tmp_path, kappa, beta, rho=1.0, sharpness=math.inf, made=None, smooth="all", fleet=None,
                offer="equal", explored=None, **overrides) -> TaxiDomain:
    """The tiny scenario calibrated with these parameters (``fleet``: the fleet stage's (K, eta, p);
    ``offer``: the neighbours' offer; ``explored``: the most taxis per zone it credits)."""
    scen = load_scenario("scenarios/tiny", **overrides)
    shape = (scen.horizon, scen.n_zones)
    stage = {} if fleet is None else dict(zip(("fleet_trips", "move_time", "fleet_sharpness"), fleet))
    cal = Calibration(list(scen.zone_ids), np.broadcast_to(np.asarray(kappa, float), shape).copy(),
                      np.broadcast_to(np.asarray(beta, float), (scen.n_zones,)).copy(), rho=rho, sharpness=sharpness,
                      made=None if made is None else np.broadcast_to(np.asarray(made, float), shape).copy(),
                      smooth=smooth, offer=offer, **stage,
                      explored=None if explored is None else np.broadcast_to(np.asarray(explored, float),
                                                                             (scen.n_zones,)).copy())
    path = tmp_path / "calibration.toml"
    save_calibration(cal, path)
    return TaxiDomain(dataclasses.replace(scen, calibration=path))


def test_file_round_trip_and_bad_files(tmp_path):
    scen = load_scenario("scenarios/tiny")
    rng = np.random.default_rng(0)
    cal = Calibration(list(scen.zone_ids), rng.uniform(0.5, 3, (scen.horizon, scen.n_zones)),
                      rng.uniform(0, 1, scen.n_zones), {"scenario": "tiny", "fit_seeds": [0, 1]}, rho=0.35,
                      sharpness=1.5)
    save_calibration(cal, tmp_path / "c.toml")
    back = load_calibration(tmp_path / "c.toml", list(scen.zone_ids), scen.horizon)
    np.testing.assert_allclose(back.kappa, cal.kappa, rtol=1e-5)
    np.testing.assert_allclose(back.beta, cal.beta, rtol=1e-5)
    assert back.rho == pytest.approx(0.35) and back.sharpness == 1.5 and back.made is None
    cal.made = rng.uniform(0.2, 1.0, (scen.horizon, scen.n_zones))
    save_calibration(cal, tmp_path / "a.toml")
    np.testing.assert_allclose(load_calibration(tmp_path / "a.toml", list(scen.zone_ids), scen.horizon).made,
                               cal.made, rtol=1e-5)
    bad = (tmp_path / "a.toml").read_text().replace("made = [\n  [", "made = [\n  [1.5, ", 1)
    assert bad != (tmp_path / "a.toml").read_text()
    (tmp_path / "bad_made.toml").write_text(bad)
    with pytest.raises(InputError, match="made"):
        load_calibration(tmp_path / "bad_made.toml", list(scen.zone_ids), scen.horizon)
    cal.made = None
    assert back.meta["fit_seeds"] == [0, 1]
    with pytest.raises(InputError, match="zones"):
        load_calibration(tmp_path / "c.toml", list(scen.zone_ids)[::-1], scen.horizon)
    with pytest.raises(InputError, match="periods"):
        load_calibration(tmp_path / "c.toml", list(scen.zone_ids), scen.horizon + 1)
    text = (tmp_path / "c.toml").read_text()
    (tmp_path / "neg.toml").write_text(text.replace("beta = [", "beta = [-1, "))
    with pytest.raises(InputError, match="beta"):
        load_calibration(tmp_path / "neg.toml", list(scen.zone_ids), scen.horizon)
    (tmp_path / "rho.toml").write_text(text.replace("rho = 0.35", "rho = 1.5"))
    with pytest.raises(InputError, match="rho"):
        load_calibration(tmp_path / "rho.toml", list(scen.zone_ids), scen.horizon)
    (tmp_path / "p.toml").write_text(text.replace("sharpness = 1.5", "sharpness = 0"))
    with pytest.raises(InputError, match="sharpness"):
        load_calibration(tmp_path / "p.toml", list(scen.zone_ids), scen.horizon)
    (tmp_path / "hard.toml").write_text(text.replace("sharpness = 1.5", "sharpness = inf"))
    assert load_calibration(tmp_path / "hard.toml", list(scen.zone_ids), scen.horizon).sharpness == math.inf
    (tmp_path / "sm.toml").write_text(text.replace('smooth = "all"', 'smooth = "some"'))
    with pytest.raises(InputError, match="smooth"):
        load_calibration(tmp_path / "sm.toml", list(scen.zone_ids), scen.horizon)
    cal.smooth = "arrivals"
    save_calibration(cal, tmp_path / "arr.toml")
    assert load_calibration(tmp_path / "arr.toml", list(scen.zone_ids), scen.horizon).smooth == "arrivals"
    cal.smooth = "all"
    assert back.fleet() is None and "fleet_trips" not in text  # no fleet stage: none written
    assert back.offer == "equal" and "offer" not in text  # the equal offer: not written (files before it read so)
    cal.offer = "demand"
    save_calibration(cal, tmp_path / "offer.toml")
    assert load_calibration(tmp_path / "offer.toml", list(scen.zone_ids), scen.horizon).offer == "demand"
    cal.offer = "pooled"
    save_calibration(cal, tmp_path / "pooled.toml")
    assert load_calibration(tmp_path / "pooled.toml", list(scen.zone_ids), scen.horizon).offer == "pooled"
    cal.offer = "demand"
    (tmp_path / "bad_offer.toml").write_text((tmp_path / "offer.toml").read_text().replace('"demand"', '"nearest"'))
    with pytest.raises(InputError, match="offer"):
        load_calibration(tmp_path / "bad_offer.toml", list(scen.zone_ids), scen.horizon)
    cal.offer = "equal"
    cal.fleet_trips, cal.move_time, cal.fleet_sharpness = 1.25, 0.35, 16.0
    save_calibration(cal, tmp_path / "fleet.toml")
    assert load_calibration(tmp_path / "fleet.toml", list(scen.zone_ids), scen.horizon).fleet() == (1.25, 0.35, 16.0)
    fleet_text = (tmp_path / "fleet.toml").read_text()
    for old, new, key in (("move_time = 0.35", "move_time = 1.5", "move_time"),
                          ("fleet_trips = 1.25", "fleet_trips = -1", "fleet_trips"),
                          ("fleet_sharpness = 16", 'fleet_sharpness = "sharp"', "fleet_sharpness"),
                          ("move_time = 0.35\n", "", "move_time")):  # (one of the three missing)
        assert old in fleet_text
        (tmp_path / "bad_fleet.toml").write_text(fleet_text.replace(old, new))
        with pytest.raises(InputError, match=key):
            load_calibration(tmp_path / "bad_fleet.toml", list(scen.zone_ids), scen.horizon)
    assert back.explored is None and "explored" not in text  # files before it: no bound
    cal.explored = rng.uniform(1, 9, scen.n_zones)
    save_calibration(cal, tmp_path / "explored.toml")
    np.testing.assert_allclose(load_calibration(tmp_path / "explored.toml", list(scen.zone_ids), scen.horizon).explored,
                               cal.explored, rtol=1e-5)
    (tmp_path / "bad_explored.toml").write_text((tmp_path / "explored.toml").read_text().replace("explored = [",
                                                                                               "explored = [-2, "))
    with pytest.raises(InputError, match="explored"):
        load_calibration(tmp_path / "bad_explored.toml", list(scen.zone_ids), scen.horizon)
    (tmp_path / "junk.toml").write_text("kappa = [")
    with pytest.raises(InputError, match="cannot read"):
        load_calibration(tmp_path / "junk.toml", list(scen.zone_ids), scen.horizon)


def test_a_checkpoint_does_not_load_after_its_calibration_changed(tmp_path):
    from cdec_sumo.learn.algorithms import make_learner
    from cdec_sumo.learn.checkpoint import load_policy, save_checkpoint
    from cdec_sumo.learn.hparams import HyperParams
    from cdec_sumo.learn.loop import run

    dom = _calibrated(tmp_path, 2.0, 0.5)
    learner = make_learner("fafc", dom, HyperParams(batch=2), seed=0)
    list(run(learner, iters=1))
    path = save_checkpoint(tmp_path / "c.pt", learner, dom.scenario)
    load_policy(path, dom.scenario, dom)  # the same calibration: loads
    again = _calibrated(tmp_path, 2.0, 0.5)  # rewritten with the same numbers: still the same bytes
    load_policy(path, again.scenario, again)
    other = _calibrated(tmp_path, 3.0, 0.5)  # recalibrated under the same path
    with pytest.raises(InputError) as err:
        load_policy(path, other.scenario, other)
    assert err.value.field == "scenario.calibration_sha256" and "train again" in str(err.value)


def test_thesis_parameters_give_the_thesis_model_exactly(tmp_path):
    """kappa = 1, beta = 0: the same counts, rewards and KPIs as the scenario with no [calibration]."""
    plain = TaxiDomain(load_scenario("scenarios/tiny"))
    assert plain.calibration is None
    same = _calibrated(tmp_path, 1.0, 0.0)
    for policy in (Uniform(), Greedy()):
        a = sample_episodes(plain, policy, 8, np.random.default_rng(3))
        b = sample_episodes(same, policy, 8, np.random.default_rng(3))
        np.testing.assert_array_equal(a.counts.n_sas, b.counts.n_sas)
        np.testing.assert_allclose(a.reward_local, b.reward_local, rtol=1e-12)
        for t in range(plain.horizon):
            ka = plain.period_kpis(a.counts.n_sa[:, t], a.demand[:, t], t)
            kb = same.period_kpis(b.counts.n_sa[:, t], b.demand[:, t], t)
            np.testing.assert_allclose(ka["served"], kb["served"], rtol=1e-12)


def test_calibration_changes_the_model(tmp_path):
    """More capacity serves more (the test above would pass for a calibration that did nothing)."""
    plain = TaxiDomain(load_scenario("scenarios/tiny", fleet_size=20))
    more = _calibrated(tmp_path, 2.0, 0.5, fleet_size=20)
    a = sample_episodes(plain, Uniform(), 16, np.random.default_rng(3))
    b = sample_episodes(more, Uniform(), 16, np.random.default_rng(3))
    served = [sum(d.period_kpis(r.counts.n_sa[:, t], r.demand[:, t], t)["served"].sum() for t in range(d.horizon))
              for d, r in ((plain, a), (more, b))]
    assert served[1] > 1.3 * served[0]


@pytest.mark.parametrize("busy, made, fleet, offer, explored", [(0, False, False, "equal", False),
                                                                (2, False, False, "equal", False),
                                                                (0, True, False, "equal", False),
                                                                (2, True, False, "equal", False),
                                                                (0, True, True, "equal", False),
                                                                (2, True, False, "demand", False),
                                                                (2, True, True, "pooled", False),
                                                                (0, True, False, "pooled", True)],
                         ids=["C=0", "C=2", "C=0-made", "C=2-made", "C=0-made-fleet", "C=2-made-demand",
                              "C=2-made-fleet-pooled", "C=0-made-pooled-explored"])
def test_calibrated_sampler_matches_agent_based_in_distribution(tmp_path, busy, made, fleet, offer, explored):
    """(``made``: moves not all made, a share per period and zone; with the "arrivals" form.
    ``fleet``: with a fleet stage that binds, 0.6 trips per taxi there less 0.4 a move.
    ``offer``: the neighbours' offer split by their unmet passengers. ``explored``: no capacity
    credited beyond 4 taxis a zone, which binds.)"""
    kw = dict(max_busy_periods=2, period_s=240.0) if busy else {}
    rng = np.random.default_rng(1)
    kappa, beta = rng.uniform(0.8, 2.5, 9), rng.uniform(0.2, 0.9, 9)
    H = load_scenario("scenarios/tiny").horizon
    domain = _calibrated(tmp_path, kappa, beta, rho=0.5, sharpness=1.5, fleet_size=30,
                         made=rng.uniform(0.3, 1.0, (H, 9)) if made else None,
                         smooth="arrivals" if made else "all", fleet=(0.6, 0.4, 4.0) if fleet else None, offer=offer,
                         explored=4.0 if explored else None, **kw)
    if explored:  # the bound binds: crowds of more than 4 taxis, and less served than without it
        ro = sample_episodes(domain, Greedy(), 4, np.random.default_rng(0))
        n_sa, d_t = ro.counts.n_sa[:, 1].astype(float), ro.demand[:, 1]
        assert (domain.incoming(n_sa) > 4).any()
        free = TaxiDomain(domain.scenario)
        free.calibration = dataclasses.replace(domain.calibration, explored=None)
        assert domain._pickup(n_sa, d_t, 1)[4].sum() < free._pickup(n_sa, d_t, 1)[4].sum()
    if fleet:  # the stage binds: it serves less than the zones' service alone
        ro = sample_episodes(domain, Greedy(), 4, np.random.default_rng(0))
        n_sa, d_t = ro.counts.n_sa[:, 1].astype(float), ro.demand[:, 1]
        assert domain._pickup(n_sa, d_t, 1)[4].sum() < 0.95 * _without_fleet(domain)._pickup(n_sa, d_t, 1)[4].sum()
    pvals = _agreement_pvalues(domain, Greedy(), episodes=600, seed=11)
    assert pvals.min() > 1e-3 / len(pvals), f"min p = {pvals.min():.2g} over {len(pvals)} tests"


def _without_fleet(domain: TaxiDomain) -> TaxiDomain:
    """The same calibrated domain with no fleet stage."""
    other = TaxiDomain(domain.scenario)
    other.calibration = dataclasses.replace(domain.calibration, fleet_trips=math.inf)
    return other


@pytest.mark.parametrize("fleet, offer, explored", [(None, "equal", None), ((0.8, 0.5, 2.0), "equal", None),
                                                   (None, "demand", None), ((0.8, 0.5, 2.0), "pooled", None),
                                                   (None, "pooled", 3.0)],
                         ids=["zones", "fleet", "demand", "fleet-pooled", "pooled-explored"])
def test_calibrated_episodes_are_in_omega(tmp_path, fleet, offer, explored):
    rng = np.random.default_rng(2)
    kappa, beta = rng.uniform(0.5, 3.0, 9), rng.uniform(0, 1, 9)
    domain = _calibrated(tmp_path, kappa, beta, fleet_size=40, max_busy_periods=1, period_s=600.0,
                         made=rng.uniform(0.2, 1.0, 9), fleet=fleet, offer=offer, explored=explored)
    ro = sample_episodes(domain, Mixture(0.5), 8, np.random.default_rng(4))
    ro.counts.validate(40, domain.valid)
    # The transition of every (state, action) is a distribution, and the served trips never
    # exceed the demand nor the capacity.
    for t in range(domain.horizon):
        P = domain.transition(ro.counts.n_sa[:, t].astype(float), ro.demand[:, t], t)
        np.testing.assert_allclose(P.sum(-1)[:, domain.valid], 1.0, atol=1e-9)
        served = domain._pickup(ro.counts.n_sa[:, t].astype(float), ro.demand[:, t], t)[4]
        assert (served <= domain.zone_demand(ro.demand[:, t]) + 1e-9).all()


def test_smooth_min_is_the_minimum_at_infinite_sharpness_and_never_above_it():
    rng = np.random.default_rng(3)
    a, b = rng.poisson(4, 200).astype(float), rng.poisson(4, 200).astype(float)
    np.testing.assert_array_equal(smooth_min(a, b), np.minimum(a, b))
    with np.errstate(divide="ignore", invalid="ignore"):  # p = 1: a b / (a + b), 0 where both are 0
        np.testing.assert_allclose(smooth_min(a, b, 1.0), np.where(a + b > 0, a * b / (a + b), 0.0))
    for p in (0.5, 2.0, 8.0):
        m = smooth_min(a, b, p)
        assert (m <= np.minimum(a, b) + 1e-12).all() and (m >= 0).all() and (m[(a == 0) | (b == 0)] == 0).all()
    # sharper is closer to the minimum
    assert (smooth_min(a, b, 8.0) >= smooth_min(a, b, 2.0) - 1e-12).all()
    # a calibrated service with a finite sharpness still conserves trips
    scen = load_scenario("scenarios/tiny")
    W = neighbour_shares(scen.neighbors, scen.n_zones)
    nhat, dz = rng.poisson(5, (50, scen.n_zones)).astype(float), rng.poisson(7, (50, scen.n_zones)).astype(float)
    kappa = rng.uniform(0.5, 2, scen.n_zones)
    sv = service(nhat, dz, kappa, rng.uniform(0, 1, scen.n_zones), W, sharpness=1.0)
    np.testing.assert_allclose(sv.served_by.sum(-1), sv.served.sum(-1))
    np.testing.assert_allclose(sv.used.sum(-1), sv.served_by - sv.own)
    assert (sv.served_by <= kappa * nhat + 1e-9).all() and (sv.served <= dz + 1e-9).all()


def test_service_conserves_trips():
    """Trips served by the taxis of each zone add up to the passengers served; no zone's taxis
    serve more than their capacity."""
    rng = np.random.default_rng(0)
    scen = load_scenario("scenarios/tiny")
    W = neighbour_shares(scen.neighbors, scen.n_zones)
    nhat = rng.poisson(5, (50, scen.n_zones)).astype(float)
    dz = rng.poisson(7, (50, scen.n_zones)).astype(float)
    kappa = rng.uniform(0.5, 2, scen.n_zones)
    sv = service(nhat, dz, kappa, rng.uniform(0, 1, scen.n_zones), W)
    np.testing.assert_allclose(sv.served_by.sum(-1), sv.served.sum(-1))
    assert (sv.served_by <= kappa * nhat + 1e-9).all() and (sv.served <= dz + 1e-9).all()


def test_trips_a_zone_has_no_taxis_for_are_driven_by_idle_taxis_nearby():
    """Two neighbour zones: A has 2 taxis and 10 passengers, and capacity for them all
    (kappa 5); B has 10 idle taxis. A's 2 taxis drive one trip each; B's idle taxis are offered
    where trips are left (A, not B, which has no passengers) and drive the other 8. So 10
    taxis end where A's passengers go, not 2 (as when A's taxis had all 10 trips), and the
    passengers served are the service's 10. With 5 idle taxis in B, B's 5 drive 5 and A's
    taxis serve the other 3 as extra trips."""
    W = np.array([[0.0, 1.0], [1.0, 0.0]])
    nhat, dz = np.array([[2.0, 10.0]]), np.array([[10.0, 0.0]])
    sv = service(nhat, dz, np.array([5.0, 5.0]), np.zeros(2), W)
    assert sv.served.tolist() == [[10.0, 0.0]]
    trips, work = drivers(nhat, sv, W)
    np.testing.assert_allclose(trips[0], [[2.0, 0.0], [8.0, 0.0]])  # A's 2 taxis drive 2 trips, B's 8 taxis 8
    np.testing.assert_allclose(work[0], [2.0, 8.0])
    nhat = np.array([[2.0, 5.0]])
    trips, work = drivers(nhat, service(nhat, dz, np.array([5.0, 5.0]), np.zeros(2), W), W)
    np.testing.assert_allclose(trips[0], [[5.0, 0.0], [5.0, 0.0]])  # A's 2 taxis drive 5 trips, B's 5 taxis 5
    np.testing.assert_allclose(work[0], [2.0, 5.0])


def test_idle_taxis_go_where_trips_are_left_not_where_none_are():
    """Three zones in a row, A - B - C: A and C each have 1 taxi and 6 passengers (kappa 6),
    B has 4 idle taxis and no passengers. B's idle taxis are offered to A and C in proportion
    to what is left there (5 each), none to B itself: they drive 4 of the 10 trips left, 2 in
    A and 2 in C (offered equally to A, B and C they would drive 4 x 2/3, a third left idle)."""
    W = neighbour_shares([[1], [0, 2], [1]], 3)
    nhat, dz = np.array([[1.0, 4.0, 1.0]]), np.array([[6.0, 0.0, 6.0]])
    sv = service(nhat, dz, np.full(3, 6.0), np.zeros(3), W)
    trips, work = drivers(nhat, sv, W)
    np.testing.assert_allclose(trips[0, 1], [2.0, 0.0, 2.0])
    np.testing.assert_allclose(work[0], [1.0, 4.0, 1.0])
    np.testing.assert_allclose(trips.sum(-2)[0], [6.0, 0.0, 6.0])  # every served trip is driven


def test_drivers_keep_every_served_trip_and_one_taxi_per_trip():
    """Random periods: the trips driven add up to the service's (per passenger zone and per taxi
    zone), no zone's taxis drive more trips than it has taxis (beyond ``R``, which only a zone
    whose every taxi drives has), and the thesis parameters give the service itself."""
    rng = np.random.default_rng(7)
    scen = load_scenario("scenarios/tiny")
    Z = scen.n_zones
    W = neighbour_shares(scen.neighbors, Z)
    nhat, dz = rng.poisson(3, (200, Z)).astype(float), rng.poisson(6, (200, Z)).astype(float)
    sv = service(nhat, dz, rng.uniform(0.5, 4, Z), rng.uniform(0, 1, Z), W, rng.uniform(0, 1, Z), sharpness=2.0)
    trips, work = drivers(nhat, sv, W)
    assert (trips >= -1e-12).all()
    np.testing.assert_allclose(trips.sum(-2), sv.served, atol=1e-9)
    np.testing.assert_allclose(trips.sum((-1, -2)), sv.served_by.sum(-1), atol=1e-9)
    assert (work <= nhat + 1e-9).all() and (work <= trips.sum(-1) + 1e-9).all()
    several = trips.sum(-1) > work + 1e-9  # taxis that drive extra trips: only where every taxi drives
    np.testing.assert_allclose(work[several], nhat[several])
    assert several.any()
    assert (work > np.minimum(sv.served_by, nhat) + 1e-6).any()  # some idle taxis drove a neighbour's trip
    thesis = service(nhat, dz, np.ones(Z), np.zeros(Z), W)
    trips1, work1 = drivers(nhat, thesis, W)
    np.testing.assert_allclose(trips1, np.eye(Z) * np.minimum(nhat, dz)[..., None])
    np.testing.assert_allclose(work1, np.minimum(nhat, dz))


def test_citywide_stage_conserves_trips_and_matches_what_the_city_can_serve():
    """With gamma = 1 and a neighbourless city (beta = 0) every passenger the city's idle taxis
    can take (one far trip each) is served, wherever the taxis are; gamma = 0 is the two-stage
    service."""
    rng = np.random.default_rng(1)
    scen = load_scenario("scenarios/tiny")
    Z = scen.n_zones
    W = neighbour_shares(scen.neighbors, Z)
    nhat = rng.poisson(4, (40, Z)).astype(float)
    dz = rng.poisson(5, (40, Z)).astype(float)
    kappa, beta = rng.uniform(0.5, 2, Z), np.zeros(Z)
    sv = service(nhat, dz, kappa, beta, W, np.ones(Z))
    own = np.minimum(dz, kappa * nhat)  # each zone's own service (p = inf: the hard minimum)
    idle = (kappa * nhat - own) / np.maximum(kappa, 1.0)  # one trip across the city per idle taxi at most
    np.testing.assert_allclose(sv.own, own)
    np.testing.assert_allclose(sv.served.sum(-1), own.sum(-1) + np.minimum((dz - own).sum(-1), idle.sum(-1)))
    np.testing.assert_allclose(sv.served_by.sum(-1), sv.served.sum(-1))
    assert (sv.served_by <= kappa * nhat + 1e-9).all() and (sv.served <= dz + 1e-9).all()
    far = sv.served_by - own  # the far trips each zone's taxis drive: at most one per idle taxi
    assert (far <= idle + 1e-9).all() and (far > 1e-9).any()
    b = rng.uniform(0, 1, Z)
    np.testing.assert_allclose(service(nhat, dz, kappa, b, W, np.zeros(Z)).used, service(nhat, dz, kappa, b, W).used)


@pytest.mark.parametrize("citywide", [False, True])
def test_service_without_zone_pairs_serves_the_same(citywide):
    """The fit's fast path (no [B, Z, Z] pairs) serves what the full service serves, and the
    pairs account for every trip a zone's taxis serve outside their zone."""
    rng = np.random.default_rng(2)
    scen = load_scenario("scenarios/tiny")
    Z = scen.n_zones
    W = neighbour_shares(scen.neighbors, Z)
    nhat, dz = rng.poisson(4, (30, Z)).astype(float), rng.poisson(6, (30, Z)).astype(float)
    args = (nhat, dz, rng.uniform(0.3, 2, Z), rng.uniform(0, 1, Z), W, rng.uniform(0, 1, Z) if citywide else None)
    full, fast = service(*args), service(*args, pairs=False)
    assert fast.used is None
    np.testing.assert_allclose(fast.served, full.served)
    np.testing.assert_allclose(fast.served_by, full.served_by)
    np.testing.assert_allclose(full.used.sum(-1), full.served_by - full.own)
    np.testing.assert_allclose(full.used.sum(-2), full.cross)


@pytest.mark.parametrize("smooth,sharpness,fleet,offer", [
    ("all", 2.0, None, "equal"), ("arrivals", 1.5, None, "equal"), ("all", math.inf, None, "equal"),
    ("all", 2.0, (0.9, 0.4, 4.0), "equal"), ("arrivals", math.inf, (1.05, 0.3, math.inf), "equal"),
    ("all", 2.0, None, "demand"), ("arrivals", math.inf, (0.9, 0.4, 4.0), "demand"),
    ("all", 2.0, None, "pooled"), ("all", math.inf, (0.9, 0.4, 4.0), "pooled")])
def test_one_zones_search_gives_the_whole_citys_error(smooth, sharpness, fleet, offer):
    """The fit varies one zone's kappa or beta at a time and recomputes only the zones that
    changes (``_OneZone``): its errors are those of the whole city's service, candidate by
    candidate (with a fleet stage too, which scales every zone by the record's factor; with the
    demand offer, whose split a zone's unmet passengers change two zones away; with the pooled
    stage, whose split a zone's pull changes two zones away)."""
    from cdec_sumo.calibration import _OneZone, _served_loss

    rng = np.random.default_rng(5)
    scen = load_scenario("scenarios/grid9")
    Z, R = scen.n_zones, 12
    W = neighbour_shares(scen.neighbors, Z)
    nhat = rng.poisson(4, (R, Z)).astype(float)
    obs = Observations(t=np.arange(R) % 3, nhat=nhat, d=rng.poisson(5, (R, Z)).astype(float),
                       own=rng.poisson(3, (R, Z)).astype(float), cross=rng.poisson(1, (R, Z)).astype(float),
                       moved=np.floor(nhat * rng.uniform(0, 1, (R, Z))))
    kappa, beta, rho = rng.uniform(0.3, 3, (R, Z)), rng.uniform(0, 1, Z), 0.6
    one = _OneZone(obs, kappa, beta, W, rho, sharpness, smooth, fleet, offer)
    if fleet is not None:  # the stage binds, so the check means something
        zonal = service(obs.nhat, obs.d, kappa, beta, W, moved=obs.moved, rho=rho, sharpness=sharpness, smooth=smooth)
        f = fleet_factor(zonal.served.sum(-1), nhat.sum(-1), obs.moved.sum(-1), *fleet)
        assert (f < 0.99).any()
    grid = np.linspace(0.1, 4, 7)
    for z in (0, 40, Z - 1):
        kk = np.broadcast_to(kappa, (len(grid), R, Z)).copy()
        kk[:, :, z] = grid[:, None] * kappa[None, :, z]
        np.testing.assert_allclose(one.kappa(z, grid[:, None] * kappa[None, :, z]),
                                   _served_loss(obs, kk, beta[None, None], W, rho=rho, sharpness=sharpness, smooth=smooth,
                                                fleet=fleet, offer=offer), rtol=1e-9)
        bb = np.broadcast_to(beta, (len(grid), Z)).copy()
        bb[:, z] = grid / 4
        np.testing.assert_allclose(one.beta_of(z, grid / 4),
                                   _served_loss(obs, kappa[None], bb[:, None, :], W, rho=rho, sharpness=sharpness,
                                                smooth=smooth, fleet=fleet, offer=offer), rtol=1e-9)

@pytest.mark.parametrize("moves", [True, False])
def test_the_fits_progress_counts_every_sweep(moves):
    """``fit`` reports each sweep once, and :func:`fit_sweeps` knows how many (the bar's total)."""
    from cdec_sumo.calibration import SCREENED, fit_sweeps

    rng = np.random.default_rng(3)
    scen = load_scenario("scenarios/tiny")
    Z, R = scen.n_zones, 8
    nhat = rng.poisson(4, (R, Z)).astype(float)
    obs = Observations(t=np.arange(R) % scen.horizon, nhat=nhat, d=rng.poisson(5, (R, Z)).astype(float),
                       own=rng.poisson(3, (R, Z)).astype(float), cross=rng.poisson(1, (R, Z)).astype(float),
                       moved=np.floor(nhat / 2) if moves else None)
    calls = []
    fit(obs, scen.horizon, neighbour_shares(scen.neighbors, Z), list(scen.zone_ids), sweeps=3,
        progress=lambda: calls.append(1))
    # (each of the three offers; with movers, each of the two forms, but the pooled stage has one;
    # with the fleet stage tried, each without and with it)
    forms = 2 * (2 if moves else 1) + 1
    assert len(calls) == fit_sweeps(obs, sweeps=3) == forms * (2 * 11 + SCREENED * 3)
    calls.clear()
    fit(obs, scen.horizon, neighbour_shares(scen.neighbors, Z), list(scen.zone_ids), sweeps=3,
        progress=lambda: calls.append(1), fleet=True)
    assert len(calls) == fit_sweeps(obs, sweeps=3, fleet=True) == 2 * forms * (2 * 11 + SCREENED * 3)
    calls.clear()
    fit(obs, scen.horizon, neighbour_shares(scen.neighbors, Z), list(scen.zone_ids), sweeps=3,
        progress=lambda: calls.append(1), offer="demand")
    assert len(calls) == fit_sweeps(obs, sweeps=3, offer="demand") == (2 if moves else 1) * (2 * 11 + SCREENED * 3)

def test_native_calibration_with_gamma_round_trips_and_stays_exact(tmp_path):
    """A [native] part with gamma: read back as written, a bad gamma is one line, and the
    native stand-in's sampler is still the agent-based oracle in distribution."""
    scen = load_scenario("scenarios/tiny", fleet_size=30)
    Z, H = scen.n_zones, scen.horizon
    rng = np.random.default_rng(5)
    cal = Calibration(list(scen.zone_ids), np.ones((H, Z)), np.zeros(Z))
    cal.native = Calibration(list(scen.zone_ids), rng.uniform(0.8, 2, (H, Z)), rng.uniform(0, 1, Z),
                             gamma=rng.uniform(0.3, 1, Z))
    path = tmp_path / "calibration.toml"
    save_calibration(cal, path)
    back = load_calibration(path, list(scen.zone_ids), H)
    np.testing.assert_allclose(back.native.gamma, cal.native.gamma, rtol=1e-5)
    assert back.gamma is None
    (tmp_path / "bad.toml").write_text(path.read_text().replace("gamma = [", "gamma = [2, "))
    with pytest.raises(InputError, match="native.gamma"):
        load_calibration(tmp_path / "bad.toml", list(scen.zone_ids), H)
    domain = TaxiDomain(dataclasses.replace(scen, calibration=path), native=True)
    assert domain.calibration.gamma is not None
    pvals = _agreement_pvalues(domain, Greedy(), episodes=600, seed=13)
    assert pvals.min() > 1e-3 / len(pvals), f"min p = {pvals.min():.2g} over {len(pvals)} tests"


def _model_data(domain, W, rng, episodes=20, **service_kw) -> Observations:
    """Observations made by the model itself: the counts of ``episodes`` episodes each of three
    policies and, per period, the expected service of ``service(..., **service_kw)`` on them."""
    Z = domain.n_zones
    parts = []
    for policy in (Uniform(), Mixture(0.3), Greedy()):
        ro = sample_episodes(domain, policy, episodes, rng)
        for t in range(domain.horizon):
            n_sa = ro.counts.n_sa[:, t].astype(float)
            nhat = domain.incoming(n_sa)
            moved = nhat - n_sa[:, :Z, 0]
            dz = domain.zone_demand(ro.demand[:, t]).astype(float)
            sv = service(nhat, dz, domain.calibration.kappa_at(t), domain.calibration.beta, W, moved=moved,
                         **service_kw)
            parts.append(Observations(np.full(len(nhat), t), nhat, dz, sv.own, sv.cross, moved))
    return Observations.concat(parts)


def test_fit_recovers_known_parameters_from_the_models_own_data(tmp_path):
    """Data made by a calibrated model (its counts and its expected service) give back its
    parameters where the data say anything about them (zones whose capacity binds), and the
    movers' share of capacity ``rho``."""
    rng = np.random.default_rng(7)
    Z = 9
    k_true = rng.uniform(0.6, 2.5, Z)
    b_true = rng.uniform(0.2, 0.9, Z)
    rho_true = 0.6
    # A fleet short of the demand, so that every zone's capacity binds in some periods.
    domain = _calibrated(tmp_path, k_true, b_true, rho=rho_true, fleet_size=25)
    W = neighbour_shares(domain.scenario.neighbors, Z)
    obs = _model_data(domain, W, rng, episodes=8, rho=rho_true)
    cal = fit(obs, domain.horizon, W, list(domain.scenario.zone_ids), ridge=0.0, offer="equal")
    assert abs(cal.rho - rho_true) <= 0.1
    binding = ((obs.d - obs.own) > 0.5).sum(0) >= 20
    assert binding.sum() >= 5
    kappa_fit = cal.kappa.mean(0)
    err = np.abs(kappa_fit[binding] / k_true[binding] - 1)
    assert err.max() < 0.15 and np.median(err) < 0.05, err  # grid steps of ~3%, coordinate descent
    # served totals are reproduced
    pred = service(obs.nhat, obs.d, cal.kappa[obs.t], cal.beta, W, moved=obs.moved, rho=cal.rho).served.sum()
    assert abs(pred - (obs.own + obs.cross).sum()) < 0.01 * (obs.own + obs.cross).sum()
    # and wrong models are not: the thesis model, and the fit that ignores the movers
    seen = obs.own + obs.cross
    sse = float(((service(obs.nhat, obs.d, cal.kappa[obs.t], cal.beta, W, moved=obs.moved, rho=cal.rho).served
                  - seen) ** 2).sum())
    thesis = float(((service(obs.nhat, obs.d, np.ones(Z), np.zeros(Z), W).served - seen) ** 2).sum())
    blind = fit(dataclasses.replace(obs, moved=None), domain.horizon, W, list(domain.scenario.zone_ids), ridge=0.0,
                sharpness=cal.sharpness, offer="equal")
    assert blind.rho == 1.0 and thesis > 20 * sse and blind.meta["fit_sse"] > 3 * sse
    assert cal.sharpness >= 8.0  # data made with the hard minimum
    # data made with the equal offer: the fit that tries both keeps it
    assert fit(obs, domain.horizon, W, list(domain.scenario.zone_ids), sweeps=3, ridge=0.0, sharpness=cal.sharpness,
               smooth=cal.smooth).offer == "equal"


def test_the_fit_credits_no_capacity_beyond_the_crowds_its_runs_had(tmp_path):
    """``explored`` is the most taxis the fit's records had in each zone: within it the fitted
    service is the unbounded one (the fit's own records never reach past it), beyond it a zone
    serves what that many taxis serve, however many more crowd in; its movers in the same share."""
    rng = np.random.default_rng(7)
    Z = 9
    domain = _calibrated(tmp_path, rng.uniform(0.6, 2.5, Z), rng.uniform(0.2, 0.9, Z), rho=0.6, fleet_size=25)
    W = neighbour_shares(domain.scenario.neighbors, Z)
    obs = _model_data(domain, W, rng, rho=0.6)
    cal = fit(obs, domain.horizon, W, list(domain.scenario.zone_ids), sweeps=2, ridge=0.0, sharpness=math.inf,
              offer="pooled")
    np.testing.assert_array_equal(cal.explored, obs.nhat.max(0))
    free = dataclasses.replace(cal, explored=None)
    np.testing.assert_allclose(predict(cal, obs, W).served, predict(free, obs, W).served)
    crowd = dataclasses.replace(obs, nhat=obs.nhat.copy(), d=obs.d + 50.0, moved=obs.movers().copy())
    z = int(np.argmax(cal.kappa.mean(0)))
    crowd.nhat[:, z] = 3 * cal.explored[z]
    crowd.moved[:, z] = 2 * cal.explored[z]  # two thirds of them moved in
    at_edge = dataclasses.replace(crowd, nhat=crowd.nhat.copy(), moved=crowd.moved.copy())
    at_edge.nhat[:, z], at_edge.moved[:, z] = cal.explored[z], 2 * cal.explored[z] / 3
    np.testing.assert_allclose(predict(cal, crowd, W).served, predict(cal, at_edge, W).served)
    assert predict(free, crowd, W).served.sum() > predict(cal, crowd, W).served.sum() + 1.0


@pytest.mark.parametrize("offer, seed, beta_low, worse", [("demand", 17, 0.5, ("equal",)),
                                                      ("pooled", 19, 0.3, ("equal", "demand"))])
def test_fit_recovers_the_neighbours_stage(tmp_path, offer, seed, beta_low, worse):
    """Data made with the neighbours' offer split by unmet demand, or with the pooled stage, give
    back that form and the capacities where they bind; the other forms fit them worse."""
    rng = np.random.default_rng(seed)
    Z = 9
    k_true, b_true = rng.uniform(0.6, 2.5, Z), rng.uniform(beta_low, 1.0 if offer == "demand" else 0.9, Z)
    domain = _calibrated(tmp_path, k_true, b_true, rho=0.6, fleet_size=25, offer=offer)
    W = neighbour_shares(domain.scenario.neighbors, Z)
    obs = _model_data(domain, W, rng, episodes=8, rho=0.6, offer=offer)
    zones = list(domain.scenario.zone_ids)
    cal = fit(obs, domain.horizon, W, zones, ridge=0.0, sharpness=math.inf)
    assert cal.offer == offer
    # the zones whose capacity binds: the own stage's (demand), the one stage's (pooled)
    binding = ((obs.d - obs.own - (obs.cross if offer == "pooled" else 0.0)) > 0.5).sum(0) >= 20
    assert binding.sum() >= 5
    err = np.abs(cal.kappa.mean(0)[binding] / k_true[binding] - 1)
    assert err.max() < 0.15 and np.median(err) < 0.05, err
    for other in worse:
        assert fit(obs, domain.horizon, W, zones, ridge=0.0, sharpness=math.inf, offer=other,
                   smooth=cal.smooth).meta["fit_sse"] > 2 * cal.meta["fit_sse"]


def test_the_pooled_stage_splits_each_zones_taxis_over_its_catchment():
    """Zone B (6 taxis, 2 passengers) between A (4 passengers, no taxi) and C (no one): B's
    capacity is split over B and A in proportion to their passengers (A's weighted by its pull
    1/2: B keeps 2/(2 + 2) of it), C, where no one waits, is offered nothing; A is served 3 by
    B's taxis, B 2 by its own; what B's taxis serve is what they were offered and taken."""
    W = neighbour_shares([[1], [0, 2], [1]], 3)
    nhat, dz = np.array([[0.0, 6.0, 0.0]]), np.array([[4.0, 2.0, 0.0]])
    sv = service(nhat, dz, 1.0, np.full(3, 0.5), W, offer="pooled")
    np.testing.assert_allclose(sv.own, [[0.0, 2.0, 0.0]])
    np.testing.assert_allclose(sv.cross, [[3.0, 0.0, 0.0]])
    np.testing.assert_allclose(sv.used[0, 1], [3.0, 0.0, 0.0])
    np.testing.assert_allclose(sv.served_by, [[0.0, 5.0, 0.0]])
    # with no pull, each zone's taxis serve their own zone only: the thesis model's min(d, nhat)
    none = service(nhat, dz, 1.0, np.zeros(3), W, offer="pooled")
    np.testing.assert_allclose(none.served, np.minimum(dz, nhat))


def test_the_demand_offer_sends_spare_taxis_where_passengers_wait():
    """Zone B (6 idle taxis) between A (4 passengers, no taxi) and C (none of either): offered
    equally, half of B's taxis are offered to C, where no one waits, and A gets 3; offered by
    unmet demand, A gets all 4. Either way B's taxis serve what A's passengers get."""
    W = neighbour_shares([[1], [0, 2], [1]], 3)
    nhat, dz = np.array([[0.0, 6.0, 0.0]]), np.array([[4.0, 0.0, 0.0]])
    equal = service(nhat, dz, 1.0, np.ones(3), W)
    demand = service(nhat, dz, 1.0, np.ones(3), W, offer="demand")
    np.testing.assert_allclose(equal.cross, [[3.0, 0.0, 0.0]])
    np.testing.assert_allclose(demand.cross, [[4.0, 0.0, 0.0]])
    for sv in (equal, demand):
        np.testing.assert_allclose(sv.used[0, 1, 0], sv.cross[0, 0])
        np.testing.assert_allclose(sv.served_by, sv.own + sv.used.sum(-1))
    # where every neighbour's passengers wait alike, the two offers are the same
    dz = np.array([[4.0, 0.0, 4.0]])
    np.testing.assert_allclose(service(nhat, dz, 1.0, np.ones(3), W, offer="demand").cross,
                               service(nhat, dz, 1.0, np.ones(3), W).cross)


def test_fit_recovers_a_smooth_saturation(tmp_path):
    """Data made with a smooth minimum (sharpness 1) give back a sharpness near 1, and the
    fit held to the hard minimum (the model without it) has a much larger error."""
    rng = np.random.default_rng(8)
    Z = 9
    k_true, b_true = rng.uniform(0.6, 2.5, Z), rng.uniform(0.2, 0.9, Z)
    domain = _calibrated(tmp_path, k_true, b_true, sharpness=1.0, fleet_size=25)
    W = neighbour_shares(domain.scenario.neighbors, Z)
    parts = []
    for policy in (Uniform(), Greedy()):
        ro = sample_episodes(domain, policy, 8, rng)
        for t in range(domain.horizon):
            nhat = domain.incoming(ro.counts.n_sa[:, t].astype(float))
            dz = domain.zone_demand(ro.demand[:, t]).astype(float)
            sv = service(nhat, dz, domain.calibration.kappa_at(t), domain.calibration.beta, W, sharpness=1.0)
            parts.append(Observations(np.full(len(nhat), t), nhat, dz, sv.own, sv.cross))
    obs = Observations.concat(parts)
    zones = list(domain.scenario.zone_ids)
    cal = fit(obs, domain.horizon, W, zones, ridge=0.0, offer="equal")
    hard = fit(obs, domain.horizon, W, zones, ridge=0.0, sharpness=math.inf, offer="equal")
    assert 0.75 <= cal.sharpness <= 1.5
    assert hard.meta["fit_sse"] > 3 * cal.meta["fit_sse"]


def test_only_the_arrivals_saturate_smoothly_in_the_arrivals_form():
    """smooth = "arrivals": a zone whose taxis already there cover its demand serves all of it
    (SUMO under stay serves everyone on Luxembourg), where "all" loses some at p = 1; the
    taxis that moved in serve what is left with the smooth minimum; at p = inf both are min."""
    W = np.zeros((2, 2))
    nhat, dz, moved = np.array([[10.0, 10.0]]), np.array([[8.0, 8.0]]), np.array([[0.0, 6.0]])
    arr = service(nhat, dz, 1.0, np.zeros(2), W, moved=moved, rho=1.0, sharpness=1.0, smooth="arrivals")
    both = service(nhat, dz, 1.0, np.zeros(2), W, moved=moved, rho=1.0, sharpness=1.0)
    np.testing.assert_allclose(arr.own[0, 0], 8.0)  # 10 taxis there for 8 passengers
    assert both.own[0, 0] < 8.0 - 1.0  # 8 * 10 / 18 ... the smooth minimum of all
    # zone 1: 4 taxis there serve 4, the 6 that moved in the rest smoothly: 4 + m_1(4, 6)
    np.testing.assert_allclose(arr.own[0, 1], 4.0 + 4.0 * 6.0 / 10.0)
    for sm in ("all", "arrivals"):
        hard = service(nhat, dz, 1.0, np.zeros(2), W, moved=moved, rho=0.5, smooth=sm)
        np.testing.assert_allclose(hard.own, np.minimum(dz, nhat - 0.5 * moved))


def test_fit_recovers_the_arrivals_form(tmp_path):
    """Data made with smooth = "arrivals" (p = 1) give back that form and a p near 1; the
    other form fits them worse. Where no taxi moved in, only "all" is tried."""
    rng = np.random.default_rng(9)
    Z = 9
    k_true, b_true = rng.uniform(0.6, 2.5, Z), rng.uniform(0.2, 0.9, Z)
    domain = _calibrated(tmp_path, k_true, b_true, rho=0.7, sharpness=1.0, fleet_size=25)
    W = neighbour_shares(domain.scenario.neighbors, Z)
    obs = _model_data(domain, W, rng, episodes=6, rho=0.7, sharpness=1.0, smooth="arrivals")
    zones = list(domain.scenario.zone_ids)
    # each form fitted in full (as the fit that tries both does), the sharpness searched
    cal = fit(obs, domain.horizon, W, zones, ridge=0.0, smooth="arrivals", offer="equal")
    assert 0.75 <= cal.sharpness <= 1.5
    other = fit(obs, domain.horizon, W, zones, ridge=0.0, smooth="all", offer="equal")
    assert other.meta["fit_sse"] > 2 * cal.meta["fit_sse"]
    # and the fit that tries both keeps the better (a short descent at the data's sharpness)
    assert fit(obs, domain.horizon, W, zones, sweeps=2, ridge=0.0, sharpness=1.0, offer="equal").smooth == "arrivals"
    assert fit(dataclasses.replace(obs, moved=None), domain.horizon, W, zones, sweeps=2, offer="equal").smooth == "all"


def test_the_fleet_stage_serves_what_the_fleets_time_allows():
    """The fleet stage scales every zone's service (and who serves it) by one factor, so that
    the city serves ``m_p(zones' total, K (taxis - eta moves))``; it never serves more than the
    zones alone, serves less the more taxis move, and with a budget that does not bind it
    changes nothing (a sanity check of the factor: 1 where the budget is far above)."""
    rng = np.random.default_rng(5)
    Z = 9
    W = neighbour_shares(load_scenario("scenarios/tiny").neighbors, Z)
    nhat = rng.poisson(6, (4, Z)).astype(float)
    moved = np.floor(nhat * rng.uniform(0, 1, (4, Z)))
    dz = rng.poisson(8, (4, Z)).astype(float)
    kappa, beta = rng.uniform(1.0, 3.0, Z), rng.uniform(0.2, 0.9, Z)
    zones = service(nhat, dz, kappa, beta, W, moved=moved, rho=0.5)
    K, eta, p = 0.8, 0.5, 4.0
    staged = service(nhat, dz, kappa, beta, W, moved=moved, rho=0.5, fleet=(K, eta, p))
    budget = K * (nhat.sum(-1) - eta * moved.sum(-1))
    np.testing.assert_allclose(staged.served.sum(-1), smooth_min(zones.served.sum(-1), budget, p), rtol=1e-12)
    f = staged.served.sum(-1) / zones.served.sum(-1)
    assert (f < 1.0).all()  # it binds here
    for a, b in ((staged.own, zones.own), (staged.cross, zones.cross), (staged.served_by, zones.served_by)):
        np.testing.assert_allclose(a, b * f[:, None], rtol=1e-12)
    np.testing.assert_allclose(staged.used, zones.used * f[:, None, None], rtol=1e-12)
    trips, work = drivers(nhat, staged, W)
    np.testing.assert_allclose(trips.sum(1), staged.served, rtol=1e-9)  # every served trip has a driver
    assert (work <= nhat + 1e-9).all()
    more = service(nhat, dz, kappa, beta, W, moved=np.minimum(moved + 2, nhat), rho=0.5, fleet=(K, eta, p))
    assert (more.served.sum(-1) < staged.served.sum(-1)).all()  # more moves, less time to serve
    loose = service(nhat, dz, kappa, beta, W, moved=moved, rho=0.5, fleet=(1e3, eta, math.inf))
    np.testing.assert_array_equal(loose.served, zones.served)
    np.testing.assert_array_equal(fleet_factor(np.zeros(2), np.ones(2), 0.0, K, eta, p), 1.0)


def test_fit_recovers_a_fleet_stage_and_adds_none_to_data_without_one(tmp_path):
    """Data made by a model with a fleet stage that binds (0.9 trips per taxi there, a move
    taking 0.4 of a period) give back K and eta near theirs, and a much smaller error than the
    fit without the stage; data made with no stage (in whole passengers) get none: it does not
    pay for its parameters."""
    rng = np.random.default_rng(10)
    Z = 9
    k_true, b_true = rng.uniform(1.5, 3.0, Z), rng.uniform(0.2, 0.9, Z)
    K, eta = 0.9, 0.4
    domain = _calibrated(tmp_path, k_true, b_true, rho=0.8, fleet_size=40, fleet=(K, eta, math.inf))
    W = neighbour_shares(domain.scenario.neighbors, Z)
    zones = list(domain.scenario.zone_ids)
    obs = _model_data(domain, W, rng, episodes=8, rho=0.8, fleet=(K, eta, math.inf))
    bound = fleet_factor((obs.own + obs.cross).sum(-1) + 1e-9, obs.nhat.sum(-1), obs.moved.sum(-1), K, eta, math.inf)
    assert 0.2 < (bound < 1.0).mean() < 0.95  # binds in some records, not all
    hard = dict(ridge=0.0, sharpness=math.inf, smooth="all", fleet=True, offer="equal")  # (the data's; the search over them: above)
    cal = fit(obs, domain.horizon, W, zones, **hard)
    assert cal.fleet() is not None, "the fleet stage was not kept"
    assert abs(cal.fleet_trips / K - 1) < 0.1 and abs(cal.move_time - eta) <= 0.1, cal.fleet()
    plain = fit(obs, domain.horizon, W, zones, **{**hard, "fleet": False})
    assert plain.meta["fit_sse"] > 3 * cal.meta["fit_sse"]
    # the same counts served by the zones alone, in whole passengers as SUMO's (noise-free data
    # would reward any stage that takes up the grids' rounding): no stage
    seen = service(obs.nhat, obs.d, domain.calibration.kappa_at(obs.t), domain.calibration.beta, W, moved=obs.moved,
                   rho=0.8)
    none = fit(dataclasses.replace(obs, own=rng.poisson(seen.own).astype(float), cross=rng.poisson(seen.cross).astype(float)),
               domain.horizon, W, zones, **hard)
    assert none.fleet() is None, none.fleet()


def test_calibrate_command_on_a_small_grid(tmp_path, capsys):
    """Real SUMO runs on grid3, two at once: the file, the report, the plot; a scenario that
    names the file runs the calibrated model; a second call resumes from the saved runs."""
    from cdec_sumo.cli import main
    from cdec_sumo.sumo.calibrate import observations

    out = tmp_path / "cal"
    args = ["calibrate", "scenarios/grid3", "--out", str(out), "--policies", "stay", "mix0.5",
            "--fit-seeds", "0", "--test-seeds", "1", "--jobs", "2"]
    assert main(args) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "largest |error|" in printed and "[calibration]" in printed
    assert "fleet stage" not in printed  # (not asked for: the default)
    assert "calibrate grid3" in captured.err and "sweep" in captured.err  # bars: the SUMO runs, the fit
    # each test run's line ends with the share served by another zone's taxis, SUMO's and the model's
    report = printed[printed.index("cross SUMO"):].splitlines()[1:3]
    assert len(report) == 2 and all(re.fullmatch(r".* \d+\.\d% +\d+\.\d%", line) for line in report)
    scen = load_scenario("scenarios/grid3")
    cal = load_calibration(out / "calibration.toml", list(scen.zone_ids), scen.horizon)
    assert (cal.kappa > 0).all() and cal.meta["fit_seeds"] == [0]
    # grid3's bridge dispatches within the zone: no passenger gets another zone's taxi, in SUMO or the fit
    assert (cal.beta == 0).all()
    assert cal.offer == "equal" and "offer equal" in printed  # (no neighbours' offer there: none to choose)
    assert all(line.endswith(("0.0%       0.0%")) for line in report)
    assert (out / "fit.png").read_bytes()[:4] == b"\x89PNG"
    import pandas as pd

    rows = pd.read_parquet(out / "observations.parquet")
    # Whole episodes: per policy SUMO's served passengers of the test run, then both models'.
    whole = printed[printed.index("over whole episodes"):].splitlines()[2:4]
    test_rows = rows[rows["split"] == "test"]
    for line in whole:
        name, sumo = line.split()[:2]
        mine = test_rows[test_rows["policy"] == name]
        assert int(sumo) == round((mine["own"] + mine["cross"]).sum()) > 0
    assert "Kendall's tau against SUMO" in printed
    assert len(rows) == 2 * 2 * scen.horizon * scen.n_zones  # policies x seeds x periods x zones
    assert set(rows["split"]) == {"fit", "test"}
    assert ((rows["own"] + rows["cross"] + rows["lost"]) <= rows["requests"]).all()
    assert rows["requests"].sum() > 0 and rows["own"].sum() > 0
    obs = observations(rows, list(scen.zone_ids))
    assert obs.nhat.sum(1).max() == scen.fleet_size  # every taxi is somewhere each period
    # the rides of the fit runs: one per passenger served, as SUMO's tripinfo times them
    times = pd.read_parquet(out / "ride_times.parquet")
    fit_rows = rows[rows["split"] == "fit"]
    assert times["rides"].sum() == (fit_rows["own"] + fit_rows["cross"]).sum() > 0
    assert (times["ride_s_median"] > 0).all() and (times["wait_s_mean"] >= 0).all()
    assert "median ride" in printed
    # the moves of the fit runs (mix0.5 moves half the free taxis): each timed one took time
    moves = pd.read_parquet(out / "move_times.parquet")
    assert moves["moves"].sum() > 0 and (moves["origin"] != moves["target"]).all()
    assert ((moves["arrived"] >= 0) & (moves["arrived"] <= 1)).all()
    assert (moves["arrived"] * moves["moves"]).sum() > 0.5 * moves["moves"].sum()  # most get there
    assert (moves.loc[moves["arrived"] > 0, "duration_s_median"] > 0).all()
    assert "got to their target zone" in printed
    # Per zone and period, the moves the policy made and those the bridge sent (moves.parquet's,
    # counted by origin and by target); made is their share, measured on the fit runs.
    assert (rows["sent_out"] <= rows["out"]).all() and rows["sent_out"].sum() == rows["sent_in"].sum() > 0
    kept = pd.concat([pd.read_parquet(out / "runs" / f"mix0.5-{s}.moves.parquet") for s in (0, 1)])
    assert rows["sent_out"].sum() == len(kept)
    assert rows.loc[rows["policy"] == "stay", "out"].sum() == 0
    assert cal.made is not None and ((cal.made > 0) & (cal.made <= 1)).all()
    fit_mix = fit_rows[fit_rows["policy"] == "mix0.5"]
    share = fit_mix["sent_out"].sum() / fit_mix["out"].sum()
    assert cal.made.min() - 1e-9 <= share <= cal.made.max() + 1e-9
    # A scenario naming the file: the calibrated model runs (simulate, in-process).
    toml = Path("scenarios/grid3/scenario.toml").read_text().replace("../../networks", str(Path("networks").resolve()))
    (tmp_path / "s.toml").write_text(toml + f'\n[calibration]\nfile = "{out / "calibration.toml"}"\n')
    assert main(["simulate", str(tmp_path / "s.toml"), "--episodes", "2", "--out", str(tmp_path / "sim"),
                 "--rerun", str(tmp_path / "sim.rrd")]) == 0  # (the recording asks for all periods at once)
    assert (tmp_path / "sim.rrd").stat().st_size > 0
    # Resume: the saved runs are used, nothing is rerun; the same parameters come out.
    before = (out / "calibration.toml").read_text()
    capsys.readouterr()
    assert main([*args, "--no-progress"]) == 0
    assert (out / "calibration.toml").read_text() == before
    assert "sweep" not in capsys.readouterr().err  # no bar


def test_calibrating_again_with_a_policy_learned_on_the_calibration(tmp_path, capsys):
    """The on-policy round (README): calibrate, train on the calibrated scenario, calibrate again
    with the checkpoint among the policies. The calibrated scenario into the folder of the file
    it names is refused before any SUMO run (that file is an input); into another folder it runs,
    and its report's thesis column is the thesis model's, not the scenario's older fit; a
    scenario naming the new fit runs the checkpoint too."""
    from cdec_sumo.cli import main

    first = tmp_path / "c1"
    base = ["--fit-seeds", "0", "--test-seeds", "1", "--no-progress"]
    assert main(["calibrate", "scenarios/grid3", "--out", str(first), "--policies", "stay", *base]) == 0
    before = capsys.readouterr().out
    toml = Path("scenarios/grid3/scenario.toml").read_text().replace("../../networks", str(Path("networks").resolve()))
    scen = tmp_path / "s.toml"
    scen.write_text(toml + f'\n[calibration]\nfile = "{first / "calibration.toml"}"\n')
    ckpt = tmp_path / "t" / "checkpoint.pt"
    assert main(["train", str(scen), "--algo", "fafc", "--iters", "3", "--batch", "2", "--out", str(ckpt.parent),
                 "--no-progress"]) == 0
    kept = (first / "calibration.toml").read_bytes()
    runs = sorted(p.name for p in (first / "runs").iterdir())
    capsys.readouterr()
    assert main(["calibrate", str(scen), "--out", str(first), "--policies", "stay", str(ckpt), *base]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "calibration the scenario names" in err and "Traceback" not in err
    assert (first / "calibration.toml").read_bytes() == kept and sorted(p.name for p in (first / "runs").iterdir()) == runs
    second = tmp_path / "c2"
    assert main(["calibrate", str(scen), "--out", str(second), "--policies", "stay", str(ckpt), *base]) == 0
    after = capsys.readouterr().out
    mine = load_scenario(scen)
    cal = load_calibration(second / "calibration.toml", list(mine.zone_ids), mine.horizon)
    assert cal.meta["policies"] == ["stay", str(ckpt)]
    assert "replace the [calibration] file" in after and str(second / "calibration.toml") in after

    def stay_row(text: str) -> list[str]:  # stay's whole-episode line: policy, SUMO, thesis, err, ...
        part = text[text.index("over whole episodes"):]
        return next(line.split() for line in part.splitlines() if line.split()[:1] == ["stay"])

    assert stay_row(after)[:4] == stay_row(before)[:4]  # SUMO's and the thesis model's served, as without the fit
    assert (first / "calibration.toml").read_bytes() == kept
    # The scenario calibrated again explores with it too (its moves read counts, not the model's
    # service: trained on another calibration of the city), and its SUMO runs are the same.
    again = tmp_path / "s2.toml"
    again.write_text(toml + f'\n[calibration]\nfile = "{second / "calibration.toml"}"\n')
    third = tmp_path / "c3"
    assert main(["calibrate", str(again), "--out", str(third), "--policies", "stay", str(ckpt), *base]) == 0
    plain = capsys.readouterr().out
    label = "t/checkpoint.pt"  # its folder and file: train names every checkpoint checkpoint.pt

    def sumo_served(text: str) -> str:
        part = text[text.index("over whole episodes"):]
        return next(line.split()[1] for line in part.splitlines() if line.split()[:1] == [label])

    assert sumo_served(plain) == sumo_served(after)


def test_calibrating_from_an_earlier_folder_reuses_its_runs_and_refuses_another_citys(tmp_path, capsys, monkeypatch):
    """``calibrate --from DIR`` takes the SUMO runs an earlier calibration kept instead of running
    them again (copied into --out; DIR is only read), runs what it lacks, and fits the same
    calibration from the same runs; a runs folder of another fleet is refused, as --out or as
    --from, with a one-line error and nothing written."""
    import cdec_sumo.sumo.calibrate as calibrate_mod
    from cdec_sumo.cli import main

    base = ["--fit-seeds", "0", "--test-seeds", "1", "--no-progress"]
    first = tmp_path / "c1"
    assert main(["calibrate", "scenarios/grid3", "--out", str(first), "--policies", "stay", "greedy", *base]) == 0
    kept = {p.name: p.read_bytes() for p in (first / "runs").iterdir()}
    assert "city.json" in kept
    real = calibrate_mod.one_run
    ran = []
    monkeypatch.setattr(calibrate_mod, "one_run", lambda name, *a: ran.append(name) or real(name, *a))
    second = tmp_path / "c2"
    capsys.readouterr()
    assert main(["calibrate", "scenarios/grid3", "--out", str(second), "--from", str(first),
                 "--policies", "stay", "greedy", "uniform", *base]) == 0
    assert ran == ["uniform", "uniform"]  # stay and greedy were copied, on both seeds
    assert {p.name: p.read_bytes() for p in (first / "runs").iterdir()} == kept  # the source untouched
    for name, data in kept.items():
        if name != "city.json":
            assert (second / "runs" / name).read_bytes() == data
    ran.clear()
    third = tmp_path / "c3"
    assert main(["calibrate", "scenarios/grid3", "--out", str(third), "--from", str(first),
                 "--policies", "stay", "greedy", *base]) == 0
    assert ran == [] and (third / "calibration.toml").read_bytes() == (first / "calibration.toml").read_bytes()
    # Another fleet: its SUMO runs differ, so c1's may not stand for them.
    other = tmp_path / "bigger.toml"
    other.write_text(Path("scenarios/grid3/scenario.toml").read_text().replace("fleet_size = 60", "fleet_size = 70")
                     .replace("../../networks", str(Path("networks").resolve())))
    capsys.readouterr()
    for args, flag in ((["--out", str(first)], "--out"), (["--out", str(tmp_path / "c4"), "--from", str(first)], "--from")):
        assert main(["calibrate", str(other), *args, "--policies", "stay", *base]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and flag in err and "another city" in err and "Traceback" not in err
    assert not (tmp_path / "c4").exists()  # refused before --out was made
    assert ran == [] and {p.name: p.read_bytes() for p in (first / "runs").iterdir()} == kept
    assert main(["calibrate", "scenarios/grid3", "--out", str(tmp_path / "c5"), "--from", str(tmp_path),
                 "--policies", "stay", *base]) == 2
    assert "no runs/ folder" in capsys.readouterr().err


@pytest.mark.parametrize("algo", ["mcac", "ccac"])
def test_a_policy_learned_on_a_calibrated_model_explores_for_the_plain_scenario(tmp_path, algo):
    """MCAC's and CCAC's global critic keeps the calibration in its state, but acting needs the
    actor alone: their checkpoint, trained on a calibrated scenario, explores for the scenario
    without it (the benchmarks' on-policy round) and moves as it does for its own."""
    from cdec_sumo.cli import main
    from cdec_sumo.learn.checkpoint import TRAINED_ON, load_policy
    from cdec_sumo.sumo.calibrate import exploration_policy

    rng = np.random.default_rng(3)
    _calibrated(tmp_path, rng.uniform(0.8, 2.5, 9), rng.uniform(0.2, 0.9, 9), rho=0.5, offer="pooled", explored=5.0)
    scen_file = tmp_path / "tiny.toml"
    scen_file.write_text(Path("scenarios/tiny/scenario.toml").read_text()
                         + f'\n[calibration]\nfile = "{tmp_path / "calibration.toml"}"\n')
    out = tmp_path / "t"
    assert main(["train", str(scen_file), "--algo", algo, "--iters", "2", "--batch", "2", "--out", str(out),
                 "--no-progress"]) == 0
    ckpt = out / "checkpoint.pt"
    plain = load_scenario("scenarios/tiny")
    dom = TaxiDomain(plain)
    mine = exploration_policy(str(ckpt), plain, dom)
    trained_for = load_scenario(scen_file)
    own = load_policy(ckpt, trained_for, TaxiDomain(trained_for))
    ro = sample_episodes(dom, mine, 3, np.random.default_rng(5))
    again = sample_episodes(dom, own, 3, np.random.default_rng(5))
    np.testing.assert_array_equal(ro.counts.n_sa, again.counts.n_sa)
    assert load_policy(ckpt, plain, dom, ignore=TRAINED_ON) is not None


def test_a_checkpoints_exploration_runs_are_named_by_its_digest(tmp_path):
    """A learned policy explores too (a checkpoint path in --policies): its kept SUMO run is named
    by the checkpoint's stem and digest, not by its path (which made folders), and a checkpoint
    trained again at the same path runs again instead of reusing the old one's run."""
    import pandas as pd

    from cdec_sumo.learn.algorithms import make_learner
    from cdec_sumo.learn.checkpoint import save_checkpoint
    from cdec_sumo.learn.hparams import HyperParams
    from cdec_sumo.learn.loop import run
    from cdec_sumo.scenario import file_digest
    from cdec_sumo.calibration import Calibration, neighbour_shares
    from cdec_sumo.sumo.calibrate import collect, collected, fit_report, run_file

    scen = load_scenario("scenarios/grid3")
    ckpt = tmp_path / "models" / "mine.pt"
    ckpt.parent.mkdir()

    def train(seed: int) -> str:
        learner = make_learner("fafc", TaxiDomain(scen), HyperParams(batch=2), seed=seed)
        list(run(learner, iters=1))
        save_checkpoint(ckpt, learner, scen)
        return file_digest(ckpt)[:10]

    first = train(0)
    assert run_file(tmp_path, str(ckpt), 0).name == f"mine-{first}-0.parquet"
    assert run_file(tmp_path, "mix0.3", 1, "moves").name == "mix0.3-1.moves.parquet"
    runs = tmp_path / "runs"
    rows = collect(scen, [str(ckpt)], [0], runs, progress=False)
    assert sorted(p.name for p in runs.iterdir()) == sorted([f"mine-{first}-0.{k}parquet" for k in ("", "moves.", "rides.")]
                                                          + ["city.json"])
    assert set(rows["policy"]) == {str(ckpt)} and rows["own"].sum() > 0
    assert len(collected("rides", [str(ckpt)], [0], runs)) == (rows["own"] + rows["cross"]).sum()
    kept = pd.read_parquet(runs / f"mine-{first}-0.parquet")
    assert collect(scen, [str(ckpt)], [0], runs, progress=False).equals(kept)  # resumed: no new run
    cal = Calibration.thesis(list(scen.zone_ids), scen.horizon)
    text, _ = fit_report(cal, rows, list(scen.zone_ids), neighbour_shares(scen.neighbors, len(scen.zone_ids)))
    assert "models/mine.pt    0" in text and str(tmp_path) not in text  # the report names it by its folder and file, not its path
    second = train(1)
    assert second != first
    collect(scen, [str(ckpt)], [0], runs, progress=False)
    assert (runs / f"mine-{second}-0.parquet").exists()  # the retrained checkpoint ran


def test_the_ranking_report_warns_where_the_model_puts_another_policy_first(tmp_path):
    """Test runs where SUMO serves every passenger under stay and none under min-cost-flow: the
    models (which have min-cost-flow serve more than stay on grid3's demand) put it first, and
    the report says so; with SUMO's figures swapped it agrees and does not warn, nor with a tie."""
    import pandas as pd

    from cdec_sumo.sumo.calibrate import ranking_report

    scen = load_scenario("scenarios/grid3")
    path = tmp_path / "thesis.toml"
    save_calibration(Calibration.thesis(list(scen.zone_ids), scen.horizon), path)
    def runs(served: dict[str, float]) -> pd.DataFrame:
        return pd.DataFrame([dict(policy=p, seed=1, period=t, zone=z, own=v, cross=0.0)
                             for p, v in served.items() for t in range(scen.horizon) for z in scen.zone_ids])
    text, out = ranking_report(scen, path, runs({"stay": 50.0, "min-cost-flow": 0.0}), episodes=4)
    assert out["best_sumo"] == "stay" and out["best_calibrated"] == "min-cost-flow"
    assert out["tau_calibrated"] == pytest.approx(-1.0)
    sumo_stay = int(text.splitlines()[2].split()[1])
    assert text.splitlines()[2].split()[0] == "stay" and sumo_stay == 50 * scen.horizon * scen.n_zones
    assert "warning: the calibrated model ranks min-cost-flow first, SUMO stay" in text
    text, out = ranking_report(scen, path, runs({"stay": 0.0, "min-cost-flow": 50.0}), episodes=4)
    assert out["tau_calibrated"] == pytest.approx(1.0) and "warning" not in text
    # SUMO serves as many under both (every request, say): no order to get wrong, no warning
    text, out = ranking_report(scen, path, runs({"stay": 50.0, "min-cost-flow": 50.0}), episodes=4)
    assert "warning" not in text and "n/a (SUMO serves as many under every policy)" in text


def test_the_ranking_report_says_what_any_policy_can_still_gain_and_when_the_fleet_is_not_short(tmp_path):
    """SUMO's best policy leaves requests unserved: the report counts them (the headroom); where
    it serves nearly all of them, it says the fleet is not short and how to make it so."""
    import pandas as pd

    from cdec_sumo.sumo.calibrate import SHORT_FLEET, ranking_report

    scen = load_scenario("scenarios/grid3")
    path = tmp_path / "thesis.toml"
    save_calibration(Calibration.thesis(list(scen.zone_ids), scen.horizon), path)
    cells = scen.horizon * scen.n_zones

    def runs(served: dict[str, float], requests: float) -> pd.DataFrame:
        return pd.DataFrame([dict(policy=p, seed=s, period=t, zone=z, own=v, cross=0.0, requests=requests)
                             for p, v in served.items() for s in (1, 2) for t in range(scen.horizon)
                             for z in scen.zone_ids])
    text, _ = ranking_report(scen, path, runs({"stay": 30.0, "min-cost-flow": 40.0}, 50.0), episodes=2)
    assert f"headroom: SUMO's best, min-cost-flow, leaves {2 * 10 * cells} of {2 * 50 * cells} requests" in text
    assert "not short" not in text
    nearly = 50.0 * (1 - SHORT_FLEET / 2)
    text, _ = ranking_report(scen, path, runs({"stay": nearly, "min-cost-flow": 40.0}, 50.0), episodes=2)
    assert "headroom: SUMO's best, stay," in text
    assert "note: the fleet is not short here (even stay serves 99.0% of the requests" in text
    assert "raise [demand] trips_per_period" in text
    # min-cost-flow serves nearly all, stay far fewer: the fleet is short, the rule leaves nothing
    text, _ = ranking_report(scen, path, runs({"stay": 30.0, "min-cost-flow": nearly}, 50.0), episodes=2)
    assert "not short" not in text and "note: min-cost-flow serves 99.0% of the requests" in text
    # policies that SUMO serves alike are shown so, not in an order their tie does not have
    text, _ = ranking_report(scen, path, runs({"stay": 40.0, "min-cost-flow": 40.0, "uniform": 30.0}, 50.0), episodes=2)
    assert re.search(r"most served first: SUMO (min-cost-flow = stay|stay = min-cost-flow), uniform;", text), text


def test_no_taxi_drives_another_zones_trip_where_the_calibration_never_matches_across_zones(tmp_path):
    """beta = 0 everywhere (a bridge that dispatches within the zone): trips a zone's capacity
    serves beyond its taxis stay with its own taxis, however many idle taxis its neighbours have;
    with some beta > 0 the neighbours' idle taxis drive them."""
    scen = load_scenario("scenarios/tiny")
    Z = scen.n_zones
    W = neighbour_shares(scen.neighbors, Z)
    nhat = np.zeros((1, Z))
    nhat[0, 0], nhat[0, scen.neighbors[0][0]] = 1.0, 20.0
    dz = np.zeros((1, Z))
    dz[0, 0] = 6.0
    kappa = np.full(Z, 8.0)
    closed = Calibration(list(scen.zone_ids), np.broadcast_to(kappa, (scen.horizon, Z)).copy(), np.zeros(Z))
    sv = service(nhat, dz, kappa, closed.beta, W)
    trips, work = drivers(nhat, sv, W, closed.open_to())
    assert not closed.open_to().any() and trips[0, 0, 0] == 6.0 and work[0, 0] == 1.0 and work.sum() == 1.0
    opened = dataclasses.replace(closed, beta=np.full(Z, 0.5))
    trips, work = drivers(nhat, sv, W, opened.open_to())
    assert opened.open_to().all() and work.sum() > 1.0 and trips[0, scen.neighbors[0][0], 0] > 0


def test_the_calibrated_models_kept_answers_are_the_fresh_ones(tmp_path, monkeypatch):
    """The calibrated model keeps its last answer per period: asked again with the very same
    counts and demand it gives the same (read-only) arrays; other counts get a fresh answer; and
    episodes and rewards are the same as with nothing kept."""
    from cdec_sumo.domains import taxi

    rng = np.random.default_rng(4)
    domain = _calibrated(tmp_path, rng.uniform(1.0, 4.0, 9), rng.uniform(0.2, 0.9, 9), fleet_size=30)
    ro = sample_episodes(domain, Uniform(), 6, np.random.default_rng(1))
    n_sa, d = ro.counts.n_sa[:, 1].astype(float), ro.demand[:, 1]
    first = domain._pickup(n_sa, d, 1)
    assert domain._pickup(n_sa.copy(), d.copy(), 1)[5] is first[5]
    with pytest.raises(ValueError):
        first[2][0, 0] = 0.5  # shared with later calls: not writable
    other = n_sa[::-1].copy()  # the episodes' counts in the other order
    assert not np.array_equal(other, n_sa)
    again = domain._pickup(other, d, 1)
    assert again[5] is not first[5] and not np.array_equal(again[2], first[2])
    kept = [sample_episodes(domain, Greedy(), 8, np.random.default_rng(2)) for _ in range(2)]
    monkeypatch.setattr(taxi, "CACHE_BYTES", 0)
    domain._served_cache.clear()
    fresh = sample_episodes(domain, Greedy(), 8, np.random.default_rng(2))
    for ro in kept:
        np.testing.assert_array_equal(ro.counts.n_sas, fresh.counts.n_sas)
        np.testing.assert_array_equal(ro.reward_local, fresh.reward_local)
    assert not domain._served_cache


@pytest.mark.parametrize("citywide", [False, True])
def test_where_the_trips_end_is_the_sum_over_every_zone_pair(tmp_path, citywide):
    """``TaxiDomain._trip_ends`` sums a zone's trips over its own and its neighbours' zones only
    (where a calibration has no city-wide stage its taxis drive no others): the same as the
    product over every zone pair, on periods where idle taxis drive neighbours' trips and some
    zones are closed to other zones' taxis (beta 0)."""
    rng = np.random.default_rng(6)
    beta = rng.uniform(0.2, 0.9, 9)
    beta[[1, 5]] = 0.0
    domain = _calibrated(tmp_path, rng.uniform(1.0, 4.0, 9), beta, fleet_size=30)
    cal = domain.calibration
    if citywide:
        cal.gamma = rng.uniform(0.2, 1.0, 9)
    ro = sample_episodes(domain, Uniform(), 16, np.random.default_rng(1))
    across = 0.0
    for t in range(domain.horizon):
        n_sa, d_t = ro.counts.n_sa[:, t].astype(float), ro.demand[:, t]
        nhat, moved = present(n_sa[:, :9], domain.target[:9], None)
        dz = d_t.sum(-1).astype(float)
        sv = service(nhat, dz, cal.kappa_at(t), cal.beta, domain._shares, cal.gamma, moved=moved)
        trips, _ = drivers(nhat, sv, domain._shares, cal.open_to())
        q = d_t / np.maximum(dz, 1.0)[..., None]
        if citywide:  # city-wide: taxis drive trips of any zone, and every pair is summed
            assert (trips[:, ~(domain._shares > 0) & ~np.eye(9, dtype=bool)] > 1e-9).any()
        np.testing.assert_allclose(domain._trip_ends(trips, q, not citywide), np.matmul(trips, q), atol=1e-12)
        across += (trips * (1.0 - np.eye(9))).sum()
    assert across > 10.0  # taxis drove other zones' trips


def test_a_move_not_made_counts_nowhere():
    """Hand-worked: zone 0 has 10 taxis, 4 told to move to zone 1 and 2 to zone 2; zone 1 has 3
    that stay. With made = (0.75, 1, 1), 3 + 1.5 moves are made; 1.5 taxis are busy all period."""
    target = np.array([[0, 1, 2], [1, 0, -1], [2, 0, -1]])  # slot 0 stays; -1: no such slot
    free_sa = np.array([[[4.0, 4.0, 2.0], [3.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    nhat, moved = present(free_sa, target, np.array([0.75, 1.0, 1.0]))
    np.testing.assert_allclose(nhat, [[4.0, 6.0, 1.5]])
    np.testing.assert_allclose(moved, [[0.0, 3.0, 1.5]])
    every, moved1 = present(free_sa, target, None)  # every move made: the thesis model's nhat
    np.testing.assert_allclose(every, [[4.0, 7.0, 2.0]])
    np.testing.assert_allclose(moved1, [[0.0, 4.0, 2.0]])


def test_made_changes_the_model_where_taxis_move_and_only_there(tmp_path):
    """made = 1 is the model without it exactly; made < 1 leaves some of the movers busy all
    period in their zone (stay is unchanged)."""
    kw = dict(fleet_size=30)
    none = _calibrated(tmp_path / "a", 1.5, 0.5, rho=0.5, **kw)
    one = _calibrated(tmp_path / "b", 1.5, 0.5, rho=0.5, made=1.0, **kw)
    part = _calibrated(tmp_path / "c", 1.5, 0.5, rho=0.5, made=0.3, **kw)
    for policy in (Uniform(), Mixture(0.0)):
        a, b = (sample_episodes(d, policy, 64, np.random.default_rng(5)) for d in (none, one))
        np.testing.assert_array_equal(a.counts.n_s, b.counts.n_s)
        np.testing.assert_allclose(a.reward_local, b.reward_local, rtol=1e-12)
        if isinstance(policy, Uniform):
            n_sa = a.counts.n_sa[:, 1].astype(float)
            P1, P3 = one.transition(n_sa, a.demand[:, 1], 1), part.transition(n_sa, a.demand[:, 1], 1)
            moving = one.valid & (one.target != np.arange(one.n_states)[:, None])
            assert moving.any() and not np.allclose(P1[:, moving], P3[:, moving])
            # a move of z to z' ends as a taxi that stayed in z' with 0.3, else busy in z all period
            z, j = np.nonzero(moving)
            np.testing.assert_allclose(P3[:, z, j], 0.3 * P3[:, one.target[z, j], 0] + 0.7 * np.eye(one.n_states)[z],
                                       atol=1e-12)
            np.testing.assert_allclose(P1[:, z, j], P1[:, one.target[z, j], 0], atol=1e-12)
            # and earns 0.3 of what a taxi that moved there and made it earns: rho = 0.5 of what a
            # taxi that stayed in z' earns (less the move's cost)
            r3 = part.local_reward(n_sa, a.demand[:, 1], 1) + part.slot_cost
            np.testing.assert_allclose(r3[:, z, j], 0.3 * 0.5 * r3[:, one.target[z, j], 0], atol=1e-12)
        else:  # stay: nobody moves, made changes nothing (but the sampler groups rows otherwise)
            for t in range(none.horizon):
                n_sa, d_t = a.counts.n_sa[:, t].astype(float), a.demand[:, t]
                np.testing.assert_allclose(part.transition(n_sa, d_t, t)[:, :, 0], none.transition(n_sa, d_t, t)[:, :, 0],
                                           atol=1e-12)
                np.testing.assert_allclose(part.period_kpis(n_sa, d_t, t)["served"], none.period_kpis(n_sa, d_t, t)["served"])


@pytest.mark.parametrize("rho, made", [(1.0, None), (0.4, None), (0.4, 0.6), (0.15, 0.9)])
def test_a_zones_fares_are_shared_by_the_capacity_each_taxi_brings(tmp_path, rho, made):
    """Under calibration the local rewards add up to the revenue less the move costs (what the
    model's objective counts), and a taxi that moved into a zone earns rho (times made) of what
    one that stayed there earns: a move earns what it adds to the zone's capacity. rho = 1 and
    every move made: every taxi of the zone the same share."""
    dom = _calibrated(tmp_path, 1.8, 0.6, rho=rho, made=made, fleet_size=40)
    ro = sample_episodes(dom, Uniform(), 8, np.random.default_rng(3))
    for t in range(dom.horizon):
        n_sa, d_t = ro.counts.n_sa[:, t].astype(float), ro.demand[:, t]
        r = dom.local_reward(n_sa, d_t, t)
        k = dom.period_kpis(n_sa, d_t, t)
        np.testing.assert_allclose((n_sa * r).sum((1, 2)), k["revenue"] - k["move_cost"], rtol=1e-9, atol=1e-9)
        earned = r + dom.slot_cost
        moving = dom.valid & (dom.target != np.arange(dom.n_states)[:, None])
        z, j = np.nonzero(moving[: dom.n_zones])
        share = rho * (1.0 if made is None else made)
        np.testing.assert_allclose(earned[:, z, j], share * earned[:, dom.target[z, j], 0], atol=1e-12)
    assert (n_sa[:, : dom.n_zones, 1:] > 0).any() and earned.max() > 0


def test_made_is_the_share_of_moves_sent_shrunk_to_the_periods():
    """fit_made recovers a known per-zone share from moves drawn with it; a zone with few
    moves is pulled to its period's share."""
    rng = np.random.default_rng(0)
    H, Z, R = 3, 4, 400
    true = np.array([0.9, 0.6, 0.75, 0.5])
    t = np.repeat(np.arange(H), R // H + 1)[:R]
    out = rng.integers(0, 30, (R, Z)).astype(float)
    out[:, 3] = 0.0
    out[0, 3] = 2.0  # zone 3: two moves in all
    got = rng.binomial(out.astype(int), true).astype(float)
    zeros = np.zeros((R, Z))
    obs = Observations(t=t, nhat=zeros, d=zeros, own=zeros, cross=zeros, moved=zeros, out=out, sent_out=got)
    a = fit_made(obs, H)
    assert a.shape == (H, Z)
    np.testing.assert_allclose(a[:, :3], np.broadcast_to(true[:3], (H, 3)), atol=0.03)
    period0 = got[t == 0].sum() / out[t == 0].sum()
    assert abs(a[0, 3] - period0) < abs(a[0, 3] - got[0, 3] / 2) + 1e-9 and abs(a[0, 3] - period0) < 0.1
    assert fit_made(dataclasses.replace(obs, out=None, sent_out=None), H) is None


def test_a_calibration_is_refused_on_another_clock_and_noted_at_another_fleet_or_demand(tmp_path, capsys):
    """The file says the periods, the day's start, the fleet and the demand level it was fitted
    at. Its trips per period do not hold for periods of another length or another hour of the
    day: refused, one line naming the file and the field, exit 2. At another fleet or demand
    level the model extrapolates: a one-line note on stderr, and the command goes on."""
    from cdec_sumo.cli import main

    out = tmp_path / "c"
    assert main(["calibrate", "scenarios/grid3", "--out", str(out), "--policies", "stay", "--fit-seeds", "0",
                 "--test-seeds", "1", "--no-progress"]) == 0
    plain = load_scenario("scenarios/grid3")
    cal = load_calibration(out / "calibration.toml", list(plain.zone_ids), plain.horizon)
    assert cal.meta["period_s"] == 600 and cal.meta["start_hour"] == 7.5 and cal.meta["fleet_size"] == 60
    assert cal.meta["requests_per_period"] == pytest.approx(plain.demand_mean.sum() / plain.horizon, rel=1e-3)
    toml = Path("scenarios/grid3/scenario.toml").read_text().replace("../../networks", str(Path("networks").resolve()))
    toml += f'\n[calibration]\nfile = "{out / "calibration.toml"}"\n'
    evaluate = ["evaluate", "--policy", "stay", "--episodes", "2", "--batch", "2", "--no-progress"]
    cases = {"same": toml, "period": toml.replace("period_s = 600", "period_s = 300"),
             "hour": toml.replace("start_hour = 7.5", "start_hour = 17.5"),
             "demand": toml.replace("trips_per_period = 70", "trips_per_period = 140")}
    for name, text in cases.items():
        (tmp_path / f"{name}.toml").write_text(text)
    capsys.readouterr()
    assert main([evaluate[0], str(tmp_path / "same.toml"), *evaluate[1:]]) == 0
    assert "note" not in capsys.readouterr().err
    for name, field in (("period", "period_s"), ("hour", "start_hour")):
        assert main([evaluate[0], str(tmp_path / f"{name}.toml"), *evaluate[1:]]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and field in err and "calibration.toml" in err
        assert "Traceback" not in err and "recalibrate" in err
    assert main([evaluate[0], str(tmp_path / "same.toml"), *evaluate[1:], "--fleet-size", "90"]) == 0
    err = capsys.readouterr().err
    assert "fitted to SUMO runs of 60 taxis, this run has 90" in err and len(err.strip().splitlines()) == 1
    assert main([evaluate[0], str(tmp_path / "demand.toml"), *evaluate[1:]]) == 0
    err = capsys.readouterr().err
    assert "requests per period" in err and "taxis" not in err
