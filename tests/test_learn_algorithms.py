"""Every algorithm runs through the shared loop (thesis ch. 5-6 and the average-flow baselines)."""

import math

import numpy as np
import pytest
import torch

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.errors import InputError
from cdec_sumo.learn.algorithms import ALGORITHMS, canonical_name, make_learner
from cdec_sumo.learn.hparams import HyperParams
from cdec_sumo.learn.loop import run
from cdec_sumo.scenario import load_scenario

from conftest import scenario_toml

torch.set_num_threads(1)

THESIS_NAMES = {"fafc", "fafc-0", "fafc-g", "ac", "afc", "fac", "ga", "ra", "mcac", "ccac", "vanilla-ac",
                "fa-avg-flow", "smfu"}


def test_all_thesis_algorithms_are_registered():
    assert set(ALGORITHMS) == THESIS_NAMES


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_algorithm_runs_one_iteration_and_moves_the_policy(name, write_scenario):
    domain = TaxiDomain(load_scenario(write_scenario(scenario_toml(qos_weight=1.0))))
    learner = make_learner(name, domain, HyperParams(batch=4, critic_steps=2), seed=3)
    before = [p.detach().clone() for p in learner.policy.parameters()]
    (metrics,) = list(run(learner, iters=1))
    assert metrics["iteration"] == learner.iteration == 1
    for key in ("objective", "actor_loss", "entropy", "wall_s"):
        assert math.isfinite(metrics[key]), key
    assert math.isfinite(metrics["critic_loss"]) == (learner.critic is not None)
    assert metrics["objective_global"] < 0  # the QoS penalty is part of the objective
    moved = sum(float((p.detach() - b).abs().sum()) for p, b in zip(learner.policy.parameters(), before))
    assert moved > 0
    d_t = domain.sample_global(np.random.default_rng(0), 1)[:, 0]
    obs = domain.observation(np.full((1, domain.n_states), 5), d_t, 0)
    pi = learner.as_policy().probs(domain, obs, None, d_t, 0)
    np.testing.assert_allclose(pi.sum(-1), 1.0)
    assert np.all(pi[:, ~domain.valid] == 0)


def test_open_loop_algorithms_ignore_the_counts(write_scenario):
    domain = TaxiDomain(load_scenario(write_scenario(scenario_toml())))
    for name in ("fafc-0", "fa-avg-flow", "smfu"):
        policy = make_learner(name, domain, HyperParams(batch=2)).as_policy()
        d_t = domain.sample_global(np.random.default_rng(0), 1)[:, 0]
        few, many = (domain.observation(np.full((1, domain.n_states), n), d_t, 1) for n in (1, 40))
        np.testing.assert_array_equal(policy.probs(domain, few, None, d_t, 1),
                                      policy.probs(domain, many, None, d_t, 1))


def test_names_are_matched_loosely_and_unknown_names_are_input_errors():
    assert canonical_name("fA+avg-flow") == "fa-avg-flow"
    assert canonical_name("fAfC-0") == "fafc-0"
    assert canonical_name("Vanilla_AC") == "vanilla-ac"
    with pytest.raises(InputError, match="unknown algorithm 'ppo'"):
        canonical_name("ppo")


def test_cpu_clock_budget_stops_training_and_counts_cpu_time(write_scenario):
    domain = TaxiDomain(load_scenario(write_scenario(scenario_toml())))
    learner = make_learner("fafc", domain, HyperParams(batch=4, critic_steps=2), seed=0)
    metrics = list(run(learner, minutes=0.02, clock="cpu"))  # 1.2 CPU seconds
    cpu = [m["cpu_s"] for m in metrics]
    assert len(metrics) >= 1 and cpu == sorted(cpu)
    assert cpu[-1] >= 1.2 and (len(cpu) == 1 or cpu[-2] < 1.2)  # stopped at the first step past the budget
    with pytest.raises(ValueError, match="clock"):
        next(run(learner, iters=1, clock="sun"))
