"""The domain registry: a scenario's ``domain = "..."`` key names the domain it builds.

:func:`make_domain` is the one place a domain is made from a scenario (the CLI, the learners'
commands, the sweep, the environments and the benchmarks go through it; the SUMO bridge, which
is taxi-only by nature, builds the taxi domain itself). A new domain registers its class here.
Imports nothing heavy: each domain's module is imported when asked for.
"""

from __future__ import annotations

import importlib
from typing import Any

# name -> "module:Class" (imported on first use)
DOMAINS: dict[str, str] = {
    "taxi": "cdec_sumo.domains.taxi:TaxiDomain",
    "grid_navigation": "cdec_sumo.domains.grid:GridNavigation",
    "grid_patrol": "cdec_sumo.domains.grid:GridPatrol",
    "police": "cdec_sumo.domains.police:PolicePatrol",
}


def domain_class(name: str) -> type:
    """The class registered under ``name`` (ValueError naming the registered ones otherwise)."""
    if name not in DOMAINS:
        raise ValueError(f"unknown domain {name!r} (have: {', '.join(DOMAINS)})")
    module, cls = DOMAINS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def make_domain(scenario, **kwargs: Any):
    """The domain of ``scenario`` (its ``domain`` field: a taxi :class:`~cdec_sumo.scenario.Scenario`
    or a :class:`~cdec_sumo.scenario.DomainScenario`), built by the class's ``from_scenario``;
    ``kwargs`` go with it (the taxi domain's ``native=True``)."""
    return domain_class(scenario.domain).from_scenario(scenario, **kwargs)


__all__ = ["DOMAINS", "domain_class", "make_domain"]
