"""The taxi fleet inside a running SUMO: where each taxi is, what it does, and commands to it.

:class:`Fleet` reads every taxi's zone (its edge's TAZ) and taxi-device state, sends a free
taxi to an edge of another zone, dispatches free taxis to the waiting passengers of their own
zone (oldest request first, nearest taxi; optionally a neighbour zone's taxi when the zone has
none), and removes passengers whose patience ran out before a taxi was assigned. It keeps only what SUMO cannot tell
cheaply: which taxis are repositioning and where to, and which passenger went to which taxi.

Repositioning uses what works in SUMO's microscopic model (SUMO 1.28): an idle taxi is
parked by its device (or still stands at its last drop-off), so ``vehicle.insertStop(v, 1,
..., flags=1)`` (a parking stop at the target edge, after the one it stands at) then
``vehicle.resume`` sends it off; a taxi already driving to such a stop has the stop replaced.
The stop goes on the edge's first lane that allows taxis (``ZoneMap.stop_lane``: lane 0 of an
OpenStreetMap street is often a sidewalk). If SUMO refuses the stop, the taxi stays as it was:
resuming first and then failing to insert would leave it without a stop, and SUMO would end its
route and take it out of the simulation. A later ``dispatchTaxi`` releases that stop.

All SUMO calls go through ``api`` (the libsumo or traci module the runner started). Imports
numpy only; the count model is the bridge's business.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from itertools import chain

import numpy as np

from .demand import ZoneMap

# Taxi state codes, as the observer sees them.
FREE, TO_PICKUP, OCCUPIED, REPOSITIONING = 0, 1, 2, 3
STATE_NAMES = ("free", "to_pickup", "occupied", "repositioning")
INVALID_DOUBLE = -1073741824.0  # SUMO's "no value" (libsumo / traci INVALID_DOUBLE_VALUE)
# Speed modes (TraCI ``setSpeedMode`` bits: safe speed, max accel, max decel, right of way at
# junctions, brake for red): SUMO's default, and the same without giving way to foes.
_SPEED_MODE_DEFAULT, _SPEED_MODE_FORCE = 0b11111, 0b10111
_REROUTED, _FORCING = "rerouted", "forcing"
_PICKED_UP = 8  # a taxi reservation's state: the person is on board (1 new, 2 retrieved, 4 assigned)


@dataclass
class DispatchStats:
    rounds: int = 0
    assigned: int = 0
    failed: int = 0
    moves: int = 0
    move_failed: int = 0
    turned_back: int = 0  # repositioning taxis told to stay, driving back into their zone (not moves)
    unstuck: int = 0  # stuck vehicles moved to a lane that leads on, rerouted around a turn, or forced in (Fleet.unstick)
    restopped: int = 0  # taxis SUMO left driving with no stop, given one again (Fleet.restop)
    routing_s: float = 0.0  # wall time of the commands SUMO answers by routing a taxi (dispatch, new stop)
    assignment: dict[str, tuple[str, float, int]] = field(default_factory=dict)  # person -> (taxi, time_s, taxi's zone)
    move_log: list[tuple[int, int, int, float, float]] = field(default_factory=list)  # every move sent:
    # (taxi, from zone, to zone, sent at s, in the target zone at s; NaN: did not get there)


class Fleet:
    """The taxis ``taxi_ids`` of a running simulation; ``home_zone`` where each was inserted."""

    def __init__(self, api, taxi_ids: list[str], home_zone: np.ndarray, zmap: ZoneMap,
                 rng: np.random.Generator, neighbours: list[list[int]] | None = None):
        self.api = api
        self.ids = list(taxi_ids)
        self.index = {v: k for k, v in enumerate(self.ids)}
        self.zmap = zmap
        self.rng = rng
        self.n = len(self.ids)
        self.neighbours = neighbours  # dispatch also from these zones when a zone has no free taxi
        self.zone = np.asarray(home_zone, int).copy()  # [N] last known zone
        self.target = np.full(self.n, -1, int)  # [N] zone a repositioning taxi drives to, -1: none
        self.stats = DispatchStats()
        self._res_xy: dict[str, tuple[float, float]] = {}
        self._helped: dict[str, str] = {}  # stuck vehicle -> _REROUTED | _FORCING, until it has moved
        self._moving: dict[int, tuple[int, int, float]] = {}  # taxi -> (from zone, to zone, sent at s)

    # ------------------------------------------------------------------ reading
    def _edge_zone(self, v: str) -> int:
        """Zone of the edge taxi ``v`` is on (a junction counts as the edge it came from)."""
        veh = self.api.vehicle
        edge = veh.getRoadID(v)
        if edge.startswith(":"):
            edge = veh.getRoute(v)[veh.getRouteIndex(v)]
        return self.zmap.zone_of(edge)

    def read_zones(self) -> np.ndarray:
        """Every taxi's current zone [N]; a taxi off the network (teleporting) keeps its last one."""
        api = self.api
        present = set(api.vehicle.getIDList())
        for k, v in enumerate(self.ids):
            if v not in present:
                continue
            z = self._edge_zone(v)
            if z >= 0:
                self.zone[k] = z
        return self.zone.copy()

    def empty_mask(self) -> np.ndarray:
        """[N] bool: the taxi device says empty (no passenger assigned or on board)."""
        mask = np.zeros(self.n, bool)
        for v in self.api.vehicle.getTaxiFleet(0):
            k = self.index.get(v)
            if k is not None:
                mask[k] = True
        return mask

    def in_network_mask(self) -> np.ndarray:
        """[N] bool: the taxi is in the simulation (inserted, not removed)."""
        mask = np.zeros(self.n, bool)
        hit = [self.index[v] for v in self.api.vehicle.getTaxiFleet(-1) if v in self.index]
        mask[hit] = True
        return mask

    def customers(self, k: int) -> list[str]:
        """The persons taxi k is to pick up or has on board, in SUMO's order (its last drop-off last)."""
        return self.api.vehicle.getParameter(self.ids[k], "device.taxi.currentCustomers").split()

    def states(self) -> np.ndarray:
        """[N] state codes FREE / TO_PICKUP / OCCUPIED / REPOSITIONING."""
        fleet, index = self.api.vehicle.getTaxiFleet, self.index
        code = np.full(self.n, FREE, np.int8)
        # getTaxiFleet(flag) lists the taxis whose state has all bits of flag: 1 pickup, 2 occupied;
        # state 3 (both) is in both lists and ends up occupied.
        for flag, c in ((1, TO_PICKUP), (2, OCCUPIED)):
            hit = [index[v] for v in fleet(flag) if v in index]
            if hit:
                code[hit] = c
        code[(code == FREE) & (self.target >= 0)] = REPOSITIONING
        return code

    def positions(self) -> np.ndarray:
        """[N, 2] x, y in metres (NaN for a taxi off the network: teleporting, or gone).

        One ``getPosition`` per taxi and no per-taxi Python work; SUMO answers a taxi that is
        not on the road (teleporting) with its invalid value, one that left the simulation with
        an error (then the taxis still there are asked one by one).
        """
        get = self.api.vehicle.getPosition
        try:
            xy = np.fromiter(chain.from_iterable(map(get, self.ids)), float, 2 * self.n).reshape(self.n, 2)
        except Exception:  # a taxi left the simulation
            xy = self._positions_one_by_one()
        xy[(xy == INVALID_DOUBLE).any(1)] = np.nan
        return xy

    def _positions_one_by_one(self) -> np.ndarray:
        veh = self.api.vehicle
        present = set(veh.getIDList())
        xy = np.full((self.n, 2), np.nan)
        for k, v in enumerate(self.ids):
            if v in present:
                xy[k] = veh.getPosition(v)
        return xy

    def odometers(self) -> tuple[np.ndarray, np.ndarray]:
        """([N] distance driven, [N] distance driven with a passenger), metres, from SUMO."""
        veh = self.api.vehicle
        present = set(veh.getIDList())
        total = np.zeros(self.n)
        occupied = np.zeros(self.n)
        for k, v in enumerate(self.ids):
            if v in present:
                total[k] = veh.getDistance(v)
                occupied[k] = float(veh.getParameter(v, "device.taxi.occupiedDistance") or 0.0)
        return total, occupied

    # ------------------------------------------------------------------ commands
    def send(self, k: int, zone: int, near: bool = False, now_s: float = math.nan) -> bool:
        """Send free taxi k to an edge of ``zone`` and park it there; False if SUMO refused.

        The edge is random (``near``: the one starting closest to the taxi), never its own.
        A move sent at ``now_s`` is timed until the taxi is in ``zone`` (:meth:`note_arrivals`).
        """
        self._refresh_zone(k)  # where it sets off from (a taxi that was busy has moved since)
        if not self._route_to(k, zone, near):
            self.stats.move_failed += 1
            return False
        self.stats.moves += 1
        self._end_move(k, math.nan)  # a move it was still on did not get there
        self._moving[k] = (int(self.zone[k]), int(zone), float(now_s))
        return True

    def hold(self, k: int) -> None:
        """Free taxi k stays in its current zone: a repositioning taxi outside its target turns
        back (not a move: its action is to stay; the move it was on is logged as not there)."""
        if self.target[k] >= 0 and self.target[k] != self.zone[k]:
            home = int(self.zone[k])
            self._refresh_zone(k)
            if self._route_to(k, home):
                self.stats.turned_back += 1
                self._end_move(k, math.nan)

    def _refresh_zone(self, k: int) -> None:
        """``zone[k]`` from the road taxi k is on (kept where the road is in no zone)."""
        src = self._edge_zone(self.ids[k])
        if src >= 0:
            self.zone[k] = src

    def _route_to(self, k: int, zone: int, near: bool = False) -> bool:
        """Give taxi k a parking stop on an edge of ``zone`` (see :meth:`send`); False if SUMO refused."""
        api, v = self.api, self.ids[k]
        veh = api.vehicle
        here = veh.getRoadID(v)
        edges = [e for e in self.zmap.usable[zone] if e != here] or self.zmap.usable[zone]
        if near:
            x, y = veh.getPosition(v)
            start = np.array([self.zmap.shape[e][0] for e in edges])
            edge = edges[int(np.argmin((start[:, 0] - x) ** 2 + (start[:, 1] - y) ** 2))]
        else:
            edge = edges[self.rng.integers(len(edges))]
        stop = dict(pos=self.zmap.stop_pos(edge), laneIndex=self.zmap.stop_lane.get(edge, 0), duration=1e6, flags=1)
        t0 = time.perf_counter()
        try:
            if veh.isStopped(v):  # the new stop first (refused: it stands on), then off it goes
                veh.insertStop(v, 1, edge, **stop)
                veh.resume(v)
            elif veh.getStops(v):
                veh.replaceStop(v, 0, edge, **stop)
            else:
                veh.insertStop(v, 0, edge, **stop)
        except Exception:  # e.g. no route to the edge: the taxi stays where it is
            return False
        finally:
            self.stats.routing_s += time.perf_counter() - t0
        self.target[k] = zone
        return True

    def _end_move(self, k: int, arrived_s: float) -> None:
        if k in self._moving:
            src, dst, t0 = self._moving.pop(k)
            self.stats.move_log.append((k, src, dst, t0, arrived_s))

    def move_records(self) -> list[tuple[int, int, int, float, float]]:
        """``stats.move_log`` and the moves still under way (not there yet: NaN)."""
        return self.stats.move_log + [(k, a, b, t0, math.nan) for k, (a, b, t0) in self._moving.items()]

    def note_arrivals(self, now_s: float) -> None:
        """Time the moves whose taxi is in its target zone now (``stats.move_log``; call it
        before :meth:`dispatch`); a move whose taxi got a new one first is logged as not there."""
        if not self._moving:
            return
        present = set(self.api.vehicle.getIDList())
        for k in list(self._moving):
            dst = self._moving[k][1]
            if self.target[k] != dst:
                self._end_move(k, math.nan)
            elif self.ids[k] in present and self._edge_zone(self.ids[k]) == dst:
                self._end_move(k, float(now_s))

    def give_up(self, persons) -> list[str]:
        """Remove those of ``persons`` (patience ran out) that no taxi is assigned to; returns them.

        Patience is the time a passenger waits for a taxi to be *assigned*: once one is on its
        way the passenger waits for it, and is never removed. Removing an assigned passenger is
        what crashed SUMO 1.28 on real networks: ``person.remove`` segfaults when the taxi of
        the passenger's reservation has left the simulation (a stale pointer in the taxi
        device), and a removal that cancels a pickup under way cuts the taxi's route to its
        current edge, where SUMO may fail to place the idle stop (a junction lane) and the
        taxi drives off the network. A reservation SUMO still lists as new or retrieved
        (``getTaxiReservations(3)``) has no taxi, and removing its passenger is safe.

        Patience is applied here, between steps, rather than by SUMO's
        ``--time-to-teleport.ride``, which cancels pickups under way as well.
        """
        if not persons:
            return []
        person = self.api.person
        unassigned = {p for r in person.getTaxiReservations(3) for p in r.persons}
        gone: list[str] = []
        for p in persons:
            if p not in unassigned:  # assigned, on board, or already gone
                continue
            person.remove(p)
            gone.append(p)
        return gone

    def restop(self, redispatch: bool = True, park_free: bool = True) -> int:
        """Give its stops back to every taxi that lost some; returns how many (the bridge calls
        it every dispatch round: a taxi that lost its stops may leave within seconds).

        SUMO drops a stop a vehicle cannot keep (sumo.log: "skips stop", e.g. when a teleport
        takes it past the stop, or the position became invalid). A taxi with no stop left
        drives to the end of its route and leaves the simulation, a passenger on board with it;
        one whose pickup was dropped drives to the drop-off of a passenger it never fetched, and
        then leaves (eclipse-sumo/sumo#16268, #14819). The bridge gives a taxi one reservation
        at a time, so a busy taxi needs its drop-off stop, and its pickup stop too until the
        passenger is aboard; one with fewer is dispatched to its reservations again
        (``redispatch``; only where the bridge dispatches).
        A free taxi driving with no stop parks on the nearest edge of the zone it is in, or of
        its move's target zone (``park_free``: where idle taxis stop, SUMO's idle behaviour
        "stop"; with "randomCircling" a free taxi drives without one). A taxi in a teleport
        waits until it is back on the road; one that has left already is
        :meth:`Bridge._check_fleet`'s business."""
        veh = self.api.vehicle
        to_pickup, occupied = set(veh.getTaxiFleet(1)), set(veh.getTaxiFleet(2))
        reservations = None
        n = 0
        for k, v in enumerate(self.ids):
            busy = v in to_pickup or v in occupied
            if busy and not redispatch:
                continue
            try:
                if busy:  # the bridge gives a taxi one reservation: its drop-off, and its pickup until aboard
                    if len(veh.getStops(v)) >= (1 if v in occupied else 2):
                        continue
                    customers = self.customers(k)
                elif veh.getStopState(v) & 1 or veh.getStops(v, 1):  # standing, or a stop ahead
                    continue
                if veh.getRoadID(v) == "":  # teleporting
                    continue
            except Exception:  # no longer in the simulation
                continue
            if busy:
                if reservations is None:
                    reservations = self.api.person.getTaxiReservations(0)
                mine = [r for r in reservations if set(r.persons) & set(customers)]
                on_board = [r.id for r in mine if r.state == _PICKED_UP]
                plan = on_board + [i for r in mine if r.state != _PICKED_UP for i in (r.id, r.id)]
                try:
                    if plan:
                        veh.dispatchTaxi(v, plan)
                        n += 1
                        continue
                except Exception:  # SUMO would not: park it at least (a passenger stays aboard)
                    pass
            elif not park_free:
                continue
            zone = int(self.target[k]) if self.target[k] >= 0 else self._edge_zone(v)
            if self._route_to(k, zone if zone >= 0 else int(self.zone[k]), near=True):
                n += 1
        self.stats.restopped += n
        return n

    def unstick(self, wait_s: float = 120.0) -> int:
        """Help every vehicle (taxi or background car) that has waited ``wait_s`` where SUMO
        would leave it until it teleports it; returns how many were helped this round.

        - On a lane with no link to its next route edge (SUMO: "waited too long (wrong lane)"):
          moved onto a lane of the same edge that has one, at the nearest gap. A vehicle given a
          new route mid-edge (a dispatch, a move) may have to reach a turning lane in a queue,
          and SUMO's lane-change model can leave it waiting there; this is the lane change a
          driver would force.
        - At a give-way line for ``2 * wait_s`` with no gap in the stream it must cross or join
          (SUMO: "waited too long (yield)", seen on Luxembourg's arterials with background
          traffic; at a light only while its turn shows a yielding green ``g``, never at red):
          rerouted around the edge behind that turn, once, or where its next stop lies on that edge
          round the block to reach it from another side (:meth:`_detour`); where no other way
          exists (a pickup across a U-turn) or it is still stuck on the new way, it
          forces its way in: it stops giving way (``setSpeedMode``, right of way ignored) until
          it has moved, then obeys the rules again. The prioritised cars brake for it, as they
          would in a city.
        Counted in ``kpis.parquet`` (``unstuck``).
        """
        api = self.api
        veh, lane_api = api.vehicle, api.lane
        present = veh.getIDList()
        alive = set(present)
        n = 0
        for v in [v for v in self._helped if v not in alive or veh.getWaitingTime(v) == 0]:
            if v in alive and self._helped[v] == _FORCING:  # it has moved: it gives way again
                veh.setSpeedMode(v, _SPEED_MODE_DEFAULT)
            del self._helped[v]
        for v in present:
            waited = veh.getWaitingTime(v)
            if waited < wait_s or self._helped.get(v) == _FORCING or veh.isStopped(v):
                continue
            lane = veh.getLaneID(v)
            if not lane or lane.startswith(":"):
                continue
            route, k = veh.getRoute(v), veh.getRouteIndex(v)
            if k < 0 or k + 1 >= len(route):
                continue
            nxt = route[k + 1]
            if self._leads_to(lane, nxt):
                # Its lane leads on: waiting for a gap or a light (a light turns green; SUMO's
                # check flags programs that never do). After ``2 * wait_s``: another way, or force.
                if waited >= 2 * wait_s and not any(d < 10.0 and state not in "gs" for _, _, d, state
                                                    in veh.getNextTLS(v)):  # not at a red, nor a free green
                    if v not in self._helped and (self._avoid(v, nxt) or self._detour(v, lane)):
                        self._helped[v] = _REROUTED
                    else:  # no other way, or still stuck on the new one
                        veh.setSpeedMode(v, _SPEED_MODE_FORCE)
                        self._helped[v] = _FORCING
                    n += 1
                continue
            edge = route[k]
            for i in range(api.edge.getLaneNumber(edge)):
                target = f"{edge}_{i}"
                if target != lane and self._leads_to(target, nxt):
                    room = veh.getLength(v) + 2 * veh.getMinGap(v)
                    others = [veh.getLanePosition(o) for o in lane_api.getLastStepVehicleIDs(target)]
                    pos = _gap_at_or_behind(min(veh.getLanePosition(v), lane_api.getLength(target) - 0.1),
                                            others, room)
                    if pos is None:
                        continue  # a queue all the way back: a later round may find a gap
                    try:
                        veh.moveTo(v, target, pos)
                    except Exception:
                        break
                    n += 1
                    break
        self.stats.unstuck += n
        return n

    def _leads_to(self, lane: str, edge: str) -> bool:
        """Whether ``lane`` has a link onto ``edge``."""
        return any(link[0].rsplit("_", 1)[0] == edge for link in self.api.lane.getLinks(lane))

    def _avoid(self, v: str, edge: str) -> bool:
        """Reroute vehicle ``v`` (through its stops) around ``edge``; True if its next edge changed."""
        veh = self.api.vehicle
        k = veh.getRouteIndex(v)
        t0 = time.perf_counter()
        try:
            veh.setAdaptedTraveltime(v, edge, 1e7)
            veh.rerouteTraveltime(v, False)
            veh.setAdaptedTraveltime(v, edge)  # forget the penalty: only this turn, now
        except Exception:
            return False
        finally:
            self.stats.routing_s += time.perf_counter() - t0
        route = veh.getRoute(v)
        return k + 1 < len(route) and route[k + 1] != edge

    def _detour(self, v: str, lane: str) -> bool:
        """Route vehicle ``v`` around the turn it waits at, not around the edge behind it: out by
        another link of its lane, then back to that edge by a way that does not come through
        this turn again (a driver who cannot turn left into a pickup's street goes straight on
        and comes round the block). For a next edge that cannot be avoided (a stop lies on it);
        True if a detour was set."""
        veh, sim = self.api.vehicle, self.api.simulation
        route, k = veh.getRoute(v), veh.getRouteIndex(v)
        here, nxt = route[k], route[k + 1]
        vtype = veh.getTypeID(v)
        t0 = time.perf_counter()
        best: tuple[float, list[str]] | None = None
        try:
            for link in self.api.lane.getLinks(lane):
                out = link[0].rsplit("_", 1)[0]
                if out == nxt:
                    continue
                way = sim.findRoute(out, nxt, vType=vtype)
                edges = list(way.edges)
                if edges and here not in edges and (best is None or way.travelTime < best[0]):
                    best = (way.travelTime, edges)
            if best is None:
                return False
            veh.setRoute(v, [here, *best[1], *route[k + 2:]])
        except Exception:  # SUMO refused the route (a stop it cannot keep): no detour
            return False
        finally:
            self.stats.routing_s += time.perf_counter() - t0
        return True

    def dispatch(self, now_s: float) -> int:
        """Assign waiting passengers to free taxis of their zone, oldest request first, nearest taxi.

        A repositioning taxi is free for its target zone only, once it has got there.
        Returns the number of assignments.
        """
        api = self.api
        waiting = api.person.getTaxiReservations(3)  # NEW | RETRIEVED: not assigned yet
        if not waiting:
            return 0
        self.stats.rounds += 1
        zone_of = self.zmap.zone_of
        need = {zone_of(r.fromEdge) for r in waiting}
        if self.neighbours is not None:
            need |= {n for z in need for n in self.neighbours[z]}
        veh = api.vehicle
        pools: dict[int, list] = {}
        for v in veh.getTaxiFleet(0):
            k = self.index.get(v)
            if k is None:
                continue
            z = self._edge_zone(v)
            if z < 0:
                continue
            self.zone[k] = z
            if z not in need or (self.target[k] >= 0 and self.target[k] != z):
                continue
            x, y = veh.getPosition(v)
            pools.setdefault(z, []).append((k, x, y))
        if not pools:
            return 0
        done = 0
        for res in sorted(waiting, key=lambda r: (r.reservationTime, r.id)):
            z = zone_of(res.fromEdge)
            pool = pools.get(z)
            if not pool and self.neighbours is not None:
                # no free taxi in the zone: the nearest free one of a neighbour zone
                cand = [(pools[n], i) for n in self.neighbours[z] if pools.get(n) for i in range(len(pools[n]))]
                if cand:
                    xy = self._res_xy.get(res.id) or self.zmap.position(res.fromEdge, res.departPos)
                    pool, _ = min(cand, key=lambda c: (c[0][c[1]][1] - xy[0]) ** 2 + (c[0][c[1]][2] - xy[1]) ** 2)
            if not pool:
                continue
            xy = self._res_xy.get(res.id)
            if xy is None:
                xy = self._res_xy[res.id] = self.zmap.position(res.fromEdge, res.departPos)
            px, py = xy
            best = min(range(len(pool)), key=lambda i: (pool[i][1] - px) ** 2 + (pool[i][2] - py) ** 2)
            k = pool[best][0]
            t0 = time.perf_counter()
            try:
                veh.dispatchTaxi(self.ids[k], [res.id])
            except Exception:  # SUMO refused (e.g. unreachable): leave it to the next round
                self.stats.failed += 1
                continue
            finally:
                self.stats.routing_s += time.perf_counter() - t0
            pool.pop(best)
            self.target[k] = -1
            for p in res.persons:
                self.stats.assignment[p] = (self.ids[k], now_s, int(self.zone[k]))
            self._res_xy.pop(res.id, None)
            done += 1
        self.stats.assigned += done
        return done


def _gap_at_or_behind(pos: float, others: list[float], room: float) -> float | None:
    """The position nearest ``pos`` and not ahead of it that is ``room`` clear of every vehicle
    in ``others`` (positions on the lane), or None."""
    for p in sorted([pos] + [o - room for o in others if o - room < pos], reverse=True):
        if p >= 0 and all(abs(o - p) >= room for o in others):
            return p
    return None


__all__ = ["Fleet", "DispatchStats", "FREE", "TO_PICKUP", "OCCUPIED", "REPOSITIONING", "STATE_NAMES"]
