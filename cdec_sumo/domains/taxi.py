"""The zonal taxi domain (thesis §2.1.1, §5.6.1, §6.4.1, appendix A.1).

Local state: the zone z of a free taxi, or with the busy-state extension the pair (z, c),
c = periods until the taxi is free again (``max_busy_periods = C``; ``C = 0`` is exactly the
thesis model). State index ``c * Z + z``, so the free states come first.
Action slots: slot 0 stays, slot k >= 1 moves to the k-th neighbour of the zone; a busy taxi
has only slot 0 (keep driving). Global component ``d_t[z, z'']``: passengers per period.

Within a period a free taxi drives to its chosen zone z' (``nhat[z'] = sum_z n_sa[z, z']``
taxis arrive there), gets a passenger with probability ``min(d_t[z'] / nhat[z'], 1)``
(eq. A.1), then ends the period in ``z'' ~ d_t[z', z''] / d_t[z']`` (A.2) earning
``pbar[z', z'']``, otherwise stays in z' (A.3). Moving z -> z' costs ``cost[z, z']``.
Local reward A.4 (trip revenue A.5 minus move cost), global QoS reward A.6.

A scenario with ``[calibration]`` replaces A.1 by the service fitted from SUMO
(:mod:`cdec_sumo.calibration`: several trips per taxi and period, passengers served by
neighbour zones' spare taxis, less service from a taxi that moved this period, and trips a
zone has no taxis for driven by idle taxis nearby, and moves that are not made: their taxis
are busy all period and end it where they started); transitions and rewards still depend on
the counts only.

Knows nothing about learning or SUMO; imports numpy and scipy only.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import truncnorm

from ..calibration import drivers, load_calibration, neighbour_shares, present, service
from ..domain import Domain
from ..scenario import Scenario, busy_periods, qos_weights


CACHE_BYTES = 256 * 2**20  # the most the calibrated model keeps of its last answers (see TaxiDomain._pickup)


class TaxiDomain(Domain):
    """The taxi city of a :class:`~cdec_sumo.scenario.Scenario` as a collective domain."""

    noop_action = 0  # slot 0: stay in the zone
    global_critic = "taxi"  # appendix B.2.2's taxi critic (cdec_sumo.learn.critics.TaxiGlobalCritic)
    agents_label = "taxis"
    zoned = True
    kpi_names = ("requests", "served", "unserved", "revenue", "move_cost", "qos_penalty", "objective")

    @classmethod
    def from_scenario(cls, scenario, **kwargs):
        return cls(scenario, **kwargs)

    def __init__(self, scenario: Scenario, native: bool = False):
        """``native``: the model's stand-in for SUMO's own dispatch, i.e. the service fitted to
        its runs where the calibration file has one (``[native]``)."""
        self.scenario = scen = scenario
        self.n_zones = Z = scen.n_zones
        self.max_busy = C = scen.max_busy_periods
        self.n_states = Z * (C + 1)
        self.n_actions = 1 + max((len(n) for n in scen.neighbors), default=0)
        self.horizon = scen.horizon
        self.fleet_size = scen.fleet_size
        S, A = self.n_states, self.n_actions

        # target[i, j]: zone that action slot j of state i drives to (-1: invalid slot).
        self.target = np.full((S, A), -1, int)
        for z in range(Z):
            self.target[z, 0] = z
            for k, nb in enumerate(scen.neighbors[z]):
                self.target[z, k + 1] = nb
        for c in range(1, C + 1):
            self.target[c * Z : (c + 1) * Z, 0] = np.arange(Z)
        self.valid = self.target >= 0
        self.zone_of_state = np.tile(np.arange(Z), C + 1)
        self.busy_of_state = np.repeat(np.arange(C + 1), Z)

        self.slot_zone = np.where(self.valid, self.target, 0)  # safe gather index
        free_valid = self.valid.copy()
        free_valid[Z:] = False
        self._free_valid = free_valid
        self.busy_next = busy_periods(scen)  # [Z, Z] extra busy periods of a trip
        # Transition group of each (state, slot): the target zone, or "still busy" for busy states.
        self._group = self.slot_zone.copy()
        self._group[Z:, :] = np.arange(Z, S)[:, None]
        self.fare = scen.fare
        self.qos_w = qos_weights(scen)  # [Z] w_z, 0 outside the QoS zones
        self.move_cost = scen.move_cost
        # cost[i, j] of each (state, slot): the empty drive of a free taxi.
        self.slot_cost = np.where(free_valid, scen.move_cost[self.zone_of_state[:, None], self.slot_zone], 0.0)

        self.state_labels = [
            scen.zone_ids[z] if c == 0 else f"{scen.zone_ids[z]}+{c}"
            for c in range(C + 1) for z in range(Z)
        ]
        self.action_labels = [
            [scen.zone_ids[self.target[i, j]] if self.valid[i, j] else "-" for j in range(A)]
            for i in range(S)
        ]
        self.obs_dim = Z + (C + 1 if C else 0) + 2 * A + self.horizon
        self.calibration = None  # the thesis model; else the fitted service (cdec_sumo.calibration)
        if scen.calibration is not None:
            self.calibration = load_calibration(scen.calibration, list(scen.zone_ids), scen.horizon,
                                                period_s=scen.period_s, start_hour=scen.start_hour)
            if native and self.calibration.native is not None:
                self.calibration = self.calibration.native
            self._shares = neighbour_shares(scen.neighbors, Z)
        self._served_cache: dict = {}  # t -> (n_sa, d_t, _pickup's result): see _pickup
        # the zones whose trips n's taxis may drive without the city-wide stage (its own and its
        # neighbours': its free slots' targets), for _trip_ends
        self._slot_open = self.valid[:Z].astype(float)  # [Z, A]

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_served_cache": {}}  # (a copy for another process starts empty)

    # ------------------------------------------------------------------ helpers
    def state_index(self, zone: np.ndarray, busy: np.ndarray | int = 0) -> np.ndarray:
        return np.minimum(busy, self.max_busy) * self.n_zones + zone

    def zone_demand(self, d_t: np.ndarray) -> np.ndarray:
        """``d_t[z] = sum_z'' d_t[z, z'']``: [B, Z]."""
        return d_t.sum(-1)

    def incoming(self, n_sa: np.ndarray) -> np.ndarray:
        """``nhat[z'] = sum_z n_sa[z, z']`` of free taxis (busy taxis do not look for passengers): [B, Z]."""
        return present(n_sa[:, : self.n_zones], self.target[: self.n_zones], None)[0]

    def _pickup(self, n_sa: np.ndarray, d_t: np.ndarray, t: int | None = None):
        """(dz, nhat, p_pick, q, served, trips): zone demand, arriving taxis, the chance that a
        taxi in z' gets work (eq. A.1), where it then ends (``q[b, z', z'']``, eq. A.2), the
        passengers served by zone (all [B, Z] but q), and under calibration the trips of each
        zone z that the taxis of each zone n drive (``trips[b, n, z]``, :func:`drivers`; None:
        the thesis model)."""
        keep = self.calibration is not None and (t is None or isinstance(t, (int, np.integer)))
        if keep:
            # The calibrated service costs [B, Z, Z] arrays, and a learner asks for the same period
            # twice (its transitions while sampling, then its rewards): the last answer of each
            # period is kept and given again for the very same counts and demand (read-only).
            t = None if t is None else int(t)
            hit = self._served_cache.get(t)
            if hit is not None and hit[0].shape == n_sa.shape and hit[1].shape == d_t.shape and \
                    np.array_equal(hit[0], n_sa) and np.array_equal(hit[1], d_t):
                return hit[2]
        dz = self.zone_demand(d_t).astype(float)
        cal = self.calibration
        # The taxis there (a move not made, under calibration, counts nowhere), and of them those that moved in.
        nhat, moved = present(n_sa[:, : self.n_zones], self.target[: self.n_zones],
                              None if cal is None else cal.made_at(t))
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(dz[..., None] > 0, d_t / dz[..., None], 0.0)  # destination split, eq. A.2
            if cal is None:
                p_pick = np.where(nhat > 0, np.minimum(dz / nhat, 1.0), (dz > 0).astype(float))  # eq. A.1
                return dz, nhat, p_pick, q, np.minimum(dz, nhat), None
            able, moved = cal.trusted(nhat, moved)  # (a crowd beyond what the fit saw: no more capacity)
            sv = service(able, dz, cal.kappa_at(t), cal.beta, self._shares, cal.gamma, moved=moved, rho=cal.rho,
                         sharpness=cal.sharpness, smooth=cal.smooth, fleet=cal.fleet(), offer=cal.offer)
            # Who drives which trip (one trip per taxi where there are taxis for it): a taxi with
            # work ends where its trip, or one of its trips, ends.
            trips, work = drivers(nhat, sv, self._shares, cal.open_to())  # [B, Z(n), Z(z)], [B, Z(n)]
            per_zone = trips.sum(-1)
            q_mix = np.where(per_zone[..., None] > 0, self._trip_ends(trips, q, cal.gamma is None) / per_zone[..., None],
                             0.0)
            p_pick = np.where(nhat > 0, np.minimum(work / nhat, 1.0), 0.0)
        out = dz, nhat, p_pick, q_mix, sv.served, trips
        if not keep:  # (periods given per episode, [B])
            return out
        for v in out:
            v.setflags(write=False)  # shared by the calls the cache answers
        if sum(v.nbytes for hit in self._served_cache.values() for v in hit[2]) + trips.nbytes < CACHE_BYTES:
            self._served_cache[t] = (np.array(n_sa), np.array(d_t), out)
        else:
            self._served_cache.clear()
        return out

    def _trip_ends(self, trips: np.ndarray, q: np.ndarray, local: bool) -> np.ndarray:
        """``trips @ q`` [B, Z(n), Z(y)]: where the trips zone n's taxis drive end. ``local``:
        no city-wide stage, so n's taxis drive trips of its own and its neighbours' zones only,
        and the sum runs over those (A terms, not Z: the [B, Z, Z, Z] product is most of a
        calibrated period's cost on a city of many zones, and with no BLAS call it does not wait
        for a second core: numpy's threaded product took 19 ms instead of 0.5 beside another process)."""
        if not local:
            return np.matmul(trips, q)
        Z = self.n_zones
        to = self.slot_zone[:Z]  # [Z, A]
        per_slot = trips[:, np.arange(Z)[:, None], to]  # [B, Z, A]: the trips of each slot's zone
        per_slot *= self._slot_open
        return np.einsum("bna,bnay->bny", per_slot, q[:, to])

    def mean_fare(self, d_t: np.ndarray) -> np.ndarray:
        """Mean fare of a trip starting in each zone, ``sum_z'' d[z,z'']/d[z] pbar[z,z'']``: [B, Z]."""
        dz = self.zone_demand(d_t).astype(float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(dz > 0, (d_t * self.fare).sum(-1) / dz, 0.0)

    # ------------------------------------------------------------------ Domain
    def obs_layout(self) -> dict:
        """Own zone (and busy level) one-hot, then the slots' free taxis and demand, then the period."""
        code = self.n_zones + (self.max_busy + 1 if self.max_busy else 0)
        counts = code + 2 * self.n_actions
        return {"dim": self.obs_dim, "state": (0, code), "counts": (code, counts), "period": (counts, self.obs_dim)}

    def global_input(self, d: np.ndarray) -> np.ndarray:
        """Zone demand ``d_t[z]`` [B, H, Z], the taxi critic's input."""
        return self.zone_demand(d).astype(np.float32)

    def fingerprint(self) -> dict:
        """The scenario's (zones, adjacency, horizon, busy states, calibration file)."""
        return self.scenario.fingerprint()

    def expected_global(self, samples: int = 256, seed: int = 0) -> np.ndarray:
        """The scenario's expected OD demand [1, H, Z, Z] (E[v_z] = 1: the truncation is symmetric)."""
        return np.asarray(self.scenario.demand_mean, float)[None]

    def initial_distribution(self) -> np.ndarray:
        b0 = np.zeros(self.n_states)
        b0[: self.n_zones] = self.scenario.initial
        return b0

    def demand_multiplier(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        """The demand noise model (thesis §5.6.1): ``v_z ~ N(1, sigma_z)`` truncated to [0, 2], of
        ``shape`` [..., Z] (1 where sigma_z = 0). The one place it is defined: the samplers and
        OAA's scenarios draw from it."""
        sigma = np.broadcast_to(self.scenario.sigma, shape)
        v = np.ones(shape)
        noisy = sigma > 1e-9
        if noisy.any():
            s = sigma[noisy]
            v[noisy] = truncnorm.rvs(-1.0 / s, 1.0 / s, loc=1.0, scale=s, random_state=rng)
        return v

    def sample_global(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """Demand ``d`` [B, H, Z, Z] (int): expected OD demand times ``v_z ~ N^(1, sigma_z)`` on [0, 2]."""
        scen = self.scenario
        v = self.demand_multiplier(rng, (batch, self.horizon, self.n_zones))
        lam = scen.demand_mean[None] * v[..., None]
        if scen.demand_sampling == "poisson":
            return rng.poisson(lam).astype(np.int32)
        return np.floor(lam + rng.random(lam.shape)).astype(np.int32)

    def observation(self, n_s: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        """Own zone (one-hot), busy level, free taxis and demand of each slot's zone / M, period."""
        B, Z, S, M = n_s.shape[0], self.n_zones, self.n_states, self.fleet_size
        parts = [np.broadcast_to(np.eye(Z)[self.zone_of_state], (B, S, Z))]
        if self.max_busy:
            parts.append(np.broadcast_to(np.eye(self.max_busy + 1)[self.busy_of_state], (B, S, self.max_busy + 1)))
        free = n_s[:, :Z].astype(float)
        dz = self.zone_demand(d_t).astype(float)
        parts.append(np.where(self.valid, free[:, self.slot_zone], 0.0) / M)
        parts.append(np.where(self.valid, dz[:, self.slot_zone], 0.0) / M)
        period = np.zeros((B, S, self.horizon))
        period[..., min(t, self.horizon - 1)] = 1.0
        parts.append(period)
        return np.concatenate(parts, axis=-1)

    def transition_groups(self, n_sa: np.ndarray, d_t: np.ndarray, t: int):
        """``P_l`` in shared form: (L [B, G, S], key [S, A]) with ``P_l[b, i, j] = L[b, key[i, j]]``.

        Group z' < Z is "drove to zone z'"; with busy states, group Z + s is "busy in state s".
        """
        B, Z, S = n_sa.shape[0], self.n_zones, self.n_states
        _, _, p_pick, q, _, _ = self._pickup(n_sa, d_t, t)
        # land[b, z', s']: where a free taxi that drove to z' is at the next period.
        # Groups: Z "drove to z'" groups, then one per busy state.
        free = np.zeros((B, Z, S))
        dest_state = self.busy_next * Z + np.arange(Z)[None, :]  # [Z, Z] state after trip z'->z''
        # Distinct z'' give distinct states, so a plain scatter (no accumulation) is exact.
        flat = (np.arange(Z)[:, None] * S + dest_state).ravel()
        free.reshape(B, -1)[:, flat] = (p_pick[..., None] * q).reshape(B, -1)
        free[:, np.arange(Z), np.arange(Z)] += 1.0 - p_pick  # eq. A.3: no passenger, stay in z'
        land = np.zeros((B, S, S))
        land[:, :Z] = free
        busy = np.arange(Z, S)
        land[:, busy, busy - Z] = 1.0  # a busy taxi has one period less to go
        e = None if self.calibration is None else self.calibration.made_at(t)
        if e is None:
            return land, self._group
        # Moves that may not be made (calibrated made): one group per (zone, slot), "made" with
        # probability made[z], else busy all period, ending it in z.
        e = np.broadcast_to(np.asarray(e, float), (B, Z))
        moves = free[:, self.slot_zone[:Z]]  # [B, Z, A, S]
        moves *= e[:, :, None, None]
        zones = np.arange(Z)
        moves[:, zones, :, zones] += (1.0 - e).T[:, :, None]  # busy all period in z: state z next
        moves[:, :, 0] = free  # staying is always possible
        A = self.n_actions
        groups = np.concatenate([moves.reshape(B, Z * A, S), land[:, Z:]], axis=1)
        key = np.arange(S * A).reshape(S, A)
        key[Z:] = Z * A + np.arange(S - Z)[:, None]
        return groups, key

    def transition(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        L, key = self.transition_groups(n_sa, d_t, t)
        return L[:, key]  # [B, S, A, S]

    def local_reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        """eq. A.4: ``-cost[z, z'] + min(d[z']/nhat[z'], 1) * mean fare of z'`` per free (z, slot);
        calibrated: ``-cost[z, z']`` plus the fares of the trips the taxis of z' drive, per unit of
        capacity, times 1 for a taxi that stayed and ``rho * made[z]`` for a move. Summed over the
        counts: revenue less move costs, as ``period_kpis``."""
        _, nhat, p_pick, _, _, trips = self._pickup(n_sa, d_t, t)
        mf = self.mean_fare(d_t)
        cal = self.calibration
        if trips is None:
            gain = p_pick * mf
            return np.where(self._free_valid, gain[:, self.slot_zone], 0.0) - self.slot_cost
        # The fares of the trips its zone's taxis drive (own zone's and neighbours'), shared in
        # proportion to the capacity each brings: a taxi that stayed 1, one that moved in rho
        # (it arrives during the period), so that a move earns what it adds, not a stayer's share.
        rho = float(cal.rho)
        e = cal.made_at(t)
        moved = present(n_sa[:, : self.n_zones], self.target[: self.n_zones], e)[1]
        weight = nhat - (1.0 - rho) * moved
        with np.errstate(divide="ignore", invalid="ignore"):
            per = np.where(weight > 0, np.einsum("bnz,bz->bn", trips, mf) / weight, 0.0)
        gain = per[:, self.slot_zone]  # [B, S, A]
        # a move earns rho of a stayer's share, and only if made (a move not made earns nothing:
        # its taxi is busy with a trip already paid)
        mover = np.broadcast_to(rho * (1.0 if e is None else np.asarray(e, float)), per.shape)
        mover = np.concatenate([mover, np.ones((per.shape[0], self.n_states - self.n_zones))], axis=1)[:, :, None]
        gain = np.concatenate([gain[:, :, :1], mover * gain[:, :, 1:]], axis=2)
        return np.where(self._free_valid, gain, 0.0) - self.slot_cost

    def global_reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        """eq. A.6: ``sum_z w_z min(0, nhat[z] - alpha d[z])``, ``w_z`` = w x the zone's mean fare."""
        scen = self.scenario
        if scen.qos_weight == 0:
            return np.zeros(n_sa.shape[0])
        dz = self.zone_demand(d_t)
        gap = np.minimum(0.0, self.incoming(n_sa) - scen.qos_alpha * dz)
        return (gap * self.qos_w).sum(-1)

    # ------------------------------------------------------------------ KPIs
    def period_kpis(self, n_sa: np.ndarray, d_t: np.ndarray, t: int | None = None) -> dict[str, np.ndarray]:
        """Per-period fleet KPIs of period t, each [B]: requests, served, unserved, revenue, move
        cost, QoS (t matters only to a calibrated model; None: its mean over periods)."""
        dz, _, _, _, served_z, _ = self._pickup(n_sa, d_t, t)  # the expected pickups
        revenue = (served_z * self.mean_fare(d_t)).sum(-1)
        move_cost = (n_sa * self.slot_cost).sum((1, 2))
        qos = -self.global_reward(n_sa, d_t, 0)
        requests = dz.sum(-1)
        return {
            "requests": requests.astype(float),
            "served": served_z.sum(-1),
            "unserved": requests - served_z.sum(-1),
            "revenue": revenue,
            "move_cost": move_cost,
            "qos_penalty": qos,
            "objective": revenue - move_cost - qos,
        }

    def zone_series(self, n_s: np.ndarray, n_sa: np.ndarray, d_t: np.ndarray,
                    t: int | None = None) -> dict[str, np.ndarray]:
        """Per-zone series of period t, each [B, Z]: free taxis, demand, served, unserved."""
        dz, _, _, _, served, _ = self._pickup(n_sa, d_t, t)
        return {"free": n_s[:, : self.n_zones].astype(float), "demand": dz.astype(float),
                "served": served, "unserved": dz - served}
