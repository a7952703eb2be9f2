"""The domain interface: the registry, ``check_domain`` on every registered domain (and on
scenario variants that exercise every part of the taxi domain), and what it catches."""

import numpy as np
import pytest

from cdec_sumo.cli import main
from cdec_sumo.domain import check_domain
from cdec_sumo.domains import DOMAINS, domain_class, make_domain
from cdec_sumo.scenario import load_scenario
from conftest import ROOT, scenario_toml

VARIANTS = {
    "taxi": [scenario_toml(), scenario_toml(nx=2, ny=3, max_busy=2, qos_weight=1.0, period_s=300),
             ROOT / "scenarios/porto"],
    "police": [ROOT / "scenarios/police", 'domain = "police"\nseed = 3\n[police]\nnx = 3\nny = 2\ncars = 4\n'
                                          'periods = 24\nincidents_per_shift = 12.0\nmax_busy = 6\nengagement = [2, 4]\n'],
    "grid_navigation": [ROOT / "scenarios/grid_navigation",
                        'domain = "grid_navigation"\n[grid_navigation]\nsize = 3\nagents = 2\nhorizon = 6\n'],
    "grid_patrol": [ROOT / "scenarios/grid_patrol", 'domain = "grid_patrol"\n[grid_patrol]\nsize = 3\nagents = 1\n'],
}


def test_every_registered_domain_is_checked_here():
    assert set(VARIANTS) == set(DOMAINS)
    assert {domain_class(n).__name__ for n in ("grid_navigation", "grid_patrol")} == {"GridNavigation", "GridPatrol"}


def test_scenario_files_build_the_domains_their_parameters_say():
    """A shipped scenario file gives the domain its Python defaults give (police: the thesis's
    district of §6.4.2), and a table's values reach the constructor."""
    from cdec_sumo.domains.police import PoliceConfig, PolicePatrol

    police = make_domain(load_scenario(ROOT / "scenarios/police"))
    assert police.fingerprint() == PolicePatrol(PoliceConfig()).fingerprint()
    rng = [np.random.default_rng(5) for _ in range(2)]
    np.testing.assert_array_equal(police.sample_global(rng[0], 3), PolicePatrol(PoliceConfig()).sample_global(rng[1], 3))
    mip = load_scenario(ROOT / "scenarios/police")
    mip.params["start"] = "mip"  # the static MIP baseline's start, as [police] start = "mip" gives
    from cdec_sumo.domains.police import static_allocation

    np.testing.assert_array_equal(make_domain(mip).allocation, static_allocation(PolicePatrol(PoliceConfig())))
    nav = make_domain(load_scenario(ROOT / "scenarios/grid_navigation", fleet_size=7))
    assert (nav.fleet_size, nav.size, nav.capacity, nav.horizon) == (7, 5, 2, 100)
    assert make_domain(load_scenario(ROOT / "scenarios/grid_patrol")).fleet_size == 4


