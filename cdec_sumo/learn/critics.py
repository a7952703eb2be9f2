"""Critics: the factored critic ``f_w(i, j, o)`` and the global taxi critic ``Q_w(n_sa, d)``.

- :class:`FactoredCritic` (chapter 5, appendix B.2.1) predicts, for every state i, the value of
  each action slot j given the state's observation o: ``[..., S, D] -> [..., S, A]``. Two
  variants: ``"per_state"``, one small network per state as in B.2.1 (input: the count features
  and the period; all S networks are evaluated in one batched matmul), and ``"shared"``, one
  network for all states that gets the one-hot of the state (its first layer is a learned
  state embedding). **The per-state critic is the default**, measured on ``scenarios/tiny``
  (3 seeds, hidden (18, 18) unless noted, learning rate 1e-3, 4 critic steps). Held-out
  eq. 5.35 error / target variance after 150 critic-only iterations under the initial policy:
  0.066 per-state, 0.070 shared, 0.054 shared with hidden (64, 64); after 200 fAfC iterations
  0.039, 0.049, 0.037; objective of the trained policy 2116, 2007, 2127. The shared critic
  needs 64-unit layers, about 8x the arithmetic of the per-state networks, to catch up, so
  B.2.1's design is kept.
  Its output is normalised by PopArt (adaptive target rescaling, van Hasselt et al. 2016,
  appendix B.1): ``f_w = mu + sigma * net``, with running target statistics and the last layer
  rescaled so that outputs are preserved when the statistics move.
- :class:`TaxiGlobalCritic` (chapter 6, appendix B.2.2) is differentiable in ``n_sa`` (MCAC,
  CCAC and vanilla AC use ``dQ_w / dn_sa``). From the incoming taxis
  ``nhat[z] = sum_z' n_sa[z', z]`` it predicts served trips ``min(d, nhat)``, the passenger
  flow with a learnable destination split (soft-max per period), the next counts ``nhat_next``,
  and ``Q_w = f_reward(nhat) + (H - 1 - t) * sum_z f_value(z, nhat_next[z], t)``, with a
  learnable fare and QoS weight per zone in ``f_reward``. It is trained on the global return
  ``R_t`` (local plus global rewards). Two departures from B.2.2, both because with thousands
  of agents the sampled ``n_sa`` hardly leave their mean, so the critic's slopes in ``n_sa`` are
  only identified where its structure fixes them: each zone's value network sees its own
  predicted count (and the period), not the whole vector; and ``f_reward`` subtracts the
  domain's move costs times one learnable scale (a free cost per (state, slot) learned staying
  as dear as moving). On thesis81 (seed 0) MCAC and CCAC with the whole vector got worse from
  iteration 20 on (objective 973k -> 930k by iteration 40, below the initial 951k); with these
  changes they reach 1155k and 1158k by iteration 40 (stay: 1152k).
  On a calibrated domain the served trips are the domain's own calibrated service (fitted trips
  per taxi, a moved taxi's share ``rho`` of a stayer's capacity, the moves made, the smooth
  saturation, the neighbours' stage, the fleet stage: :mod:`cdec_sumo.calibration`), the taxis that leave with a
  passenger are the domain's drivers (one trip per taxi; trips a zone has no taxis for driven
  by idle taxis of the zones around it, who leave from there: :func:`drivers_t`), and a move not
  made keeps its taxi in its zone, so the critic's next counts are the domain's expected next
  counts when its split is the demand's.

Imports numpy and torch; the global critic reads the taxi domain's zones, slot targets and move
costs.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from .policy import ObsLayout, mlp


class PopArt(nn.Module):
    """Running mean / std of critic targets, with the output-preserving rescale of a last layer."""

    def __init__(self, beta: float):
        super().__init__()
        self.beta = beta
        self.register_buffer("mu", torch.zeros(()))
        self.register_buffer("nu", torch.ones(()))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))

    @property
    def sigma(self) -> torch.Tensor:
        return (self.nu - self.mu ** 2).clamp(min=1e-8).sqrt().clamp(min=1e-4 * self.mu.abs() + 1e-6)

    @torch.no_grad()
    def update(self, x: torch.Tensor, w: torch.Tensor | None = None,
               last: tuple[torch.Tensor, torch.Tensor] | None = None) -> None:
        """Move the statistics towards the (``w``-weighted) targets ``x``; rescale ``last`` = (W, b)."""
        w = torch.ones_like(x) if w is None else w.expand_as(x)
        total = w.sum().clamp(min=1e-12)
        beta = 1.0 if self.count == 0 else self.beta  # the first batch sets the statistics
        mu_old, sigma_old = self.mu.clone(), self.sigma.clone()
        self.mu.mul_(1 - beta).add_(beta * (w * x).sum() / total)
        self.nu.mul_(1 - beta).add_(beta * (w * x * x).sum() / total)
        self.count += 1
        if last is not None:
            weight, bias = last  # "preserving outputs precisely": sigma' W' = sigma W, ...
            sigma_new = self.sigma
            weight.mul_(sigma_old / sigma_new)
            bias.mul_(sigma_old).add_(mu_old - self.mu).div_(sigma_new)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mu) / self.sigma


class StateLinear(nn.Module):
    """S independent linear layers applied in one batched matmul: [..., S, n_in] -> [..., S, n_out]."""

    def __init__(self, n_states: int, n_in: int, n_out: int):
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)  # as nn.Linear's default initialisation
        self.weight = nn.Parameter(torch.empty(n_states, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n_states, n_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("...si,sio->...so", x, self.weight) + self.bias


def state_mlp(n_states: int, n_in: int, hidden: tuple[int, ...], n_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [StateLinear(n_states, n_in, h), nn.ReLU()]
        n_in = h
    layers.append(StateLinear(n_states, n_in, n_out))
    return nn.Sequential(*layers)


class FactoredCritic(nn.Module):
    """``f_w(i, j, o)`` for all states and slots: [..., S, D] -> [..., S, A] (normalised units)."""

    def __init__(self, layout: ObsLayout, n_states: int, n_actions: int,
                 hidden: tuple[int, ...] = (18, 18), kind: str = "per_state", popart_beta: float = 0.05):
        super().__init__()
        self.layout, self.kind = layout, kind
        c0, c1 = layout.counts
        # Without its own affine part (the first layer has one), the input does not depend on
        # w and is computed once per batch for all critic steps (features).
        self.norm = nn.LayerNorm(c1 - c0, elementwise_affine=False)
        if kind == "per_state":
            # B.2.1: one network f(i, .) per state i; its own-state one-hot would be a constant.
            n_in = (c1 - c0) + (layout.period[1] - layout.period[0])
            self.net = state_mlp(n_states, n_in, hidden, n_actions)
        elif kind == "shared":
            self.net = mlp(layout.dim, hidden, n_actions)
        else:
            raise ValueError(f"unknown factored critic kind {kind!r}")
        self.popart = PopArt(popart_beta)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """The network input of observations [..., S, D]: layer-normed counts, the period (, state)."""
        c0, c1 = self.layout.counts
        counts = self.norm(obs[..., c0:c1])
        if self.kind == "per_state":
            p0, p1 = self.layout.period
            return torch.cat([counts, obs[..., p0:p1]], -1)
        return torch.cat([obs[..., :c0], counts, obs[..., c1:]], -1)

    def forward(self, obs: torch.Tensor | None = None, features: torch.Tensor | None = None) -> torch.Tensor:
        """The normalised critic ``(f_w - mu) / sigma`` [..., S, A] of ``obs`` (or of its features)."""
        return self.net(self.features(obs) if features is None else features)

    def values(self, obs: torch.Tensor) -> torch.Tensor:
        """``f_w(i, j, o)`` in reward units."""
        return self.popart.mu + self.popart.sigma * self(obs)

    def update_targets(self, q: torch.Tensor, weight: torch.Tensor) -> None:
        """Track the targets' statistics (weighted by ``n_sa``) and keep the outputs unchanged."""
        last = self.net[-1]
        self.popart.update(q, weight, (last.weight, last.bias))


