"""The bridge: run a zone-level policy car by car in SUMO and read the run back as counts.

Thesis names (SPEC §1, §4): ``n_s`` taxis per local state, ``n_sa`` per state and action
slot, ``n_sas`` per state, slot and the state at the next period start; ``pi(j | i, o)`` the
shared policy, ``o`` the observation the count model's own
:meth:`~cdec_sumo.domains.taxi.TaxiDomain.observation` computes.

Each period start (SPEC §4): read every taxi's zone and whether it is free -> its state
``i`` (a busy taxi counts in the zone of its passenger's destination, where it is free again,
as in the model (eq. A.2); with busy states ``C > 0`` as ``(that zone, 1)``)
-> ``n_s``; at the same moment each taxi's new state closes the previous period's ``n_sas``.
Every free taxi then samples its own action ``j ~ pi(. | i, o)`` (decentralised execution;
a centralised planner's ``n_sa`` is dealt out to the taxis of each state instead), and movers
drive to an edge of the target zone. Without busy states (``C = 0``: in the model every taxi
is free at a period start) a busy taxi draws its action too and makes its move once it has
dropped its passenger off; with ``C > 0`` busy taxis keep slot 0, as in the model. During the period, every
``dispatch_interval_s``, free taxis are sent to the waiting passengers of their zone and
passengers not in a taxi ``patience_s`` after their request give up (see
:class:`~cdec_sumo.sumo.fleet.Fleet`). A *native* run (the SUMO peer) leaves dispatch and
idling to SUMO (patience stays the bridge's) and records the same counts with every taxi on
slot 0. After the last period the run drains (``drain_s``): no more decisions, dispatch goes
on, so late passengers of the last period can still be served, and then every taxi that has a
passenger delivers them (at most ``RIDE_OUT_S``): a passenger who got a taxi counts as served.

Fares are booked per delivered passenger (``fare[origin, destination]`` of the scenario, to
the period of the request), empty driving from SUMO's odometers (distance minus occupied
distance, ``move_per_km`` per km). After the run, :func:`finalise` replaces the live trip
records by SUMO's own ``tripinfo`` (exact pickup, drop-off, taxi and route length).

The bridge reads SUMO and hands on counts, KPIs and trip records; it writes no files and
logs nothing. An :class:`Observer` (e.g. a Rerun recorder) can watch through two hooks.
Imports numpy, pandas and the count model; SUMO only through the runner's ``api``.
"""

from __future__ import annotations

import math
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from ..counts import CountTable
from ..sampler import draw_rows, row_cdf
from .demand import ZoneMap
from .fleet import STATE_NAMES, Fleet
from .runner import SumoRunner, SumoTrouble

PENDING, SERVED, LOST = 0, 1, 2
STATUS_NAMES = ("pending", "served", "lost")
RIDE_OUT_S = 3600.0  # after the drain: the longest a taxi has to deliver the passengers it has
KPI_COLUMNS = ("requests", "served", "unserved", "revenue", "move_cost", "qos_penalty", "objective")


class Observer:
    """Hooks into a bridged run; subclass and override what you need (defaults do nothing).

    ``on_step`` is called every ``step_stride_s`` simulated seconds, ``on_period`` at the end
    of every period. Arrays are the bridge's own copies; keep them if you like.
    """

    step_stride_s: float = 10.0

    def on_period(self, period: int, n_s: np.ndarray, n_sa: np.ndarray,
                  zone_series: dict[str, np.ndarray], kpis: dict[str, float]) -> None:
        """``n_s`` [S], ``n_sa`` [S, A] of the period; ``zone_series`` arrays [Z]."""

    def on_step(self, time_s: float, vehicle_ids: list[str], xy: np.ndarray, state: np.ndarray) -> None:
        """``xy`` [N, 2] metres, ``state`` [N] codes of :data:`~cdec_sumo.sumo.fleet.STATE_NAMES`."""


