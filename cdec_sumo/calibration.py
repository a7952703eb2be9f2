"""The count model calibrated from SUMO: service capacity and cross-zone matching (issue 11).

The thesis model lets a taxi that ends its move in zone z serve at most one passenger of z per
period. In SUMO a taxi serves as many short trips as the period allows, and a passenger whose
zone has no free taxi gets one from a neighbour zone (``dispatch_scope = "neighbours"``), and
a move takes time. Fitted parameters put that into the model, from the counts alone, so it stays a
count model (transitions and rewards depend on ``n_sa`` and ``d`` only; the collective sampler
stays exact; every learner runs unchanged):

- ``kappa[h, z]``: trips per taxi per period in period h (service capacity). It also absorbs
  what the count model does not see, e.g. that a taxi busy at the period start frees up later.
- ``beta[z]``: the share of zone z's unmet demand that the spare capacity of its neighbour
  zones serves.
- ``rho``: the service capacity of a taxi that moved into the zone this period, as a share of
  one that stayed (a move takes time; 1: the same).
- ``made[h, z]``: the share of the moves out of zone z in period h that taxis make. With
  ``C = 0`` every taxi counts as free at a period start, in the zone of its passenger's
  destination; in SUMO a taxi still busy with that passenger makes its move once it is free,
  and one busy all period does not make it at all: it serves no one that period and ends it in
  z (:func:`present`). Measured, not fitted: the moves the bridge sent over those the policy
  made, per period and zone (shrunk to the period's share where a zone made few, :func:`fit_made`).
  ``None``: every move is made.
- ``sharpness`` (p): how abruptly service saturates. Passengers and free taxis arrive through
  the period, so a zone whose capacity only just covers its demand still loses some (a
  passenger who finds no free taxi in time gives up): served is the smooth minimum
  ``m_p(d, c) = min(d, c) (1 + r^p)^(-1/p)``, ``r = min / max``, which is ``min`` at
  ``p = inf`` (the thesis model) and ``d c / (d + c)`` at ``p = 1``.
- ``offer``: how a zone's taxis serve its neighbours' passengers: its spare capacity (what its
  own passengers leave) offered in ``"equal"`` shares, or by their unmet passengers
  (``"demand"``: SUMO sends a waiting passenger the nearest free taxi, so a busy centre's spare
  taxis go where passengers wait); or ``"pooled"``: each zone's capacity split over itself and
  its neighbours in proportion to their passengers (a neighbour's weighted by its pull
  ``beta``), every zone served in one stage from what is split to it (:func:`_pooled`). In a
  busy city a taxi counted in a zone at the period start is where its passenger gets off, and
  SUMO sends it to the nearest waiting passenger from there, often across the border: its own
  zone has no first claim on it. The same parameters in each form; :func:`fit` fits each and
  keeps the best (fitted on one SUMO seed and tested on another, the best in sample was the best
  out of sample on the benchmarks' four scenarios, not on a small spider city: README,
  "Calibrating the count model").
- the fleet stage ``(K, eta, p_f)`` (optional): the fleet's time, city-wide. A taxi drives
  passengers only while it is not moving, and the zones' capacities do not see that where
  they never bind (a busy centre's short trips): the city serves at most
  ``K (sum nhat - eta sum moved)`` trips a period (eta: the share of a period a move takes),
  and every zone's service is scaled by one factor to the smooth minimum of that and the
  zones' total (:func:`fleet_factor`). On Luxembourg's own runs the zones' service alone
  over-predicted the policy that moves most (uniform) by 2.8% and under-predicted stay by
  2.2%; with the stage, fitted K = 1.21 and eta = 0.35 (SUMO's moves took ~3 of the period's
  10 minutes), -0.2% and -1.6%. Fitted on request only (``fit(..., fleet=True)``, ``calibrate
  --fleet-stage``), and then kept only where it pays for its parameters: out of sample it has
  not paid yet (README, "Calibrating the count model").
- ``explored[z]``: the most taxis the fit's records had in zone z (measured, not fitted). Every
  stage sees at most that many taxis of a zone (``nhat`` clipped, its movers in the same share:
  :meth:`Calibration.trusted`); who ends where still counts every taxi. The fit's own records
  never exceed it, so the fit is the same with it; a crowd no exploration run made is credited
  with no more than the largest the fit saw: a learner maximises the model, and ``kappa`` times a
  crowd over-predicted every such learner on a spider city by 19-30% (with it: 3-4%; README).

One period, per zone (``nhat`` taxis arriving, ``d`` passengers, ``N(n)`` neighbours of n)::

    cap = kappa * (nhat - (1 - rho) moved);  own = m_p(d, cap);  unmet = d - own;  spare = cap - own
    offer[z] = sum_{n : z in N(n)} spare[n] / |N(n)|
    cross[z] = beta[z] * m_p(unmet[z], offer[z])
    used[n, z] = cross[z] * (spare[n] / |N(n)|) / offer[z]        (taxis of n serving z)

With ``offer = "demand"`` zone n splits its spare among its neighbours in proportion to their
unmet passengers instead, ``spare[n] unmet[z] / sum_{z' in N(n)} unmet[z']`` for z (:func:`offered`).
With ``offer = "pooled"`` there is one stage (``smooth`` is "all"; :func:`_pooled`)::

    q[n] = cap[n] / (d[n] + sum_{z in N(n)} beta[z] d[z]);  offer[z] = d[z] (q[z] + beta[z] sum_{n : z in N(n)} q[n])
    served[z] = m_p(d[z], offer[z]);  own[z] = served[z] d[z] q[z] / offer[z];  cross = served - own

SUMO's own dispatch (``[native]``) matches city-wide, not only with neighbours: a third stage
with ``gamma[z]``, the share of what is still unmet that the spare taxis of the whole city serve
(``gamma`` is fitted for ``[native]`` only; the bridge dispatches to neighbours at most). A taxi
sent across the city spends most of a period reaching its passenger, so each spare taxi drives
at most one such trip per period: the stage offers a zone's spare capacity over ``max(kappa, 1)``
(its idle taxis where a taxi serves more than one trip a period), not its spare trips.
(Offered as trips, the short trips of a busy centre, kappa ~ 10, let a few idle taxis there
serve the whole city, and the fit had to bend ``kappa`` period by period to make SUMO's
collapse happen at the fit seeds' time; as taxis, the collapse comes from the counts: on
held-out seeds the largest served error fell from 8.3% to 4.6% on grid9 and from 4.0% to 1.7%
on grid4-event, whose n_s TV fell from 9.7% to 7.0%)::

    unmet2 = unmet - cross;  idle[n] = (spare[n] - sum_z used[n, z]) / max(kappa[n], 1);  U = sum_z gamma[z] unmet2[z]
    far[z] = gamma[z] unmet2[z] min(1, sum idle / U);  used[n, z] += far[z] idle[n] / sum idle

and last, with a fleet stage, every zone's own, cross, used and served_by times::

    f = m_{p_f}(sum_z served[z], K max(sum_z nhat[z] - eta sum_z moved[z], 0)) / sum_z served[z]

Who drives the trips (:func:`drivers`): the capacity may let a zone's taxis serve more trips
than it has taxis; in SUMO those trips are mostly driven by other free taxis nearby. So each
taxi drives at most one trip, zone n's taxis a share ``min(1, nhat / served_by)`` of each of
theirs; what is left of zone z's trips goes to the taxis without a trip in z and its neighbours,
as far as there are any (an idle taxi is offered to the zones around it in proportion to the
trips left there, as SUMO sends a waiting passenger the nearest free taxi); the rest stays with
the taxis that served them (several trips each).
A taxi has had work with probability (its zone's taxis that drive a trip) / ``nhat`` and ends
in the destination of one of its zone's driven trips (drawn in proportion). The zone's fares
are its taxis' local rewards, shared by the capacity each brings (1 for a taxi that stayed,
``rho`` for one that moved in: ``TaxiDomain.local_reward``). This moves no passenger: what is served is the service's. With ``kappa = 1``, ``beta = 0`` (and
``rho = 1``, ``p = inf``, ``made`` None, no fleet stage, no ``explored``, any offer) this is eq. A.1 exactly; a scenario with no ``[calibration]`` does not
use this module at all.

The file (``calibration.toml``, written by ``cdec-sumo calibrate``, named by a scenario's
``[calibration] file``) holds ``zones``, ``kappa`` (one row per period) and ``beta`` (and
optionally ``rho``, ``sharpness``, ``smooth``, ``made``, and ``fleet_trips``, ``move_time``,
``fleet_sharpness`` together, ``offer`` and ``explored``), plus how they were fitted. :func:`fit` estimates the parameters from per-period, per-zone observations.
Imports numpy only (and tomllib to read).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError

FORMAT = "cdec-sumo-calibration"
VERSION = 1
KAPPA_GRID = np.exp(np.linspace(math.log(0.05), math.log(10.0), 161))  # the values fit searches


@dataclass
class Calibration:
    """Fitted service parameters of one scenario: ``kappa`` [H, Z], ``beta`` [Z]."""

    zones: list[str]
    kappa: np.ndarray
    beta: np.ndarray
    meta: dict = field(default_factory=dict)
    native: "Calibration | None" = None  # the same fitted to runs of SUMO's own dispatch, if any
    gamma: np.ndarray | None = None  # [Z] city-wide matching share ([native] only); None: none
    rho: float = 1.0  # capacity of a taxi that moved this period, as a share of one that stayed
    sharpness: float = math.inf  # p of the smooth minimum of demand and capacity (inf: min)
    smooth: str = "all"  # which capacity saturates smoothly: "all", or "arrivals" (the taxis that moved in)
    made: np.ndarray | None = None  # [H, Z] share of a zone's moves in a period that are made; None: all
    fleet_trips: float = math.inf  # K of the fleet stage: trips per taxi there per period, city-wide (inf: no stage)
    move_time: float = 0.0  # eta of the fleet stage: the share of its period a move made takes from its taxi
    fleet_sharpness: float = math.inf  # p of the fleet stage's smooth minimum
    offer: str = "equal"  # how a zone's spare is offered to its neighbours: "equal" shares, or "demand" (by their unmet)
    explored: np.ndarray | None = None  # [Z] the most taxis the fit's runs had in a zone; None: no bound

    def trusted(self, nhat: np.ndarray, moved: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """The taxis whose capacity the model credits, and of them those that moved in: in zone z
        at most ``explored[z]``, the most the runs it was fitted to had there (of a crowd beyond
        it, the fit has seen nothing: SUMO's crowds served less than ``kappa`` times more taxis
        says, README), the movers in the same share. Who ends where still counts every taxi."""
        if self.explored is None:
            return nhat, moved
        nhat = np.asarray(nhat, float)
        kept = np.minimum(nhat, self.explored)
        if moved is None:
            return kept, None
        with np.errstate(divide="ignore", invalid="ignore"):
            share = np.where(nhat > 0, kept / np.where(nhat > 0, nhat, 1.0), 1.0)
        return kept, np.asarray(moved, float) * share

    def fleet(self) -> tuple[float, float, float] | None:
        """``(K, eta, p)`` of the fleet stage (:func:`fleet_factor`), None where it has none."""
        return None if math.isinf(self.fleet_trips) else (self.fleet_trips, self.move_time, self.fleet_sharpness)

    @classmethod
    def thesis(cls, zones: list[str], horizon: int) -> "Calibration":
        """``kappa = 1``, ``beta = 0``: the thesis model's service (eq. A.1)."""
        return cls(list(zones), np.ones((horizon, len(zones))), np.zeros(len(zones)))

    def open_to(self) -> np.ndarray:
        """[Z] bool: the zones whose passengers taxis of other zones may drive (:func:`drivers`):
        every zone where the calibration matches across zones at all (some beta or gamma > 0),
        none where it never does (e.g. fitted to a bridge that dispatches within the zone)."""
        across = bool(self.beta.any()) or (self.gamma is not None and bool(self.gamma.any()))
        return np.full(len(self.zones), across)

    def kappa_at(self, t) -> np.ndarray:
        """``kappa`` [Z] of period t, [B, Z] of periods t [B] (the mean over periods for ``None``)."""
        return _of_period(self.kappa, t)

    def made_at(self, t) -> np.ndarray | None:
        """``made`` [Z] of period t, [B, Z] of periods t [B] (the mean for ``None``); None: every
        move is made."""
        return None if self.made is None else _of_period(self.made, t)


