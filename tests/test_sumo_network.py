"""Tests for cdec_sumo.sumo.network: grid builder, TAZ/net readers, zone geometry, zones JSON.

Real netgenerate and sumolib, no mocks. Checks are computed independently of the module where
possible (drivable edges from sumolib permissions, shortest paths from sumolib's router).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cdec_sumo.errors import InputError
from cdec_sumo.sumo.network import (
    build_grid_city,
    load_net,
    read_taz,
    read_zones_json,
    write_zones_json,
    zone_geometry,
)

REPO = Path(__file__).resolve().parent.parent
BLOCK_M = 200.0
BLOCKS = 3


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid")
    net_path, taz_path, zones_path = build_grid_city(out, "g3", 3, 3, blocks_per_zone=BLOCKS,
                                                     block_length_m=BLOCK_M, speed_mps=13.89)
    net = load_net(net_path)
    return dict(net_path=net_path, taz_path=taz_path, zones_path=zones_path, net=net,
                zones=read_taz(taz_path, net), geo=read_zones_json(zones_path))


def drivable_ids(net) -> set[str]:
    return {e.getID() for e in net.getEdges(withInternal=False)
            if e.getFunction() == "" and e.allows("passenger") and e.allows("taxi")}


def test_grid_has_expected_junctions_and_files(grid):
    nodes = grid["net"].getNodes()
    assert len(nodes) == (3 * BLOCKS + 1) ** 2
    assert all(p.exists() and p.stat().st_size > 0 for p in (grid["net_path"], grid["taz_path"], grid["zones_path"]))


def test_grid_zones_cover_every_drivable_edge_exactly_once(grid):
    zones = grid["zones"]
    assert list(zones) == [f"z{i}" for i in range(9)]
    listed = [e for edges in zones.values() for e in edges]
    assert len(listed) == len(set(listed)), "an edge is in two zones"
    assert set(listed) == drivable_ids(grid["net"])
    assert all(len(edges) > 0 for edges in zones.values())


def test_grid_zone_is_the_tile_holding_the_edge_midpoint(grid):
    net, tile_m = grid["net"], BLOCKS * BLOCK_M
    for zi, (zid, edges) in enumerate(grid["zones"].items()):
        col, row = zi % 3, zi // 3
        for eid in edges:
            shape = np.asarray(net.getEdge(eid).getLanes()[0].getShape())
            mid = shape.mean(axis=0)  # straight grid lanes: the mean of the ends is the middle
            # outer streets' outer lanes sit up to a lane width outside the tiled square
            assert col * tile_m - 5 <= mid[0] <= (col + 1) * tile_m + 5, (zid, eid)
            assert row * tile_m - 5 <= mid[1] <= (row + 1) * tile_m + 5, (zid, eid)


def test_grid_adjacency_symmetric_and_contains_grid_neighbours(grid):
    adj = grid["geo"].adjacency
    assert len(adj) == 9
    for i, nbrs in enumerate(adj):
        assert nbrs == sorted(nbrs) and i not in nbrs
        for j in nbrs:
            assert i in adj[j], f"zone {i} -> {j} but not back"
        col, row = i % 3, i // 3
        for dc, dr in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            if 0 <= col + dc < 3 and 0 <= row + dr < 3:
                assert (row + dr) * 3 + col + dc in nbrs, f"zone {i} misses grid neighbour"
    # corner zone z0 cannot touch the far corner z8
    assert 8 not in adj[0]


def test_grid_matrices_positive_finite_and_match_sumolib_router(grid):
    geo, net = grid["geo"], grid["net"]
    for m in (geo.dist_m, geo.time_s):
        assert m.shape == (9, 9)
        assert np.isfinite(m).all() and (m > 0).all()
    # zone centroids lie near tile centres
    tile_m = BLOCKS * BLOCK_M
    for i, (x, y) in enumerate(geo.centroid_xy):
        assert abs(x - (i % 3 + 0.5) * tile_m) < 50 and abs(y - (i // 3 + 0.5) * tile_m) < 50
    # off-diagonal entries equal sumolib's router, midpoint to midpoint of the representative edges
    for i, j in ((0, 1), (0, 8), (8, 0), (4, 2), (6, 5)):
        a, b = net.getEdge(geo.rep_edge[i]), net.getEdge(geo.rep_edge[j])
        _, d = net.getShortestPath(a, b, vClass="taxi", fromPos=a.getLength() / 2, toPos=b.getLength() / 2)
        _, t = net.getFastestPath(a, b, vClass="taxi", fromPos=a.getLength() / 2, toPos=b.getLength() / 2)
        assert geo.dist_m[i, j] == pytest.approx(d, abs=0.01)
        assert geo.time_s[i, j] == pytest.approx(t, abs=0.01)
        # a road trip is never shorter than the straight line between the midpoints
        assert geo.dist_m[i, j] >= math.dist(geo.centroid_xy[i], geo.centroid_xy[j]) - 2 * BLOCK_M
    # an intra-zone trip is shorter than a trip to the far corner
    assert geo.dist_m[0, 0] < geo.dist_m[0, 8]
    # the representative edge is the zone edge nearest to the centroid
    mids = {e: np.asarray(net.getEdge(e).getLanes()[0].getShape()).mean(axis=0) for e in grid["zones"]["z4"]}
    best = min(math.dist(m, geo.centroid_xy[4]) for m in mids.values())
    assert math.dist(mids[geo.rep_edge[4]], geo.centroid_xy[4]) == pytest.approx(best, abs=0.01)


def test_grid_build_is_deterministic(grid, tmp_path):
    paths = build_grid_city(tmp_path, "g3", 3, 3, blocks_per_zone=BLOCKS, block_length_m=BLOCK_M, speed_mps=13.89)
    for new, old in zip(paths, (grid["net_path"], grid["taz_path"], grid["zones_path"])):
        assert new.read_bytes() == old.read_bytes(), new.name


def test_build_grid_city_rejects_bad_arguments(tmp_path):
    with pytest.raises(InputError, match="zones_x"):
        build_grid_city(tmp_path, "bad", 0, 3)
    with pytest.raises(InputError, match="block_length_m"):
        build_grid_city(tmp_path, "bad", 2, 2, block_length_m=-1.0)


def test_zones_json_round_trip(grid, tmp_path):
    net, zones = grid["net"], grid["zones"]
    geo = zone_geometry(net, zones)
    path = write_zones_json(geo, tmp_path / "z.zones.json")
    back = read_zones_json(path)
    assert back.zone_ids == geo.zone_ids
    assert back.adjacency == geo.adjacency
    assert back.edges == geo.edges
    assert back.rep_edge == geo.rep_edge
    np.testing.assert_allclose(back.centroid_xy, geo.centroid_xy, atol=1e-3)
    np.testing.assert_allclose(back.dist_m, geo.dist_m, atol=1e-3)
    np.testing.assert_allclose(back.time_s, geo.time_s, atol=1e-3)
    assert len(back.boundary) == 9
    for a, b in zip(back.boundary, geo.boundary):
        np.testing.assert_allclose(a, b, atol=1e-3)
    # without tile shapes the border is a closed hull around the zone's lanes
    assert geo.boundary[0][0] == geo.boundary[0][-1] and len(geo.boundary[0]) >= 4


@pytest.mark.parametrize("field", ["zone_ids", "dist_m", "adjacency", "edges", "time_s"])
def test_zones_json_missing_field(grid, tmp_path, field):
    doc = json.loads(grid["zones_path"].read_text())
    del doc[field]
    bad = tmp_path / "bad.zones.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(InputError) as err:
        read_zones_json(bad)
    assert "bad.zones.json" in str(err.value) and field in str(err.value) and "\n" not in str(err.value)


def test_zones_json_wrong_shape_and_garbage(grid, tmp_path):
    doc = json.loads(grid["zones_path"].read_text())
    doc["dist_m"] = doc["dist_m"][:-1]
    bad = tmp_path / "shape.zones.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="shape.zones.json: dist_m"):
        read_zones_json(bad)
    junk = tmp_path / "junk.zones.json"
    junk.write_text("{not json")
    with pytest.raises(InputError, match="junk.zones.json"):
        read_zones_json(junk)


def _taz(tmp_path: Path, name: str, body: str) -> Path:
    p = tmp_path / name
    p.write_text(f"<tazs>\n{body}\n</tazs>\n")
    return p


def test_read_taz_unknown_edge(grid, tmp_path):
    some = grid["zones"]["z0"][0]
    p = _taz(tmp_path, "unknown.taz.xml", f'<taz id="a" edges="{some} no_such_edge"/>')
    with pytest.raises(InputError) as err:
        read_taz(p, grid["net"])
    msg = str(err.value)
    assert "unknown.taz.xml" in msg and "no_such_edge" in msg and "taz[a]" in msg


def test_read_taz_unparsable(grid, tmp_path):
    p = tmp_path / "broken.taz.xml"
    p.write_text('<tazs><taz id="a" edges="x"></tazs>')
    with pytest.raises(InputError, match="broken.taz.xml"):
        read_taz(p, grid["net"])
    with pytest.raises(InputError, match="missing.taz.xml"):
        read_taz(tmp_path / "missing.taz.xml", grid["net"])


def test_read_taz_edge_in_two_zones_and_empty_zone(grid, tmp_path):
    e0, e1 = grid["zones"]["z0"][:2]
    p = _taz(tmp_path, "twice.taz.xml", f'<taz id="a" edges="{e0}"/><taz id="b" edges="{e1} {e0}"/>')
    with pytest.raises(InputError, match=r"twice.taz.xml: taz\[b\].*already in zone 'a'"):
        read_taz(p, grid["net"])
    p = _taz(tmp_path, "empty.taz.xml", f'<taz id="a" edges="{e0}"/><taz id="b" edges=""/>')
    with pytest.raises(InputError, match=r"empty.taz.xml: taz\[b\]"):
        read_taz(p, grid["net"])


def test_read_taz_accepts_source_sink_children(grid, tmp_path):
    e0, e1 = grid["zones"]["z0"][:2]
    p = _taz(tmp_path, "children.taz.xml",
             f'<taz id="a"><tazSource id="{e0}" weight="1"/><tazSink id="{e0}" weight="1"/>'
             f'<tazSink id="{e1}" weight="1"/></taz>')
    assert read_taz(p, grid["net"]) == {"a": [e0, e1]}


def test_load_net_errors_are_one_line(tmp_path):
    with pytest.raises(InputError, match="nope.net.xml: network file not found"):
        load_net(tmp_path / "nope.net.xml")
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge id='a' from='x'")
    with pytest.raises(InputError) as err:
        load_net(bad)
    assert "bad.net.xml" in str(err.value) and "\n" not in str(err.value)
    empty = tmp_path / "empty.net.xml"
    empty.write_text("<net/>")
    with pytest.raises(InputError, match="empty.net.xml"):
        load_net(empty)


@pytest.mark.parametrize("name,n_zones", [("grid3", 9), ("grid4", 16), ("grid9", 81)])
def test_shipped_networks_are_consistent(name, n_zones):
    net = load_net(REPO / "networks" / f"{name}.net.xml")
    zones = read_taz(REPO / "networks" / f"{name}.taz.xml", net)
    geo = read_zones_json(REPO / "networks" / f"{name}.zones.json")
    assert len(zones) == n_zones and geo.zone_ids == list(zones)
    assert geo.edges == zones
    assert {e for es in zones.values() for e in es} == drivable_ids(net)
    assert np.isfinite(geo.dist_m).all() and (geo.dist_m > 0).all() and (geo.time_s > 0).all()
    # the sidecar is up to date with the network (rebuild with networks/build.py otherwise)
    np.testing.assert_allclose(zone_geometry(net, zones).dist_m, geo.dist_m, atol=1e-3)
