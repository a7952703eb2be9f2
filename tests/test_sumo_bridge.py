"""Tests for the SUMO bridge (cdec_sumo.sumo.bridge / fleet / demand) with real libsumo on grid3.

Each fixture is one real SUMO run of the grid3 scenario (60 taxis, 5 periods of 600 s, about
a second or two each); the tests check what the count model needs from it: every taxi in
every period, Omega, passenger bookkeeping against SUMO's own tripinfo, and repositioning.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cdec_sumo.counts import CountTable
from cdec_sumo.policies import Policy
from cdec_sumo.scenario import load_scenario
from cdec_sumo.sumo.bridge import Observer, read_tripinfo
from cdec_sumo.sumo.fleet import STATE_NAMES
from cdec_sumo.sumo.validate import prepare, run_in_sumo

ROOT = Path(__file__).resolve().parents[1]
GRID3 = ROOT / "scenarios" / "grid3"


class Recorder(Observer):
    step_stride_s = 60.0

    def __init__(self):
        self.periods, self.steps = [], []

    def on_period(self, period, n_s, n_sa, zone_series, kpis):
        self.periods.append((period, n_s, n_sa, zone_series, kpis))

    def on_step(self, time_s, vehicle_ids, xy, state):
        self.steps.append((time_s, list(vehicle_ids), xy, state))


class AlwaysMove(Policy):
    """Every free taxi drives to its zone's first neighbour (slot 1)."""

    def probs(self, domain, obs, n_s, d_t, t):
        pi = np.zeros((n_s.shape[0], domain.n_states, domain.n_actions))
        pi[..., 1] = 1.0
        return pi


@pytest.fixture(scope="module")
def setup():
    return prepare(load_scenario(GRID3), seed=0)


@pytest.fixture(scope="module")
def greedy(setup, tmp_path_factory):
    rec = Recorder()
    out = run_in_sumo(setup, "greedy", tmp_path_factory.mktemp("greedy"), observer=rec)
    return out, rec


@pytest.fixture(scope="module")
def native(setup, tmp_path_factory):
    return run_in_sumo(setup, None, tmp_path_factory.mktemp("native"), native=True)


@pytest.fixture(scope="module")
def planner(setup, tmp_path_factory):
    return run_in_sumo(setup, "min-cost-flow", tmp_path_factory.mktemp("mcf"))


@pytest.fixture(scope="module", params=["greedy", "native", "planner"])
def run(request, greedy, native, planner):
    return {"greedy": greedy[0], "native": native, "planner": planner}[request.param]


def test_demand_realisation_becomes_one_passenger_per_trip(setup):
    pax, zmap = setup.passengers, setup.zmap
    assert len(pax) == int(setup.demand.sum())
    got = np.zeros_like(setup.demand)
    np.add.at(got, (pax["period"], pax["origin"], pax["destination"]), 1)
    np.testing.assert_array_equal(got, setup.demand)
    assert (pax["from_edge"].map(zmap.edge_zone) == pax["origin"]).all()
    assert (pax["to_edge"].map(zmap.edge_zone) == pax["destination"]).all()
    P = setup.scenario.period_s
    assert ((pax["request_s"] > pax["period"] * P) & (pax["request_s"] < (pax["period"] + 1) * P)).all()
    # the fleet starts where the count model's n_s(0) puts it
    np.testing.assert_array_equal(np.bincount(setup.taxis["zone"], minlength=zmap.n_zones),
                                  setup.n_s0[: zmap.n_zones])
    assert (setup.taxis["edge"].map(zmap.edge_zone) == setup.taxis["zone"]).all()


def test_every_taxi_is_accounted_for_in_every_period(run, setup):
    res = run.result
    M = setup.domain.fleet_size
    assert res.status == "ok" and res.periods_done == setup.domain.horizon
    assert (res.kpis["taxis_in_network"] == M).all()
    assert (res.counts.n_s.sum(-1) == M).all()
    np.testing.assert_array_equal(res.counts.n_s[0, 0], setup.n_s0)


def test_sumo_counts_satisfy_omega(run, setup):
    run.result.counts.validate(setup.domain.fleet_size, setup.domain.valid)


def test_served_never_exceeds_requested_and_every_passenger_is_booked_once(run, setup):
    k = run.result.kpis
    assert (k["served"] <= k["requests"]).all()
    np.testing.assert_array_equal(k["served"] + k["lost"] + k["pending"], k["requests"])
    np.testing.assert_array_equal(k["requests"], setup.demand.sum((1, 2)))
    assert k["served"].sum() > 0.5 * k["requests"].sum()  # taxis are neither idle nor swamped