@pytest.mark.parametrize("text,field,why", [
    ('domain = "police"\n[police]\ncarz = 3\n', "'carz' in [police]", "did you mean 'cars'"),
    ('domain = "police"\n[police]\nengagement = [6]\n', "police.engagement", "must be a list like [6, 18]"),
    ('domain = "police"\n[police]\ncars = 2.5\n', "police.cars", "integer"),
    ('domain = "grid_patrol"\n[grid_patrol]\nsize = 1\n', "grid_patrol", "need size >= 2"),
    ('domain = "police"\n[police]\nstart = "random"\n', "police", "start must be one of 'spread', 'mip'"),
    ('domain = "police"\n[police]\nurgent_share = 1.5\n', "police", "urgent_share must be in [0, 1]"),
    ('domain = "police"\n[police]\nperiods = 48\n', "police", "at most one incident per period"),
    ('domain = "police"\n[police]\nengagement = [18, 6]\n', "police", "1 <= lo <= hi"),
    ('domain = "police"\nlearning = 3\n', "learning", "must be a table"),
    ('domain = "grid_navigation"\n[grid_navigation]\np_move = 1.5\n', "grid_navigation", "p_move in [0, 1]"),
    ('domain = "grid_patrol"\nfleet_size = 4\n', "fleet_size", "not used by the grid_patrol domain"),
    ('domain = "grid_navigation"\n[grid_navigation]\nsize = 1000000\n', "grid_navigation.size", "10000"),
])
def test_a_bad_domain_scenario_is_one_line_naming_the_field(text, field, why, write_scenario, capsys, tmp_path):
    path = write_scenario(text)
    assert main(["simulate", str(path), "--episodes", "1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and field in err[0] and why in err[0], err


def test_the_cli_trains_evaluates_and_simulates_another_domain(tmp_path, capsys):
    """train -> checkpoint -> evaluate and simulate, on the grid patrol scenario file; what only
    a taxi city has (greedy, the planners, --max-var, --rerun) is refused in one line."""
    import pandas as pd

    spec = str(ROOT / "scenarios/grid_patrol")
    out = tmp_path / "train"
    assert main(["train", spec, "--algo", "mcac", "--iters", "2", "--out", str(out), "--no-progress"]) == 0
    assert main(["evaluate", spec, "--policy", str(out / "checkpoint.pt"), "--episodes", "4", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "4 robots" in text and "reward_global" in text
    assert main(["simulate", spec, "--episodes", "3", "--out", str(tmp_path / "sim")]) == 0
    kpis = pd.read_parquet(tmp_path / "sim" / "kpis.parquet")
    assert list(kpis.columns) == ["episode", "period", "reward_local", "reward_global", "objective"]
    assert len(kpis) == 3 * 50 and kpis["objective"].sum() >= 0
    capsys.readouterr()
    for argv, field in ((["evaluate", spec, "--policy", "oaa"], "--policy"),
                        (["evaluate", spec, "--policy", "greedy"], "--policy"),
                        (["evaluate", spec, "--policy", "stay", "--max-var", "2"], "max_var"),
                        (["simulate", spec, "--policy", "stay", "--rerun", str(tmp_path / "r.rrd")], "--rerun"),
                        (["check", spec], "domain: cdec-sumo check runs a taxi city in SUMO"),
                        (["validate", spec], "domain: cdec-sumo validate runs a taxi city"),
                        (["calibrate", spec, "--out", str(tmp_path / "cal")], "domain: cdec-sumo calibrate")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and field in err[0], (argv, err)
    assert main(["train", spec, "--algo", "smfu", "--iters", "1", "--out", str(tmp_path / "smfu")]) == 2
    assert "cannot model a global component" in capsys.readouterr().err
    assert main(["sweep", spec, "--policies", "stay", "uniform", "--seeds", "0", "--episodes", "4",
                 "--set", "fleet_size=2,4", "--out", str(tmp_path / "sweep")]) == 0
    table = pd.read_parquet(tmp_path / "sweep" / "sweep.parquet")
    assert sorted(table["fleet_size"]) == [2, 2, 4, 4] and np.isfinite(table["objective"]).all()


@pytest.mark.parametrize("name,k", [(n, k) for n, v in VARIANTS.items() for k in range(len(v))])
def test_check_domain_passes(name, k, write_scenario):
    spec = VARIANTS[name][k]
    scen = load_scenario(spec if not isinstance(spec, str) else write_scenario(spec))
    domain = make_domain(scen)
    assert isinstance(domain, domain_class(name)) and scen.domain == name
    check_domain(domain)


def test_check_domain_catches_a_broken_domain(write_scenario):
    domain = make_domain(load_scenario(write_scenario(scenario_toml())))
    broken = domain.transition_groups

    def leaky(n_sa, d_t, t):  # a taxi that vanishes: rows no longer sum to one
        L, key = broken(n_sa, d_t, t)
        return L * 0.9, key

    domain.transition_groups = leaky
    with pytest.raises(AssertionError, match="not distributions"):
        check_domain(domain)


def test_default_transition_groups_follow_transition(write_scenario):
    """A domain without shared groups gets one group per (state, slot) with the same rows."""
    from cdec_sumo.domain import Domain

    domain = make_domain(load_scenario(write_scenario(scenario_toml(max_busy=1))))
    rng = np.random.default_rng(0)
    n_sa = rng.integers(0, 5, (2, domain.n_states, domain.n_actions)) * domain.valid
    d_t = domain.sample_global(rng, 2)[:, 0]
    L, key = Domain.transition_groups(domain, n_sa, d_t, 0)
    np.testing.assert_allclose(L[:, key], domain.transition(n_sa, d_t, 0))


def test_an_unknown_domain_is_refused_in_one_line(write_scenario, capsys, tmp_path):
    path = write_scenario('domain = "robots"\n' + scenario_toml())
    assert main(["simulate", str(path), "--episodes", "1", "--out", str(tmp_path / "o")]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert str(path) in line and "domain: must be one of 'taxi', " in line and "(got 'robots')" in line
    path = write_scenario('domain = "grid_patrol"\n' + scenario_toml())  # a taxi city's tables
    assert main(["simulate", str(path), "--episodes", "1", "--out", str(tmp_path / "o")]) == 2
    assert "a taxi city's table, not used by the grid_patrol domain" in capsys.readouterr().err


# ---------------------------------------------------------------- the grid domains (§5.6.2, §6.4.3)
from cdec_sumo.domains.grid import GridNavigation, GridPatrol  # noqa: E402
from cdec_sumo.learn.algorithms import ALGORITHMS, make_learner  # noqa: E402
from cdec_sumo.learn.hparams import HyperParams  # noqa: E402
from cdec_sumo.learn.loop import run  # noqa: E402
from cdec_sumo.policies import Stay, Uniform  # noqa: E402
from cdec_sumo.sampler import sample_episodes  # noqa: E402

def from_file(text: str):
    """The domain of a scenario file with ``text``, built as the CLI builds it (make_domain)."""
    import tempfile
    from pathlib import Path

    path = Path(tempfile.mkdtemp(prefix="cdec-domain-")) / "scenario.toml"
    path.write_text(text)
    return make_domain(load_scenario(path))


GRIDS = {"navigation": lambda: from_file('domain = "grid_navigation"\n[grid_navigation]\nsize = 4\nagents = 10\n'
                                         'horizon = 10\n'),
         "patrol": lambda: from_file('domain = "grid_patrol"\n[grid_patrol]\nsize = 4\nagents = 3\nhorizon = 10\n')}


@pytest.mark.parametrize("name", list(GRIDS))
def test_check_domain_passes_on_the_grid_domains(name):
    check_domain(GRIDS[name]())


def test_navigation_congestion_and_goal_follow_a8_a9():
    dom = GridNavigation(size=3, agents=6, horizon=4)
    n_sa = np.zeros((1, dom.n_states, dom.n_actions), int)
    n_sa[0, 0, 2] = 4  # four agents move right out of (0, 0): over capacity 2
    n_sa[0, 3, 2] = 2  # two move right out of (0, 1): at capacity
    P, r = dom.transition(n_sa, None, 0), dom.local_reward(n_sa, None, 0)
    assert P[0, 0, 2, 1] == pytest.approx(0.8 * 2 / 4) and P[0, 0, 2, 0] == pytest.approx(1 - 0.4)
    assert P[0, 3, 2, 4] == pytest.approx(0.8) and r[0, 0, 2] == -1 and r[0, 3, 2] == 0
    assert r[0, dom.goal].max() == 1 and P[0, dom.goal, 0, dom.entries].sum() == pytest.approx(1)


def test_patrol_target_stays_until_reached_and_pays_the_team_once():
    dom = GridPatrol(size=3, agents=2, horizon=3)
    d = np.array([[[4], [7], [2]]], np.int32)  # the target starts at the centre, where both robots are
    n_sa = np.zeros((1, dom.n_states, dom.n_actions), int)
    n_sa[0, 4, 0] = 2  # both stay on it: reached, one reward for the team
    assert dom.global_reward(n_sa, d[:, 0], 0)[0] == 1
    dom.advance_global(None, d, n_sa, 0)
    assert d[0, 1, 0] == 7  # reached: the next candidate becomes the target
    dom.advance_global(None, d, n_sa, 1)  # nobody heads for cell 7
    assert d[0, 2, 0] == 7 and dom.global_reward(n_sa, d[:, 1], 1)[0] == 0


def test_patrol_rollouts_are_the_same_in_the_collective_sampler_and_the_oracle():
    """Endogenous d (P_g): the agent-based oracle moves the target as the sampler does; with
    deterministic moves and the stay policy both give the same counts and rewards."""
    from cdec_sumo.agent_based import simulate_agents

    dom = GridPatrol(size=3, agents=2, horizon=6)
    a = sample_episodes(dom, Stay(), 8, np.random.default_rng(1))
    b = simulate_agents(dom, Stay(), 8, np.random.default_rng(1))
    np.testing.assert_array_equal(a.demand, b.demand)
    np.testing.assert_array_equal(a.reward_global, b.reward_global)


@pytest.mark.parametrize("name", list(GRIDS))
@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_every_learner_trains_on_the_grid_domains(name, algo):
    if name == "patrol" and algo in ("fa-avg-flow", "smfu"):  # a target that moves when reached
        with pytest.raises(ValueError, match="cannot model a global component that depends on the agents"):
            make_learner(algo, GRIDS[name](), HyperParams(batch=4), seed=0)
        return
    learner = make_learner(algo, GRIDS[name](), HyperParams(batch=4), seed=0)
    metrics = list(run(learner, iters=2))
    assert len(metrics) == 2 and all(np.isfinite(m["objective"]) for m in metrics)


def test_mcac_learns_to_patrol():
    """A claim that can fail: MCAC's policy on a 3x3 patrol with 2 robots beats the uniform walk
    (it starts near "stay", which reaches ~0.1 targets an episode against the walk's ~1.7)."""
    dom = GridPatrol(size=3, agents=2, horizon=12)
    learner = make_learner("mcac", dom, HyperParams(batch=32, lr_actor=3e-3), seed=0)
    for _ in run(learner, iters=150):
        pass
    learned = sample_episodes(dom, learner.as_policy(), 256, np.random.default_rng(5)).reward.sum(1)
    uniform = sample_episodes(dom, Uniform(), 256, np.random.default_rng(5)).reward.sum(1)
    assert learned.mean() > uniform.mean() + 3 * np.sqrt(learned.var() / 256 + uniform.var() / 256)


# ---------------------------------------------------------------- police patrolling (§6.4.2, A.4)
from cdec_sumo.domains.police import PoliceConfig, PolicePatrol, static_allocation  # noqa: E402

SMALL_POLICE = PoliceConfig(nx=3, ny=2, cars=4, periods=12, incidents_per_shift=6.0, engagement=(2, 4), max_busy=8)


def test_check_domain_passes_on_police():
    check_domain(PolicePatrol(SMALL_POLICE))
    check_domain(PolicePatrol(SMALL_POLICE).with_allocation(np.array([1, 0, 1, 0, 2, 0])))


def test_police_sends_the_earliest_car_and_counts_late_responses():
    dom = PolicePatrol(SMALL_POLICE)
    Z, S, A = dom.n_zones, dom.n_states, dom.n_actions
    n_sa = np.zeros((1, S, A), int)
    n_sa[0, 0, 0] = 1  # a free car stays in sector 0
    n_sa[0, 3 * Z + 5, 0] = 3  # three cars busy 3 more periods in sector 5
    # An urgent incident in sector 5: the busy cars there are free in 2 periods, then 1 to drive;
    # the car in sector 0 is travel[0, 5] away. The earliest is sent.
    d_t = np.array([[1, 5, 1, 3]])
    land, group, assigned, response = dom._dispatch(n_sa, d_t)
    want = min(dom.travel[0, 5], 2 + dom.travel[5, 5])
    assert response[0] == want
    late = dom.late(n_sa, d_t)[0]
    assert late == (want > SMALL_POLICE.urgent_periods)
    L, key = dom.transition_groups(n_sa, d_t, 0)
    g = group[0]
    assert dom.travel[0, 5] > 3 and g == 2 * Z + 5  # sector 0 is 7.5 km away: a car of sector 5 goes
    assert L[0, g, g] == pytest.approx(2 / 3) and L[0, g, assigned[0]] == pytest.approx(1 / 3)  # A.13, A.14
    assert assigned[0] == (2 + 2 * dom.travel[5, 5] + 3) * Z + 5  # busy: wait, drive there and back, engage
    no_incident = dom.late(n_sa, np.array([[0, 5, 1, 3]]))
    assert no_incident[0] == 0


def test_static_allocation_places_every_car_and_beats_an_even_spread():
    dom = PolicePatrol()
    x = static_allocation(dom)
    assert x.sum() == dom.fleet_size and (x >= 0).all()
    even = np.bincount(np.arange(dom.fleet_size) * dom.n_zones // dom.fleet_size, minlength=dom.n_zones)
    late = {}
    for name, alloc in (("mip", x), ("even", even)):
        ro = sample_episodes(dom.with_allocation(alloc), Stay(), 16, np.random.default_rng(3), transitions=False)
        late[name] = -ro.reward_global.sum() / ro.demand[..., 0].sum()
    assert late["mip"] < late["even"]


@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_every_learner_trains_on_police(algo):
    dom = from_file('domain = "police"\n[police]\nnx = 3\nny = 2\ncars = 4\nperiods = 12\nengagement = [2, 4]\n'
                    'max_busy = 8\nincidents_per_shift = 6.0\n')
    assert dom.fingerprint() == PolicePatrol(SMALL_POLICE).fingerprint()
    if algo in ("fa-avg-flow", "smfu"):  # an incident's sector has no mean (thesis §6.4.2)
        with pytest.raises(ValueError, match="unable to model this domain"):
            make_learner(algo, dom, HyperParams(batch=2), seed=0)
        return
    learner = make_learner(algo, dom, HyperParams(batch=2), seed=0)
    metrics = list(run(learner, iters=2))
    assert len(metrics) == 2 and all(np.isfinite(m["objective"]) for m in metrics)
