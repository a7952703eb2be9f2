"""Gymnasium and PettingZoo environments (cdec_sumo.envs): their APIs, seeding, and that a step is
exactly one period of the collective sampler."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.envs import ENV_ID, LOGIT_BOUND, FleetEnv, ZoneParallelEnv
from cdec_sumo.errors import InputError
from cdec_sumo.policies import Stay
from cdec_sumo.sampler import sample_episodes
from cdec_sumo.scenario import load_scenario
from conftest import ROOT, scenario_toml

GRID3 = str(ROOT / "scenarios" / "grid3")


@pytest.fixture
def busy_qos(write_scenario):
    """A 2x2 city with busy states and the QoS penalty on: every part of the reward and the state."""
    return write_scenario(scenario_toml(nx=2, ny=2, fleet=30, horizon=4, period_s=300, max_busy=1, qos_weight=1.0))


def stay_logits(domain) -> np.ndarray:
    return np.where(np.arange(domain.n_actions) == domain.noop_action, LOGIT_BOUND, -LOGIT_BOUND) \
        * np.ones((domain.n_states, 1), np.float32)


def test_fleet_env_passes_gymnasium_check_env_without_warnings(tmp_path):
    # Made through the registry, so check_env also opens the "rerun" render mode from the spec.
    env = gymnasium.make(ENV_ID, scenario=GRID3, rrd_path=tmp_path / "check.rrd")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    env.close()


@pytest.mark.parametrize("rewards", ["team", "local"])
def test_zone_env_passes_pettingzoo_parallel_api_and_seed_tests(busy_qos, rewards):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(ZoneParallelEnv(busy_qos, rewards=rewards), num_cycles=10)
        parallel_seed_test(lambda: ZoneParallelEnv(busy_qos, rewards=rewards), num_cycles=10)
    assert [str(w.message) for w in caught] == []
    env = ZoneParallelEnv(busy_qos)
    env.reset(seed=0)
    assert env.state() in env.state_space
    assert env.possible_agents == [f"zone_z{k}" for k in range(4)]


def test_same_seed_gives_the_same_trajectory_for_the_same_actions(busy_qos):
    env = FleetEnv(busy_qos)
    actions = np.random.default_rng(1).uniform(-3, 3, (env.domain.horizon,) + env.action_space.shape)

    def episode(seed):
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for a in actions:
            obs, reward, terminated, truncated, info = env.step(a)
            out += [obs, reward, info["n_sa"]]
        assert terminated and not truncated
        return out

    a, b, c = episode(5), episode(5), episode(6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


@pytest.mark.parametrize("which", ["grid3", "busy_qos"])
def test_stay_logits_reproduce_sample_episodes_of_stay_draw_for_draw(which, busy_qos):
    env = FleetEnv(GRID3 if which == "grid3" else busy_qos)
    domain, H = env.domain, env.domain.horizon
    rng = np.random.default_rng(7)
    env.reset(seed=7)
    for episode in range(2):  # the second episode continues both generators
        if episode:
            env.reset()
        want = sample_episodes(domain, Stay(), 1, rng)
        for t in range(H):
            np.testing.assert_array_equal(env.n_s, want.counts.n_s[0, t])
            np.testing.assert_array_equal(env.demand[t], want.demand[0, t])
            _, reward, terminated, _, info = env.step(stay_logits(domain))
            np.testing.assert_array_equal(info["n_sa"], want.counts.n_sa[0, t])
            assert reward == pytest.approx(want.reward[0, t], abs=1e-9)
            assert info["reward_global"] == pytest.approx(want.reward_global[0, t], abs=1e-9)
            assert info["objective"] == pytest.approx(reward, abs=1e-9)  # the KPI is the reward
            assert terminated == (t == H - 1)
        np.testing.assert_array_equal(env.n_s, want.counts.n_s[0, H])


def test_zone_agents_with_the_fleet_logits_draw_the_fleet_trajectory(busy_qos):
    fleet, zones = FleetEnv(busy_qos), ZoneParallelEnv(busy_qos, rewards="local")
    Z = fleet.domain.n_zones
    logits = np.random.default_rng(2).uniform(-3, 3, (fleet.domain.horizon,) + fleet.action_space.shape)
    fleet.reset(seed=4)
    obs, infos = zones.reset(seed=4)
    assert infos["zone_z0"]["move_mask"].tolist() == fleet.action_masks()[0].tolist()
    for t, a in enumerate(logits):
        np.testing.assert_allclose(obs["zone_z1"], np.minimum(
            fleet.domain.observation(fleet.n_s[None], fleet.demand[t][None], t)[0, 1], 1.0), rtol=1e-6)
        _, reward, _, _, info = fleet.step(a)
        obs, rewards, terms, _, infos = zones.step({agent: a[z] for z, agent in enumerate(zones.possible_agents)})
        np.testing.assert_array_equal(zones.fleet.n_s, fleet.n_s)
        # Local rewards: the zones' own taxis' shares of the local part of the team reward.
        assert sum(rewards.values()) == pytest.approx(info["reward_local"], abs=1e-9)
        assert len(rewards) == Z and infos["zone_z2"]["served"] == info["served"]
    assert all(terms.values()) and zones.agents == []


def test_rerun_render_mode_logs_every_period_of_every_episode(tmp_path, busy_qos):
    from cdec_sumo.viz.readback import read_component

    rrd = tmp_path / "env.rrd"
    env = FleetEnv(busy_qos, render_mode="rerun", rrd_path=rrd)
    H, Z = env.domain.horizon, env.domain.n_zones
    free = []
    env.reset(seed=0)
    for _ in range(2):
        for _ in range(H):
            free.append(env.n_s[:Z].copy())
            env.step(env.action_space.sample())
        env.reset()
    env.close()
    env.close()  # a second close is allowed (gymnasium's check)
    df = read_component(rrd, "model/zones/free", "Scalars:scalars")
    assert df["period"].tolist() == list(range(2 * H))  # episode e, period t at e * H + t
    np.testing.assert_array_equal(np.stack(df["value"].to_numpy()), np.array(free))


def test_bad_input_is_an_input_error(busy_qos):
    env = FleetEnv(busy_qos)
    with pytest.raises(InputError, match="call reset"):
        env.step(env.action_space.sample())
    env.reset(seed=0)
    with pytest.raises(InputError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(InputError, match="finite"):
        env.step(np.full(env.action_space.shape, np.nan))
    with pytest.raises(InputError, match="fleet_size"):
        FleetEnv(busy_qos, fleet_size=0)
    with pytest.raises(InputError, match="not a scenario override"):
        FleetEnv(busy_qos, horizon=3)
    with pytest.raises(InputError, match="rrd_path"):
        FleetEnv(busy_qos, render_mode="rerun")
    with pytest.raises(InputError, match="render_mode"):
        FleetEnv(busy_qos, render_mode="human")
    with pytest.raises(InputError, match="scenario file not found"):
        FleetEnv("no/such/scenario")
    zones = ZoneParallelEnv(busy_qos)
    zones.reset(seed=0)
    with pytest.raises(InputError, match="no action for zone_z3"):
        zones.step({a: np.zeros(zones.action_space(a).shape) for a in zones.agents[:3]})
    with pytest.raises(InputError, match="rewards"):
        ZoneParallelEnv(busy_qos, rewards="mine")


def test_overrides_and_domains_are_taken_as_the_cli_takes_them(busy_qos):
    env = FleetEnv(busy_qos, fleet_size=17, qos_weight=0.0)
    assert env.domain.fleet_size == 17 and env.domain.scenario.qos_weight == 0.0
    domain = TaxiDomain(load_scenario(busy_qos))
    assert FleetEnv(domain).domain is domain
    with pytest.raises(InputError, match="not to a built domain"):
        FleetEnv(domain, max_var=2.0)


def test_core_package_does_not_import_the_environments():
    code = ("import sys, cdec_sumo.cli, cdec_sumo.sampler, cdec_sumo.registry, cdec_sumo.domains.taxi;"
            "sys.exit(any(m in sys.modules for m in ('gymnasium', 'pettingzoo', 'cdec_sumo.envs')))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_readme_ppo_example_trains_and_plays_an_episode(monkeypatch):
    """The README's example itself (the python block of its "Gymnasium and PettingZoo" section)."""
    import re

    monkeypatch.chdir(ROOT)
    section = (ROOT / "README.md").read_text().split("## Gymnasium and PettingZoo", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert len(code.strip().splitlines()) <= 14
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    model, env, action, total, info = (ns[k] for k in ("model", "env", "action", "total", "info"))
    assert model.num_timesteps == 128
    assert action in env.action_space and np.isfinite(total)
    assert env.t == env.domain.horizon and env.n_s.sum() == env.domain.fleet_size
    assert 0 <= info["served"] <= info["requests"]


class _StayAgent:
    """A FleetEnv agent that always answers the stay logits (slot 0 high, the others low)."""

    def __init__(self, domain):
        self.logits = np.full((domain.n_states, domain.n_actions), -LOGIT_BOUND, np.float32)
        self.logits[:, 0] = LOGIT_BOUND

    def predict(self, obs, deterministic=True):
        return np.broadcast_to(self.logits, (len(obs),) + self.logits.shape), None


def test_a_fleet_agent_runs_as_a_policy_of_the_sampler():
    from cdec_sumo.envs import FleetAgentPolicy, load_domain

    domain = load_domain(GRID3)
    ro = sample_episodes(domain, FleetAgentPolicy(_StayAgent(domain)), 3, np.random.default_rng(5))
    ref = sample_episodes(domain, Stay(), 3, np.random.default_rng(5))
    np.testing.assert_array_equal(ro.counts.n_sa, ref.counts.n_sa)
    np.testing.assert_array_equal(ro.counts.n_s, ref.counts.n_s)


def _stay_logits(domain) -> np.ndarray:
    logits = np.full((domain.n_states, domain.n_actions), -LOGIT_BOUND, np.float32)
    logits[:, 0] = LOGIT_BOUND
    return logits


def test_sumo_env_passes_check_env_and_replays_validate(tmp_path):
    """The SUMO env (real libsumo on grid3): the checker, and stay's episode of seed 3 serves
    what ``validate --policy stay --seed 3`` serves, with rewards that add up to its objective."""
    from cdec_sumo.envs import SumoFleetEnv
    from cdec_sumo.sumo.validate import prepare, run_in_sumo

    env = SumoFleetEnv(GRID3, out_dir=tmp_path / "env")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    assert not [w for w in caught if "cdec" in str(w.filename) or "env_checker" in str(w.filename)], \
        [str(w.message) for w in caught]
    stay = _stay_logits(env.domain)
    episodes = []
    for _ in range(2):
        obs, info = env.reset(seed=3)
        assert info["sumo_seed"] == 3 and obs in env.observation_space
        rewards, done = [], False
        while not done:
            obs, reward, done, truncated, info = env.step(stay)
            assert not truncated and info["status"] == "ok"
            rewards.append(reward)
        episodes.append(rewards)
    env.close()
    assert episodes[0] == episodes[1]  # the same seed and actions: the same run
    scen = load_scenario(GRID3)
    out = run_in_sumo(prepare(scen, 3), "stay", tmp_path / "validate", policy=Stay(), write=False)
    assert sum(episodes[0]) == pytest.approx(float(out.result.kpis["objective"].sum()), rel=1e-9)


def test_zone_env_in_sumo_passes_the_parallel_api_test():
    env = ZoneParallelEnv(GRID3, sumo=True)
    parallel_api_test(env, num_cycles=8)
    obs, infos = env.reset(seed=2)
    steps = 0
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step({a: np.zeros(env.domain.n_actions) for a in env.agents})
        steps += 1
        assert len(set(rewards.values())) == 1  # the team reward
        assert not any(truncs.values())
    assert steps == env.domain.horizon
    env.close()
    with pytest.raises(InputError, match="team reward"):
        ZoneParallelEnv(GRID3, sumo=True, rewards="local")


def test_sumo_env_renders_each_episode_to_rerun(tmp_path):
    """The SUMO env's recording read back: every period of two episodes, the free taxis per zone
    as the env saw them at each period start, and the taxis car by car."""
    from cdec_sumo.envs import SumoFleetEnv
    from cdec_sumo.viz.readback import entity_paths, read_component

    rrd = tmp_path / "sumo-env.rrd"
    env = SumoFleetEnv(GRID3, out_dir=tmp_path / "env", render_mode="rerun", rrd_path=rrd)
    H, Z = env.domain.horizon, env.domain.n_zones
    stay, free = _stay_logits(env.domain), []
    for seed in (3, 4):
        env.reset(seed=seed)
        done = False
        while not done:
            free.append(env.n_s[:Z].copy())
            _, _, done, truncated, _ = env.step(stay)
            assert not truncated
    env.close()
    env.close()
    df = read_component(rrd, "sumo/zones/free", "Scalars:scalars")
    assert df["period"].tolist() == list(range(2 * H))
    np.testing.assert_array_equal(np.stack(df["value"].to_numpy()), np.array(free))
    assert "/sumo/vehicles" in entity_paths(rrd)
    with pytest.raises(InputError, match="rrd_path"):
        SumoFleetEnv(GRID3, render_mode="rerun")