def test_served_trips_are_ordered_request_pickup_dropoff(run):
    trips = run.result.trips
    served = trips[trips["status"] == "served"]
    assert len(served) > 0
    assert (served["request_s"] < served["pickup_s"]).all()
    assert (served["pickup_s"] < served["dropoff_s"]).all()
    assert (served["taxi"].str.startswith("taxi")).all() and (served["route_length_m"] > 0).all()
    assert trips.loc[trips["status"] != "served", "pickup_s"].isna().all()


def test_booked_fares_equal_the_trip_records(run, setup):
    trips = run.result.trips
    info = read_tripinfo(run.out_dir / "sumo.tripinfo.xml").set_index("person")
    served_sumo = set(info.index[info["status"] == "served"])
    booked = set(trips.loc[trips["booked_fare"] > 0, "person"])
    assert booked == served_sumo  # what the bridge booked live is what SUMO says was delivered
    np.testing.assert_allclose(trips["booked_fare"], trips["fare"])
    zid = {z: k for k, z in enumerate(setup.zmap.zone_ids)}
    want = setup.scenario.fare[trips["origin"].map(zid), trips["destination"].map(zid)]
    np.testing.assert_allclose(trips["fare"], np.where(trips["status"] == "served", want, 0.0))
    by_period = trips.groupby("period")["fare"].sum().reindex(range(setup.domain.horizon), fill_value=0)
    np.testing.assert_allclose(run.result.kpis["revenue"], by_period)


def test_empty_driving_is_booked_from_sumo_odometers(run, setup):
    k = run.result.kpis
    assert (k["empty_km"] > 0).all()
    np.testing.assert_allclose(k["move_cost"], k["empty_km"] * 0.3)  # grid3: move_per_km = 0.3


def test_outputs_on_disk_match_the_result(greedy, setup):
    out, _ = greedy
    sas = pd.read_parquet(out.out_dir / "counts_sas.parquet")
    assert list(sas.columns) == ["episode", "period", "zone", "action", "next_zone", "count"]
    assert sas["count"].sum() == setup.domain.fleet_size * setup.domain.horizon
    assert set(sas["zone"]) <= set(setup.domain.state_labels)
    kpis = pd.read_parquet(out.out_dir / "kpis.parquet")
    pd.testing.assert_frame_equal(kpis, out.result.kpis, check_dtype=False)
    trips = pd.read_parquet(out.out_dir / "trips.parquet")
    assert len(trips) == len(setup.passengers)


def test_policies_decide_and_native_never_repositions(greedy, native, planner):
    assert greedy[0].result.kpis["moves"].sum() > 0
    assert planner.result.kpis["moves"].sum() > 0
    assert native.result.kpis["moves"].sum() == 0
    n_sa = native.result.counts.n_sa
    assert n_sa[..., 1:].sum() == 0  # every taxi on slot 0 (stay) in the native run


def test_the_fleets_time_by_state_is_what_the_observer_sees(greedy, native, setup):
    """The ``<state>_share`` KPIs: every period's shares sum to 1, SUMO's own dispatch never
    repositions, greedy does, and each share is the one of the taxi states the observer saw
    during the period (sampled at other instants, so near, not equal)."""
    from cdec_sumo.sumo.fleet import REPOSITIONING, STATE_NAMES

    cols = [f"{n}_share" for n in STATE_NAMES]
    for out in (greedy[0], native):
        k = out.result.kpis
        assert np.allclose(k[cols].sum(axis=1), 1.0)
        assert (k["occupied_share"] > 0).all() and (k["served"] > 0).all()
    assert (native.result.kpis["repositioning_share"] == 0).all()
    k = greedy[0].result.kpis
    assert (k["repositioning_share"] > 0).any()
    period_s = setup.scenario.period_s
    for t in range(len(k)):
        seen = np.array([np.bincount(st, minlength=len(STATE_NAMES)) for ts, _, _, st in greedy[1].steps
                         if t * period_s <= ts < (t + 1) * period_s], float)
        share = seen.sum(0) / seen.sum()
        assert np.allclose(k.loc[t, cols].to_numpy(float), share, atol=0.05), t
        assert (share[REPOSITIONING] > 0) == (k.loc[t, "repositioning_share"] > 0) or share[REPOSITIONING] < 0.02