def smooth_min_t(a: torch.Tensor, b: torch.Tensor, p: float) -> torch.Tensor:
    """:func:`cdec_sumo.calibration.smooth_min` in torch, with gradients finite everywhere
    (``r`` kept off 0, where ``r^p`` has an infinite slope for ``p < 1``)."""
    lo = torch.minimum(a, b)
    if math.isinf(p):
        return lo
    r = (lo / torch.maximum(a, b).clamp(min=1e-6)).clamp(min=1e-6)
    return lo * (1.0 + r ** p) ** (-1.0 / p)


def drivers_t(nhat: torch.Tensor, own: torch.Tensor, spare: torch.Tensor, frac: torch.Tensor,
              slots: "Slots") -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`cdec_sumo.calibration.drivers` in torch, for the taxis' next zones: ``(leaving,
    carried)`` [..., Z], the taxis of each zone n that drive a trip (its ``work``) and the same by
    their trips' zone (``sum_n work[n] trips[n, z] / sum_z trips[n, z]``: a taxi of n that works
    ends where one of its zone's driven trips ends, drawn in proportion, as the domain's
    transitions). The service's stages come in as ``own``, ``spare`` and ``frac``, all [..., Z]:
    the taxis of n serve ``spare[n] W[n, z] frac[z]`` of zone z's passengers (equal offer: each
    zone's capacity left after its own passengers, and the share of each zone's offer taken by
    its cross stage; demand offer: :func:`cdec_sumo.calibration.offered`'s ``per`` and that share
    times ``u``). The zone pairs [n, z] are held as n's action slots [n, a] (its own zone
    and its neighbours: the only zones its taxis serve or drive for without the city-wide
    stage), ``slots``: A terms per zone, not Z (on grid9, 16 episodes, a critic step with its count
    gradient took 3.4x the time of one without drivers in the [..., Z, Z] form, 1.8x so).
    Divisions are kept off 0 so that slopes stay finite."""
    tiny = 1e-9
    to, onto = slots.target, slots.onto

    def by_zone(x: torch.Tensor) -> torch.Tensor:  # [..., Z, A] -> [..., Z]: summed onto each slot's zone
        return x.flatten(-2) @ onto

    used = spare.unsqueeze(-1) * slots.share * frac[..., to]  # [..., n, a]: trips of to[n, a] n's taxis serve
    served_by = own + used.sum(-1)
    P = used + own.unsqueeze(-1) * slots.own
    extra = torch.where(served_by > nhat, 1.0 - nhat / served_by.clamp(min=tiny), torch.zeros_like(nhat))
    driven = served_by * (1.0 - extra)
    left = by_zone(extra.unsqueeze(-1) * P)  # [..., z]: trips of z the serving taxis have no taxi for
    V = slots.reach * left[..., to]  # an idle taxi's offer, in proportion to the trips left
    V = V / V.sum(-1, keepdim=True).clamp(min=tiny)
    idle = torch.relu(nhat - driven)
    offer = by_zone(idle.unsqueeze(-1) * V)
    take = torch.minimum(left, offer)
    handed = take / left.clamp(min=tiny)  # share of what is left that idle taxis drive
    taken = idle.unsqueeze(-1) * V * (take / offer.clamp(min=tiny))[..., to]
    trips = P - extra.unsqueeze(-1) * P * handed[..., to] + taken
    work = driven + taken.sum(-1)
    carried = by_zone((work / trips.sum(-1).clamp(min=tiny)).unsqueeze(-1) * trips)
    return work, carried


class Slots(nn.Module):
    """The zone pairs of :func:`drivers_t` as each zone's action slots: ``target`` [Z, A] (the slot's
    zone), ``share`` [Z, A] (``W[n, to]``, 0 for its own zone and invalid slots), ``own`` [A]
    (slot 0's one-hot), ``reach`` [Z, A] (where an idle taxi may drive: its own zone, and its
    neighbours where open) and ``onto`` [Z * A, Z] (each slot's one-hot zone)."""

    def __init__(self, domain, open_to: np.ndarray):
        super().__init__()
        Z, A = domain.n_zones, domain.n_actions
        valid = domain.valid[:Z]
        to = np.where(valid, domain.target[:Z], np.arange(Z)[:, None])
        other = valid & (to != np.arange(Z)[:, None])
        share = np.where(other, domain._shares[np.arange(Z)[:, None], to], 0.0)
        reach = (other & (share > 0) & np.asarray(open_to, bool)[to])
        reach[:, 0] = True
        onto = np.zeros((Z * A, Z), np.float32)
        onto[np.arange(Z * A), to.ravel()] = valid.ravel()
        for name, value in (("target", torch.as_tensor(to)), ("share", torch.as_tensor(share, dtype=torch.float32)),
                            ("own", torch.as_tensor(np.eye(A, dtype=np.float32)[0])),
                            ("reach", torch.as_tensor(reach, dtype=torch.float32)), ("onto", torch.as_tensor(onto))):
            self.register_buffer(name, value, persistent=False)


class TaxiGlobalCritic(nn.Module):
    """``Q_w(n_sa, d_t, t)`` with the taxi structure of appendix B.2.2; differentiable in n_sa."""

    def __init__(self, domain, hidden: tuple[int, ...] = (18, 18), popart_beta: float = 0.05):
        super().__init__()
        Z, S, A, H = domain.n_zones, domain.n_states, domain.n_actions, domain.horizon
        self.Z, self.S, self.A, self.H, self.M = Z, S, A, H, float(domain.fleet_size)
        self.alpha = float(domain.scenario.qos_alpha)
        arrive = np.zeros((S * A, Z), np.float32)  # nhat = n_sa @ arrive: free taxis driving to z
        free = (np.arange(S)[:, None] < Z) & domain.valid
        rows = np.flatnonzero(free.ravel())
        arrive[rows, domain.target.ravel()[rows]] = 1.0
        self.register_buffer("arrive", torch.as_tensor(arrive))
        # Empty-drive cost of each (state, slot), from the domain's zone-to-zone move costs.
        self.register_buffer("slot_cost", torch.as_tensor(domain.slot_cost, dtype=torch.float32))
        # Scales set from the first batch (calibrate), so that all parameters start at O(1).
        self.register_buffer("fare_scale", torch.ones(()))
        self.register_buffer("value_scale", torch.ones(()))
        self.log_fare = nn.Parameter(torch.zeros(Z))  # pbar_z = fare_scale * exp(log_fare)
        self.qos = nn.Parameter(torch.zeros(Z))  # w_z / fare_scale
        self.log_move = nn.Parameter(torch.zeros(()))  # move costs = exp(log_move) * slot_cost
        self.trans = nn.Parameter(torch.zeros(H, Z, Z))  # w_t^trans logits (soft-max over z')
        # f_value(z, nhat_next[z], t): one network per zone on its own predicted count and the
        # period; the first layer is a weight on the count plus a per-(period, zone) offset.
        h0, bound = hidden[0], 1.0 / math.sqrt(1 + H)  # as nn.Linear on [count, one-hot period]
        self.value_count = nn.Parameter(torch.empty(Z, h0).uniform_(-bound, bound))
        self.value_period = nn.Parameter(torch.empty(H, Z, h0).uniform_(-bound, bound))
        self.value = state_mlp(Z, h0, hidden[1:], 1)
        with torch.no_grad():
            self.value[-1].weight.mul_(0.1)
            self.value[-1].bias.fill_(1.0)  # start at the mean reward per zone and period
        self.popart = PopArt(popart_beta)  # statistics of R_t, for the loss scale only
        # A calibrated domain serves by its fitted service (cdec_sumo.calibration), not min(d, nhat):
        # its capacity per taxi, a moved taxi's share of it, the moves made, the smooth saturation
        # and the neighbours' stage, as the domain's own service (its city-wide stage is SUMO's
        # dispatch's stand-in, which no learner trains on).
        cal = getattr(domain, "calibration", None)
        self.calibrated = cal is not None
        if self.calibrated:
            self.register_buffer("kappa", torch.as_tensor(cal.kappa, dtype=torch.float32))  # [H, Z]
            self.register_buffer("beta", torch.as_tensor(cal.beta, dtype=torch.float32))
            self.register_buffer("shares", torch.as_tensor(domain._shares, dtype=torch.float32))
            # (made from the domain, not kept in checkpoints: those of earlier versions still load)
            made = np.ones((H, Z)) if cal.made is None else cal.made
            self.register_buffer("made", torch.as_tensor(made, dtype=torch.float32), persistent=False)  # [H, Z]
            explored = np.full(Z, np.inf) if cal.explored is None else cal.explored  # (as made)
            self.register_buffer("explored", torch.as_tensor(explored, dtype=torch.float32), persistent=False)
            moves = free & (np.arange(A)[None, :] > 0)  # (state, slot) rows that move a free taxi
            self.register_buffer("moves", torch.as_tensor(moves.ravel(), dtype=torch.float32), persistent=False)
            origin = np.zeros((S * A, Z), np.float32)  # a move not made: its taxi stays in its zone
            origin[np.flatnonzero(moves.ravel()), (np.arange(S)[:, None] % Z).repeat(A, 1).ravel()[moves.ravel()]] = 1.0
            self.register_buffer("origin", torch.as_tensor(origin), persistent=False)
            self.register_buffer("origin_zone", torch.as_tensor(np.arange(S * A) // A % Z), persistent=False)
            self.rho, self.sharpness, self.smooth = float(cal.rho), float(cal.sharpness), cal.smooth
            self.fleet = cal.fleet()  # the fleet stage (K, eta, p), or None
            self.offer = cal.offer
            reach = (domain._shares > 0).astype(np.float32)  # the pooled stage's neighbour pairs
            self.register_buffer("reach_m", torch.as_tensor(reach), persistent=False)
            self.register_buffer("n_nbs", torch.as_tensor(reach.sum(1)), persistent=False)
            self.slots = Slots(domain, cal.open_to())  # the zone pairs of drivers_t

    def flows(self, n_sa: torch.Tensor, dz: torch.Tensor, t: torch.Tensor | None):
        """``(nhat, served, leaving, carried, stuck)`` [..., Z] of counts ``n_sa`` and zone demand
        ``dz``: the taxis there for the service, the passengers served (``min(d, nhat)``, or the
        calibrated service of period t; ``None``: the mean over periods), the taxis that leave each
        zone with a passenger, the same taxis by their passengers' zone (whose destination split
        takes them on), and (calibrated) the taxis whose move was not made (busy all period in
        their zone). Thesis model: a zone's taxis drive its own passengers, one each
        (``leaving = carried = served``); calibrated: :func:`drivers_t`, as the domain."""
        flat = n_sa.flatten(-2)
        if not self.calibrated:
            nhat = flat @ self.arrive
            served = torch.minimum(dz, nhat)
            return nhat, served, served, served, torch.zeros_like(nhat)
        kappa, made = (self.kappa.mean(0), self.made.mean(0)) if t is None else (self.kappa[t], self.made[t])
        made_rows = made[..., self.origin_zone]  # [..., S*A]: the share made of each row's moves
        gone = flat * self.moves * made_rows  # moves made
        moved = gone @ self.arrive
        nhat = (flat * (1.0 - self.moves)) @ self.arrive + moved
        stuck = (flat * self.moves * (1.0 - made_rows)) @ self.origin
        # the taxis whose capacity the model credits (cdec_sumo.calibration.Calibration.trusted)
        able = torch.minimum(nhat, self.explored)
        able_in = moved * torch.where(nhat > 0, able / nhat.clamp(min=1e-9), torch.ones_like(nhat))
        if self.offer == "pooled":
            own, cross, per, used = self._pooled(nhat, dz, kappa * (able - (1.0 - self.rho) * able_in))
        elif self.smooth == "arrivals":
            cap_here, cap_in = kappa * (able - able_in), kappa * self.rho * able_in
            own = torch.minimum(dz, cap_here)
            own = own + smooth_min_t(dz - own, cap_in, self.sharpness)
            cap = cap_here + cap_in
        else:
            cap = kappa * (able - (1.0 - self.rho) * able_in)
            own = smooth_min_t(dz, cap, self.sharpness)
        if self.offer != "pooled":
            per, u = cap - own, None  # the neighbours' offer, as the domain's (cdec_sumo.calibration.offered)
            if self.offer == "demand":
                u = torch.relu(dz - own)
                den = u @ self.shares.T
                per = torch.where(den > 0, per / den.clamp(min=1e-9), torch.zeros_like(per))
            offer = per @ self.shares if u is None else u * (per @ self.shares)
            cross = self.beta * smooth_min_t(dz - own, offer, self.sharpness)
        if self.fleet is not None:  # every zone's service scaled by the fleet's budget, as the domain's
            K, eta, p = self.fleet
            total = (own + cross).sum(-1, keepdim=True)
            budget = K * (able.sum(-1, keepdim=True) - eta * able_in.sum(-1, keepdim=True)).clamp(min=0.0)
            f = smooth_min_t(total, budget, p) / total.clamp(min=1e-6)
            own, cross = own * f, cross * f
            if self.offer == "pooled":
                used = used * f
        if self.offer == "pooled":
            frac = used  # (per W frac: what n's taxis serve in z, as the domain's)
        else:
            frac = cross / offer.clamp(min=1e-9)
            frac = frac if u is None else frac * u
        leaving, carried = drivers_t(nhat, own, per, frac, self.slots)
        return nhat, own + cross, leaving, carried, stuck

    def _pooled(self, nhat: torch.Tensor, dz: torch.Tensor, cap: torch.Tensor):
        """The pooled stage (:func:`cdec_sumo.calibration._pooled`): ``(own, cross, per, frac)``
        with ``per[n] W[n, z] frac[z]`` the trips of z that n's taxis serve (W's row of n holds
        ``1 / |N(n)|`` at each neighbour, so ``per`` is ``q`` times ``|N(n)|``)."""
        den = dz + (self.beta * dz) @ self.reach_m.T
        q = torch.where(den > 0, cap / den.clamp(min=1e-9), torch.zeros_like(cap))
        pull = self.beta * dz * (q @ self.reach_m)
        offer = dz * q + pull
        take = smooth_min_t(dz, offer, self.sharpness) / offer.clamp(min=1e-9)
        return take * dz * q, take * pull, q * self.n_nbs, take * self.beta * dz

    @torch.no_grad()
    def calibrate(self, n_sa: torch.Tensor, dz: torch.Tensor, reward: torch.Tensor) -> None:
        """Set the fare and value scales from a first batch (rewards [B, H] of counts n_sa)."""
        served = self.flows(n_sa, dz, None)[1].sum()
        self.fare_scale.fill_(float(reward.sum().clamp(min=1e-6) / served.clamp(min=1e-6)))
        self.value_scale.fill_(float(reward.mean().clamp(min=1e-6)) / self.Z)

    def next_counts(self, n_sa: torch.Tensor, dz: torch.Tensor, t: torch.Tensor):
        """``(nhat, served, nhat_next)`` [..., Z]: :meth:`flows`' taxis there and passengers served,
        and B.2.2's next free-taxi counts, the taxis that stay free (or whose move was not made)
        plus those that arrive with a passenger by the learned destination split."""
        nhat, served, leaving, carried, stuck = self.flows(n_sa, dz, t)
        split = torch.softmax(self.trans, -1)  # w_t^trans(z, z'), rows sum to 1: [H, Z, Z]
        # Passenger flows dhat^{zz'} = carried(z) w(z, z'): taxis leave with passengers of z and
        # arrive in z' (calibrated: they leave the zone they were in, which may be a neighbour of
        # z; a move not made stays where it was).
        if t.dim() and t.shape[-1] == self.H and bool((t == torch.arange(self.H)).all()):
            arriving = torch.einsum("...hz,hzk->...hk", carried, split)  # whole episodes: no gather
        else:
            arriving = (carried.unsqueeze(-2) @ split[t]).squeeze(-2)
        return nhat, served, nhat - leaving + arriving + stuck

    def forward(self, n_sa: torch.Tensor, dz: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``Q_w`` [...] of counts ``n_sa`` [..., S, A], zone demand ``dz`` [..., Z], period ``t`` [...]."""
        # incoming taxis [..., Z]; dhat_t(z) = min(d_t(z), nhat_t(z)) (or calibrated)
        nhat, served, nhat_next = self.next_counts(n_sa, dz, t)
        fare = self.fare_scale * self.log_fare.exp()
        reward = (fare * served).sum(-1) \
            + self.fare_scale * (self.qos * torch.clamp(nhat - self.alpha * dz, max=0.0)).sum(-1) \
            - self.log_move.exp() * (self.slot_cost * n_sa).sum((-2, -1))  # f_reward
        share = nhat_next * (self.Z / self.M)  # 1 = a uniform share of the fleet
        hidden = torch.relu(share.unsqueeze(-1) * self.value_count + self.value_period[t])  # [..., Z, h]
        per_zone = self.value(hidden)[..., 0]
        remaining = (self.H - 1 - t).to(n_sa.dtype)
        return reward + remaining * self.value_scale * per_zone.sum(-1)  # + f_value


class CountGlobalCritic(nn.Module):
    """A domain-generic ``Q_w(n_sa, d_t, t)`` (appendix B.2.2's form without a domain's structure):
    ``f_reward(nhat, g_t) + (H - 1 - t) f_value(nhat, g_t, t)``, with ``nhat`` the agents heading
    for each state (``domain.slot_target``) as a share of M and ``g_t = domain.global_input(d)``;
    both parts are MLPs. Differentiable in ``n_sa`` (MCAC's and CCAC's credit)."""

    def __init__(self, domain, hidden: tuple[int, ...] = (32, 32), popart_beta: float = 0.05):
        super().__init__()
        S, A, H = domain.n_states, domain.n_actions, domain.horizon
        self.S, self.H, self.M = S, H, float(domain.fleet_size)
        to = np.where(domain.valid, domain.slot_target, np.arange(S)[:, None])
        heads = np.zeros((S * A, S), np.float32)  # nhat = n_sa @ heads
        heads[np.arange(S * A), to.ravel()] = 1.0
        self.register_buffer("heads", torch.as_tensor(heads))
        n_g = int(np.prod(domain.global_input(domain.sample_global(np.random.default_rng(0), 1)).shape[2:]))
        self.reward = mlp(S + n_g, hidden, 1)
        self.value = mlp(S + n_g + H, hidden, 1)
        self.register_buffer("scale", torch.ones(()))
        self.popart = PopArt(popart_beta)  # statistics of R_t, for the loss scale only

    @torch.no_grad()
    def calibrate(self, n_sa: torch.Tensor, g: torch.Tensor, reward: torch.Tensor) -> None:
        """Set the output scale from a first batch's rewards [B, H]."""
        self.scale.fill_(float(reward.abs().mean().clamp(min=1e-6)))

    def forward(self, n_sa: torch.Tensor, g: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``Q_w`` [...] of counts ``n_sa`` [..., S, A], global input ``g`` [..., F], period ``t`` [...]."""
        nhat = (n_sa.flatten(-2) @ self.heads) / self.M
        x = torch.cat([nhat, g], -1)
        period = torch.nn.functional.one_hot(t, self.H).to(n_sa.dtype)
        remaining = (self.H - 1 - t).to(n_sa.dtype)
        return self.scale * (self.immediate(nhat, g, x) + remaining * self.value(torch.cat([x, period], -1))[..., 0])

    def immediate(self, nhat: torch.Tensor, g: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``f_reward``: here an MLP of the heading counts and g."""
        return self.reward(x)[..., 0]


class PatrolGlobalCritic(CountGlobalCritic):
    """Appendix B.2.2's patrol critic: ``f_reward = w sum_i min(nhat(i), v_t(i))`` with ``v_t`` the
    target's one-hot (the team is paid once however many reach it), plus the generic value MLP."""

    def __init__(self, domain, hidden: tuple[int, ...] = (32, 32), popart_beta: float = 0.05):
        super().__init__(domain, hidden, popart_beta)
        self.reward = None  # the structure replaces the generic reward MLP
        self.weight = nn.Parameter(torch.ones(()))

    def immediate(self, nhat: torch.Tensor, g: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.weight * torch.minimum(nhat * self.M, g).sum(-1)


def make_global_critic(domain, hidden: tuple[int, ...], popart_beta: float) -> nn.Module:
    """The domain's global critic (``domain.global_critic``): B.2.2's taxi or patrol design, or generic."""
    if domain.global_critic == "taxi":
        return TaxiGlobalCritic(domain, hidden, popart_beta)
    if domain.global_critic == "patrol":
        return PatrolGlobalCritic(domain, hidden, popart_beta)
    return CountGlobalCritic(domain, hidden, popart_beta)
