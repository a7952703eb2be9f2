"""Centralised fleet planners over counts: the reference points the learned policies are measured by.

A planner sees every taxi (the whole count vector ``n_s``) and the current demand ``d_t`` and
returns the action counts directly (``centralised = True``)::

    counts(rng, domain, n_s [B, S], d_t [B, Z, Z], t) -> n_sa [B, S, A]   (int)

with ``sum_j n_sa[i, j] = n_s[i]``, only valid slots used, and busy states (``i >= Z``) on
slot 0. Three planners over the :class:`~cdec_sumo.domains.taxi.TaxiDomain`:

- :class:`PlusOne` -- the zonal form of the "plus-one" rebalancing rule of mobility-on-demand
  simulators (e.g. the Plus-One rebalancer of AMoDeus, Ruch et al., ITSC 2018): every taxi
  that leaves a zone with a passenger is replaced by an empty one, so each zone keeps its count.
- :class:`MinCostFlow` -- one step of a min-cost flow (a transport LP on the zone adjacency
  graph) that moves free taxis towards demand-proportional targets.
- :class:`OAA` -- the online anticipatory planner the thesis compares against (§6.4.1, after
  Mercier and Van Hentenryck, IJCAI 2007, its ref. [67]): each period it samples future demand
  scenarios, solves a fleet-flow LP on the time-expanded zone graph (sample average
  approximation, the first period's moves shared by all scenarios), and executes only the
  first period's moves.

The LPs are fluid (expected-value) versions of the count model of appendix A.1: moved taxis
arrive within the period, ``y[z] <= min(d[z], nhat[z])`` trips are served, served taxis land by
the destination split ``d[z, z''] / d[z]`` (after the trip's busy periods), the others stay
where they arrived. LP flows become counts by :func:`round_counts`. Thesis names: ``n_s``,
``n_sa``, ``nhat`` (incoming free taxis), ``d_t``; LP variables ``x`` (empty moves, staying
included), ``y`` (served trips), ``u`` (QoS shortfall of eq. A.6).

Knows the taxi domain's arrays (``target``, ``valid``, ``move_cost``, ``scenario``) but nothing
about learning or SUMO; imports numpy and scipy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from .scenario import busy_periods, qos_weights


def round_counts(flow: np.ndarray, n_s: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Integer ``n_sa`` [B, S, A] with row sums exactly ``n_s`` [B, S] from a fractional flow.

    Each row is rescaled to sum to ``n_s[i]`` (a row without flow stays on slot 0), then rounded
    by cumulative rounding: entry j becomes ``round(sum_{j'<=j} x) - round(sum_{j'<j} x)``, so
    every entry is the floor or the ceiling of its share, the row sum is exact, and slots with
    no flow (invalid ones included) get exactly zero.
    """
    n = np.asarray(n_s, np.int64)
    x = np.where(valid, np.maximum(np.nan_to_num(flow), 0.0), 0.0)
    tot = x.sum(-1)
    empty = tot <= 0
    x[..., 0] = np.where(empty, 1.0, x[..., 0])
    tot = np.where(empty, 1.0, tot)
    cum = np.rint(np.cumsum(x * (n / tot)[..., None], -1))
    cum[..., -1] = n  # exact, whatever the round-off of the rescaled sum
    return np.diff(cum, axis=-1, prepend=0.0).astype(np.int64)


def _free_slots(domain):
    """Valid (zone, slot) pairs of free taxis: zone, slot, target zone, move cost."""
    Z = domain.n_zones
    z, k = np.nonzero(domain.valid[:Z])
    to = domain.target[z, k]
    return z, k, to, domain.move_cost[z, to]