def test_observer_sees_every_period_and_the_fleet(greedy, setup):
    out, rec = greedy
    H, M, Z = setup.domain.horizon, setup.domain.fleet_size, setup.domain.n_zones
    assert [p[0] for p in rec.periods] == list(range(H))
    for period, n_s, n_sa, series, kpis in rec.periods:
        np.testing.assert_array_equal(n_s, out.result.counts.n_s[0, period])
        np.testing.assert_array_equal(n_sa, out.result.counts.n_sa[0, period])
        assert {"free", "demand", "served", "unserved"} <= set(series) and series["demand"].shape == (Z,)
        assert kpis["period"] == period and "served" in kpis
    assert len(rec.steps) >= H * setup.scenario.period_s / Observer.step_stride_s / 6 - 1
    t, ids, xy, state = rec.steps[-1]
    assert len(ids) == M and xy.shape == (M, 2) and np.isfinite(xy).all()
    assert state.shape == (M,) and set(np.unique(state)) <= set(range(len(STATE_NAMES)))


class WhereTaxisAre(Observer):
    """At each period end (= the next period start), straight from SUMO: free taxis per zone of
    their road, busy taxis per zone of their last passenger's destination."""

    def __init__(self, setup):
        self.zmap, self.setup = setup.zmap, setup
        self.dest = dict(zip(setup.passengers["person"], setup.passengers["destination"]))
        self.free, self.busy, self.busy_road = {}, {}, {}

    def on_period(self, period, n_s, n_sa, zone_series, kpis):
        import libsumo

        veh, Z = libsumo.vehicle, self.zmap.n_zones
        free, busy, road = np.zeros(Z, int), np.zeros(Z, int), np.zeros(Z, int)
        empty = set(veh.getTaxiFleet(0))
        for v in veh.getTaxiFleet(-1):
            edge = veh.getRoadID(v)
            z = self.zmap.zone_of(veh.getRoute(v)[veh.getRouteIndex(v)] if edge.startswith(":") else edge)
            if v in empty:
                free[z] += 1
            else:
                road[z] += 1
                busy[self.dest[veh.getParameter(v, "device.taxi.currentCustomers").split()[-1]]] += 1
        self.free[period + 1], self.busy[period + 1], self.busy_road[period + 1] = free, busy, road


def test_a_busy_taxi_counts_where_its_passenger_gets_off(setup, tmp_path):
    """The model's state of a taxi with a passenger is the trip's destination (eq. A.2), so the
    bridge counts a busy taxi there, not on the road it is on at the period start."""
    seen = WhereTaxisAre(setup)
    res = run_in_sumo(setup, "greedy", tmp_path, observer=seen, isolate=False, write=False).result
    Z = setup.domain.n_zones
    moved = 0
    for t in seen.free:
        np.testing.assert_array_equal(res.counts.n_s[0, t, :Z], seen.free[t] + seen.busy[t])
        moved += int(np.abs(seen.busy[t] - seen.busy_road[t]).sum())
    assert sum(b.sum() for b in seen.busy.values()) > 0 and moved > 0  # busy taxis, some not yet in their zone


def test_a_passenger_who_got_a_taxi_is_delivered_after_a_short_drain(setup, tmp_path):
    """With a drain far shorter than a ride, the taxis still deliver the passengers they have
    (the model counts a trip as served when it gets a taxi): nobody assigned is left pending."""
    short = dataclasses.replace(setup, settings=dataclasses.replace(setup.settings, drain_s=5.0))
    res = run_in_sumo(short, "greedy", tmp_path).result
    trips = res.trips
    late = trips[trips["request_s"] > (setup.domain.horizon * setup.scenario.period_s) - 120]
    assert len(late) > 0 and late["assigned_s"].notna().any()  # some got a taxi just before the end
    assert (trips.loc[trips["assigned_s"].notna(), "status"] == "served").all()
    assert (trips.loc[trips["status"] == "pending", "assigned_s"].isna()).all()