@dataclass
class BridgeResult:
    """What a run produced; ``counts`` holds the finished periods only."""

    counts: CountTable  # [1, periods_done (+1), ...]
    periods_done: int
    kpis: pd.DataFrame
    trips: pd.DataFrame
    status: str  # "ok" | "crashed" (SUMO failed, or a taxi left the simulation) | "gridlock"
    message: str
    teleports: int
    sim_s: float
    wall_s: float
    wall_sumo_s: float  # inside SUMO's simulation steps
    wall_routing_s: float = 0.0  # inside the commands SUMO answers by routing a taxi (dispatch, moves)
    collisions: int = 0  # vehicles SUMO reported colliding (counted, not teleported: --collision.action warn)
    moves: pd.DataFrame | None = None  # every move sent (Bridge.move_table): zones, period, sent and arrival times


def move_cost_per_km(scenario) -> float:
    """The scenario's empty-driving price per km (``move_cost = move_per_km * dist_km`` off the diagonal)."""
    off = ~np.eye(scenario.n_zones, dtype=bool) & (scenario.dist_km > 0)
    if not off.any():
        return 0.0
    return float(np.median(scenario.move_cost[off] / scenario.dist_km[off]))


class Bridge:
    """One SUMO run of one policy (or of SUMO's own dispatch, ``native=True``) on one demand."""

    def __init__(self, runner: SumoRunner, domain, policy, zmap: ZoneMap, taxis: pd.DataFrame,
                 passengers: pd.DataFrame, demand: np.ndarray, rng: np.random.Generator, *,
                 native: bool = False, observer: Observer | None = None):
        self.runner = runner
        self.api = runner.api
        self.domain = domain
        self.scenario = scen = domain.scenario
        self.policy = policy
        self.zmap = zmap
        self.native = native
        self.observer = observer
        self._kpi_cache: tuple | None = None  # ((periods done, sim time), kpis()) of the last call
        self.rng = rng
        self.demand = np.asarray(demand)  # [H, Z, Z]
        self.settings = runner.settings
        self.period_s = float(scen.period_s)
        self.H, self.S, self.A = domain.horizon, domain.n_states, domain.n_actions
        self.table = CountTable.zeros(1, self.H, self.S, self.A)
        neighbours = scen.neighbors if runner.settings.dispatch_scope == "neighbours" else None
        self.fleet = Fleet(self.api, list(taxis["taxi"]), taxis["zone"].to_numpy(), zmap, rng, neighbours)
        self.N = self.fleet.n
        self.move_per_km = move_cost_per_km(scen)

        # passengers, live
        self.pax = passengers.reset_index(drop=True)
        self.pax_person = self.pax["person"].to_numpy(dtype=object)
        self.pax_index = {p: k for k, p in enumerate(self.pax_person)}
        self.pax_period = self.pax["period"].to_numpy()
        self.pax_o = self.pax["origin"].to_numpy()
        self.pax_d = self.pax["destination"].to_numpy()
        self.pax_request = self.pax["request_s"].to_numpy()
        n = len(self.pax)
        self.pax_status = np.full(n, PENDING, np.int8)
        self.pax_dropoff = np.full(n, np.nan)
        self.pax_fare = np.zeros(n)
        self._patience_next = 0  # passengers before this index had their patience checked
        if n and (np.diff(self.pax_request) < 0).any():
            raise ValueError("passengers must be sorted by request time")

        # per period, live
        self.empty_m = np.zeros(self.H)
        self.moves = np.zeros(self.H, int)
        self.move_failed = np.zeros(self.H, int)
        self.unstuck = np.zeros(self.H, int)  # taxis moved off a lane that does not lead on (Fleet.unstick)
        self.restopped = np.zeros(self.H, int)  # taxis SUMO left with no stop, given one (Fleet.restop)
        self.free_start = np.zeros(self.H, int)
        self.time_by_state = np.zeros((self.H, len(STATE_NAMES)))  # taxis in each state, summed over dispatch rounds
        self.present = np.zeros(self.H + 1, int)
        self.wall = np.zeros(self.H)
        self.sim_start = np.zeros(self.H)
        self.periods_done = 0
        self._state = np.zeros(self.N, int)  # state of each taxi at the current period start
        self._action = np.zeros(self.N, int)
        self._empty = np.ones(self.N, bool)  # free (taxi device empty) at the current period start
        self.pending = np.full(self.N, -1, int)  # zone a busy taxi moves to once free (-1: none)
        self._odo = (np.zeros(self.N), np.zeros(self.N))
        self._next = {"dispatch": 0.0, "observe": 0.0, "check": 60.0}  # simulated times of the next ticks
        self.status, self.message = "ok", ""
        self._wall0 = time.perf_counter()

    # ------------------------------------------------------------------ the loop
    def run(self, on_period_end: Callable[["Bridge"], None] | None = None) -> BridgeResult:
        """All periods, then the drain; SUMO trouble ends the run early (see ``status``)."""
        self._wall0 = time.perf_counter()
        try:
            self.start()
            for t in range(self.H):
                self.step_period(t)
                if on_period_end is not None:
                    on_period_end(self)
            self.finish()
        except SumoTrouble as err:
            self.status, self.message = err.kind, str(err)
            self.runner.status, self.runner.message = err.kind, str(err)
        except Exception as err:  # a command SUMO could not survive (e.g. the traci link died)
            if _is_fatal(err):
                self.status, self.message = "crashed", f"SUMO crashed: {err}"
                self.runner.status, self.runner.message = self.status, self.message
            else:
                raise
        return self.result()

    def start(self) -> None:
        """Put the fleet on the road and read ``n_s[0]`` (the first step of :meth:`run`)."""
        self._insert_fleet()
        self._read_states(0)

    def step_period(self, t: int) -> None:
        """Period ``t`` of :meth:`run`: decide, simulate to its end, read ``n_s[t + 1]``.
        SUMO trouble raises :class:`SumoTrouble` (``run`` turns it into the status)."""
        w0 = time.perf_counter()
        self.sim_start[t] = self.runner.time_s
        self._decide(t)
        self._simulate_until((t + 1) * self.period_s)
        self._read_states(t + 1)
        self.wall[t] = time.perf_counter() - w0
        self.periods_done = t + 1
        self._period_done(t)

    def finish(self) -> None:
        """After the last period: let waiting and riding passengers finish (``drain_s``)."""
        self.pending[:] = -1  # no decisions after the horizon
        self._drain()

    def _insert_fleet(self) -> None:
        """Step until every taxi is on the road (all depart at t = 0; a blocked one a little later)."""
        api = self.api
        for _ in range(max(1, int(60 / self.settings.step_length_s))):
            self._on_arrivals(self.runner.step())
            if len(api.vehicle.getTaxiFleet(-1)) >= self.N:  # background cars do not count
                return

    def _simulate_until(self, end_s: float) -> None:
        """Step SUMO to ``end_s``: give-ups and dispatch every ``dispatch_interval_s``, the
        observer every ``step_stride_s``, a gridlock check every minute; arrivals every step."""
        run, s, nxt = self.runner, self.settings, self._next
        stride = self.observer.step_stride_s if self.observer is not None else math.inf
        now = run.time_s
        while now < end_s - 1e-9:
            if now >= nxt["dispatch"]:
                period = min(int(now // self.period_s), self.H - 1)
                if now < self.H * self.period_s:  # where the fleet's time goes (not in the drain)
                    here = self.fleet.in_network_mask()  # (a taxi not yet inserted is in no state)
                    self.time_by_state[period] += np.bincount(self.fleet.states()[here], minlength=len(STATE_NAMES))
                self.restopped[period] += self.fleet.restop(redispatch=not self.native,
                                                            park_free=s.native_idle == "stop")
                self._check_fleet(now)
                self._expire(now)
                if not self.native:
                    self.fleet.note_arrivals(now)
                    self._after_drop_off(now)
                    self.fleet.dispatch(now)
                self.unstuck[period] += self.fleet.unstick()
                nxt["dispatch"] = now + s.dispatch_interval_s
            if now >= nxt["observe"]:
                self._observe(now)
                nxt["observe"] = now + stride
            arrived = run.step()
            now = run.time_s
            if arrived:
                self._on_arrivals(arrived)
            if now >= nxt["check"]:
                run.check_progress(self.fleet.ids, busy=len(self.api.vehicle.getTaxiFleet(0)) < self.N)
                nxt["check"] = now + 60.0

    def _check_fleet(self, now: float) -> None:
        """Raise :class:`SumoTrouble` ("crashed") when a taxi left the simulation: SUMO ends a
        taxi's route after it skipped a stop (e.g. at a collision; sumo.log says "skips stop"),
        and the fleet the counts describe is then no longer whole."""
        vehicle = self.api.vehicle
        if len(vehicle.getTaxiFleet(-1)) >= self.N:
            return
        gone = []
        for v in sorted(set(self.fleet.ids) - set(vehicle.getTaxiFleet(-1))):
            try:
                vehicle.getRoadID(v)  # a teleporting taxi is still known
            except Exception:  # libsumo's TraCIException: "Vehicle ... is not known"
                gone.append(v)
        if gone:
            raise SumoTrouble("crashed", f"taxi {gone[0]!r} left the simulation at t={now:g} s (SUMO ended its "
                                         f"route; sumo.log says why, e.g. it skipped a stop), in period "
                                         f"{min(int(now // self.period_s), self.H - 1)}")

    def _drain(self) -> None:
        """After the horizon: no decisions; dispatch goes on for ``drain_s`` or until every
        passenger is done, then taxis that still have a passenger (to pick up or on board) take
        them where they are going, for at most ``RIDE_OUT_S`` more. A passenger who got a taxi
        is served, however long their ride: the model's ``served`` counts trips that got a taxi."""
        run = self.runner
        end = run.time_s + self.settings.drain_s
        while (self.pax_status == PENDING).any() and run.time_s < end:
            self._simulate_until(min(end, run.time_s + 60.0))
        end += RIDE_OUT_S
        while ((self.pax_status == PENDING).any() and run.time_s < end
               and len(self.api.vehicle.getTaxiFleet(-1)) > len(self.api.vehicle.getTaxiFleet(0))):  # one has a passenger
            self._simulate_until(min(end, run.time_s + 60.0))

    # ------------------------------------------------------------------ period start
    def _read_states(self, t: int) -> None:
        """``n_s[t]``; for t > 0 also closes ``n_sas[t-1]`` and the period's empty distance."""
        fleet, domain = self.fleet, self.domain
        if t > 0:
            self._check_fleet(self.runner.time_s)
        if not self.native:
            fleet.note_arrivals(self.runner.time_s)
        zone = fleet.read_zones()
        arrived = fleet.target == zone
        fleet.target[arrived] = -1
        empty = fleet.empty_mask()
        busy = np.where(empty, 0, min(1, domain.max_busy))
        state = domain.state_index(self._drop_off_zones(zone, empty), busy)
        self.table.n_s[0, t] = np.bincount(state, minlength=self.S)
        self.present[t] = len(self.api.vehicle.getTaxiFleet(-1))
        total, occ = fleet.odometers()
        if t > 0:
            np.add.at(self.table.n_sas[0, t - 1], (self._state, self._action, state), 1)
            self.empty_m[t - 1] = float(((total - self._odo[0]) - (occ - self._odo[1])).sum())
        self._odo = (total, occ)
        self._state = state
        self._empty = empty

    def _drop_off_zones(self, zone: np.ndarray, empty: np.ndarray) -> np.ndarray:
        """The zone each taxi counts in: a free taxi's own, a busy one's last passenger's
        destination, where it is free again (the model's state: eq. A.2 ends a trip's period in
        the destination). A busy taxi whose passenger the bridge does not know keeps its own."""
        zone = zone.copy()
        for k in np.flatnonzero(~empty):
            known = [self.pax_index[p] for p in self.fleet.customers(int(k)) if p in self.pax_index]
            if known:
                zone[k] = self.pax_d[known[-1]]
        return zone

    def _decide(self, t: int) -> None:
        """``n_sa[t]``: every free taxi draws its action; movers are sent on their way. Without
        busy states (``C = 0``) every taxi of the model is free at a period start, so a busy taxi
        draws its action too (from its state, its passenger's destination) and carries it out
        once it has dropped the passenger off (:meth:`_after_drop_off`)."""
        domain, fleet = self.domain, self.fleet
        state, free = self._state, self._empty
        n_s = self.table.n_s[0, t]
        d_t = self.demand[t]
        action = np.zeros(self.N, int)
        self.free_start[t] = int(free.sum())
        self.pending[:] = -1  # a move a busy taxi did not get to make lapses at the period's end
        everyone = domain.max_busy == 0
        if not self.native and (free.any() or everyone):
            idx = np.arange(self.N) if everyone else np.flatnonzero(free)
            if getattr(self.policy, "centralised", False):
                n_sa = np.asarray(self.policy.counts(self.rng, domain, n_s[None], d_t[None], t))[0]
                action[idx] = _deal_out(n_sa, state[idx], self.rng, free[idx])
            else:
                obs = domain.observation(n_s[None], d_t[None], t)
                pi = np.asarray(self.policy.probs(domain, obs, n_s[None], d_t[None], t))[0]  # [S, A]
                pi = np.where(domain.valid, np.maximum(pi, 0.0), 0.0)
                pi[pi.sum(1) <= 0, 0] = 1.0
                pi /= pi.sum(1, keepdims=True)
                action[idx] = draw_rows(self.rng, row_cdf(pi), state[idx])
            target = domain.target[state, action]
            moves0, failed0 = fleet.stats.moves, fleet.stats.move_failed
            for k in idx:
                if not free[k]:  # busy: after its drop-off, in the zone of its state
                    if target[k] != domain.zone_of_state[state[k]]:
                        self.pending[k] = target[k]
                elif target[k] != fleet.zone[k]:
                    fleet.send(int(k), int(target[k]), now_s=self.runner.time_s)
                else:
                    fleet.hold(int(k))
            self.moves[t] = fleet.stats.moves - moves0
            self.move_failed[t] = fleet.stats.move_failed - failed0
        self._action = action
        self.table.n_sa[0, t] = np.bincount(state * self.A + action, minlength=self.S * self.A).reshape(self.S, self.A)

    # ------------------------------------------------------------------ during the period
    def _after_drop_off(self, now: float) -> None:
        """Send the taxis that were busy at the period start and are free now where their
        action said (before dispatch can give them a passenger of the zone they stopped in)."""
        waiting = np.flatnonzero(self.pending >= 0)
        if not len(waiting):
            return
        fleet = self.fleet
        empty = fleet.empty_mask()
        t = min(int(now // self.period_s), self.H - 1)
        moves0, failed0 = fleet.stats.moves, fleet.stats.move_failed
        for k in waiting[empty[waiting]]:
            fleet.send(int(k), int(self.pending[k]), now_s=now)
            self.pending[k] = -1
        self.moves[t] += fleet.stats.moves - moves0
        self.move_failed[t] += fleet.stats.move_failed - failed0

    def _on_arrivals(self, arrived) -> None:
        """Passengers SUMO delivered in the last step: book their fares."""
        now = self.runner.time_s - self.settings.step_length_s  # the step they arrived in
        fare = self.scenario.fare
        for p in arrived:
            k = self.pax_index.get(p)
            if k is None or self.pax_status[k] != PENDING:  # a removed passenger "arrives" too
                continue
            self.pax_status[k] = SERVED
            self.pax_dropoff[k] = now
            self.pax_fare[k] = fare[self.pax_o[k], self.pax_d[k]]

    def _expire(self, now: float) -> None:
        """Passengers not in a taxi ``patience_s`` after their request give up (once each)."""
        limit = now - self.settings.patience_s
        k0 = self._patience_next
        k1 = int(np.searchsorted(self.pax_request, limit, side="right"))
        if k1 <= k0:
            return
        self._patience_next = k1
        cand = [k for k in range(k0, k1) if self.pax_status[k] == PENDING]
        for p in self.fleet.give_up([self.pax_person[k] for k in cand]):
            self.pax_status[self.pax_index[p]] = LOST

    def _observe(self, now: float) -> None:
        if self.observer is None:
            return
        fleet = self.fleet
        self.observer.on_step(now, fleet.ids, fleet.positions(), fleet.states())

    # ------------------------------------------------------------------ results
    def _period_done(self, t: int) -> None:
        if self.observer is None:
            return
        Z = self.domain.n_zones
        n_s, n_sa = self.table.n_s[0, t].copy(), self.table.n_sa[0, t].copy()
        mine = self.pax_period == t
        served = np.bincount(self.pax_o[mine & (self.pax_status == SERVED)], minlength=Z).astype(float)
        demand = self.demand[t].sum(-1).astype(float)
        taxis = np.bincount(self.domain.zone_of_state, weights=n_s, minlength=Z)
        series = {"free": n_s[:Z].astype(float), "taxis": taxis, "demand": demand,
                  "incoming": self.domain.incoming(n_sa[None].astype(float))[0],
                  "served": served, "unserved": demand - served}
        row = self.kpis().iloc[t].to_dict()
        self.observer.on_period(t, n_s, n_sa, series, row)

    def counts(self) -> CountTable:
        """The finished periods' count table (Omega holds for it)."""
        h = self.periods_done
        return CountTable(self.table.n_s[:, : h + 1].copy(), self.table.n_sa[:, :h].copy(),
                          self.table.n_sas[:, :h].copy())

    def trips(self) -> pd.DataFrame:
        """Per-passenger records as known now (pickup and route length come with :func:`finalise`)."""
        zid = np.asarray(self.zmap.zone_ids, dtype=object)
        assign = self.fleet.stats.assignment
        persons = self.pax["person"].to_numpy()
        none = ("", math.nan, -1)
        taxi = [assign.get(p, none)[0] if s == SERVED else "" for p, s in zip(persons, self.pax_status)]
        assigned = np.array([assign.get(p, none)[1] for p in persons], float)
        # The zone the assigned taxi was in ("" where SUMO's own dispatch chose it: not known).
        taxi_zone = np.asarray(list(zid) + [""], dtype=object)[[assign.get(p, none)[2] for p in persons]]
        return pd.DataFrame({
            "person": persons, "period": self.pax_period, "origin": zid[self.pax_o],
            "destination": zid[self.pax_d], "from_edge": self.pax["from_edge"].to_numpy(),
            "to_edge": self.pax["to_edge"].to_numpy(), "request_s": self.pax_request,
            "assigned_s": assigned, "pickup_s": np.full(len(persons), np.nan), "dropoff_s": self.pax_dropoff,
            "taxi": taxi, "taxi_zone": taxi_zone, "fare": self.pax_fare,
            "route_length_m": np.full(len(persons), np.nan),
            "status": np.asarray(STATUS_NAMES, dtype=object)[self.pax_status],
        })

    def move_table(self) -> pd.DataFrame:
        """Every move sent so far: taxi, zones, the period it was sent in, when, and when the
        taxi was in its target zone (checked every dispatch tick; NaN: it got a passenger or a
        new move first, or the run ended), and the duration in seconds."""
        log = self.fleet.move_records()
        zid = np.asarray(self.zmap.zone_ids, dtype=object)
        arr = np.array([r[1:] for r in log], float).reshape(-1, 4)
        sent, got = arr[:, 2], arr[:, 3]
        return pd.DataFrame({
            "taxi": np.asarray([self.fleet.ids[r[0]] for r in log], dtype=object),
            "origin": zid[arr[:, 0].astype(int)], "target": zid[arr[:, 1].astype(int)],
            "period": np.minimum(sent // self.period_s, self.H - 1).astype(int), "sent_s": sent,
            "arrived_s": got, "duration_s": got - sent})

    def kpis(self, trips: pd.DataFrame | None = None) -> pd.DataFrame:
        """Per-period KPIs of the finished periods (the abstract simulator's columns first).

        Without ``trips`` the table is computed once per simulated instant: the observer and the
        period-end callback of the same period share it."""
        if trips is not None:
            return period_kpis(self, trips)
        key = (self.periods_done, self._sim_time())
        if self._kpi_cache is None or self._kpi_cache[0] != key:
            self._kpi_cache = (key, period_kpis(self, self.trips()))
        return self._kpi_cache[1]

    def _sim_time(self) -> float:
        try:
            return float(self.runner.time_s)
        except Exception:  # SUMO is gone
            return float(self.runner.stats.steps * self.settings.step_length_s)

    def result(self) -> BridgeResult:
        trips = self.trips()
        return BridgeResult(
            counts=self.counts(), periods_done=self.periods_done, kpis=period_kpis(self, trips), trips=trips,
            status=self.status, message=self.message, teleports=self.runner.stats.teleports,
            sim_s=self._sim_time(),
            wall_s=time.perf_counter() - self._wall0, wall_sumo_s=self.runner.stats.wall_step_s,
            wall_routing_s=self.fleet.stats.routing_s, collisions=self.runner.stats.collisions, moves=self.move_table())


def fleet_time_shares(time_by_state: np.ndarray) -> dict[str, np.ndarray]:
    """``<state>_share`` per period: the share of the fleet's time in each taxi state (free,
    to_pickup, occupied, repositioning), from the taxis in the simulation counted in each state at
    every dispatch round (each row of ``time_by_state`` [H, 4] sums to taxis x rounds); NaN for a period with no
    round. A policy that repositions much in a fleet with no free taxi spends here what the
    passengers wait for."""
    total = time_by_state.sum(-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(total > 0, time_by_state / total, np.nan)
    return {f"{name}_share": share[:, k] for k, name in enumerate(STATE_NAMES)}


def period_kpis(bridge: Bridge, trips: pd.DataFrame) -> pd.DataFrame:
    """KPIs per finished period from the trip records (by request period) and the fleet counters."""
    h = bridge.periods_done
    dom = bridge.domain
    by = trips.groupby("period")
    idx = np.arange(h)
    requests = by.size().reindex(idx, fill_value=0).to_numpy(float)
    served = (trips["status"] == "served").groupby(trips["period"]).sum().reindex(idx, fill_value=0).to_numpy(float)
    lost = (trips["status"] == "lost").groupby(trips["period"]).sum().reindex(idx, fill_value=0).to_numpy(float)
    revenue = trips["fare"].where(trips["status"] == "served", 0.0).groupby(trips["period"]).sum()
    revenue = revenue.reindex(idx, fill_value=0.0).to_numpy(float)
    wait = (trips["pickup_s"] - trips["request_s"]).where(trips["status"] == "served")
    mean_wait = wait.groupby(trips["period"]).mean().reindex(idx).to_numpy(float)
    empty_km = bridge.empty_m[:h] / 1000.0
    move_cost = empty_km * bridge.move_per_km
    n_sa = bridge.table.n_sa[0, :h].astype(float)
    model = [dom.period_kpis(n_sa[t][None], bridge.demand[t][None], t) for t in range(h)]
    qos = np.array([m["qos_penalty"][0] for m in model])
    tele_t = np.array([tt for tt, _ in bridge.runner.stats.teleported])
    teleports = np.array([((tele_t >= bridge.sim_start[t]) & (tele_t < (t + 1) * bridge.period_s)).sum()
                          if len(tele_t) else 0 for t in range(h)])
    df = pd.DataFrame({
        "episode": np.zeros(h, int), "period": idx,
        "requests": requests, "served": served, "unserved": requests - served,
        "revenue": revenue, "move_cost": move_cost, "qos_penalty": qos,
        "objective": revenue - move_cost - qos,
        "lost": lost, "pending": requests - served - lost, "empty_km": empty_km,
        "mean_wait_s": mean_wait, "moves": bridge.moves[:h], "move_failures": bridge.move_failed[:h],
        "free_at_start": bridge.free_start[:h], "taxis_in_network": bridge.present[:h],
        "teleports": teleports.astype(int), "unstuck": bridge.unstuck[:h],
        "restopped": bridge.restopped[:h],
        **fleet_time_shares(bridge.time_by_state[:h]),
        "model_served": np.array([m["served"][0] for m in model]) if h else np.zeros(0),
        "model_move_cost": np.array([m["move_cost"][0] for m in model]) if h else np.zeros(0),
        "sim_start_s": bridge.sim_start[:h], "wall_s": bridge.wall[:h],
    })
    return df


# ---------------------------------------------------------------------- after the run
def read_tripinfo(path: str | Path) -> pd.DataFrame:
    """Passenger rides from SUMO's ``--tripinfo-output`` (``personinfo/ride``), one row per person.

    Columns: ``person``, ``request_s``, ``pickup_s`` (NaN: never picked up), ``dropoff_s``
    (NaN: not arrived), ``taxi`` ("" if none), ``route_length_m``, ``status``. A file cut
    short by a crash yields the rows before the cut.
    """
    rows = []
    try:
        for _, el in ET.iterparse(str(path), events=("end",)):
            if el.tag != "personinfo":
                continue
            ride = el.find("ride")
            if ride is not None:
                veh = ride.get("vehicle", "")
                pickup = float(ride.get("depart", "-1"))
                arrival = float(ride.get("arrival", "-1"))
                length = float(ride.get("routeLength", "-1"))
                picked = veh not in ("", "NULL") and pickup >= 0
                done = arrival >= 0
                status = ("served" if done else "pending") if picked else ("lost" if done else "pending")
                rows.append((el.get("id"), float(el.get("depart")), pickup if picked else math.nan,
                             arrival if picked and done else math.nan, veh if picked else "",
                             length if picked and length >= 0 else math.nan, status))
            el.clear()
    except (ET.ParseError, FileNotFoundError):
        pass
    return pd.DataFrame(rows, columns=["person", "request_s", "pickup_s", "dropoff_s", "taxi",
                                       "route_length_m", "status"])


def finalise(bridge: Bridge, result: BridgeResult, tripinfo: str | Path) -> BridgeResult:
    """Trip records and KPIs from SUMO's tripinfo (after the runner closed); live values remain
    where tripinfo has no row. ``trips.booked_fare`` keeps what the bridge booked live."""
    info = read_tripinfo(tripinfo).set_index("person")
    trips = result.trips.copy()
    trips["booked_fare"] = trips["fare"]
    # SUMO's record wins for every passenger it saw delivered; the others keep the live
    # status (a passenger removed for lack of patience has no tripinfo row).
    info = info[info["status"] == "served"]
    have = trips["person"].isin(info.index)
    sel = info.reindex(trips.loc[have, "person"])
    for col in ("pickup_s", "dropoff_s", "taxi", "route_length_m", "status"):
        trips.loc[have, col] = sel[col].to_numpy()
    fare = bridge.scenario.fare[bridge.pax_o, bridge.pax_d]
    trips["fare"] = np.where(trips["status"] == "served", fare, 0.0)
    result.trips = trips
    result.kpis = period_kpis(bridge, trips)
    return result


def _deal_out(n_sa: np.ndarray, state: np.ndarray, rng: np.random.Generator,
              first: np.ndarray | None = None) -> np.ndarray:
    """Actions for taxis in ``state`` [F] from a planner's counts ``n_sa`` [S, A].

    The moves of each state go to its taxis in random order, those marked ``first`` [F] (the
    free ones) before the others; any taxi beyond the planned moves stays (slot 0).
    """
    action = np.zeros(len(state), int)
    n_sa = np.asarray(n_sa, np.int64)
    for i in np.unique(state):
        who = np.flatnonzero(state == i)
        rng.shuffle(who)
        if first is not None:
            who = who[np.argsort(~first[who], kind="stable")]
        slots = np.repeat(np.arange(1, n_sa.shape[1]), np.maximum(n_sa[i, 1:], 0))[: len(who)]
        action[who[: len(slots)]] = slots
    return action


def _is_fatal(err: Exception) -> bool:
    """An error that means SUMO itself is gone (traci's FatalTraCIError, a closed connection)."""
    name = type(err).__name__
    return name in ("FatalTraCIError",) or isinstance(err, (ConnectionError, BrokenPipeError, EOFError))


__all__ = ["Bridge", "BridgeResult", "Observer", "finalise", "read_tripinfo", "period_kpis",
           "move_cost_per_km", "KPI_COLUMNS", "STATUS_NAMES"]