def _split(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zone demand [..., Z] and destination split q [..., Z, Z] of OD tables ``d`` [..., Z, Z]."""
    dz = d.sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(dz[..., None] > 0, d / dz[..., None], 0.0)
    return dz, q


# --------------------------------------------------------------------------- plus-one

class PlusOne:
    """Zonal plus-one: refill each zone's net loss of taxis from its neighbours' net gains.

    Per episode and period, with ``n[z]`` free taxis and zone demand ``d[z]``:

    1. expected departures with a passenger if every taxi stays: ``e[z] = min(d[z], n[z])``;
    2. expected occupied arrivals: ``a[z] = sum_z' e[z'] d[z', z] / d[z']`` (the trips' split);
    3. a zone whose departures outnumber its arrivals is short ``need[z] = max(e - a, 0)``
       taxis: one replacement per departed taxi not already replaced by an arrival;
    4. a zone with ``e <= a`` may give ``give[z] = max(min(n - e, a - e), 0)``: idle taxis it will
       not miss (it still keeps its count after the gift);
    5. every short zone asks its adjacent donors in proportion to their ``give`` (at most its
       ``need`` in all); a donor asked for more than ``give`` scales all requests down.

    Moves are one step (neighbours only); the flows are rounded by :func:`round_counts`.
    Busy taxis keep driving. Deterministic; ``rng`` is unused.
    """

    name = "plus-one"
    centralised = True

    def __init__(self, domain):
        Z = domain.n_zones
        self.adj = np.zeros((Z, Z))  # adj[z', z] = 1: z' is a neighbour of z
        for z, nbs in enumerate(domain.scenario.neighbors):
            self.adj[nbs, z] = 1.0
        self.move = domain.valid[:Z].copy()
        self.move[:, 0] = False  # [Z, A] slots that leave the zone

    def counts(self, rng, domain, n_s, d_t, t):
        Z = domain.n_zones
        n = n_s[:, :Z].astype(float)  # [B, Z]
        dz, q = _split(d_t.astype(float))
        e = np.minimum(dz, n)
        a = np.einsum("bz,bzy->by", e, q)
        need = np.maximum(e - a, 0.0)
        give = np.maximum(np.minimum(n - e, a - e), 0.0)
        offered = give @ self.adj  # [B, Z] what the neighbours of each zone could give
        with np.errstate(divide="ignore", invalid="ignore"):
            take = np.where(offered > 0, np.minimum(1.0, need / offered), 0.0)
        to = domain.slot_zone[:Z]  # [Z, A]
        req = np.where(self.move, give[:, :, None] * take[:, to], 0.0)  # [B, Z, A] donor z -> slot
        asked = req.sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(asked > give, give / asked, 1.0)
        req *= scale[..., None]
        flow = np.zeros(n_s.shape + (domain.n_actions,))
        flow[:, :, 0] = n_s  # busy taxis and everyone not moved stay
        flow[:, :Z, 1:] = req[:, :, 1:]
        flow[:, :Z, 0] = n - req.sum(-1)
        return round_counts(flow, n_s, domain.valid)


# --------------------------------------------------------------------------- min-cost flow

class MinCostFlow:
    """Min-cost flow of free taxis towards demand-proportional targets, first hop executed.

    Target of zone z: ``T[z] = F * d_t[z] / sum_z' d_t[z']`` with F the free taxis (every zone
    keeps its taxis when there is no demand). The transport LP per episode routes taxis along
    the directed adjacency arcs ``f[z, k] >= 0`` (slot k >= 1 of zone z, cost ``cost[z, to]``)
    with deficits ``u[z] >= 0``::

        min  sum_{z,k} cost[z, to(z,k)] f[z,k] + lam sum_z u[z]
        s.t. n[z] - out[z] + in[z] + u[z] >= T[z]      (reach the target, or pay lam per taxi)
             n[z] - out[z] + in[z] >= 0

    (``out[z] = sum_k f[z, k]``, ``in[z] = sum_{to(z',k)=z} f[z', k]``) with ``lam`` above the
    dearest path, so the LP first fills every deficit it can reach and then does so at least
    cost. Flows may cross several zones, but a taxi moves one zone per period: zone z executes
    the first hop of its outgoing flow, ``f[z, k] * min(1, n[z] / out[z])`` taxis on slot k, and
    the rest of a path is re-planned next period. All episodes go into one block-diagonal LP
    (HiGHS); moves are rounded by :func:`round_counts`. Deterministic; ``rng`` is unused.
    """

    name = "min-cost-flow"
    centralised = True

    def __init__(self, domain):
        Z = domain.n_zones
        fz, fk, fto, fcost = _free_slots(domain)
        arc = fk > 0
        self.az, self.ak, self.ato, acost = fz[arc], fk[arc], fto[arc], fcost[arc]
        na = len(self.az)
        cols = np.arange(na)
        # net[z] = in[z] - out[z] as a [Z, na] matrix.
        net = (sp.csr_matrix((np.ones(na), (self.ato, cols)), shape=(Z, na))
               - sp.csr_matrix((np.ones(na), (self.az, cols)), shape=(Z, na)))
        self.na = na
        self.lam = 1.0 + Z * float(acost.max(initial=0.0))
        # One episode: variables [f (na), u (Z)]; rows: -(net + u) <= n - T, -net <= n.
        self.a_ub = sp.vstack([sp.hstack([-net, -sp.eye(Z)]), sp.hstack([-net, sp.csr_matrix((Z, Z))])])
        self.c = np.concatenate([acost, np.full(Z, self.lam)])

    def counts(self, rng, domain, n_s, d_t, t):
        B, Z = n_s.shape[0], domain.n_zones
        n = n_s[:, :Z].astype(float)
        dz = domain.zone_demand(d_t).astype(float)
        total = dz.sum(-1, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            target = np.where(total > 0, n.sum(-1, keepdims=True) * dz / total, n)  # [B, Z]
        b_ub = np.concatenate([n - target, n], axis=1).ravel()
        res = linprog(np.tile(self.c, B), A_ub=sp.kron(sp.identity(B, format="csr"), self.a_ub, format="csr"),
                      b_ub=b_ub, bounds=(0, None), method="highs")
        flow = np.zeros(n_s.shape + (domain.n_actions,))
        flow[:, :, 0] = n_s
        if res.status == 0:
            f = res.x.reshape(B, -1)[:, : self.na]  # [B, na]
            out = np.zeros((B, Z))
            np.add.at(out, (slice(None), self.az), f)
            with np.errstate(divide="ignore", invalid="ignore"):
                share = np.where(out > n, n / out, 1.0)
            move = f * share[:, self.az]
            flow[:, self.az, self.ak] = move
            moved = np.zeros((B, Z))
            np.add.at(moved, (slice(None), self.az), move)
            flow[:, :Z, 0] = n - moved
        return round_counts(flow, n_s, domain.valid)


# --------------------------------------------------------------------------- OAA

@dataclass
class OAAConfig:
    """Settings of the online anticipatory planner."""

    lookahead: int = 4
    """Periods in the planning window, the current one included (clipped at the horizon)."""
    n_scenarios: int = 4
    """K sampled demand scenarios for the periods after the current one."""
    sample: bool = True
    """Sample the scenarios from the domain's demand model (multiplier noise of §5.6.1 and
    Poisson/round sampling); False plans on the single mean-demand scenario."""


class _Coo:
    """Accumulates a sparse matrix from placed blocks (COO triplets)."""

    def __init__(self):
        self.r, self.c, self.v = [], [], []

    def put(self, rows, cols, vals, r0, c0):
        self.r.append(np.asarray(rows) + r0)
        self.c.append(np.asarray(cols) + c0)
        self.v.append(np.broadcast_to(np.asarray(vals, float), np.shape(rows)))

    def csr(self, shape):
        if not self.r:
            return sp.csr_matrix(shape)
        return sp.csr_matrix((np.concatenate(self.v), (np.concatenate(self.r), np.concatenate(self.c))),
                             shape=shape)


class OAA:
    """Online anticipatory planner: a sampled time-expanded fleet-flow LP, first period executed.

    At period t the window is ``tau = 0 .. W-1`` (``W = min(lookahead, H - t)``). Period 0 uses
    the observed demand ``d_t``; periods ``tau >= 1`` use K sampled scenarios (zone demand
    sampled as the domain samples it, destination split and fares from the expected OD table).
    Per period-block (period 0 once, every later period once per scenario) the variables are
    ``x[z, k]`` (free taxis of z on valid slot k, staying included), ``y[z]`` (trips served in z)
    and, when the QoS weight w > 0, ``u[z]`` (shortfall of the QoS zones). The LP::

        max  sum_blocks p_b [ sum_z fbar[z] y[z] - sum_{z,k} cost[z, to(z,k)] x[z,k] - w sum_z u[z] ]
        s.t. sum_k x_0[z, k] = n_s[z]                                   (free taxis now)
             sum_k x_tau[z, k] = nhat_{tau-1}[z] - y_{tau-1}[z]          (unserved stay)
                 + sum_{tau', z'} y_tau'[z'] q_tau'[z', z] [tau' + 1 + b(z', z) = tau]  (trips land)
                 + n_s[(tau, z)]                                        (busy taxis freed)
             y_tau[z] <= nhat_tau[z],   0 <= y_tau[z] <= d_tau[z]
             u_tau[z] >= alpha d_tau[z] - nhat_tau[z]   (QoS zones, eq. A.6)

    with ``p_0 = 1``, ``p_b = 1/K`` for scenario blocks, and ``b(z', z)`` the busy periods of a
    trip. Period 0 is shared by all scenarios (non-anticipativity). One LP per episode, solved
    with HiGHS; the first period's ``x_0`` is rounded to counts by :func:`round_counts`.
    """

    name = "oaa"
    centralised = True

    def __init__(self, domain, config: OAAConfig | None = None):
        self.config = cfg = config or OAAConfig()
        if cfg.lookahead < 1 or cfg.n_scenarios < 1:
            raise ValueError("OAA needs lookahead >= 1 and n_scenarios >= 1")
        scen = domain.scenario
        Z = self.Z = domain.n_zones
        self.C = domain.max_busy
        self.fz, self.fk, self.fto, self.fcost = _free_slots(domain)
        nx = self.nx = len(self.fz)
        self.xcols = np.arange(nx)
        self.qos_w = qos_weights(scen)  # [Z] penalty per passenger short (eq. A.6)
        self.qz = np.flatnonzero(scen.qos_zones) if scen.qos_weight > 0 else np.zeros(0, int)
        self.nq = len(self.qz)
        self.nv = nx + Z + self.nq  # variables per block: [x, y, u]
        self.busy = busy_periods(scen)  # [Z, Z]
        self.alpha = float(scen.qos_alpha)
        self.fare = scen.fare
        _, self.q_mean = _split(scen.demand_mean)  # [H, Z, Z]
        self.fbar_mean = (self.q_mean * scen.fare).sum(-1)  # [H, Z]
        # nhat rows of the free slots, restricted to QoS zones: (row in qz, column of x).
        pos = np.full(Z, -1)
        pos[self.qz] = np.arange(self.nq)
        keep = pos[self.fto] >= 0
        self.q_rows, self.q_cols = pos[self.fto][keep], self.xcols[keep]

    # ---------------------------------------------------------------- scenarios
    def future_demand(self, rng, domain, t: int, periods: int) -> np.ndarray:
        """Zone demand of periods ``t+1 .. t+periods`` in K scenarios: [K, periods, Z]."""
        scen, K = domain.scenario, self.config.n_scenarios
        lam = scen.demand_mean[t + 1 : t + 1 + periods]  # [P, Z, Z]
        if not self.config.sample:
            return lam.sum(-1)[None]
        v = domain.demand_multiplier(rng, (K, periods, self.Z))  # the domain's noise model
        if scen.demand_sampling == "poisson":
            # The sum of an origin's Poisson OD counts is Poisson with the summed mean.
            return rng.poisson(lam.sum(-1)[None] * v).astype(float)
        od = lam[None] * v[..., None]
        return np.floor(od + rng.random(od.shape)).sum(-1)

    # ---------------------------------------------------------------- the LP
    def build(self, n_s: np.ndarray, d_t: np.ndarray, t: int, future: np.ndarray):
        """The LP of one episode as ``linprog`` arguments; ``future`` [K, W-1, Z] zone demand."""
        Z, nx, nv, nq, C = self.Z, self.nx, self.nv, self.nq, self.C
        W = 1 + future.shape[1]
        K = future.shape[0] if W > 1 else 1
        n_blocks = 1 + (W - 1) * K

        def blk(tau, k):
            return 0 if tau == 0 else 1 + (tau - 1) * K + k

        dz0, q0 = _split(d_t.astype(float))
        fbar0 = (q0 * self.fare).sum(-1)
        dz = np.zeros((n_blocks, Z))
        fbar = np.zeros((n_blocks, Z))
        weight = np.zeros(n_blocks)
        q_of = [q0] + [None] * (n_blocks - 1)
        dz[0], fbar[0], weight[0] = dz0, fbar0, 1.0
        for tau in range(1, W):
            for k in range(K):
                b = blk(tau, k)
                dz[b], fbar[b], weight[b] = future[k, tau - 1], self.fbar_mean[t + tau], 1.0 / K
                q_of[b] = self.q_mean[t + tau]

        zs = np.arange(Z)
        eq, ub = _Coo(), _Coo()
        b_eq = np.zeros(n_blocks * Z)
        n_ub = Z + nq
        b_ub = np.zeros(n_blocks * n_ub)
        for tau in range(W):
            for k in range(K if tau else 1):
                b = blk(tau, k)
                r_eq, c0 = b * Z, b * nv
                eq.put(self.fz, self.xcols, 1.0, r_eq, c0)  # sum_k x_tau[z, k]
                if tau == 0:
                    b_eq[r_eq : r_eq + Z] = n_s[:Z]
                elif tau <= C:
                    b_eq[r_eq : r_eq + Z] = n_s[tau * Z : (tau + 1) * Z]
                for tp in range(max(0, tau - 1 - C), tau):
                    bp = blk(tp, k)
                    cp = bp * nv
                    if tp == tau - 1:  # unserved taxis of the previous period stay
                        eq.put(self.fto, self.xcols, -1.0, r_eq, cp)
                        eq.put(zs, zs, 1.0, r_eq, cp + nx)
                    land = q_of[bp] * (self.busy == tau - tp - 1)  # [z', z]
                    src, dst = np.nonzero(land)
                    eq.put(dst, src, -land[src, dst], r_eq, cp + nx)
                r_ub = b * n_ub
                ub.put(zs, zs, 1.0, r_ub, c0 + nx)  # y <= nhat
                ub.put(self.fto, self.xcols, -1.0, r_ub, c0)
                if nq:  # -u - nhat <= -alpha d
                    ub.put(self.q_rows, self.q_cols, -1.0, r_ub + Z, c0)
                    ub.put(np.arange(nq), np.arange(nq), -1.0, r_ub + Z, c0 + nx + Z)
                    b_ub[r_ub + Z : r_ub + n_ub] = -self.alpha * dz[b, self.qz]

        c = np.concatenate([weight[:, None] * self.fcost, -weight[:, None] * fbar,
                            weight[:, None] * self.qos_w[self.qz]], axis=1).ravel()
        upper = np.concatenate([np.full((n_blocks, nx), np.inf), dz, np.full((n_blocks, nq), np.inf)], 1)
        bounds = np.stack([np.zeros(n_blocks * nv), upper.ravel()], 1)
        return dict(c=c, A_ub=ub.csr((n_blocks * n_ub, n_blocks * nv)), b_ub=b_ub,
                    A_eq=eq.csr((n_blocks * Z, n_blocks * nv)), b_eq=b_eq, bounds=bounds)

    def solve(self, n_s: np.ndarray, d_t: np.ndarray, t: int, future: np.ndarray):
        """First-period moves ``x_0`` [nx] of one episode's LP (None if HiGHS fails), and the result."""
        res = linprog(method="highs", **self.build(n_s, d_t, t, future))
        return (res.x[: self.nx] if res.status == 0 else None), res

    def counts(self, rng, domain, n_s, d_t, t):
        B, Z, H = n_s.shape[0], self.Z, domain.horizon
        W = max(1, min(self.config.lookahead, H - t))
        flow = np.zeros(n_s.shape + (domain.n_actions,))
        flow[:, :, 0] = n_s
        for b in range(B):
            future = self.future_demand(rng, domain, t, W - 1)
            x0, _ = self.solve(n_s[b], d_t[b], t, future)
            if x0 is not None:
                flow[b, :Z] = 0.0
                flow[b, self.fz, self.fk] = x0
        return round_counts(flow, n_s, domain.valid)


PLANNERS = {"plus-one": PlusOne, "min-cost-flow": MinCostFlow, "oaa": OAA}


def make_planner(name: str, domain):
    """The centralised planner called ``name`` ("plus-one", "min-cost-flow", "oaa") for ``domain``."""
    try:
        cls = PLANNERS[name]
    except KeyError:
        raise ValueError(f"unknown planner {name!r} (have: {', '.join(PLANNERS)})") from None
    return cls(domain)


__all__ = ["PlusOne", "MinCostFlow", "OAA", "OAAConfig", "round_counts", "make_planner", "PLANNERS"]
