"""The one training loop that every algorithm shares (thesis Algorithms 3 and 4).

Each iteration of :meth:`Learner.step` is::

    sample count tables n_{1:H} ~ P(n_{1:H}; pi) and rewards        (Alg. 3/4, line 5: Algorithm 1)
    update the critic on them                                       (Alg. 3 lines 6-8, Alg. 4 line 6)
    update the actor with the algorithm's policy gradient           (Alg. 3 lines 9-13, Alg. 4 lines 7-10)

The critic update is one of three small classes, the class attribute ``critic_update``:

- :class:`IndividualValues` (``fC``): the factored critic on individual values (eq. 5.35),
  ``sum_{t,i,j} n_sa[i,j] (f_w(i,j,o) - Q_t(i,j))^2`` with Q_t from Thm 5.2 (local rewards);
- :class:`SharedGlobalValues` (``fC+g``): the same with an equal share of the global reward
  in every agent's reward (fAfC on chapter 6's rewards);
- :class:`PeriodTotals` (``C``): the same critic on the period totals (Alg. 3 line 7),
  ``sum_t (sum n_sa f_w - R_t)^2``;
- :class:`GlobalReturn` (``Q``): the global taxi critic ``Q_w(n_sa, d)`` on the global return
  ``R_t`` (chapter 6);

or ``None`` (the average-flow baselines, whose values come from the flow). An algorithm
(``fafc.py``, ``mcac.py``, ``ccac.py``, ``baselines.py``) then only writes :meth:`actor_loss`.
Targets and advantages are rescaled adaptively (PopArt, appendix B.1); sums over agents are
divided by ``B * M`` so that a loss is per agent and episode.

Imports numpy, torch and the core's sampler; it knows taxis only through the global critic
of :mod:`.critics` (the thesis's B.2.2 design is taxi-specific).
"""

from __future__ import annotations

import copy
import time
from functools import cached_property
from typing import Iterator

import numpy as np
import torch

from ..sampler import Rollout, sample_episodes
from ..stats import t_halfwidth
from .critics import FactoredCritic, make_global_critic
from .hparams import HyperParams
from .policy import PolicyNet, TorchPolicy, obs_layout
from .values import individual_values, mean_local_rewards, returns_to_go


class Batch:
    """One iteration's count sample as float32 tensors, plus what the hooks derive from it.

    ``obs [B, H, S, D]``, ``t [B, H]``, ``n_s [B, H, S]``, ``n_sa [B, H, S, A]``; the rest is
    computed on first use (e.g. the individual values only for the ``fC`` / ``C`` critics).
    """

    def __init__(self, domain, rollout: Rollout):
        self.domain, self.rollout = domain, rollout
        c, d = rollout.counts, rollout.demand
        B, H = c.batch, c.horizon
        self.B, self.H, self.M = B, H, float(domain.fleet_size)
        obs = np.empty((B, H, domain.n_states, domain.obs_dim), np.float32)
        for t in range(H):
            obs[:, t] = domain.observation(c.n_s[:, t], d[:, t], t)
        self.obs = torch.from_numpy(obs)
        self.t = torch.arange(H).expand(B, H)
        self.n_s = torch.from_numpy(c.n_s[:, :H].astype(np.float32))
        self.n_sa = torch.from_numpy(c.n_sa.astype(np.float32))
        self.critic_features: torch.Tensor | None = None  # set by the first factored-critic call

    @cached_property
    def q_individual(self) -> torch.Tensor:
        """Individual values ``Q_t(i, j)`` of Thm 5.2 on this sample: [B, H, S, A]."""
        c = self.rollout.counts
        r = mean_local_rewards(self.domain, c.n_sa, self.rollout.demand)
        Q, _ = individual_values(c.n_s, c.n_sa, c.n_sas, r)
        return torch.from_numpy(Q.astype(np.float32))

    @cached_property
    def q_individual_shared(self) -> torch.Tensor:
        """Individual values with each period's global reward shared equally by the agents
        (every agent's reward is ``r_t(i, j) + R^g_t / M``): [B, H, S, A]."""
        c = self.rollout.counts
        r = mean_local_rewards(self.domain, c.n_sa, self.rollout.demand)
        r = r + (self.rollout.reward_global / self.M)[:, :, None, None]
        Q, _ = individual_values(c.n_s, c.n_sa, c.n_sas, r)
        return torch.from_numpy(Q.astype(np.float32))

    @cached_property
    def returns_total(self) -> torch.Tensor:
        """Global return ``R_t`` of local plus global rewards: [B, H]."""
        return torch.from_numpy(returns_to_go(self.rollout.reward).astype(np.float32))

    @cached_property
    def global_input(self) -> torch.Tensor:
        """``domain.global_input(d)`` [B, H, F], the global critic's view of d (taxis: zone demand)."""
        return torch.from_numpy(np.ascontiguousarray(self.domain.global_input(self.rollout.demand), np.float32))


