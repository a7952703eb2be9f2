"""Police patrolling (thesis §6.4.2, appendix A.4): patrol cars re-allocate between sectors so
that incidents are reached within their response-time threshold. Global rewards only.

The thesis's incident records (an Asian city's 24 sectors, 31 days) are not public;
:class:`PoliceConfig` generates a district with its statistics: 24 sectors on a 6 x 4 grid of
2.5 km, 16 cars (20 km/h: 10 minutes to a neighbouring sector), 5-minute periods over a 7 am - 7 pm shift (144 periods), 55 incidents per
shift on average (at most one per period), a share of them urgent (threshold 10 min = 2
periods; others 20 min = 4 periods), engagement 30-90 min; sectors differ in incident rates
(drawn once per district from the seed).

Local state ``(sector i, c)``: ``c`` periods until the car is free at its base sector i (state
index ``c * Z + i``, the free states first, as the taxis' busy states). A free car stays
(slot 0) or moves its base to a neighbouring sector (it arrives after the drive, A.12); a
busy car only keeps going (slot 0). The global component ``d_t = (incident?, sector, urgent,
engagement)``. When an incident comes, the command centre sends the earliest car (A.13-A.16):
the sector ``k*`` minimising drive time + the earliest free time of its cars, one car of that
group, each with chance ``1 / n`` (its count); that car is busy for the drive there and back
and the engagement. The team's reward is -1 for an incident reached after its threshold
(A.17). Simplifications, stated: the assignment sees the cars after this period's moves (the
thesis: the counts before them); cars decide every period (the thesis: only when an incident
comes; staying is always allowed, so a policy can wait).

``static_allocation`` solves the static baseline the thesis compares with ("MIP", [21]) as
the maximum expected covering location problem (Daskin 1983) with scipy's HiGHS MILP: the
number of cars per sector maximising the expected incidents within threshold when each car
is busy with the district's utilisation; with :meth:`PolicePatrol.with_allocation` the fleet
starts there (every episode the same counts) and ``stay`` keeps it there.

Imports numpy and scipy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..domain import Domain


@dataclass(frozen=True)
class PoliceConfig:
    """A generated district with the thesis's statistics (§6.4.2, A.4)."""

    nx: int = 6
    ny: int = 4
    cars: int = 16
    periods: int = 144  # 5-minute periods, 7 am - 7 pm
    incidents_per_shift: float = 55.0
    urgent_share: float = 0.3
    urgent_periods: int = 2  # 10 min
    other_periods: int = 4  # 20 min
    engagement: tuple[int, int] = (6, 18)  # periods, uniform (30-90 min)
    spacing_km: float = 2.5
    speed_kmh: float = 20.0  # city traffic: a neighbouring sector is 2 periods (10 min) away
    max_busy: int = 20  # busy levels kept (100 min): a longer job frees its car at that length
    rate_spread: float = 1.0  # sector rates ~ Gamma(1 / spread^2): 0 = all sectors alike
    seed: int = 0

    def __post_init__(self):
        lo, hi = self.engagement
        checks = [(self.nx >= 1 and self.ny >= 1 and self.nx * self.ny >= 2, "nx x ny must be at least 2 sectors"),
                  (self.cars >= 1, "cars must be at least 1"), (self.periods >= 1, "periods must be at least 1"),
                  (0 <= self.incidents_per_shift <= self.periods,
                   "incidents_per_shift must be in [0, periods] (at most one incident per period)"),
                  (0 <= self.urgent_share <= 1, "urgent_share must be in [0, 1]"),
                  (self.urgent_periods >= 1 and self.other_periods >= 1, "urgent_periods and other_periods must be >= 1"),
                  (1 <= lo <= hi, "engagement must be [lo, hi] periods with 1 <= lo <= hi"),
                  (self.spacing_km > 0 and self.speed_kmh > 0, "spacing_km and speed_kmh must be > 0"),
                  (self.max_busy >= 1, "max_busy must be at least 1"), (self.rate_spread >= 0, "rate_spread must be >= 0")]
        for ok, why in checks:
            if not ok:
                raise ValueError(why)


