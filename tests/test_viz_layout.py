"""Map geometry, colours and blueprint of a recording (cdec_sumo.viz.layout)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb

from cdec_sumo.scenario import load_scenario
from cdec_sumo.viz.layout import BALANCED, SHORTAGE, SURPLUS, blueprint, gap_colors, map_geometry, triangulate

ROOT = Path(__file__).resolve().parents[1]


def _area(p: np.ndarray) -> float:
    return 0.5 * abs(sum(p[i - 1, 0] * p[i, 1] - p[i, 0] * p[i - 1, 1] for i in range(len(p))))


def test_triangulate_covers_a_concave_polygon_exactly():
    ring = np.array([[0, 0], [4, 0], [4, 4], [2, 1.5], [0, 4]], float)  # one reflex corner
    for r in (ring, ring[::-1]):  # either orientation
        tris = triangulate(r)
        assert len(tris) == len(r) - 2
        assert sum(_area(r[list(t)]) for t in tris) == pytest.approx(_area(r))


def test_grid_scenario_zones_are_tiles_round_the_centroids():
    scen = load_scenario("builtin:tiny")
    geo = map_geometry(scen)
    assert geo.zone_size_km == pytest.approx(2.0) and geo.roads_km == []
    for c, b in zip(geo.centroid_km, geo.borders_km):
        np.testing.assert_allclose(b.min(0), c - 1.0)
        np.testing.assert_allclose(b.max(0), c + 1.0)
    fill = sum(_area(geo.fill_vertices[t, :2]) for t in geo.fill_triangles)
    assert fill == pytest.approx(scen.n_zones * 4.0)


def test_network_scenario_draws_zone_borders_and_roads_from_its_files():
    pytest.importorskip("sumolib")
    scen = load_scenario(ROOT / "scenarios" / "grid3")
    geo = map_geometry(scen)
    assert len(geo.borders_km) == scen.n_zones and len(geo.roads_km) > 20
    lo, hi = geo.extent_km()
    for road in geo.roads_km:  # roads lie in the zones' box (both in km, same net coordinates)
        assert (road >= lo - geo.zone_size_km).all() and (road <= hi + geo.zone_size_km).all()
    assert set(geo.fill_zone) == set(range(scen.n_zones))


def test_gap_colours_run_from_shortage_through_balanced_to_surplus():
    rgb = gap_colors(np.array([-10.0, 0.0, 10.0, 2.5]), scale=5.0)
    np.testing.assert_array_equal(rgb[0], np.round(SHORTAGE))
    np.testing.assert_array_equal(rgb[1], np.round(BALANCED))
    np.testing.assert_array_equal(rgb[2], np.round(SURPLUS))
    np.testing.assert_array_equal(rgb[3], np.round((BALANCED + SURPLUS) / 2))


def test_blueprint_has_a_map_per_side():
    geo = map_geometry(load_scenario("builtin:tiny"))
    bp = blueprint(geo, ["model", "sumo"])
    assert isinstance(bp, rrb.Blueprint)
    maps = bp.root_container.contents[0].contents  # top row: the maps
    assert [v.name for v in maps] == ["map (model)", "map (sumo)"]
