"""Gymnasium and PettingZoo environments over the count model: one step is one period.

:class:`FleetEnv` (a ``gymnasium.Env``) has one agent, the centralised fleet: it observes the
counts ``n_s`` / M, the zone demand ``d_t[z]`` / M and the period (one-hot), and acts with a
Box of logits ``[S, A]``. :class:`ZoneParallelEnv` (a PettingZoo ``ParallelEnv``) has one agent
per zone, ``zone_<id>``: the dispatcher of the zone's free taxis, which sees the domain's own
local observation ``o(z, n_s, d_t, t)`` of that zone and acts with the logits ``[A]`` of the
zone's action slots.

Either way the logits become the policy ``pi(j | i)`` by a softmax over the state's valid
slots (``domain.valid``; the other logits are ignored), and the period is drawn by the
collective sampler itself (:func:`~cdec_sumo.sampler.sample_policy_counts`, then
:func:`~cdec_sumo.sampler.sample_transitions`: thesis Algorithm 1, lines 5-6). ``reset(seed=s)``
draws the episode's demand with ``domain.sample_global`` and the first counts from
``Mul(M, b0)`` in the order :func:`~cdec_sumo.sampler.sample_episodes` does, from a generator
equal to ``np.random.default_rng(s)``. An episode under fixed logits is therefore an episode of
``sample_episodes`` under the policy they make, draw for draw: logits of ``+-LOGIT_BOUND`` give
exactly deterministic choices (e^-40 is below float64's resolution of 1), so the stay logits
reproduce ``sample_episodes(domain, Stay(), 1, np.random.default_rng(s))``.

The reward of a period is what the learners optimise, ``sum_ij n_sa r_t(i, j)`` plus the
global (QoS) part (:meth:`~cdec_sumo.domain.Domain.reward`); ``info`` holds the period's KPIs.
With ``render_mode="rerun"`` every period is logged as it is stepped to a Rerun recording
(:class:`~cdec_sumo.viz.record.ModelRecorder`, the ``period`` timeline counts on over episodes).

Imports gymnasium, pettingzoo and the model; rerun only through the recorder, on request. The
core package never imports this module (``pip install -e '.[rl]'`` brings its dependencies).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .config import FLAGS, check_integer, check_number
from .domain import Domain
from .errors import InputError
from .policies import Policy
from .sampler import sample_policy_counts, sample_transitions
from .scenario import Scenario, load_scenario

ENV_ID = "cdec_sumo/Fleet-v0"  # gymnasium.make(ENV_ID, scenario="scenarios/grid3")
LOGIT_BOUND = 20.0  # the action Box is [-LOGIT_BOUND, LOGIT_BOUND]; see the module docstring
OVERRIDES = ("max_var", "qos_weight", "fleet_size")  # as the CLI's --max-var, --qos-weight, --fleet-size


def load_domain(scenario: Domain | Scenario | str | Path, **overrides: Any) -> Domain:
    """The domain an environment runs, a zoned one (taxis): a built domain as it is; a :class:`Scenario` or a
    scenario spec (a ``.toml``, a folder with ``scenario.toml``, ``builtin:NAME``) as the CLI
    builds it, ``make_domain(load_scenario(spec, **overrides))``."""
    for key, value in overrides.items():
        if key not in OVERRIDES:
            raise InputError("environment", key, f"not a scenario override (have: {', '.join(OVERRIDES)})")
        kind, lo, hi = FLAGS[key]
        fail = lambda reason, key=key: InputError("environment", key, reason)  # noqa: E731
        if kind is int:
            check_integer(value, lo, hi, fail)
        else:
            check_number(value, lo, hi, False, fail)
    if isinstance(scenario, Domain):
        if overrides:
            raise InputError("environment", ", ".join(overrides), "overrides apply to a scenario, not to a built domain")
        if not scenario.zoned:
            raise InputError("environment", "scenario", "the environments need a taxi domain (zones and demand)")
        return scenario
    from .domains import make_domain

    domain = make_domain(scenario.with_overrides(**overrides) if overrides else scenario) \
        if isinstance(scenario, Scenario) else make_domain(load_scenario(scenario, **overrides))
    if not domain.zoned:
        raise InputError("environment", "scenario", "the environments need a taxi domain (zones and demand)")
    return domain


def masked_softmax(logits: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``pi [..., A]``: the softmax of ``logits`` over the ``valid`` slots, zero elsewhere."""
    z = np.where(valid, logits, -np.inf)
    e = np.exp(z - z.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


class _Given(Policy):
    """The policy ``pi [S, A]`` of one period, in the sampler's policy interface."""

    def __init__(self, pi: np.ndarray):
        self.pi = pi

    def probs(self, domain, obs, n_s, d_t, t):
        return self.pi[None]


class FleetEnv(gymnasium.Env):
    """The whole fleet as one agent; one step is one period of the count model.

    ``scenario``: a domain, a scenario, or a scenario spec (see :func:`load_domain`, which also
    takes ``overrides``: ``max_var``, ``qos_weight``, ``fleet_size``). Observation, float32 in
    [0, 1]: ``n_s / M`` [S], zone demand ``min(d_t[z] / M, 1)`` [Z], period one-hot [H] (after
    the horizon: the last period's bit and no demand, as the domain's own observation has it).
    Demand is capped at the fleet size because no zone gets more than M taxis: neither the
    pickup chance ``min(d / nhat, 1)`` nor the served ``min(d, nhat)`` changes beyond it.
    Action: logits [S, A] in ``[-LOGIT_BOUND, LOGIT_BOUND]``, the invalid slots' ignored
    (:meth:`action_masks`). ``info``: the period's KPIs (``requests``, ``served``, ``revenue``,
    ..., ``objective``, as ``cdec-sumo simulate`` reports them), ``reward_local``,
    ``reward_global`` and the drawn ``n_sa`` [S, A]. ``render_mode="rerun"`` logs every period
    to ``rrd_path``.
    """

    metadata = {"render_modes": ["rerun"], "render_fps": 4}

    def __init__(self, scenario: Domain | Scenario | str | Path = "builtin:tiny", *, render_mode: str | None = None,
                 rrd_path: str | Path | None = None, **overrides: Any):
        self.domain = domain = load_domain(scenario, **overrides)
        S, A, H, Z = domain.n_states, domain.n_actions, domain.horizon, domain.n_zones
        self.observation_space = spaces.Box(0.0, 1.0, (S + Z + H,), np.float32)
        self.action_space = spaces.Box(-LOGIT_BOUND, LOGIT_BOUND, (S, A), np.float32)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise InputError("environment", "render_mode", f"must be None or 'rerun' (got {render_mode!r})")
        self.render_mode = render_mode
        self._recorder = None
        if render_mode == "rerun":
            if rrd_path is None:
                raise InputError("environment", "rrd_path", "render_mode='rerun' needs the path of the .rrd to write")
            from .viz.record import ModelRecorder

            self._recorder = ModelRecorder(rrd_path, domain.scenario, domain, application="env")
        self._episode = -1
        self.t = H  # no episode before reset()
        self.n_s = np.zeros(S, np.int64)  # [S] counts at the current period start
        self.demand = np.zeros((H, Z, Z))  # [H, Z, Z] this episode's d

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode: its demand ``d`` and first counts ``n_s(0) ~ Mul(M, b0)`` (``options`` unused)."""
        super().reset(seed=seed)
        rng, domain = self.np_random, self.domain
        self.demand = domain.sample_global(rng, 1)[0]
        self.n_s = rng.multinomial(domain.fleet_size, domain.initial_distribution())
        self.t = 0
        self._episode += 1
        return self._obs(), {}

    def step(self, action):
        """One period: ``n_sa`` from the action's policy, reward, ``n_s(t+1)`` (Algorithm 1, lines 5-6)."""
        if self.t >= self.domain.horizon:
            raise InputError("environment", "step", "no episode running: call reset()")
        logits = np.asarray(action, np.float64)
        if logits.shape != self.action_space.shape or not np.isfinite(logits).all():
            raise InputError("environment", "action", f"must be finite logits of shape {self.action_space.shape} "
                                                      f"(got shape {logits.shape})")
        return self._step(masked_softmax(logits, self.domain.valid))

    def action_masks(self) -> np.ndarray:
        """``[S, A]`` bool: which action slots (logits) count in each state (``domain.valid``)."""
        return self.domain.valid.copy()

    def render(self) -> None:
        """Nothing to return: with ``render_mode="rerun"`` :meth:`step` logs each period itself."""

    def close(self) -> None:
        """Complete the recording, if there is one (may be called more than once)."""
        if self._recorder is not None:
            self._recorder.close()
            self._recorder = None

    # ------------------------------------------------------------------ the period
    def _step(self, pi: np.ndarray):
        """Draw one period under the policy ``pi [S, A]``; the gymnasium step tuple."""
        rng, domain, t = self.np_random, self.domain, self.t
        n_s, d_t = self.n_s[None], self.demand[t][None]
        n_sa = sample_policy_counts(rng, domain, _Given(pi), n_s, d_t, t)  # [1, S, A]
        local, glob = domain.reward(n_sa, d_t, t)
        _, n_next = sample_transitions(rng, domain, n_sa, d_t, t)
        kpis = domain.period_kpis(n_sa, d_t, t)  # each [1]
        if self._recorder is not None:
            self._recorder.log_periods(np.array([self._episode * domain.horizon + t]), n_sa,
                                       domain.zone_series(n_s, n_sa, d_t, t), kpis)
        info: dict[str, Any] = {k: float(v[0]) for k, v in kpis.items()}
        info.update(reward_local=float(local[0]), reward_global=float(glob[0]), n_sa=n_sa[0])
        self.n_s, self.t = n_next[0], t + 1
        return self._obs(), float(local[0] + glob[0]), self.t == domain.horizon, False, info

    def _d_t(self) -> np.ndarray:
        """This period's demand (none after the horizon)."""
        return self.demand[self.t] if self.t < self.domain.horizon else np.zeros_like(self.demand[0])

    def _obs(self) -> np.ndarray:
        return fleet_observation(self.domain, self.n_s, self._d_t(), self.t)


def fleet_observation(domain: Domain, n_s: np.ndarray, d_t: np.ndarray, t: int) -> np.ndarray:
    """:class:`FleetEnv`'s observation of counts ``n_s [S]`` and demand ``d_t`` at period ``t``."""
    M, H = domain.fleet_size, domain.horizon
    period = np.zeros(H)
    period[min(t, H - 1)] = 1.0
    dz = domain.zone_demand(d_t)
    return np.concatenate([n_s / M, np.minimum(dz / M, 1.0), period]).astype(np.float32)


class FleetAgentPolicy(Policy):
    """A :class:`FleetEnv` agent (anything with ``predict(obs, deterministic=...)``, e.g. a
    Stable-Baselines3 model) as a policy of the samplers and of the SUMO bridge: the logits it
    answers to the fleet observation, a softmax over each state's valid slots, as in the env."""

    centralised = False

    def __init__(self, agent, name: str = "fleet-agent", deterministic: bool = True):
        self.agent, self.name, self.deterministic = agent, name, deterministic

    def probs(self, domain, obs, n_s, d_t, t):
        B = n_s.shape[0]
        o = np.stack([fleet_observation(domain, n_s[b], d_t[b], t) for b in range(B)])  # [B, S + Z + H]
        logits, _ = self.agent.predict(o, deterministic=self.deterministic)
        logits = np.clip(np.asarray(logits, float).reshape(B, domain.n_states, domain.n_actions),
                         -LOGIT_BOUND, LOGIT_BOUND)
        return masked_softmax(logits, domain.valid[None])


if ENV_ID not in gymnasium.registry:  # a re-import (importlib.reload) must not register twice
    gymnasium.register(id=ENV_ID, entry_point="cdec_sumo.envs:FleetEnv")


class ZoneParallelEnv(ParallelEnv):
    """One agent per zone, ``zone_<id>``: the dispatcher of the zone's free taxis.

    Each agent observes the domain's local observation of its zone's free taxis,
    ``o(z, n_s, d_t, t)`` (:meth:`~cdec_sumo.domains.taxi.TaxiDomain.observation`: own zone
    one-hot, busy level, the free taxis and demand / M of each action slot's zone, i.e. its own
    and its neighbours', and the period one-hot), float32 [obs_dim] with the demand capped at 1
    as in :class:`FleetEnv`, and acts with the logits [A] of its slots (slot 0 stays, slot k
    drives to the k-th neighbour). Busy taxis have no choice. Every agent has the same spaces,
    so one policy can serve all zones (the thesis's shared policy); a zone with fewer
    neighbours ignores its last logits, which ``infos[agent]["move_mask"]`` marks. (PettingZoo's
    ``"action_mask"`` key is for discrete actions: its API test calls ``space.sample(mask=...)``
    with it, which a Box refuses.) ``infos`` also holds the period's fleet KPIs.

    ``rewards="team"`` (default): every agent gets the period's collective reward.
    ``rewards="local"``: each zone gets the local reward of the taxis it dispatched,
    ``sum_j n_sa[z, j] r_t(z, j)``; these sum to the team reward less its global (QoS) part, the
    objective of the thesis's local-reward learners (fAfC). :meth:`state` is the
    :class:`FleetEnv` observation (for centralised critics). Other arguments as :class:`FleetEnv`.
    ``sumo=True``: the zones dispatch car by car in SUMO, each step a period of
    :class:`SumoFleetEnv` (team reward only).
    """

    metadata = {"name": "cdec_sumo_zones_v0", "render_modes": ["rerun"], "render_fps": 4}

    def __init__(self, scenario: Domain | Scenario | str | Path = "builtin:tiny", *, rewards: str = "team",
                 render_mode: str | None = None, rrd_path: str | Path | None = None, sumo: bool = False,
                 **overrides: Any):
        domain = load_domain(scenario, **overrides)
        if rewards not in ("team", "local"):
            raise InputError("environment", "rewards", f"must be 'team' or 'local' (got {rewards!r})")
        if sumo:
            if rewards != "team":
                raise InputError("environment", "sumo", "the zones in SUMO share the team reward")
            self.fleet: FleetEnv = SumoFleetEnv(domain, render_mode=render_mode, rrd_path=rrd_path)
        else:
            self.fleet = FleetEnv(domain, render_mode=render_mode, rrd_path=rrd_path)
        self.domain, self.rewards, self.render_mode = domain, rewards, render_mode
        self.possible_agents = [f"zone_{z}" for z in domain.scenario.zone_ids]
        self.agents: list[str] = []
        A = domain.n_actions
        # One space object per agent, the same one at every call (PettingZoo seeds them per agent).
        self.observation_spaces = {a: spaces.Box(0.0, 1.0, (domain.obs_dim,), np.float32) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Box(-LOGIT_BOUND, LOGIT_BOUND, (A,), np.float32) for a in self.possible_agents}
        self.state_space = self.fleet.observation_space

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        """A new episode, drawn as :meth:`FleetEnv.reset` draws it (``options`` unused)."""
        self.fleet.reset(seed=seed)
        self.agents = list(self.possible_agents)
        return self._observations(), self._infos({})

    def step(self, actions: dict[str, Any]):
        """One period with every zone's free taxis split by the softmax of its logits."""
        missing = [a for a in self.agents if a not in actions]
        if missing or not self.agents:
            raise InputError("environment", "actions", f"no action for {', '.join(missing)}" if missing
                             else "no episode running: call reset()")
        Z, A = self.domain.n_zones, self.domain.n_actions
        logits = np.zeros((self.domain.n_states, A))  # busy states: slot 0 is their only valid slot
        for z, agent in enumerate(self.possible_agents):
            row = np.asarray(actions[agent], np.float64)
            if row.shape != (A,) or not np.isfinite(row).all():
                raise InputError("environment", f"actions[{agent!r}]",
                                 f"must be finite logits of shape ({A},) (got shape {row.shape})")
            logits[z] = row
        _, reward, done, truncated, info = self.fleet._step(masked_softmax(logits, self.domain.valid))
        if self.rewards == "team":
            rewards = dict.fromkeys(self.agents, reward)
        else:
            d_t = self.fleet.demand[self.fleet.t - 1][None]
            n_sa = info["n_sa"][None]
            per_zone = (n_sa * self.domain.local_reward(n_sa, d_t, self.fleet.t - 1))[0, :Z].sum(-1)  # [Z]
            rewards = {a: float(per_zone[z]) for z, a in enumerate(self.possible_agents)}
        obs, infos = self._observations(), self._infos(info)
        terminations = dict.fromkeys(self.agents, done)
        truncations = dict.fromkeys(self.agents, truncated)
        if done or truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The global view: the :class:`FleetEnv` observation of the current period."""
        return self.fleet._obs()

    def render(self) -> None:
        """Nothing to return: with ``render_mode="rerun"`` :meth:`step` logs each period itself."""

    def close(self) -> None:
        self.fleet.close()

    def _observations(self) -> dict[str, np.ndarray]:
        fleet = self.fleet
        o = self.domain.observation(fleet.n_s[None], fleet._d_t()[None], fleet.t)[0]  # [S, obs_dim]
        o = np.minimum(o, 1.0).astype(np.float32)  # only the demand entries can exceed 1
        return {a: o[z] for z, a in enumerate(self.possible_agents)}

    def _infos(self, period: dict) -> dict[str, dict]:
        """Each agent's move mask and the period's fleet KPIs (``period``: :meth:`FleetEnv.step`'s info)."""
        kpis = {k: v for k, v in period.items() if k != "n_sa"}
        return {a: {"move_mask": self.domain.valid[z].copy(), **kpis} for z, a in enumerate(self.possible_agents)}


class SumoFleetEnv(FleetEnv):
    """:class:`FleetEnv`'s agent car by car in SUMO: one step is one period of a bridged SUMO run.

    The same observation and action as :class:`FleetEnv` (so an agent trained on the count
    model acts here unchanged); every free taxi draws its move from the action's policy and
    drives it, passengers are dispatched as in ``cdec-sumo validate`` (:class:`~cdec_sumo.sumo.
    bridge.Bridge`). ``reset(seed=s)`` starts SUMO on the passengers, fleet and background cars of
    seed ``s`` (the same run as ``validate --seed s``); the reward of a step is the objective
    booked during it (fares of delivered passengers, by their request period, less the period's
    empty driving), so an episode's rewards add up to the run's objective; the last step also
    lets the passengers under way finish (``drain_s``). ``info``: the period's KPIs as in
    ``validate``'s ``kpis.parquet`` (without wall time and waiting times, known after the run).
    SUMO runs in this process (libsumo: one simulation per process, so one such env per
    process); a step SUMO cannot finish (gridlock, crash) ends the episode as truncated with
    ``info["status"]``. Needs a scenario with a ``[network]``. ``render_mode="rerun"`` records
    each episode's SUMO run to ``rrd_path`` as ``validate --rerun`` does (the taxis car by car,
    the zones' counts and the KPIs; episode e's period t at e * H + t).
    """

    metadata = {"render_modes": ["rerun"], "render_fps": 4}

    def __init__(self, scenario: Domain | Scenario | str | Path, *, out_dir: str | Path | None = None,
                 use_traci: bool = False, render_mode: str | None = None, rrd_path: str | Path | None = None,
                 **overrides: Any):
        super().__init__(scenario, **overrides)
        if not self.domain.scenario.network:
            raise InputError(self.domain.scenario.source, "network", "SumoFleetEnv needs a scenario with a [network]")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise InputError("environment", "render_mode", f"must be None or 'rerun' (got {render_mode!r})")
        self.render_mode = render_mode
        self._recording = self._observer = None
        if render_mode == "rerun":
            if rrd_path is None:
                raise InputError("environment", "rrd_path", "render_mode='rerun' needs the path of the .rrd to write")
            from .viz.record import FleetRecording

            self._recording = FleetRecording(rrd_path, self.domain.scenario, self.domain, "env", sides=("sumo",))
        import tempfile

        self._out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="cdec-sumo-env-"))
        self._use_traci = use_traci
        self._runner = self._bridge = None
        self._booked = 0.0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new SUMO run (``options`` unused); ``info["sumo_seed"]``: its seed."""
        from .sumo.bridge import Bridge
        from .sumo.validate import make_runner, prepare

        gymnasium.Env.reset(self, seed=seed)
        self._close_sumo()
        sumo_seed = int(self.np_random.integers(2**31 - 1)) if seed is None else int(seed)
        setup = prepare(self.domain.scenario, sumo_seed)
        self._out.mkdir(parents=True, exist_ok=True)
        runner, rng = make_runner(setup, self._out, use_traci=self._use_traci)
        self._runner = runner.__enter__()
        if self._recording is not None:
            from .viz.record import SumoRecorder

            self._observer = SumoRecorder(self._recording, episode=self._episode + 1)
        self._bridge = Bridge(runner, setup.domain, _Given(np.zeros((self.domain.n_states, self.domain.n_actions))),
                              setup.zmap, setup.taxis, setup.passengers, setup.demand, rng, observer=self._observer)
        self._bridge.start()
        self.demand, self.t, self._booked = setup.demand, 0, 0.0
        self.n_s = self._bridge.table.n_s[0, 0].copy()
        self._episode += 1
        return self._obs(), {"sumo_seed": sumo_seed}

    def _step(self, pi: np.ndarray):
        from .sumo.runner import SumoTrouble

        bridge, t, H = self._bridge, self.t, self.domain.horizon
        bridge.policy = _Given(pi)
        truncated, status = False, "ok"
        try:
            bridge.step_period(t)
            if t + 1 == H:
                bridge.finish()
        except SumoTrouble as err:
            truncated, status = True, f"{err.kind}: {err}"
        kpis = bridge.kpis()
        total = float(kpis["objective"].sum())
        reward, self._booked = total - self._booked, total
        row = kpis.iloc[t].drop(["wall_s", "mean_wait_s"]) if len(kpis) > t else {}  # wall time; pickups come at the end
        info: dict[str, Any] = {k: float(v) for k, v in dict(row).items()}
        info.update(status=status, teleports=self._runner.stats.teleports)
        self.n_s, self.t = bridge.table.n_s[0, t + 1].copy(), t + 1
        terminated = self.t == H and not truncated
        if terminated or truncated:
            self.t = H
            self._close_sumo()
        return self._obs(), reward, terminated, truncated, info

    def close(self) -> None:
        """End the SUMO run and complete the recording, if any (may be called more than once)."""
        self._close_sumo()
        if self._recording is not None:
            self._recording.close()
            self._recording = None
        super().close()

    def _close_sumo(self) -> None:
        if self._observer is not None:
            self._observer.flush()
            self._observer = None
        if self._runner is not None:
            runner, self._runner, self._bridge = self._runner, None, None
            runner.__exit__(None, None, None)


__all__ = ["ENV_ID", "LOGIT_BOUND", "FleetEnv", "ZoneParallelEnv", "SumoFleetEnv", "FleetAgentPolicy",
           "fleet_observation", "load_domain", "masked_softmax"]
