"""Shared fixtures: scenario files written on the fly for small, fast tests."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# A three-zone line a - b - c with a demand table (tests write demand.csv beside it).
EXPLICIT = textwrap.dedent("""
    fleet_size = 10
    horizon = 2
    [zones]
    ids = ["a", "b", "c"]
    xy_km = [[0, 0], [1, 0], [2, 0]]
    adjacency = { a = ["b"], b = ["c"] }
    [demand]
    file = "demand.csv"
""")


def scenario_toml(nx=3, ny=3, fleet=50, horizon=6, period_s=1800, max_busy=0, max_var=1.0,
                  trips=30.0, qos_weight=0.0, seed=0, extra="") -> str:
    return textwrap.dedent(f"""
        name = "t"
        seed = {seed}
        fleet_size = {fleet}
        horizon = {horizon}
        period_s = {period_s}
        start_hour = 6.0
        [zones.grid]
        nx = {nx}
        ny = {ny}
        spacing_km = 2.0
        [demand]
        trips_per_period = {trips}
        business_zones = ["z0"]
        max_var = {max_var}
        [qos]
        weight = {qos_weight}
        zones = 2
        [busy]
        max_periods = {max_busy}
        speed_kmh = 25.0
    """) + textwrap.dedent(extra)


@pytest.fixture
def write_scenario(tmp_path):
    def write(text: str, name: str = "scenario.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path
    return write


@pytest.fixture(scope="session")
def local_ray():
    """One local Ray of 2 CPUs for every test that runs jobs on Ray (its start takes seconds);
    :func:`cdec_sumo.parallel.map_jobs` uses it and leaves it up."""
    import ray

    from cdec_sumo.parallel import start_ray

    start_ray(2)
    yield
    ray.shutdown()
