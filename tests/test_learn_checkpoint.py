"""Checkpoints: atomic round trip, resuming, and refusing broken files and foreign scenarios."""

import numpy as np
import pytest
import torch

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.errors import InputError
from cdec_sumo.learn.algorithms import make_learner
from cdec_sumo.learn.checkpoint import load_learner, load_policy, read_checkpoint, save_checkpoint
from cdec_sumo.learn.hparams import HyperParams
from cdec_sumo.learn.loop import run
from cdec_sumo.registry import make_policy
from cdec_sumo.scenario import load_scenario

from conftest import scenario_toml

torch.set_num_threads(1)


def _trained(write_scenario, algo="fafc", iters=2, **kw):
    scen = load_scenario(write_scenario(scenario_toml(**kw)))
    domain = TaxiDomain(scen)
    learner = make_learner(algo, domain, HyperParams(batch=4), seed=1)
    metrics = list(run(learner, iters=iters))
    return scen, domain, learner, metrics


def _probs(policy, domain):
    rng = np.random.default_rng(0)
    n_s = rng.multinomial(domain.fleet_size, domain.initial_distribution(), size=3)
    d_t = domain.sample_global(rng, 3)[:, 2]
    return policy.probs(domain, domain.observation(n_s, d_t, 2), n_s, d_t, 2)


@pytest.mark.parametrize("algo", ["fafc", "mcac", "fafc-0"])
def test_checkpoint_round_trip_gives_the_same_policy(write_scenario, tmp_path, algo):
    scen, domain, learner, metrics = _trained(write_scenario, algo)
    path = save_checkpoint(tmp_path / "run" / "checkpoint.pt", learner, scen, metrics=metrics, wall_s=1.5)
    assert not [p for p in path.parent.iterdir() if p.name != "checkpoint.pt"]  # no temporary left
    meta, _ = read_checkpoint(path)
    assert meta["algo"] == algo and meta["iteration"] == 2 and meta["wall_s"] == 1.5
    assert meta["scenario"] == scen.fingerprint()
    assert [m["objective"] for m in meta["metrics"]] == [m["objective"] for m in metrics]
    want = _probs(learner.as_policy(), domain)
    np.testing.assert_allclose(_probs(load_policy(path, scen, domain), domain), want)
    np.testing.assert_allclose(_probs(make_policy(str(path), scen, domain), domain), want)


def test_resumed_training_continues_exactly(write_scenario, tmp_path):
    scen, domain, straight, _ = _trained(write_scenario, iters=3)
    _, _, first, _ = _trained(write_scenario, iters=2)
    path = save_checkpoint(tmp_path / "c.pt", first, scen)
    resumed, _ = load_learner(path, scen, domain)
    assert resumed.iteration == 2
    list(run(resumed, iters=3))
    for a, b in zip(straight.policy.parameters(), resumed.policy.parameters()):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("change, field", [
    (dict(nx=4), "scenario.zone_ids"),
    (dict(horizon=8), "scenario.horizon"),
    (dict(max_busy=1), "scenario.max_busy_periods"),
])
def test_checkpoint_on_an_incompatible_scenario_is_an_input_error(write_scenario, tmp_path, change, field):
    scen, domain, learner, _ = _trained(write_scenario)
    path = save_checkpoint(tmp_path / "c.pt", learner, scen)
    other = load_scenario(write_scenario(scenario_toml(**change), name="other.toml"))
    with pytest.raises(InputError) as err:
        load_policy(path, other, TaxiDomain(other))
    assert err.value.field == field
    assert err.value.source == str(path)
    assert "\n" not in str(err.value)


def test_same_zones_with_other_demand_and_fleet_is_compatible(write_scenario, tmp_path):
    scen, domain, learner, _ = _trained(write_scenario)
    path = save_checkpoint(tmp_path / "c.pt", learner, scen)
    other = load_scenario(write_scenario(scenario_toml(fleet=80, trips=50, max_var=3.0), name="o.toml"))
    load_policy(path, other, TaxiDomain(other))


@pytest.mark.parametrize("content", [b"", b"not a checkpoint at all", None])
def test_unreadable_checkpoint_is_an_input_error(write_scenario, tmp_path, content):
    scen, domain, learner, _ = _trained(write_scenario, iters=1)
    path = tmp_path / "bad.pt"
    if content is None:  # a truncated real checkpoint
        good = save_checkpoint(tmp_path / "good.pt", learner, scen).read_bytes()
        path.write_bytes(good[: len(good) // 2])
    else:
        path.write_bytes(content)
    with pytest.raises(InputError, match="not a readable checkpoint") as err:
        load_policy(path, scen, domain)
    assert err.value.source == str(path)


def test_checkpoint_with_pickled_code_is_refused(write_scenario, tmp_path):
    scen, domain, _, _ = _trained(write_scenario, iters=1)
    path = tmp_path / "evil.pt"
    torch.save({"meta": "{}", "state": {"x": np.random.default_rng()}}, path)  # not weights-only
    with pytest.raises(InputError, match="not a readable checkpoint"):
        load_policy(path, scen, domain)