def _of_period(rows: np.ndarray, t) -> np.ndarray:
    """Row t of a per-period table [H, Z], rows t [B] (clipped to the table), the mean for ``None``."""
    if t is None:
        return rows.mean(0)
    return rows[np.clip(np.asarray(t, int), 0, len(rows) - 1)]


# ---------------------------------------------------------------------- the service formula
def neighbour_shares(neighbors: list[list[int]], n_zones: int) -> np.ndarray:
    """``W[n, z] = 1 / |N(n)|`` for z a neighbour of n (0 elsewhere): [Z, Z]."""
    W = np.zeros((n_zones, n_zones))
    for n, nbs in enumerate(neighbors):
        nbs = [z for z in nbs if z != n]
        if nbs:
            W[n, nbs] = 1.0 / len(nbs)
    return W


def present(free_sa: np.ndarray, target: np.ndarray, made: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The taxis there for the service of one period, ``(nhat, moved)`` (both [B, Z]): of the
    taxis' counts ``free_sa`` [B, Z, A] (slot ``j`` of zone z drives to ``target[z, j]`` [Z, A];
    slot 0 stays; invalid slots hold no taxis), a share ``made`` [Z] or [B, Z] of zone z's moves
    is made (``moved``: those, by target zone); the others' taxis are busy all period and serve
    no one. ``made`` None: every move is made (``nhat`` is the thesis model's)."""
    free_sa = np.asarray(free_sa, float)
    B, Z, A = free_sa.shape
    e = np.ones((B, Z)) if made is None else np.broadcast_to(np.asarray(made, float), (B, Z))
    moving = free_sa[..., 1:] * e[..., None]  # [B, Z, A-1]: the moves made
    code = np.arange(B)[:, None] * Z + target[None, :, 1:].reshape(1, -1)
    valid = (target[:, 1:] >= 0).reshape(-1)
    moved = np.bincount(code[:, valid].ravel(), weights=moving.reshape(B, -1)[:, valid].ravel(),
                        minlength=B * Z).reshape(B, Z)
    return free_sa[..., 0] + moved, moved


@dataclass
class Service:
    """One period's service, each [B, Z] unless said: see the module docstring."""

    own: np.ndarray
    cross: np.ndarray  # served by taxis of other zones: neighbours' (and the city's, with gamma)
    used: np.ndarray | None  # [B, Z(n), Z(z)]: trips of zone z served by taxis of zone n (None: not asked)
    served_by: np.ndarray  # trips served by the taxis of each zone: own + sum_z used

    @property
    def served(self) -> np.ndarray:
        """Passengers served, by their zone: own + cross."""
        return self.own + self.cross


def smooth_min(a: np.ndarray, b: np.ndarray, p: float | np.ndarray = math.inf) -> np.ndarray:
    """``min(a, b) (1 + r^p)^(-1/p)`` with ``r = min / max`` (a, b >= 0): ``min`` at ``p = inf``,
    never above it, and 0 where either is 0."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    if np.all(np.isinf(p)):
        return lo
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(hi > 0, lo / hi, 0.0)
        return lo * (1.0 + r ** p) ** (-1.0 / p)


def offered(spare: np.ndarray, unmet: np.ndarray, W: np.ndarray, offer: str = "equal"
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The neighbours' stage's offer, ``(offered, per, u)``: the spare capacity of the neighbours
    offered to each zone [..., z], and the terms of its split: zone n offers zone z
    ``per[n] W[n, z] u[z]`` of its ``spare[n]``. ``"equal"``: ``u = 1`` (None), ``per = spare``,
    each neighbour an equal share (``W``); ``"demand"``: ``u = unmet``, ``per = spare / sum_z W[n, z] u[z]``,
    each neighbour in proportion to its passengers still waiting (SUMO sends a waiting passenger
    the nearest free taxi: the spare taxis of a busy centre go to the neighbour whose passengers
    wait, not in equal parts to every neighbour)."""
    if offer == "equal":
        return spare @ W, spare, None
    u = np.maximum(unmet, 0.0)
    den = u @ W.T  # [..., n]
    with np.errstate(divide="ignore", invalid="ignore"):
        per = np.where(den > 0, spare / np.where(den > 0, den, 1.0), 0.0)
    return u * (per @ W), per, u


def service(nhat: np.ndarray, dz: np.ndarray, kappa: np.ndarray, beta: np.ndarray, W: np.ndarray,
            gamma: np.ndarray | None = None, pairs: bool = True, moved: np.ndarray | None = None,
            rho: float | np.ndarray = 1.0, sharpness: float | np.ndarray = math.inf,
            smooth: str = "all", fleet: tuple | None = None, offer: str = "equal") -> Service:
    """The calibrated service of one period from ``nhat`` and zone demand ``dz`` (both [B, Z]);
    ``gamma`` [Z] adds the city-wide stage (SUMO's own dispatch); ``moved`` [B, Z]: how many of
    ``nhat`` moved in this period, each with ``rho`` of a stayer's capacity; ``sharpness``: p of
    the smooth minimum (:func:`smooth_min`); ``smooth``: which capacity saturates smoothly,
    ``"all"`` or only the taxis that moved in (``"arrivals"``: the zone's passengers are served
    first by the taxis already there, up to the hard minimum, then by those arriving through the
    period, whom a passenger may miss); ``fleet``: ``(K, eta, p)`` of the fleet stage
    (:func:`fleet_factor`; None: none); ``offer``: how a zone's spare is split among its
    neighbours (:func:`offered`). ``pairs=False`` leaves out ``used`` (the [B, Z, Z] zone
    pairs), which the fit does not need."""
    nhat = np.asarray(nhat, float)
    dz = np.asarray(dz, float)
    if offer == "pooled":
        own, cap, cross, per, frac, M = _pooled(nhat, dz, kappa, beta, W, moved, rho, sharpness)
    else:
        own, cap = _own_service(nhat, dz, kappa, moved, rho, sharpness, smooth)
        offer_z, per, u = offered(cap - own, dz - own, W, offer)  # [B, z]: spare of the neighbours offered to z
        cross = beta * smooth_min(dz - own, offer_z, sharpness)
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(offer_z > 0, cross / offer_z, 0.0)  # share of each offer taken
        if u is not None:
            frac = frac * u  # (per[n] W[n, z] u[z] frac[z]: what n's taxis serve in z)
        M = W
    unmet = dz - own
    spare = cap - own
    taken = per * (frac @ M.T)  # [B, n]: trips the taxis of n serve in neighbour zones
    used = per[..., :, None] * M * frac[..., None, :] if pairs else None
    if gamma is not None:
        spare2 = np.maximum(spare - taken, 0.0)  # [B, n]
        want = gamma * (unmet - cross)  # [B, z]
        idle = spare2 / np.maximum(kappa, 1.0)  # a far pickup takes a period: one trip per idle taxi at most
        pool, total = idle.sum(-1, keepdims=True), want.sum(-1, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            far = want * np.where(total > 0, np.minimum(1.0, pool / total), 0.0)
            share = np.where(pool > 0, idle / pool, 0.0)
        taken = taken + share * far.sum(-1, keepdims=True)
        if pairs:
            used = used + share[..., :, None] * far[..., None, :]
        cross = cross + far
    served_by = own + taken
    if fleet is not None:  # every zone's service scaled by the fleet's budget (used too: who serves stays)
        f = fleet_factor((own + cross).sum(-1), nhat.sum(-1), 0.0 if moved is None else np.asarray(moved, float).sum(-1),
                         *fleet)[..., None]
        own, cross, served_by = own * f, cross * f, served_by * f
        used = None if used is None else used * f[..., None]
    return Service(own=own, cross=cross, used=used, served_by=served_by)


def fleet_factor(total: np.ndarray, taxis: np.ndarray, moves: np.ndarray | float, trips, move_time, p) -> np.ndarray:
    """The fleet stage's share of the zones' service that the fleet's time allows, per period
    (elementwise; ``trips``, ``move_time``, ``p`` may be arrays): the zones' service ``total``
    (summed over the city), the taxis there ``taxis`` and the moves made ``moves`` (summed too)::

        budget = K * max(taxis - eta * moves, 0);  factor = m_p(total, budget) / total

    A taxi drives passengers only in the time it is not moving: the fleet as a whole can drive
    at most K trips per taxi-period that no move takes (eta: the share of a period one move
    takes). The zones' service alone does not see it: where capacity per zone is plentiful
    (a busy centre's short trips) it never binds, but a fleet that moves many taxis has less
    time to serve (on Luxembourg, the zones' service alone over-predicted the policy that moves
    most by 2.8% and under-predicted stay by 2.2% on their own runs). 1 where ``total`` is 0."""
    total = np.asarray(total, float)
    budget = np.asarray(trips, float) * np.maximum(np.asarray(taxis, float) - np.asarray(move_time, float) * moves, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(total > 0, smooth_min(total, budget, p) / np.where(total > 0, total, 1.0), 1.0)


def _pooled(nhat, dz, kappa, beta, W, moved, rho, sharpness):
    """The pooled neighbours' stage (``offer = "pooled"``): ``(own, cap, cross, per, frac, M)``,
    where zone n's taxis serve ``per[n] M[n, z] frac[z]`` of a neighbour z's passengers. Each
    zone's capacity is split over itself and its neighbours in proportion to their passengers,
    a neighbour's weighted by its pull ``beta[z]``, and every zone is served from what all of
    them split to it, in one stage::

        q[n] = cap[n] / (d[n] + sum_{z in N(n)} beta[z] d[z])
        offer[z] = d[z] (q[z] + beta[z] sum_{n : z in N(n)} q[n]);  served[z] = m_p(d[z], offer[z])
        own[z] = served[z] d[z] q[z] / offer[z];  used[n, z] = served[z] beta[z] d[z] q[n] / offer[z]

    (``M``: the neighbour pairs, 1 or 0.)"""
    M = (W > 0).astype(float)
    cap = kappa * (nhat if moved is None else nhat - (1.0 - rho) * np.asarray(moved, float))
    den = dz + (beta * dz) @ M.T  # [..., n]
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(den > 0, cap / np.where(den > 0, den, 1.0), 0.0)
        pull = beta * dz * (q @ M)  # [..., z]: what the neighbours split to z
        offer = dz * q + pull
        served = smooth_min(dz, offer, sharpness)
        take = np.where(offer > 0, served / np.where(offer > 0, offer, 1.0), 0.0)  # share of each offer taken
    own = take * dz * q
    return own, cap, take * pull, q, take * beta * dz, M


def _own_service(nhat, dz, kappa, moved, rho, sharpness, smooth: str) -> tuple[np.ndarray, np.ndarray]:
    """The first stage of :func:`service`, zone by zone: ``(own, cap)``, the passengers the
    zone's own taxis serve and their capacity (elementwise in every argument)."""
    if smooth == "arrivals":
        m = np.zeros_like(nhat) if moved is None else np.asarray(moved, float)
        cap_here, cap_in = kappa * (nhat - m), kappa * rho * m
        own = np.minimum(dz, cap_here)
        return own + smooth_min(dz - own, cap_in, sharpness), cap_here + cap_in
    cap = kappa * (nhat if moved is None else nhat - (1.0 - rho) * np.asarray(moved, float))
    return smooth_min(dz, cap, sharpness), cap


def drivers(nhat: np.ndarray, sv: Service, W: np.ndarray,
            open_to: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Which taxis drive the served trips, one trip per taxi where there are taxis for it:
    ``(trips, work)``: ``trips[b, n, z]`` [B, Z, Z], the trips of zone z whose passengers the
    taxis of zone n drive (``sum_n trips[n, z]`` is the service's ``served[z]``, so what is
    served and earned is the service's), and ``work[b, n]`` [B, Z], the taxis of n that drive
    one (``<= nhat[n]``; those taxis drive all of n's trips, some of them several).

    The service's capacity may let a zone's taxis serve more trips than it has taxis; in SUMO
    those trips are mostly driven by other free taxis nearby. So: the taxis of n drive their
    share ``min(1, nhat / served_by)`` of each of their trips; what is left of zone z's trips is
    offered to the taxis without a trip in z and its neighbours (each such taxi offered to its
    zone and its neighbours in proportion to the trips left there: a taxi idle beside one zone
    with trips left and one without goes to the first, as SUMO's nearest free taxi does; offered
    equally, it idled in part where nothing was left, and on grid9 the business centre's taxis
    stayed idle while SUMO's drove the neighbour zones' passengers), who drive what they can (in
    proportion); the rest stays with the taxis that served it, as extra trips. ``open_to`` [Z] (bool): the zones whose
    passengers taxis of other zones may drive at all (None: every zone; :meth:`Calibration.open_to`:
    those the calibration matches across zones). Where no zone's taxis serve more trips than it
    has taxis (the thesis model), ``trips`` is the service's own and used, and ``work`` its
    ``served_by``."""
    Z = nhat.shape[-1]
    P = np.array(sv.used, float) if sv.used is not None else np.zeros(nhat.shape + (Z,))
    P[..., np.arange(Z), np.arange(Z)] += sv.own
    with np.errstate(divide="ignore", invalid="ignore"):
        extra = np.where(sv.served_by > nhat, 1.0 - nhat / sv.served_by, 0.0)  # share of n's trips beyond its taxis
    driven = sv.served_by * (1.0 - extra)  # = min(served_by, nhat)
    left = np.einsum("...n,...nz->...z", extra, P)  # [B, z]: trips of z the serving taxis have no taxi for
    if not (left > 1e-12).any():
        return P, driven
    reach = ((W > 0) & (True if open_to is None else np.asarray(open_to, bool)[None, :])) | np.eye(Z, dtype=bool)
    # [B, m, z]: the share of an idle taxi of m offered to z, in proportion to the trips left
    # there (SUMO sends a waiting passenger the nearest free taxi, wherever it is idle)
    V = reach * left[..., None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        V /= np.where((total := V.sum(-1, keepdims=True)) > 0, total, 1.0)
    idle = np.maximum(nhat - driven, 0.0)  # [B, m]
    offer = np.einsum("...m,...mz->...z", idle, V)
    with np.errstate(divide="ignore", invalid="ignore"):
        take = np.minimum(left, offer)
        frac = np.where(offer > 0, take / offer, 0.0)  # share of each offer taken
        kept = np.where(left > 0, 1.0 - take / left, 0.0)  # share of what is left that stays
    stays = extra[..., :, None] * P  # (in place from here: [B, Z, Z] arrays are the cost)
    stays *= (1.0 - kept)[..., None, :]  # trips handed to idle taxis nearby
    trips = P - stays
    taken = idle[..., :, None] * V
    taken *= frac[..., None, :]
    trips += taken
    return trips, driven + taken.sum(-1)


# ---------------------------------------------------------------------- file
def save_calibration(cal: Calibration, path: Path) -> None:
    """Write ``cal`` as TOML (the format :func:`load_calibration` reads)."""
    def num(x: float) -> str:
        return f"{float(x):.6g}"

    lines = [f'format = "{FORMAT}"', f"version = {VERSION}"]
    for key, val in cal.meta.items():
        if isinstance(val, str):
            lines.append(f"{key} = {_toml_str(val)}")
        elif isinstance(val, (int, float)) and not isinstance(val, bool):
            lines.append(f"{key} = {num(val) if isinstance(val, float) else val}")
        elif isinstance(val, (list, tuple)):
            lines.append(f"{key} = [{', '.join(_toml_str(v) if isinstance(v, str) else num(v) for v in val)}]")
    lines.append(f"zones = [{', '.join(_toml_str(z) for z in cal.zones)}]")
    lines.append("# kappa: trips per taxi per period, one row per period, one column per zone")
    lines.append("kappa = [")
    lines += [f"  [{', '.join(num(v) for v in row)}]," for row in cal.kappa]
    lines.append("]")
    lines.append("# beta: share of a zone's unmet demand that neighbour zones' spare taxis serve")
    lines.append(f"beta = [{', '.join(num(v) for v in cal.beta)}]")
    lines.append("# rho: capacity of a taxi that moved into its zone this period, as a share of one that stayed")
    lines.append(f"rho = {num(cal.rho)}")
    lines.append("# sharpness: p of the smooth minimum of demand and capacity (inf: the thesis model's min)")
    lines.append(f"sharpness = {num(cal.sharpness)}")
    lines.append('# smooth: which capacity saturates smoothly: "all", or "arrivals" (only the taxis that moved in)')
    lines.append(f"smooth = {_toml_str(cal.smooth)}")
    if cal.offer != "equal":
        lines.append('# offer: how a zone\'s taxis serve its neighbours: "demand" (spare taxis by their unmet passengers) '
                     'or "pooled" (every taxi split over its zone and the neighbours by their passengers)')
        lines.append(f"offer = {_toml_str(cal.offer)}")
    if cal.fleet() is not None:
        lines.append("# the fleet stage: at most fleet_trips trips per taxi there and period, city-wide, less")
        lines.append("# move_time of a period for each move made; fleet_sharpness: p of its smooth minimum")
        lines.append(f"fleet_trips = {num(cal.fleet_trips)}")
        lines.append(f"move_time = {num(cal.move_time)}")
        lines.append(f"fleet_sharpness = {num(cal.fleet_sharpness)}")
    if cal.made is not None:
        lines.append("# made: share of the moves out of a zone that taxis make (the others are busy all period), one row per period")
        lines.append("made = [")
        lines += [f"  [{', '.join(num(v) for v in row)}]," for row in cal.made]
        lines.append("]")
    if cal.explored is not None:
        lines.append(_EXPLORED_NOTE)
        lines.append(f"explored = [{', '.join(num(v) for v in cal.explored)}]")
    if cal.native is not None:
        lines.append("")
        lines.append("[native]  # fitted to runs of SUMO's own dispatch: the model's stand-in for it (stay)")
        lines.append("kappa = [")
        lines += [f"  [{', '.join(num(v) for v in row)}]," for row in cal.native.kappa]
        lines.append("]")
        lines.append(f"beta = [{', '.join(num(v) for v in cal.native.beta)}]")
        lines.append(f"sharpness = {num(cal.native.sharpness)}")
        if cal.native.gamma is not None:
            lines.append("# gamma: share of what is still unmet that the spare taxis of the whole city serve")
            lines.append(f"gamma = [{', '.join(num(v) for v in cal.native.gamma)}]")
        if cal.native.explored is not None:
            lines.append(_EXPLORED_NOTE)
            lines.append(f"explored = [{', '.join(num(v) for v in cal.native.explored)}]")
    from .outputs import atomic_write

    text = "\n".join(lines) + "\n"
    atomic_write(Path(path), lambda tmp: Path(tmp).write_text(text))


_EXPLORED_NOTE = "# explored: the most taxis the fit's runs had in each zone; the model credits no capacity beyond it"


def _explored(raw: dict, path: Path, prefix: str, Z: int) -> np.ndarray | None:
    """``explored`` [Z] of a calibration table (files without one: None, no bound)."""
    if "explored" not in raw:
        return None
    try:
        v = np.asarray(raw["explored"], float)
    except (TypeError, ValueError):
        v = np.full(0, np.nan)
    if v.shape != (Z,) or not (np.isfinite(v).all() and (v >= 0).all()):
        raise InputError(str(path), f"{prefix}explored", f"must be {Z} non-negative numbers (taxis per zone)")
    return v


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


CLOCK = {"period_s": "periods of {:g} s", "start_hour": "a day that starts at hour {:g}"}  # what kappa's rows mean


def load_calibration(path: Path, zone_ids: list[str], horizon: int, period_s: float | None = None,
                     start_hour: float | None = None) -> Calibration:
    """Read a calibration file for a scenario with ``zone_ids`` and ``horizon`` periods (of
    ``period_s`` seconds from ``start_hour``: a file fitted to another clock is refused, since its
    ``kappa`` counts trips per period of that clock; files that do not say are taken as they are)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(str(path), "calibration", f"cannot read: {exc}") from None
    if raw.get("format") != FORMAT or raw.get("version") != VERSION:
        raise InputError(str(path), "format", f"not a {FORMAT} file of version {VERSION}")
    zones = raw.get("zones")
    if zones != list(zone_ids):
        raise InputError(str(path), "zones", "the zones differ from the scenario's (recalibrate for this scenario)")
    for key, have in (("period_s", period_s), ("start_hour", start_hour)):
        fitted = raw.get(key)
        if have is None or key not in raw:
            continue
        if isinstance(fitted, bool) or not isinstance(fitted, (int, float)) or not math.isfinite(fitted):
            raise InputError(str(path), key, "must be a number (the scenario's, as cdec-sumo calibrate writes it)")
        if abs(float(fitted) - float(have)) > 1e-9:
            raise InputError(str(path), key, f"fitted to {CLOCK[key].format(fitted)}, the scenario has "
                                             f"{CLOCK[key].format(have)}: its trips per period do not hold there "
                                             f"(recalibrate for this scenario)")
    kappa, beta = _parameters(raw, path, "", len(zone_ids), horizon)
    native = None
    if "native" in raw:
        if not isinstance(raw["native"], dict):
            raise InputError(str(path), "native", "must be a table with kappa and beta")
        native = Calibration(list(zones), *_parameters(raw["native"], path, "native.", len(zone_ids), horizon))
        if "gamma" in raw["native"]:
            gamma = np.asarray(raw["native"]["gamma"], float) if isinstance(raw["native"]["gamma"], list) else None
            if gamma is None or gamma.shape != (len(zone_ids),) or not (np.isfinite(gamma).all() and
                                                                      (gamma >= 0).all() and (gamma <= 1).all()):
                raise InputError(str(path), "native.gamma", f"must be {len(zone_ids)} numbers in [0, 1]")
            native.gamma = gamma
        native.sharpness = _sharpness(raw["native"], path, "native.")
        native.explored = _explored(raw["native"], path, "native.", len(zone_ids))
    rho = raw.get("rho", 1.0)
    if isinstance(rho, bool) or not isinstance(rho, (int, float)) or not 0.0 <= rho <= 1.0:
        raise InputError(str(path), "rho", "must be a number in [0, 1]")
    made = None
    if "made" in raw:
        try:
            made = np.asarray(raw["made"], float)
        except (TypeError, ValueError):
            made = np.full(0, np.nan)
        if made.shape != kappa.shape or not (np.isfinite(made).all() and (made >= 0).all() and (made <= 1).all()):
            raise InputError(str(path), "made", f"must be {horizon} rows of {len(zone_ids)} numbers in [0, 1]")
    fleet = {}
    if "fleet_trips" in raw:
        for key, lo, hi in (("fleet_trips", 1e-3, 1e3), ("move_time", 0.0, 1.0), ("fleet_sharpness", 0.1, math.inf)):
            v = raw.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:  # (also NaN)
                raise InputError(str(path), key, f"must be a number in [{lo:g}, {hi:g}] (the fleet stage: fleet_trips, "
                                                 "move_time and fleet_sharpness together)")
            fleet[key] = float(v)
    meta = {k: v for k, v in raw.items()
            if k not in ("format", "version", "zones", "kappa", "beta", "native", "rho", "sharpness", "made", "smooth",
                         "fleet_trips", "move_time", "fleet_sharpness", "offer", "explored")}
    smooth = raw.get("smooth", "all")
    if smooth not in SMOOTH:
        raise InputError(str(path), "smooth", f"must be one of {', '.join(map(repr, SMOOTH))}")
    offer = raw.get("offer", "equal")
    if offer not in OFFERS:
        raise InputError(str(path), "offer", f"must be one of {', '.join(map(repr, OFFERS))}")
    return Calibration(list(zones), kappa, beta, meta, native, rho=float(rho), sharpness=_sharpness(raw, path, ""),
                       made=made, smooth=smooth, offer=offer, explored=_explored(raw, path, "", len(zone_ids)), **fleet)


def requests_per_period(demand_mean: np.ndarray) -> float:
    """The expected requests per period of a scenario's ``demand_mean`` [H, Z, Z]."""
    return float(np.asarray(demand_mean).sum()) / len(demand_mean)


def recalibration_notes(cal: Calibration, fleet_size: int, demand_mean: np.ndarray) -> list[str]:
    """What differs between the SUMO runs ``cal`` was fitted to and a scenario of ``fleet_size``
    taxis and expected demand ``demand_mean`` (from the file's ``fleet_size`` and
    ``requests_per_period``, as ``cdec-sumo calibrate`` writes them): trips per taxi and the
    neighbours' shares are measured at one fleet and demand level and need not hold at another
    (README, "Calibrating the count model"). Empty where nothing differs or the file does not say."""
    notes = []
    requests = requests_per_period(demand_mean)
    fitted = cal.meta.get("fleet_size")
    if isinstance(fitted, int) and not isinstance(fitted, bool) and fitted != fleet_size:
        notes.append(f"the calibration was fitted to SUMO runs of {fitted} taxis, this run has {fleet_size}")
    fitted = cal.meta.get("requests_per_period")
    if (isinstance(fitted, (int, float)) and not isinstance(fitted, bool) and fitted > 0
            and abs(requests / fitted - 1.0) > DEMAND_TOLERANCE):
        notes.append(f"the calibration was fitted to SUMO runs of {fitted:.0f} requests per period, this run expects "
                     f"{requests:.0f}")
    return notes


DEMAND_TOLERANCE = 0.1  # a demand level further than this from the fitted one is worth a note


def _sharpness(raw: dict, path: Path, prefix: str) -> float:
    """``sharpness`` of a calibration table (files without one: inf, the hard minimum)."""
    p = raw.get("sharpness", math.inf)
    if isinstance(p, bool) or not isinstance(p, (int, float)) or not p >= 0.1:  # also NaN
        raise InputError(str(path), f"{prefix}sharpness", "must be a number >= 0.1 (inf: the hard minimum)")
    return float(p)


def _parameters(raw: dict, path: Path, prefix: str, Z: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``kappa`` [H, Z] and ``beta`` [Z] of a calibration table, checked."""
    try:
        kappa = np.asarray(raw.get("kappa"), float)
        beta = np.asarray(raw.get("beta"), float)
    except (TypeError, ValueError):
        raise InputError(str(path), f"{prefix}kappa", "kappa and beta must be numbers") from None
    if kappa.ndim != 2 or kappa.shape[1] != Z or len(kappa) < 1:
        raise InputError(str(path), f"{prefix}kappa", f"must be rows of {Z} numbers (one row per period)")
    if len(kappa) != horizon:
        raise InputError(str(path), f"{prefix}kappa", f"has {len(kappa)} periods, the scenario {horizon}")
    if beta.shape != (Z,):
        raise InputError(str(path), f"{prefix}beta", f"must be {Z} numbers")
    if not (np.isfinite(kappa).all() and (kappa >= 0).all() and kappa.max() <= 1e3):
        raise InputError(str(path), f"{prefix}kappa", "must be finite numbers in [0, 1000]")
    if not (np.isfinite(beta).all() and (beta >= 0).all() and (beta <= 1).all()):
        raise InputError(str(path), f"{prefix}beta", "must be numbers in [0, 1]")
    return kappa, beta


# ---------------------------------------------------------------------- fitting
@dataclass
class Observations:
    """Per-period, per-zone measurements of R (run, period) records, each [R, Z] but ``t`` [R]:
    taxis arriving (``nhat``), passengers (``d``), served by taxis of their own zone (``own``)
    and by taxis of a neighbour zone (``cross``), and how many of ``nhat`` moved there this
    period (``moved``; None: not recorded, i.e. none); where the moves were recorded, ``out``
    (taxis of the zone told to move away) and ``sent_out`` (of those, the moves the bridge sent:
    the others' taxis were busy all period), and then ``nhat`` counts the taxis there (:func:`present`)."""

    t: np.ndarray
    nhat: np.ndarray
    d: np.ndarray
    own: np.ndarray
    cross: np.ndarray
    moved: np.ndarray | None = None
    out: np.ndarray | None = None
    sent_out: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t)

    def movers(self) -> np.ndarray:
        return np.zeros_like(self.nhat) if self.moved is None else self.moved

    @staticmethod
    def concat(parts: list["Observations"]) -> "Observations":
        cols = [np.concatenate([getattr(p, f) for p in parts]) for f in ("t", "nhat", "d", "own", "cross")]
        moved = None if all(p.moved is None for p in parts) else np.concatenate([p.movers() for p in parts])
        moves = {}
        if all(p.out is not None and p.sent_out is not None for p in parts):
            moves = {k: np.concatenate([getattr(p, k) for p in parts]) for k in ("out", "sent_out")}
        return Observations(*cols, moved=moved, **moves)


SMOOTH = ("all", "arrivals")
OFFERS = ("equal", "demand", "pooled")  # the neighbours' stage (offered, _pooled)
BETA_GRID = np.linspace(0.0, 1.0, 41)
RHO_GRID = np.linspace(0.0, 1.0, 21)
SHARPNESS_GRID = np.array([0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 16.0, math.inf])
SCREENED = 3  # sharpness values of the screen fitted in full (see fit)
FACTOR_GRID = np.exp(np.linspace(math.log(0.25), math.log(4.0), 81))
FLEET_GRID = np.exp(np.linspace(math.log(0.2), math.log(20.0), 121))  # K of the fleet stage (fit_fleet)


def _served_loss(obs: Observations, kappa: np.ndarray, beta: np.ndarray, W: np.ndarray,
                 gamma: np.ndarray | None = None, rho: float | np.ndarray = 1.0,
                 sharpness: float | np.ndarray = math.inf, smooth: str = "all",
                 fleet: tuple | None = None, offer: str = "equal") -> np.ndarray:
    """Squared error of the served passengers per record and zone, for candidate parameters
    ``kappa`` [K, R, Z] (or broadcastable), ``beta`` and ``gamma`` [K, 1, Z], ``rho`` and
    ``sharpness`` [K, 1, 1], the fleet stage ``fleet`` and the ``offer`` (held): [K]."""
    sv = service(obs.nhat[None], obs.d[None], kappa, beta, W, gamma, pairs=False, moved=obs.movers()[None],
                 rho=rho, sharpness=sharpness, smooth=smooth, fleet=fleet, offer=offer)
    return ((sv.served - (obs.own + obs.cross)[None]) ** 2).sum((1, 2))


class _OneZone:
    """The squared error of :func:`_served_loss` when one zone's ``kappa`` or ``beta`` alone
    takes each of several values, without the city-wide stage (``gamma`` None): zone z's
    ``kappa`` changes the service of z and of the zones its spare taxis are offered to
    (``W[z] > 0``), its ``beta`` that of z alone, so only those columns are computed again
    (the fit's cost on a city of many zones; the same numbers as the whole city's, to rounding).
    With the ``"demand"`` offer, z's unmet passengers also change how each zone offering to z
    splits its spare, so the zones those offer to are computed again too; with the pooled stage,
    z's ``kappa`` changes what z splits to itself and its neighbours, its ``beta`` the split of
    every zone that has z as a neighbour, and so the zones those split to.
    The fleet stage scales a record's every zone by one factor of the record's sum, so the error
    is kept as per-record sums (of the service, its square, its product with what was seen)
    that a change of a few columns updates."""

    def __init__(self, obs: Observations, kappa: np.ndarray, beta: np.ndarray, W: np.ndarray, rho: float,
                 sharpness: float, smooth: str, fleet: tuple | None = None, offer: str = "equal"):
        self.obs, self.beta, self.W, self.rho, self.p, self.smooth = obs, beta, W, rho, sharpness, smooth
        self.fleet = fleet
        self.seen = obs.own + obs.cross  # [R, Z]
        self.m = obs.movers()
        self.pooled = offer == "pooled"
        if self.pooled:
            self._pooled_init(kappa)
            return
        self.own, cap = _own_service(obs.nhat, obs.d, kappa, self.m, rho, sharpness, smooth)
        self.unmet, self.spare = obs.d - self.own, cap - self.own
        self.offer, self.per, self.u = offered(self.spare, self.unmet, W, offer)
        self.G = None if self.u is None else self.per @ W  # (offer = u G)
        self.den = None if self.u is None else self.u @ W.T  # (per = spare / den)
        self.bound = smooth_min(self.unmet, self.offer, sharpness)  # what cross would be at beta = 1
        self.served = self.own + beta * self.bound  # [R, Z], before the fleet stage
        self._sums()

    def _sums(self) -> None:
        self.taxis, self.moves = self.obs.nhat.sum(-1), self.m.sum(-1)
        self.S, self.Q = self.served.sum(-1), (self.served ** 2).sum(-1)
        self.P, self.T2 = (self.served * self.seen).sum(-1), float((self.seen ** 2).sum())
        self.total = float(self._loss(self.S, self.Q, self.P))

    def _pooled_init(self, kappa: np.ndarray) -> None:
        """The pooled stage's terms (:func:`_pooled`): ``q`` and its denominator, and ``Qin``,
        what the neighbours split to each zone per passenger and unit of pull."""
        d, W = self.obs.d, self.W
        self.M = (W > 0).astype(float)
        self.cap = kappa * (self.obs.nhat - (1.0 - self.rho) * self.m)
        self.den = d + (self.beta * d) @ self.M.T
        self.q = self._q(self.cap, self.den)
        self.Qin = self.q @ self.M
        self.served = smooth_min(d, d * (self.q + self.beta * self.Qin), self.p)
        self._sums()

    @staticmethod
    def _q(cap: np.ndarray, den: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(den > 0, cap / np.where(den > 0, den, 1.0), 0.0)

    def _loss(self, S: np.ndarray, Q: np.ndarray, P: np.ndarray) -> np.ndarray:
        """The error of per-record sums [..., R] of the service, its square and its product with
        what was seen: [...]."""
        if self.fleet is None:
            return (Q - 2.0 * P).sum(-1) + self.T2
        f = fleet_factor(S, self.taxis, self.moves, *self.fleet)
        return (f * f * Q - 2.0 * f * P).sum(-1) + self.T2

    def _swap(self, cols: np.ndarray, new: np.ndarray) -> np.ndarray:
        """[K]: the error with the service of columns ``cols`` replaced by ``new`` [K, R, len(cols)]."""
        old = self.served[:, cols]
        return self._loss(self.S + (new - old).sum(-1), self.Q + (new ** 2 - old ** 2).sum(-1),
                          self.P + ((new - old) * self.seen[:, cols]).sum(-1))

    def kappa(self, z: int, kappa_z: np.ndarray) -> np.ndarray:
        """[K]: the error with zone z's ``kappa`` of each record ``kappa_z`` [K, R]."""
        o = self.obs
        if self.pooled:
            return self._kappa_pooled(z, kappa_z)
        own, cap = _own_service(o.nhat[:, z], o.d[:, z], kappa_z, self.m[:, z], self.rho, self.p, self.smooth)
        if self.u is not None:
            return self._kappa_demand(z, own, cap)
        nbs = np.flatnonzero(self.W[z] > 0)
        served_z = own + self.beta[z] * smooth_min(o.d[:, z] - own, self.offer[:, z], self.p)  # [K, R]
        if not len(nbs):
            return self._swap(np.array([z]), served_z[..., None])
        offer = self.offer[:, nbs] + ((cap - own) - self.spare[:, z])[..., None] * self.W[z, nbs]  # [K, R, n]
        served = self.own[:, nbs] + self.beta[nbs] * smooth_min(self.unmet[:, nbs], offer, self.p)
        return self._swap(np.concatenate([[z], nbs]), np.concatenate([served_z[..., None], served], -1))

    def _kappa_demand(self, z: int, own: np.ndarray, cap: np.ndarray) -> np.ndarray:
        """:meth:`kappa` with the ``"demand"`` offer, given zone z's ``own`` and ``cap`` [K, R]:
        z's spare changes what z offers, z's unmet the split of every zone offering to z
        (``A``), and so the offer to every zone those offer to (``T``)."""
        W = self.W
        A = np.union1d([z], np.flatnonzero(W[:, z] > 0))  # the zones whose split changes
        T = np.union1d([z], np.flatnonzero(W[A].sum(0) > 0))  # the zones whose offer changes
        iz_a, iz_t = np.searchsorted(A, z), np.searchsorted(T, z)
        u_z = np.maximum(self.obs.d[:, z] - own, 0.0)  # [K, R]
        den = self.den[:, A] + W[A, z] * (u_z - self.u[:, z])[..., None]  # [K, R, |A|]
        spare = np.broadcast_to(self.spare[:, A], den.shape).copy()
        spare[..., iz_a] = cap - own
        with np.errstate(divide="ignore", invalid="ignore"):
            per = np.where(den > 0, spare / np.where(den > 0, den, 1.0), 0.0)
        u = np.broadcast_to(self.u[:, T], den.shape[:-1] + (len(T),)).copy()
        u[..., iz_t] = u_z
        offer = u * (self.G[:, T] + (per - self.per[:, A]) @ W[np.ix_(A, T)])
        own_t = np.broadcast_to(self.own[:, T], u.shape).copy()
        own_t[..., iz_t] = own
        unmet = np.broadcast_to(self.unmet[:, T], u.shape).copy()
        unmet[..., iz_t] = self.obs.d[:, z] - own
        return self._swap(T, own_t + self.beta[T] * smooth_min(unmet, offer, self.p))

    def _kappa_pooled(self, z: int, kappa_z: np.ndarray) -> np.ndarray:
        """:meth:`kappa` with the pooled stage: z's capacity changes ``q[z]``, so the offer to z
        and to the zones it splits to."""
        o = self.obs
        q_z = self._q(kappa_z * (o.nhat[:, z] - (1.0 - self.rho) * self.m[:, z]), self.den[:, z])  # [K, R]
        nbs = np.flatnonzero(self.M[z] > 0)
        served_z = smooth_min(o.d[:, z], o.d[:, z] * (q_z + self.beta[z] * self.Qin[:, z]), self.p)
        if not len(nbs):
            return self._swap(np.array([z]), served_z[..., None])
        Qin = self.Qin[:, nbs] + (q_z - self.q[:, z])[..., None]  # [K, R, n]
        served = smooth_min(o.d[:, nbs], o.d[:, nbs] * (self.q[:, nbs] + self.beta[nbs] * Qin), self.p)
        return self._swap(np.concatenate([[z], nbs]), np.concatenate([served_z[..., None], served], -1))

    def _beta_pooled(self, z: int, beta_z: np.ndarray) -> np.ndarray:
        """:meth:`beta_of` with the pooled stage: z's pull changes the offer to z, and the split
        (``q``) of every zone that has z as a neighbour (``A``), so the offer to the zones those
        split to (``T``)."""
        d, M = self.obs.d, self.M
        A = np.flatnonzero(M[:, z] > 0)
        T = np.union1d(np.union1d([z], A), np.flatnonzero(M[A].sum(0) > 0)).astype(int)
        db = (beta_z - self.beta[z])[:, None, None]  # [K, 1, 1]
        q_A = self._q(self.cap[:, A], self.den[:, A] + db * d[:, z][None, :, None])  # [K, R, |A|]
        Qin = self.Qin[:, T] + (q_A - self.q[:, A]) @ M[np.ix_(A, T)]  # [K, R, |T|]
        q = np.broadcast_to(self.q[:, T], Qin.shape).copy()
        q[..., np.searchsorted(T, A)] = q_A
        beta = np.broadcast_to(self.beta[T], (len(beta_z), len(T))).copy()
        beta[:, np.searchsorted(T, z)] = beta_z
        return self._swap(T, smooth_min(d[:, T], d[:, T] * (q + beta[:, None, :] * Qin), self.p))

    def beta_of(self, z: int, beta_z: np.ndarray) -> np.ndarray:
        """[K]: the error with zone z's ``beta`` each of ``beta_z`` [K]."""
        if self.pooled:
            return self._beta_pooled(z, beta_z)
        served = self.own[:, z] + beta_z[:, None] * self.bound[:, z]
        return self._swap(np.array([z]), served[..., None])


def fit(obs: Observations, horizon: int, W: np.ndarray, zones: list[str], sweeps: int = 6,
        ridge: float = 1.0, citywide: bool = False, sharpness: float | None = None,
        smooth: str | None = None, progress=None, fleet: bool = False, _staged: bool = False,
        offer: str | None = None) -> Calibration:
    """Least-squares fit of ``kappa[h, z] = g[h] k[z]`` and ``beta[z]`` to the passengers served
    per record and zone (own zone's taxis and neighbours' together), by coordinate descent on
    grids: each zone's ``k`` (``KAPPA_GRID``), then each zone's ``beta`` (``BETA_GRID``), then each
    period's factor ``g`` (``FACTOR_GRID``, periods with no record keep 1), ``sweeps`` rounds.

    A zone whose capacity never bound serves the same for every larger ``k``, and a large ``k``
    also lends neighbours spare taxis the data may not show: each ``log k[z]`` and ``log g[h]``
    pays ``ridge`` squared passengers per record for each unit away from its start (``k``:
    served trips per arriving taxi, pooled over all zones; ``g``: 1), so such a zone keeps that.
    ``citywide``: also each zone's ``gamma`` (``BETA_GRID``), the city-wide stage of SUMO's own
    dispatch. Where the records have taxis that moved in, also ``rho`` (``RHO_GRID``), after
    the factors in each round.

    ``fleet`` (not with ``citywide``; off by default, ``cdec-sumo calibrate --fleet-stage``): the
    whole fit is made twice, without and with the fleet stage (fitted after ``rho`` in each
    round: its ``(K, eta, p)`` given the zones' service, :func:`fit_fleet`; the zones' parameters
    of the next round are fitted under it), and the stage kept only where it pays for its three
    parameters by the Bayesian information criterion, ``n ln(SSE_stage / SSE) + 3 ln n < 0`` over
    the n records x zones (:func:`keeps_fleet`):
    on Luxembourg's runs it lowered the error by 7% (n = 1920), on grid9's by 0.7% (n = 4860:
    kept, by a small margin), and on grid4-event's the descent with it ended higher (not kept).

    ``sharpness`` is held fixed through the descent (the other parameters adapt to it, so a
    descent step on it alone stalls): ``None`` tries each of ``SHARPNESS_GRID`` for two
    sweeps, then fits the ``SCREENED`` best of them (least squared error; ties: the sharper)
    for ``sweeps`` each and keeps the best of those (two sweeps can rank them wrongly: on noise-free
    data made with the hard minimum the screen's first, 6, ended at 1.7x the error of the hard
    minimum fitted in full).
    ``smooth`` ``None``: each form of ``SMOOTH`` is fitted so (where the records have taxis that
    moved in), and the one with the least squared error kept (ties: ``"all"``). ``made`` is
    measured, not fitted (:func:`fit_made`). ``offer`` (:func:`offered`): ``None`` fits each of
    ``OFFERS`` so and keeps the one with the least squared error (ties: ``"equal"``; the same
    parameters either way). ``progress``: called once after each sweep of any of these fits
    (:func:`fit_sweeps` of them in all).
    """
    def again(**changed) -> Calibration:  # this fit with some of its arguments changed
        args = dict(sweeps=sweeps, ridge=ridge, citywide=citywide, sharpness=sharpness, smooth=smooth,
                    progress=progress, fleet=fleet, _staged=_staged, offer=offer)
        return fit(obs, horizon, W, zones, **{**args, **changed})

    if offer is None:  # each offer fitted in full, the better kept
        return _least([again(offer=o) for o in OFFERS])
    if fleet and not citywide and not _staged:  # with and without the fleet stage, each in full
        plain, staged = again(fleet=False), again(_staged=True)
        return staged if keeps_fleet(plain, staged, obs.nhat.size) else plain
    movers = obs.moved is not None and obs.moved.sum() > 0
    if smooth is None:  # each form fitted in full (a short descent ranks them wrongly), the better kept
        if not movers or offer == "pooled":  # (the pooled stage has one form)
            smooth = "all"
        else:
            return _least([again(smooth=sm) for sm in SMOOTH])
    if sharpness is None:  # a short descent screens the grid; the best SCREENED of it are fitted in full
        sse = np.asarray([again(sweeps=2, sharpness=float(p)).meta["fit_sse"] for p in SHARPNESS_GRID])
        order = np.lexsort((-np.arange(len(sse)), sse))[:SCREENED]  # least error first (ties: the sharper)
        return _least([again(sharpness=float(SHARPNESS_GRID[i])) for i in order])
    Z = obs.nhat.shape[1]
    served = obs.own + obs.cross
    rho = 1.0
    fit_rho = obs.moved is not None and obs.moved.sum() > 0

    sharp = float(sharpness)
    stage = None  # the fleet stage (K, eta, p): none until the first round fits it

    def loss(kappa, beta_, gamma_=None, rho_=None, sharp_=None):
        return _served_loss(obs, kappa, beta_, W, gamma_, rho if rho_ is None else rho_,
                            sharp if sharp_ is None else sharp_, smooth, stage, offer)

    tot_nhat = obs.nhat.sum()
    k0 = float(served.sum() / tot_nhat) if tot_nhat > 0 else 1.0
    k_start = min(max(k0, KAPPA_GRID[0]), KAPPA_GRID[-1])
    k = np.full(Z, k_start)
    beta = np.full(Z, 0.5)
    gamma = np.full(Z, 0.5) if citywide else None
    g = np.ones(horizon)
    t = np.minimum(obs.t, horizon - 1)

    R = max(len(obs), 1)

    def pick(grid: np.ndarray, losses: np.ndarray, current: float, start: float | None = None) -> float:
        if start is not None:  # ridge on the log scale
            losses = losses + ridge * R * np.log(grid / start) ** 2
        best = losses.min()
        ok = np.flatnonzero(losses <= best + 1e-9 * max(1.0, best))
        return float(grid[ok[np.argmin(np.abs(np.log(grid[ok] + 1e-12) - np.log(current + 1e-12)))]])

    def one_zone() -> _OneZone:  # the error with the current parameters, to vary one zone's
        return _OneZone(obs, k[None] * g[t][:, None], beta, W, rho, sharp, smooth, stage, offer)

    for _ in range(sweeps):
        for z in range(Z):
            if gamma is None:
                losses = one_zone().kappa(z, KAPPA_GRID[:, None] * g[t][None, :])
            else:
                kk = np.broadcast_to(k, (len(KAPPA_GRID), Z)).copy()
                kk[:, z] = KAPPA_GRID
                losses = loss(kk[:, None, :] * g[t][None, :, None], beta[None, None], _grid(gamma))
            k[z] = pick(KAPPA_GRID, losses, k[z], k_start)
        for z in range(Z):
            if gamma is None:
                losses = one_zone().beta_of(z, BETA_GRID)
            else:
                bb = np.broadcast_to(beta, (len(BETA_GRID), Z)).copy()
                bb[:, z] = BETA_GRID
                losses = loss((k[None] * g[t][:, None])[None], bb[:, None, :], _grid(gamma))
            beta[z] = pick(BETA_GRID, losses, beta[z])
        if gamma is not None:
            for z in range(Z):
                cc = np.broadcast_to(gamma, (len(BETA_GRID), Z)).copy()
                cc[:, z] = BETA_GRID
                gamma[z] = pick(BETA_GRID, loss((k[None] * g[t][:, None])[None], beta[None, None],
                                                        cc[:, None, :]), gamma[z])
        for h in np.unique(t):
            gg = np.broadcast_to(g, (len(FACTOR_GRID), horizon)).copy()
            gg[:, h] = FACTOR_GRID
            kap = gg[:, t][..., None] * k[None, None, :]  # [K, R, Z]
            g[h] = pick(FACTOR_GRID, loss(kap, beta[None, None], _grid(gamma)), g[h], 1.0)
        if fit_rho:
            kap = (k[None] * g[t][:, None])[None]
            rho = pick(RHO_GRID, loss(kap, beta[None, None], _grid(gamma), RHO_GRID[:, None, None]), rho)
        if _staged:
            zonal = service(obs.nhat, obs.d, k[None] * g[t][:, None], beta, W, moved=obs.movers(), rho=rho,
                            sharpness=sharp, smooth=smooth, pairs=False, offer=offer).served
            stage = fit_fleet(obs, zonal)
        if progress is not None:
            progress()
    kappa = np.clip(g[:, None] * k[None, :], 0.0, 1e3)
    sse = float(loss(kappa[t][None], beta[None, None], _grid(gamma))[0])
    meta = {"records": int(len(obs)), "fit_sse": sse, "served_per_taxi": k0}
    K, eta, p = (math.inf, 0.0, math.inf) if stage is None else stage
    return Calibration(list(zones), kappa, beta, meta, gamma=gamma, rho=float(rho), sharpness=sharp,
                       made=fit_made(obs, horizon), smooth=smooth, fleet_trips=K, move_time=eta, fleet_sharpness=p,
                       offer=offer, explored=obs.nhat.max(0) if len(obs) else None)


def _least(fits: list[Calibration]) -> Calibration:
    """The fit of least squared error (ties: the first)."""
    sse = np.asarray([f.meta["fit_sse"] for f in fits])
    return fits[int(np.flatnonzero(sse <= sse.min() * (1 + 1e-9))[0])]


def keeps_fleet(plain: Calibration, staged: Calibration, n: int) -> bool:
    """Whether the fit with the fleet stage (``staged``) is kept over the one without
    (``plain``), both fitted to ``n`` records x zones: it has a stage, and the Bayesian information
    criterion of Gaussian errors favours it, ``n ln(SSE_staged / SSE_plain) + 3 ln n < 0``."""
    a, b = float(plain.meta["fit_sse"]), float(staged.meta["fit_sse"])
    if staged.fleet() is None or n < 2 or b <= 0 or a <= 0:
        return staged.fleet() is not None and b < a
    return n * math.log(b / a) + 3.0 * math.log(n) < 0.0


def fit_fleet(obs: Observations, zonal: np.ndarray) -> tuple[float, float, float] | None:
    """The fleet stage ``(K, eta, p)`` (:func:`fleet_factor`) of least squared error given the
    zones' service ``zonal`` [R, Z] of the records: K on ``FLEET_GRID``, eta on ``RHO_GRID``
    (held at 0 where no taxi moved), p on ``SHARPNESS_GRID``, searched on every sixth K and
    every other eta first, then on every K and eta near the best of those with its p and the
    p beside it (a fifth of the whole grid's cost; ties: the smaller K, then eta). None where no
    candidate errs less than none at all."""
    seen = obs.own + obs.cross
    S, Q, P = zonal.sum(-1), (zonal ** 2).sum(-1), (zonal * seen).sum(-1)  # [R]
    taxis, moves = obs.nhat.sum(-1), obs.movers().sum(-1)
    etas = RHO_GRID if moves.sum() > 0 else np.zeros(1)
    best, where = float((Q - 2.0 * P).sum()), None
    tol = 1e-9 * max(1.0, abs(best) + float((seen ** 2).sum()))

    def search(ks: np.ndarray, es: np.ndarray, ps: np.ndarray) -> None:
        nonlocal best, where
        for ip in ps:
            f = fleet_factor(S, taxis, moves, FLEET_GRID[ks, None, None], etas[es][None, :, None],
                             float(SHARPNESS_GRID[ip]))  # [K, E, R]
            err = (f * f * Q - 2.0 * f * P).sum(-1)  # [K, E]
            i = np.unravel_index(int(np.argmin(err)), err.shape)
            if err[i] < best - tol:
                best, where = float(err[i]), (int(ks[i[0]]), int(es[i[1]]), int(ip))

    search(np.arange(0, len(FLEET_GRID), 6), np.arange(0, len(etas), 2), np.arange(len(SHARPNESS_GRID)))
    if where is None:
        return None
    k, _, ip = where
    search(np.arange(max(k - 6, 0), min(k + 7, len(FLEET_GRID))), np.arange(len(etas)),
           np.arange(max(ip - 1, 0), min(ip + 2, len(SHARPNESS_GRID))))
    k, e, ip = where
    return float(FLEET_GRID[k]), float(etas[e]), float(SHARPNESS_GRID[ip])


def fit_sweeps(obs: Observations, sweeps: int = 6, sharpness: float | None = None, smooth: str | None = None,
               citywide: bool = False, fleet: bool = False, offer: str | None = None) -> int:
    """How many sweeps :func:`fit` makes with these arguments (for a progress bar)."""
    forms = len(SMOOTH) if smooth is None and obs.moved is not None and obs.moved.sum() > 0 else 1
    stages = 2 if fleet and not citywide else 1
    per_form = (2 * len(SHARPNESS_GRID) + (SCREENED - 1) * sweeps if sharpness is None else 0) + sweeps
    return stages * per_form * sum(1 if o == "pooled" else forms for o in (OFFERS if offer is None else (offer,)))


MADE_PRIOR = 10.0  # moves: how many a zone's own share needs to count as much as its period's


def fit_made(obs: Observations, horizon: int, prior: float = MADE_PRIOR) -> np.ndarray | None:
    """``made[h, z]``: the share of zone z's moves in period h that the bridge sent,
    ``(sent + prior a_h) / (moves + prior)`` with ``a_h`` the share over all zones in period h
    (over all periods where h has no moves, 1 where there are none at all). None where the
    records have no moves recorded (every move is made)."""
    if obs.out is None or obs.sent_out is None or obs.out.sum() <= 0:
        return None
    t = np.minimum(obs.t, horizon - 1)
    Z = obs.out.shape[1]
    out, sent = np.zeros((horizon, Z)), np.zeros((horizon, Z))
    np.add.at(out, t, obs.out)
    np.add.at(sent, t, np.minimum(obs.sent_out, obs.out))
    overall = sent.sum() / out.sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        a_h = np.where(out.sum(1) > 0, sent.sum(1) / out.sum(1), overall)
    return np.clip((sent + prior * a_h[:, None]) / (out + prior), 0.0, 1.0)


def _grid(gamma: np.ndarray | None) -> np.ndarray | None:
    return None if gamma is None else gamma[None, None]


def predict(cal: Calibration, obs: Observations, W: np.ndarray) -> Service:
    """The calibrated model's service for each observation record (its ``nhat`` and ``d``)."""
    kappa = cal.kappa[np.minimum(obs.t, len(cal.kappa) - 1)]
    nhat, moved = cal.trusted(obs.nhat, obs.moved)
    return service(nhat, obs.d, kappa, cal.beta, W, cal.gamma, moved=moved, rho=cal.rho,
                   sharpness=cal.sharpness, smooth=cal.smooth, fleet=cal.fleet(), offer=cal.offer)  # (nhat: the taxis there, see Observations)


__all__ = ["Calibration", "Observations", "recalibration_notes", "requests_per_period", "CLOCK", "Service", "service", "offered", "OFFERS", "fleet_factor", "fit_fleet", "present", "drivers", "fit_made", "neighbour_shares", "fit", "fit_sweeps", "predict",
           "load_calibration", "save_calibration", "smooth_min", "KAPPA_GRID", "BETA_GRID", "FACTOR_GRID",
           "RHO_GRID", "SHARPNESS_GRID", "SCREENED", "FLEET_GRID"]