def test_without_busy_states_a_busy_taxi_moves_once_it_has_dropped_off(setup, tmp_path):
    """In the C = 0 model every taxi is free at a period start, so in SUMO every taxi draws an
    action: the free ones move at once, a busy one after its drop-off (more moves than free
    taxis), and a move not made by the period's end lapses."""
    res = run_in_sumo(setup, "always-move", tmp_path, policy=AlwaysMove(), write=False).result
    M, k = setup.domain.fleet_size, res.kpis
    assert res.status == "ok"
    assert (res.counts.n_sa[0, ..., 1].sum(-1) == M).all()  # everyone drew slot 1
    assert (k["free_at_start"] < M).any()  # there were busy taxis at some period start
    assert (k["moves"] + k["move_failures"] > k["free_at_start"]).any()  # ... and they moved later
    assert (k["moves"] + k["move_failures"] <= M).all()  # at most one move per taxi and period


def test_repositioned_idle_taxis_arrive_in_their_target_zone_without_teleporting(setup, tmp_path):
    scen = setup.scenario.with_overrides(demand_mean=np.zeros_like(setup.scenario.demand_mean))
    empty = prepare(scen, seed=0)
    assert len(empty.passengers) == 0
    out = run_in_sumo(empty, "always-move", tmp_path, policy=AlwaysMove(), write=False)
    res, dom = out.result, empty.domain
    assert res.status == "ok" and res.teleports == 0
    assert (res.kpis["moves"] == dom.fleet_size).all() and (res.kpis["move_failures"] == 0).all()
    t, i, j, i2 = np.nonzero(res.counts.n_sas[0])
    assert len(t) > 0
    np.testing.assert_array_equal(dom.zone_of_state[i2], dom.target[i, j])  # landed where sent
    # every move is timed: sent at its period's start (free taxis), in the target zone within the period
    mv = res.moves
    assert len(mv) == res.kpis["moves"].sum() and (mv["origin"] != mv["target"]).all()
    P = empty.scenario.period_s
    since = mv["sent_s"] - mv["period"] * P
    assert ((since >= 0) & (since <= 5)).all()  # (the fleet enters the network in the first second)
    assert mv["duration_s"].notna().all() and (mv["duration_s"] > 0).all() and (mv["duration_s"] < P).all()
    # the taxi is in the target zone at its next period start (the counts), and a move's
    # origin is where the counts had the taxi
    per = mv.groupby(["period", "origin", "target"]).size()
    zid = list(empty.zmap.zone_ids)
    for (t_, a, b), n in per.items():
        assert res.counts.n_sa[0, t_, zid.index(a), list(dom.target[zid.index(a)]).index(zid.index(b))] >= n


def test_same_seed_same_run(greedy, setup, tmp_path):
    again = run_in_sumo(setup, "greedy", tmp_path, write=False)
    a, b = greedy[0].result, again.result
    np.testing.assert_array_equal(a.counts.n_sas, b.counts.n_sas)
    np.testing.assert_array_equal(a.kpis["served"], b.kpis["served"])


def test_counts_of_finished_periods_only(greedy):
    res = greedy[0].result
    c = res.counts
    assert isinstance(c, CountTable) and c.horizon == res.periods_done and c.n_s.shape[1] == res.periods_done + 1


def test_a_passenger_gives_up_only_before_a_taxi_is_assigned(setup, tmp_path):
    # Removing a passenger whose taxi is on its way is what crashed SUMO on real networks
    # (see Fleet.give_up): with a short patience many give up, none of them had a taxi.
    scen = load_scenario(GRID3)
    scen.sumo = {**scen.sumo, "patience_s": 60.0}
    impatient = prepare(scen, seed=0)
    trips = run_in_sumo(impatient, "stay", tmp_path, write=False).result.trips
    lost, served = trips[trips["status"] == "lost"], trips[trips["status"] == "served"]
    assert len(lost) > 0.1 * len(trips)
    assert lost["assigned_s"].isna().all()
    assert (served["assigned_s"] - served["request_s"] <= 60.0 + impatient.settings.dispatch_interval_s).all()
    assert (served["assigned_s"] <= served["pickup_s"]).all()


def test_a_stuck_taxi_moves_to_the_nearest_gap_behind_it_on_the_lane_that_leads_on():
    from cdec_sumo.sumo.fleet import _gap_at_or_behind

    queue = [100.0, 92.5, 85.0, 77.5, 60.0]  # vehicles standing at a red light
    assert _gap_at_or_behind(100.0, queue, 10.0) == 50.0
    assert _gap_at_or_behind(100.0, [50.0], 10.0) == 100.0
    assert _gap_at_or_behind(5.0, [5.0], 10.0) is None  # no room before the lane's start
    for pos in (_gap_at_or_behind(p, queue, 10.0) for p in (100.0, 70.0, 30.0)):
        assert pos is not None and all(abs(o - pos) >= 10.0 for o in queue)


