"""Hyper-parameters: defaults of appendix B.1, the scenario's [learning] table, CLI overrides."""

import pytest

from cdec_sumo.errors import InputError
from cdec_sumo.learn.hparams import HyperParams, from_scenario, parse_assignments
from cdec_sumo.scenario import load_scenario

from conftest import scenario_toml


def test_defaults_follow_appendix_b2_network_sizes():
    hp = HyperParams()
    assert hp.hidden == (18, 18) == hp.critic_hidden and hp.critic_kind == "per_state"


def test_a_new_policy_starts_near_stay_unless_told_otherwise(write_scenario):
    import dataclasses

    import numpy as np

    from cdec_sumo.domains.taxi import TaxiDomain
    from cdec_sumo.learn.algorithms import make_learner
    from cdec_sumo.sampler import sample_episodes

    domain = TaxiDomain(load_scenario(write_scenario(scenario_toml())))
    def moving(algo, **hp):
        learner = make_learner(algo, domain, dataclasses.replace(HyperParams(), **hp), seed=0)
        n_sa = sample_episodes(domain, learner.as_policy(), 8, np.random.default_rng(0)).counts.n_sa
        return 1.0 - n_sa[..., 0].sum() / n_sa.sum()

    # uniform start: most taxis drive off (all but 1 of A slots); noop start: most stay
    assert moving("fafc", init_noop_logit=0.0) > 0.5 > moving("fafc")
    assert moving("ra") > 0.5  # replicator dynamics start uniform (see learn.fafc.RA)


def test_cli_overrides_the_learning_table_which_overrides_defaults(write_scenario):
    scen = load_scenario(write_scenario(scenario_toml(extra='[learning]\nbatch = 8\nhidden = [32, 32]\n')))
    hp = from_scenario(scen, parse_assignments(["batch=16", "critic_kind=shared"]))
    assert (hp.batch, hp.hidden, hp.critic_kind) == (16, (32, 32), "shared")
    assert from_scenario(scen).batch == 8
    assert HyperParams.from_dict(hp.to_dict()) == hp


@pytest.mark.parametrize("table, field, reason", [
    ("bogus = 1", "learning.bogus", "unknown hyper-parameter"),
    ("batch = 2.5", "learning.batch", "must be an integer"),
    ("critic_kind = 'big'", "learning.critic_kind", "must be one of per_state, shared"),
    ("hidden = [0]", "learning.hidden", "positive layer sizes"),
    ("lr_actor = true", "learning.lr_actor", "must be float"),
])
def test_bad_learning_values_name_the_scenario_field(write_scenario, table, field, reason):
    path = write_scenario(scenario_toml(extra=f"[learning]\n{table}\n"))
    with pytest.raises(InputError, match=reason) as err:
        from_scenario(load_scenario(path))
    assert (err.value.source, err.value.field) == (str(path), field)


def test_malformed_assignment_is_an_input_error():
    with pytest.raises(InputError, match="KEY=VALUE"):
        parse_assignments(["batch"])
