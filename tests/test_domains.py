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
}


def test_every_registered_domain_has_variants_here():
    assert set(VARIANTS) == set(DOMAINS)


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
    assert str(path) in line and "domain: must be one of 'taxi' (got 'robots')" in line