def test_taxis_and_passengers_only_use_edges_long_enough_for_a_taxi():
    # SUMO's DRT town has many junction stubs shorter than a taxi ("Invalid departPos" before)
    from cdec_sumo.sumo.demand import MIN_EDGE_M

    drt = prepare(load_scenario(ROOT / "scenarios" / "drt"), seed=0)
    length = drt.zmap.length_m
    assert min(length.values()) < MIN_EDGE_M  # the town has such edges in its zones
    assert all(length[e] >= MIN_EDGE_M for e in drt.taxis["edge"])
    assert all(length[e] >= MIN_EDGE_M for e in drt.passengers["from_edge"])
    assert all(length[e] >= MIN_EDGE_M for e in drt.passengers["to_edge"])
    assert ((drt.taxis["pos"] > 0) & (drt.taxis["pos"] < drt.taxis["edge"].map(length))).all()


class MoveThenStay(Policy):
    """Every free taxi drives to slot 1 in even periods and stays in odd ones."""

    def probs(self, domain, obs, n_s, d_t, t):
        pi = np.zeros((n_s.shape[0], domain.n_states, domain.n_actions))
        pi[..., 1 if t % 2 == 0 else 0] = 1.0
        return pi


def test_a_taxi_told_to_stay_while_still_on_its_move_turns_back_and_that_is_not_a_move(setup, tmp_path):
    """Periods shorter than a move: at an odd period start many taxis are still on the way and
    are told to stay; they drive back into their zone, and the moves KPI counts only the moves
    their actions asked for (the logged ones), none in the stay periods."""
    scen = setup.scenario.with_overrides(demand_mean=np.zeros_like(setup.scenario.demand_mean), period_s=40.0)
    short = prepare(scen, seed=0)
    res = run_in_sumo(short, "move-then-stay", tmp_path, policy=MoveThenStay(), write=False).result
    assert res.status == "ok"
    moves = res.kpis["moves"].to_numpy()
    assert moves[0::2].sum() > 0 and moves[1::2].sum() == 0
    assert moves.sum() == len(res.moves)
    late = res.moves[res.moves["duration_s"].isna()]  # turned back before they got there
    assert len(late) > 0 and (late["period"] % 2 == 0).all()


class RemoveATaxi(Observer):
    """Takes one busy taxi out of the simulation in the second period (as SUMO does when it ends
    the route of a taxi that skipped a stop)."""

    step_stride_s = 30.0

    def __init__(self):
        self.removed = None

    def on_step(self, time_s, vehicle_ids, xy, state):
        import libsumo

        busy = [v for v, c in zip(vehicle_ids, state) if STATE_NAMES[c] != "free"]
        if self.removed is None and time_s >= 700.0 and busy:
            self.removed = busy[0]
            libsumo.vehicle.remove(self.removed)


def test_a_taxi_that_leaves_the_simulation_ends_the_run_as_a_crash_keeping_the_finished_periods(setup, tmp_path):
    seen = RemoveATaxi()
    res = run_in_sumo(setup, "greedy", tmp_path, observer=seen, isolate=False, write=False).result
    assert seen.removed is not None
    assert res.status == "crashed" and res.periods_done == 1
    assert f"taxi {seen.removed!r} left the simulation" in res.message and "period 1" in res.message
    assert res.counts.n_s[0, : res.periods_done + 1].sum(-1).tolist() == [setup.domain.fleet_size] * 2


DRT = ROOT / "scenarios" / "drt"  # an OpenStreetMap town from SUMO's wheel: streets with sidewalks


@pytest.fixture(scope="module")
def drt_idle():
    """SUMO's DRT town with no passengers, 2 periods: the fleet only repositions."""
    scen = load_scenario(DRT)
    scen = scen.with_overrides(horizon=2, demand_mean=np.zeros_like(scen.demand_mean[:2]))
    return prepare(scen, seed=0)


