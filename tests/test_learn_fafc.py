"""fAfC and its variants (thesis chapter 5, Algorithm 3) learn on the tiny city."""

import numpy as np
import pytest
import torch

from cdec_sumo.domains.taxi import TaxiDomain
from cdec_sumo.learn.algorithms import make_learner
from cdec_sumo.learn.fafc import FactoredActor, FactoredActorCritic, GradientAscent, Replicator, UnfactoredActor
from cdec_sumo.learn.hparams import HyperParams
from cdec_sumo.learn.loop import Batch, run
from cdec_sumo.policies import Stay, Uniform
from cdec_sumo.sampler import sample_episodes
from cdec_sumo.scenario import load_scenario

from conftest import ROOT

torch.set_num_threads(1)


def _mean_objective(domain, policy, episodes=96, seed=7):
    return sample_episodes(domain, policy, episodes, np.random.default_rng(seed)).reward.sum(1).mean()


def test_fafc_on_tiny_beats_stay_and_uniform_by_a_clear_margin():
    domain = TaxiDomain(load_scenario(ROOT / "scenarios" / "tiny"))
    learner = make_learner("fafc", domain, HyperParams(), seed=0)
    for _ in run(learner, iters=100):
        pass
    learned = _mean_objective(domain, learner.as_policy())
    baseline = max(_mean_objective(domain, Stay()), _mean_objective(domain, Uniform()))
    assert learned > 1.15 * baseline, (learned, baseline)


ACTORS = {a.label: a for a in (FactoredActor(), UnfactoredActor(), GradientAscent(), Replicator())}


@pytest.mark.parametrize("actor", list(ACTORS))
def test_every_actor_gradient_is_zero_for_a_constant_critic(actor):
    # With f_w the same for every action, no action is better: fA, gA and rA give no gradient
    # (their baselines cancel it); the unfactored A is the exception and still pushes.
    domain = TaxiDomain(load_scenario(ROOT / "scenarios" / "tiny"))
    learner = type("L", (FactoredActorCritic,), {"name": "x", "actor": ACTORS[actor]})(domain, HyperParams(batch=2))
    batch = Batch(domain, sample_episodes(domain, learner.as_policy(), 2, np.random.default_rng(0)))
    with torch.no_grad():
        last = learner.critic.net[-1]
        last.weight.zero_()
        last.bias.fill_(0.7)
    learner.policy.zero_grad()
    learner.actor_loss(batch).backward()
    size = sum(float(p.grad.abs().sum()) for p in learner.policy.parameters())
    if actor == "A":
        assert size > 1e-3
    else:
        assert size < 1e-5