class PolicePatrol(Domain):
    """Patrol cars in sectors; incidents dispatched to the earliest car; -1 per late response."""

    noop_action = 0
    global_critic = "generic"
    agents_label = "cars"
    mean_global = False  # d holds an incident's sector: its mean is no sector (thesis §6.4.2: no average flow)
    kpi_names = ("incidents", "late", "objective")

    STARTS = ("spread", "mip")  # [police] start: cars drawn uniformly over sectors, or the static MIP allocation

    @classmethod
    def parameters(cls) -> dict:
        """The ``[police]`` table of a scenario file: :class:`PoliceConfig`'s fields but ``seed``
        (the scenario's seed draws the district), and ``start``: ``"spread"`` (each car in a
        uniformly drawn sector) or ``"mip"`` (every episode from :func:`static_allocation`, the
        thesis's static baseline; ``stay`` then keeps it)."""
        import dataclasses

        return {**{f.name: f.default for f in dataclasses.fields(PoliceConfig) if f.name != "seed"}, "start": "spread"}

    @classmethod
    def from_scenario(cls, scenario, **kwargs):
        params = dict(scenario.params)
        start = params.pop("start", "spread")
        if start not in cls.STARTS:
            raise ValueError(f"start must be one of {', '.join(map(repr, cls.STARTS))} (got {start!r})")
        dom = cls(PoliceConfig(**params, seed=scenario.seed), **kwargs)
        return dom.with_allocation(static_allocation(dom)) if start == "mip" else dom

    def period_kpis(self, n_sa, d_t, t=None):
        late = self.late(n_sa, d_t)
        return {"incidents": d_t[:, 0].astype(float), "late": late, "objective": -late}

    def __init__(self, config: PoliceConfig = PoliceConfig(), allocation: np.ndarray | None = None):
        cfg = self.config = config
        Z = self.n_zones = cfg.nx * cfg.ny
        self.fleet_size, self.horizon = cfg.cars, cfg.periods
        xy = np.array([[k % cfg.nx, k // cfg.nx] for k in range(Z)], float) * cfg.spacing_km
        km = np.abs(xy[:, None] - xy[None]).sum(-1)  # street (Manhattan) distance
        period_km = cfg.speed_kmh * 5.0 / 60.0
        self.travel = np.maximum(1, np.ceil(km / period_km - 1e-9)).astype(int)  # delta(i, j) periods; 1 within a sector
        self.neighbors = [sorted(j for j in range(Z) if km[i, j] == cfg.spacing_km) for i in range(Z)]
        rng = np.random.default_rng([cfg.seed, 11])
        shape = 1.0 / max(cfg.rate_spread, 1e-6) ** 2
        w = rng.gamma(shape, 1.0, Z) if cfg.rate_spread > 0 else np.ones(Z)
        self.sector_p = w / w.sum()
        self.p_incident = min(1.0, cfg.incidents_per_shift / cfg.periods)
        lo, hi = cfg.engagement
        self.max_busy = C = int(min(2 * self.travel.max() + hi, cfg.max_busy))
        self.n_states = S = Z * (C + 1)
        self.n_actions = A = 1 + max(map(len, self.neighbors))
        self.slot_target = np.full((S, A), -1, int)
        self.slot_target[np.arange(S), 0] = np.arange(S)  # stay / keep going (its own state)
        for i, nb in enumerate(self.neighbors):
            for k, j in enumerate(nb):
                self.slot_target[i, k + 1] = j  # a free car re-bases (its landing state, see _landing)
        self.valid = self.slot_target >= 0
        self.zone_of_state, self.busy_of_state = np.tile(np.arange(Z), C + 1), np.repeat(np.arange(C + 1), Z)
        self.state_labels = [f"s{i}" if c == 0 else f"s{i}+{c}" for c in range(C + 1) for i in range(Z)]
        self.action_labels = [[("stay" if j == 0 else f"to s{self.slot_target[i, j]}") if self.valid[i, j] else "-"
                               for j in range(A)] for i in range(S)]
        # Landing state of each (state, slot) before any dispatch: busy cars count down, a move
        # arrives after its drive (A.11, A.12).
        land = np.empty((S, A), int)
        for s in range(S):
            i, c = s % Z, s // Z
            for j in range(A):
                if not self.valid[s, j]:
                    land[s, j] = s
                elif c > 0:
                    land[s, j] = (c - 1) * Z + i
                elif j == 0:
                    land[s, j] = i
                else:
                    dest = self.slot_target[s, j]
                    land[s, j] = (self.travel[i, dest] - 1) * Z + dest
        self.landing = land
        self.obs_dim = Z + C + 1 + 2 * A + 1 + self.horizon
        self.allocation = None if allocation is None else np.asarray(allocation, int)
        if self.allocation is not None and (self.allocation.shape != (Z,) or self.allocation.sum() != cfg.cars):
            raise ValueError(f"allocation must give {Z} sectors' cars, {cfg.cars} in all")

    def with_allocation(self, allocation: np.ndarray) -> "PolicePatrol":
        """The same district, every episode starting from ``allocation`` [Z] cars per sector."""
        return PolicePatrol(self.config, allocation)

    # ------------------------------------------------------------------ Domain
    def initial_distribution(self) -> np.ndarray:
        b0 = np.zeros(self.n_states)
        b0[: self.n_zones] = (self.allocation / self.fleet_size if self.allocation is not None
                              else np.full(self.n_zones, 1.0 / self.n_zones))
        return b0

    def initial_counts(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        if self.allocation is None:
            return super().initial_counts(rng, batch)
        n = np.zeros((batch, self.n_states), np.int64)
        n[:, : self.n_zones] = self.allocation
        return n

    def sample_global(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """``d`` [B, H, 4] int: incident (0/1), sector, urgent (0/1), engagement periods."""
        cfg, H, Z = self.config, self.horizon, self.n_zones
        d = np.zeros((batch, H, 4), np.int32)
        d[..., 0] = rng.random((batch, H)) < self.p_incident
        d[..., 1] = rng.choice(Z, (batch, H), p=self.sector_p)
        d[..., 2] = rng.random((batch, H)) < cfg.urgent_share
        d[..., 3] = rng.integers(cfg.engagement[0], cfg.engagement[1] + 1, (batch, H))
        return d

    def _dispatch(self, n_sa: np.ndarray, d_t: np.ndarray):
        """Per episode: (landing counts [B, S], dispatched group [B] (-1: no incident), the
        assigned car's new state [B], response periods [B])."""
        B, S, Z = n_sa.shape[0], self.n_states, self.n_zones
        code = np.arange(B)[:, None] * S + self.landing.ravel()[None, :]
        land = np.bincount(code.ravel(), weights=n_sa.reshape(B, -1).ravel(), minlength=B * S).reshape(B, S)
        c_of = self.busy_of_state[None, :].repeat(B, 0).astype(float)
        c_of[land == 0] = np.inf
        earliest = c_of.reshape(B, -1, Z).min(1)  # [B, Z] earliest free time per sector
        loc = d_t[:, 1]
        resp = self.travel[:, loc].T + earliest  # [B, Z] response if sector k is sent
        k = resp.argmin(1)
        response = resp[np.arange(B), k]
        c_min = earliest[np.arange(B), k]
        has = d_t[:, 0] > 0  # some car is somewhere: the response is finite
        c0 = np.where(np.isfinite(c_min), c_min, 0).astype(int)
        group = np.where(has, c0 * Z + k, -1)
        busy = c0 + 2 * self.travel[k, loc] + d_t[:, 3]  # there, engaged, back to base
        assigned = np.minimum(busy, self.max_busy) * Z + k
        return land, group, assigned, np.where(has, response, 0.0)

    def transition_groups(self, n_sa: np.ndarray, d_t: np.ndarray, t: int):
        """Group = landing state; the dispatched group's cars each leave with chance 1 / n (A.13-A.16)."""
        B, S = n_sa.shape[0], self.n_states
        land, group, assigned, _ = self._dispatch(n_sa, d_t)
        L = np.broadcast_to(np.eye(S), (B, S, S)).copy()
        b = np.flatnonzero(group >= 0)
        if len(b):
            g = group[b]
            p = 1.0 / land[b, g]
            L[b, g, g] = 1.0 - p
            L[b, g, assigned[b]] += p
        return L, self.landing

    def transition(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        L, key = self.transition_groups(n_sa, d_t, t)
        return L[:, key]

    def local_reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        return np.zeros(n_sa.shape)

    def late(self, n_sa: np.ndarray, d_t: np.ndarray) -> np.ndarray:
        """1 where this period's incident is reached after its threshold: [B]."""
        _, group, _, response = self._dispatch(n_sa, d_t)
        threshold = np.where(d_t[:, 2] > 0, self.config.urgent_periods, self.config.other_periods)
        return ((group >= 0) & (response > threshold)).astype(float)

    def global_reward(self, n_sa: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        return -self.late(n_sa, d_t)  # A.17

    def observation(self, n_s: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
        """Own sector and busy level (one-hot each); free cars and whether the incident is in each
        slot's sector; whether there is an incident; the period."""
        B, S, Z = n_s.shape[0], self.n_states, self.n_zones
        sector = np.where(self.valid, self.slot_target % Z, 0)  # [S, A] each slot's sector
        code = np.concatenate([np.eye(Z)[self.zone_of_state], np.eye(self.max_busy + 1)[self.busy_of_state]], 1)
        parts = [np.broadcast_to(code, (B, S, code.shape[1]))]
        free = n_s[:, :Z].astype(float) / self.fleet_size
        parts.append(np.where(self.valid, free[:, sector], 0.0))
        here = (d_t[:, 0, None, None] > 0) & (sector[None] == d_t[:, 1, None, None])
        parts.append(np.where(self.valid, here, False).astype(float))
        parts.append(np.broadcast_to((d_t[:, 0] > 0).astype(float)[:, None, None], (B, S, 1)))
        period = np.zeros((B, S, self.horizon))
        period[..., min(t, self.horizon - 1)] = 1.0
        parts.append(period)
        return np.concatenate(parts, axis=-1)

    def obs_layout(self) -> dict:
        code = self.n_zones + self.max_busy + 1
        counts = code + 2 * self.n_actions + 1
        return {"dim": self.obs_dim, "state": (0, code), "counts": (code, counts), "period": (counts, self.obs_dim)}

    def global_input(self, d: np.ndarray) -> np.ndarray:
        """The incident as features: [B, H, Z + 2] (its sector one-hot if any, urgent, engagement)."""
        Z = self.n_zones
        g = np.zeros(d.shape[:2] + (Z + 2,), np.float32)
        has = d[..., 0] > 0
        g[..., :Z] = np.eye(Z, dtype=np.float32)[d[..., 1]] * has[..., None]
        g[..., Z] = d[..., 2] * has
        g[..., Z + 1] = d[..., 3] * has / self.config.engagement[1]
        return g

    def fingerprint(self) -> dict:
        return {**super().fingerprint(), "config": {k: list(v) if isinstance(v, tuple) else v
                                                    for k, v in self.config.__dict__.items()}}


def static_allocation(domain: PolicePatrol) -> np.ndarray:
    """The MEXCLP static allocation [Z] (cars per sector) by HiGHS (``scipy.optimize.milp``):
    maximise the expected share of incidents reached within threshold, each car busy with the
    district's utilisation q: a sector covered by k cars within threshold is served with chance
    ``1 - q^k``. Urgent and other incidents are weighted by their shares."""
    from scipy.optimize import Bounds, LinearConstraint, milp

    cfg, Z, M = domain.config, domain.n_zones, domain.fleet_size
    lo, hi = cfg.engagement
    busy = 2 * float((domain.travel * domain.sector_p[None]).sum(1).mean()) + (lo + hi) / 2.0
    q = min(0.95, domain.p_incident * busy / M)
    terms = []  # (weight, coverage row): incidents of sector l and urgency u covered by its k-th car
    for thr, share in ((cfg.urgent_periods, cfg.urgent_share), (cfg.other_periods, 1 - cfg.urgent_share)):
        cover = (domain.travel <= thr).astype(float)  # cover[s, l]: a car in s reaches l in time
        for l in range(Z):
            terms.append((domain.sector_p[l] * share, cover[:, l]))
    K = M
    n_z = len(terms) * K
    # Variables: x [Z] (cars per sector, integer), z [terms, K] in [0, 1] (the k-th covering car).
    c = np.concatenate([np.zeros(Z), -np.concatenate([[w * (1 - q) * q**k for k in range(K)] for w, _ in terms])])
    rows, lb, ub = [np.concatenate([np.ones(Z), np.zeros(n_z)])], [M], [M]
    for t, (_, cover) in enumerate(terms):
        row = np.zeros(Z + n_z)
        row[:Z] = -cover
        row[Z + t * K: Z + (t + 1) * K] = 1.0
        rows.append(row)  # sum_k z_tk <= sum_s cover[s] x_s
        lb.append(-np.inf)
        ub.append(0.0)
    res = milp(c, constraints=LinearConstraint(np.array(rows), lb, ub),
               integrality=np.concatenate([np.ones(Z), np.zeros(n_z)]),
               bounds=Bounds(np.zeros(Z + n_z), np.concatenate([np.full(Z, M), np.ones(n_z)])))
    if not res.success:
        raise RuntimeError(f"the static allocation MILP failed: {res.message}")
    x = np.round(res.x[:Z]).astype(int)
    x[np.argmax(x)] += M - x.sum()  # rounding
    return x


__all__ = ["PoliceConfig", "PolicePatrol", "static_allocation"]