def test_on_streets_with_a_sidewalk_a_repositioned_taxi_stops_on_a_lane_it_may_use(drt_idle, tmp_path):
    zmap = drt_idle.zmap
    from cdec_sumo.sumo.network import load_net

    net = load_net(zmap.net_path)
    edges = [e for z in zmap.usable for e in z]
    walk = [e for e in edges if not net.getEdge(e).getLanes()[0].allows("taxi")]
    assert len(walk) > len(edges) / 2, "the town's lane 0 is no sidewalk any more: this test tests nothing"
    for e in walk:
        assert zmap.stop_lane[e] > 0 and net.getEdge(e).getLanes()[zmap.stop_lane[e]].allows("taxi")
        assert zmap.length_m[e] == pytest.approx(net.getEdge(e).getLanes()[zmap.stop_lane[e]].getLength())
    res = run_in_sumo(drt_idle, "always-move", tmp_path, policy=AlwaysMove(), write=False).result
    assert res.status == "ok"
    assert (res.kpis["move_failures"] == 0).all() and (res.kpis["moves"] == drt_idle.domain.fleet_size).all()


def test_a_taxi_whose_new_stop_sumo_refuses_stands_where_it_stood(drt_idle, tmp_path):
    """A refused move must not set the taxi off without a stop: SUMO would end its route and
    take it out of the simulation (seen on the DRT town: a taxi resumed from its drop-off)."""
    from cdec_sumo.sumo.bridge import Bridge
    from cdec_sumo.sumo.validate import make_runner

    setup = drt_idle
    # stops on lane 0, and only on edges whose lane 0 is a sidewalk: SUMO refuses every one
    sidewalk = [[e for e in z if setup.zmap.stop_lane[e] > 0] for z in setup.zmap.usable]
    assert all(sidewalk), "a zone without sidewalks: this test would not refuse there"
    zmap = dataclasses.replace(setup.zmap, stop_lane={}, usable=sidewalk)
    runner, rng = make_runner(setup, tmp_path)
    with runner:
        bridge = Bridge(runner, setup.domain, AlwaysMove(), zmap, setup.taxis, setup.passengers,
                        setup.demand, rng)
        bridge.start()
        api, fleet = runner.api, bridge.fleet
        for _ in range(30):
            runner.step()
        refused = 0
        for k, v in enumerate(fleet.ids):
            if not api.vehicle.isStopped(v):
                continue
            edge = api.vehicle.getRoadID(v)
            if not fleet.send(k, (int(fleet.zone[k]) + 1) % zmap.n_zones):
                refused += 1
                assert api.vehicle.isStopped(v) and api.vehicle.getRoadID(v) == edge
        assert refused >= 10
        for _ in range(300):
            runner.step()
        assert sorted(api.vehicle.getTaxiFleet(-1)) == sorted(fleet.ids)  # nobody left


class DropStops(Observer):
    """Takes every stop from three taxis driving in period 1 (as SUMO drops a stop it cannot
    keep, "skips stop"): one with a passenger on board, one on its way to a passenger, one free."""

    step_stride_s = 30.0

    def __init__(self):
        self.done: dict[str, tuple[str, list[str]]] = {}  # kind -> (taxi, its passengers)

    def on_step(self, time_s, vehicle_ids, xy, state):
        import libsumo

        veh = libsumo.vehicle
        if time_s < 700.0 or len(self.done) == 3:
            return
        for v, c in zip(vehicle_ids, state):
            kind = "idle" if STATE_NAMES[c] in ("free", "repositioning") else STATE_NAMES[c]
            if kind in self.done or any(v == t for t, _ in self.done.values()) or veh.isStopped(v):
                continue
            stops = veh.getStops(v)
            if not stops:
                continue
            self.done[kind] = (v, veh.getParameter(v, "device.taxi.currentCustomers").split())
            for _ in stops:
                veh.replaceStop(v, 0, "")
            assert not veh.getStops(v)


def test_a_taxi_sumo_left_without_a_stop_is_given_one_and_delivers_its_passenger(setup, tmp_path):
    seen = DropStops()
    res = run_in_sumo(setup, AlwaysMove.__name__, tmp_path, policy=AlwaysMove(), observer=seen,
                      isolate=False, write=False).result
    assert set(seen.done) == {"idle", "occupied", "to_pickup"}, seen.done
    assert res.status == "ok", res.message  # without restop: a taxi left the simulation
    assert res.kpis["restopped"].sum() >= 2  # the busy two (SUMO's device may give the idle one its idle stop first)
    trips = res.trips.set_index("person")
    for kind, (taxi, persons) in seen.done.items():
        for p in persons:  # the passenger on board and the one waiting both get where they are going
            assert trips.loc[p, "status"] == "served" and trips.loc[p, "taxi"] == taxi, (kind, p)
    assert (res.kpis["taxis_in_network"] == setup.domain.fleet_size).all()