def count_gradient(critic: torch.nn.Module, n_sa: torch.Tensor, dz: torch.Tensor,
                   t: torch.Tensor) -> torch.Tensor:
    """``dQ_w / dn_sa`` [..., S, A] at the counts ``n_sa`` (a constant for the actor)."""
    n = n_sa.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        (g,) = torch.autograd.grad(critic(n, dz, t).sum(), n)
    return g


class CriticUpdate:
    """How a learner's critic is built, given its targets and trained (Alg. 3 lines 6-8, Alg. 4 line 6)."""

    label = ""  # the thesis's name for it

    def build(self, learner) -> torch.nn.Module:
        raise NotImplementedError

    def track_targets(self, learner, batch: Batch) -> None:
        """Update the target statistics (PopArt) from this batch before the critic steps."""
        raise NotImplementedError

    def loss(self, learner, batch: Batch) -> torch.Tensor:
        raise NotImplementedError

    def value_scale(self, learner) -> torch.Tensor:
        """sigma of one agent's return: advantages are divided by it (B.1)."""
        return learner.critic.popart.sigma


class IndividualValues(CriticUpdate):
    """``fC``: the factored critic ``f_w(i, j, o)`` on individual values (eq. 5.35)."""

    label = "fC"

    def build(self, learner) -> torch.nn.Module:
        hp, d = learner.hp, learner.domain
        return FactoredCritic(learner.layout, d.n_states, d.n_actions, hp.critic_hidden, hp.critic_kind, hp.popart_beta)

    def track_targets(self, learner, batch: Batch) -> None:
        learner.critic.update_targets(batch.q_individual, batch.n_sa)

    def loss(self, learner, batch: Batch) -> torch.Tensor:
        f = learner.f_w(batch)  # normalised f_w [B, H, S, A]
        q = learner.critic.popart.normalise(batch.q_individual)
        return self.fit(batch, f, q)

    def fit(self, batch: Batch, f: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        return (batch.n_sa * (f - q) ** 2).sum() / batch.n_sa.sum()  # eq. 5.35


class SharedGlobalValues(IndividualValues):
    """``fC`` on individual values whose rewards include an equal share ``R^g_t / M`` of the
    period's global reward: how fAfC learns from global rewards in chapter 6 (l. 2339: "for
    global rewards, we change the training procedure of the critic"; the thesis does not print
    the change, this is the simplest one that makes sum_ij n_sa Q_t equal the total return)."""

    label = "fC+g"

    def track_targets(self, learner, batch: Batch) -> None:
        learner.critic.update_targets(batch.q_individual_shared, batch.n_sa)

    def loss(self, learner, batch: Batch) -> torch.Tensor:
        return self.fit(batch, learner.f_w(batch), learner.critic.popart.normalise(batch.q_individual_shared))


class PeriodTotals(IndividualValues):
    """``C``: the same critic fitted to the period totals (Alg. 3 line 7)."""

    label = "C"

    def fit(self, batch: Batch, f: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        return (((batch.n_sa * (f - q)).sum((-2, -1)) / batch.M) ** 2).mean()


class GlobalReturn(CriticUpdate):
    """``Q``: the global critic ``Q_w(n_sa, d)`` on the global return ``R_t`` (chapter 6)."""

    label = "Q"

    def build(self, learner) -> torch.nn.Module:
        return make_global_critic(learner.domain, learner.hp.critic_hidden, learner.hp.popart_beta)

    def track_targets(self, learner, batch: Batch) -> None:
        critic = learner.critic
        if critic.popart.count == 0:
            critic.calibrate(batch.n_sa, batch.global_input, torch.from_numpy(batch.rollout.reward.astype(np.float32)))
        critic.popart.update(batch.returns_total)

    def loss(self, learner, batch: Batch) -> torch.Tensor:
        q = learner.critic(batch.n_sa, batch.global_input, batch.t)
        return (((q - batch.returns_total) / learner.critic.popart.sigma) ** 2).mean()

    def value_scale(self, learner) -> torch.Tensor:
        return learner.critic.popart.sigma / learner.domain.fleet_size  # the critic values the whole fleet


class Learner:
    """The shared loop; subclasses set the class attributes and write :meth:`actor_loss`."""

    name = ""
    critic_update: CriticUpdate | None = IndividualValues()  # None: no critic (average-flow baselines)
    open_loop = False  # pi(j | i, t) instead of pi(j | i, o, t)
    noop_start = True  # start near the no-op action (HyperParams.init_noop_logit); False: uniform

    def __init__(self, domain, hp: HyperParams, seed: int = 0):
        self.domain, self.hp, self.seed = domain, hp, seed
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.layout = obs_layout(domain)
        noop_logit = hp.init_noop_logit if self.noop_start else 0.0
        self.policy = PolicyNet(self.layout, domain.valid, domain.horizon, hp.hidden, self.open_loop,
                                domain.noop_action, noop_logit)
        self.critic = self.critic_update.build(self) if self.critic_update is not None else None
        self.actor_opt = torch.optim.Adam(self.policy.parameters(), lr=hp.lr_actor)
        self.critic_opt = (torch.optim.Adam(self.critic.parameters(), lr=hp.lr_critic)
                           if self.critic is not None else None)
        self.iteration = 0
        self._table = None
        self.extra: dict[str, float] = {}  # algorithm-specific metrics of the last actor update

    # ------------------------------------------------------------------ the hook
    def actor_loss(self, batch: Batch) -> torch.Tensor:
        """Minus the algorithm's policy-gradient surrogate, per agent and episode."""
        raise NotImplementedError

    # ------------------------------------------------------------------ the loop
    def as_policy(self) -> TorchPolicy:
        return TorchPolicy(self.policy, self.name)

    @property
    def needs_transitions(self) -> bool:
        """Whether the critic reads n_sas (the individual values of Thm 5.2); else it is not kept."""
        return isinstance(self.critic_update, IndividualValues)

    def step(self) -> dict[str, float]:
        """One iteration; returns its metrics (objective of the sampled episodes, losses, times)."""
        hp = self.hp
        start = time.perf_counter()
        with torch.no_grad():
            rollout = sample_episodes(self.domain, self.as_policy(), hp.batch, self.rng, out=self._table,
                                      transitions=self.needs_transitions)  # line 5
        self._table = rollout.counts  # reused next time: the last batch is done with by then
        batch = Batch(self.domain, rollout)
        sampled = time.perf_counter()

        critic_loss = float("nan")
        if self.critic is not None:
            self.critic_update.track_targets(self, batch)
            for _ in range(hp.critic_steps):
                loss = self.critic_update.loss(self, batch)
                self._apply(self.critic_opt, self.critic, loss)
                critic_loss = float(loss.detach())
        self.extra = {}
        for _ in range(hp.actor_steps):
            loss = self.actor_loss(batch)
            self._apply(self.actor_opt, self.policy, loss)
        actor_loss = float(loss.detach())
        self.iteration += 1

        total = rollout.reward.sum(1)  # [B] objective of each sampled episode
        ci95 = float(t_halfwidth(total)) if len(total) > 1 else 0.0
        with torch.no_grad():
            logp = self.policy(batch.obs, batch.t)
            ent = -(logp.exp() * logp).sum(-1)  # per state
            entropy = float((batch.n_s * ent).sum() / batch.n_s.sum())
        done = time.perf_counter()
        return {
            "iteration": self.iteration,
            "objective": float(total.mean()),
            "objective_ci95": ci95,
            "objective_local": float(rollout.reward_local.sum(1).mean()),
            "objective_global": float(rollout.reward_global.sum(1).mean()),
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "entropy": entropy,
            "sample_s": sampled - start,
            "update_s": done - sampled,
            **self.extra,
        }

    def _apply(self, opt: torch.optim.Optimizer, module: torch.nn.Module, loss: torch.Tensor) -> None:
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.hp.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(module.parameters(), self.hp.max_grad_norm)
        opt.step()

    # ------------------------------------------------------------------ critics
    def f_w(self, batch: Batch) -> torch.Tensor:
        """The factored critic on the batch, normalised by PopArt: [B, H, S, A]."""
        if batch.critic_features is None:
            batch.critic_features = self.critic.features(batch.obs)
        return self.critic(features=batch.critic_features)

    def value_scale(self) -> torch.Tensor:
        """sigma of one agent's return: advantages are divided by it (B.1)."""
        return self.critic_update.value_scale(self)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        state = {"policy": self.policy.state_dict(), "actor_opt": self.actor_opt.state_dict()}
        if self.critic is not None:
            state["critic"] = self.critic.state_dict()
            state["critic_opt"] = self.critic_opt.state_dict()
        return copy.deepcopy(state)

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        if self.critic is not None:
            self.critic.load_state_dict(state["critic"])
            self.critic_opt.load_state_dict(state["critic_opt"])

    def rng_state(self) -> dict:
        return self.rng.bit_generator.state

    def set_rng_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state


def run(learner: Learner, iters: int | None = None, minutes: float | None = None,
        wall_s: float = 0.0, clock: str = "wall") -> Iterator[dict[str, float]]:
    """Iterate until ``learner.iteration == iters`` or ``minutes`` of training time are used.

    Yields each iteration's metrics with ``wall_s``, the cumulative training time (starting
    from ``wall_s`` when a run is resumed), and ``cpu_s``, the process CPU time it took.
    ``clock="cpu"`` counts the budget in CPU seconds instead of wall seconds: on a shared
    machine every learner then gets the same compute (the same as wall time on an idle one
    with one thread). With neither limit it runs until stopped.
    """
    if clock not in ("wall", "cpu"):
        raise ValueError(f"clock must be 'wall' or 'cpu' (got {clock!r})")
    budget = None if minutes is None else 60.0 * minutes
    cpu_s = 0.0
    while (iters is None or learner.iteration < iters) and \
            (budget is None or (cpu_s if clock == "cpu" else wall_s) < budget):
        start, cpu0 = time.perf_counter(), time.process_time()
        metrics = learner.step()
        wall_s += time.perf_counter() - start
        cpu_s += time.process_time() - cpu0
        metrics["wall_s"], metrics["cpu_s"] = wall_s, cpu_s
        yield metrics
