"""Tests for cdec_sumo.sumo.partition on real networks (netgenerate output and the OSM net
shipped in the eclipse-sumo wheel). Strong connectivity and coverage are checked with an
independent search over sumolib's own connection data, not with the module's graph code.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import sumo

from cdec_sumo.errors import InputError
from cdec_sumo.sumo.network import build_grid_city, load_net, read_taz, read_zones_json, sumo_binary
from cdec_sumo.sumo.partition import main, partition_network, partition_network_report, write_taz

REPO = Path(__file__).resolve().parent.parent
OSM_NET = Path(sumo.SUMO_HOME) / "tools" / "game" / "DRT" / "osm.net.xml"
CLASSES = ("passenger", "taxi")


def _drivable(edge) -> bool:
    return edge.getFunction() == "" and all(edge.allows(c) for c in CLASSES)


def _next(edge, forward: bool) -> set[str]:
    """Edges reachable by one connection that every drivable class may take (or reverse)."""
    out = None
    for c in CLASSES:
        nb = edge.getAllowedOutgoing(c) if forward else edge.getAllowedIncoming(c)
        ids = {e.getID() for e in nb if _drivable(e)}
        out = ids if out is None else out & ids
    return out


def _reach(net, start: str, allowed: set[str] | None, forward: bool) -> set[str]:
    seen, stack = {start}, [start]
    while stack:
        for v in _next(net.getEdge(stack.pop()), forward):
            if (allowed is None or v in allowed) and v not in seen:
                seen.add(v)
                stack.append(v)
    return seen


def check_partition(net, zones: dict[str, list[str]]) -> None:
    listed = [e for es in zones.values() for e in es]
    assert len(listed) == len(set(listed)), "an edge is in two zones"
    kept = set(listed)
    # kept edges = the strongly connected component (of all drivable edges) they belong to ...
    start = listed[0]
    scc = _reach(net, start, None, True) & _reach(net, start, None, False)
    assert kept == scc
    # ... and it is the largest one: no dropped drivable edge has a bigger component
    dropped = {e.getID() for e in net.getEdges() if _drivable(e)} - kept
    for eid in sorted(dropped)[:50]:
        assert len(_reach(net, eid, None, True) & _reach(net, eid, None, False)) <= len(kept)
    # every zone is strongly connected on its own edges
    for zid, es in zones.items():
        s = set(es)
        assert _reach(net, es[0], s, True) == s, f"{zid}: not every edge reachable inside the zone"
        assert _reach(net, es[0], s, False) == s, f"{zid}: not every edge can reach the first inside the zone"


@pytest.fixture(scope="module")
def grid_net(tmp_path_factory):
    out = tmp_path_factory.mktemp("pgrid")
    net_path, _, _ = build_grid_city(out, "g", 4, 4, blocks_per_zone=2)
    return load_net(net_path)


@pytest.fixture(scope="module")
def osm_net():
    assert OSM_NET.is_file(), "eclipse-sumo wheel should ship tools/game/DRT/osm.net.xml"
    return load_net(OSM_NET)


@pytest.fixture(scope="module")
def random_net(tmp_path_factory):
    """A random network with one-way streets and dead ends: hard for the repair step."""
    path = tmp_path_factory.mktemp("prand") / "rand.net.xml"
    subprocess.run([str(sumo_binary("netgenerate")), "--rand", "--rand.iterations", "200",
                    "--rand.bidi-probability", "0.7", "--seed", "3", "--default.junctions.type", "priority",
                    "--no-warnings", "--output-file", str(path)],
                   check=True, capture_output=True, env={"SUMO_HOME": sumo.SUMO_HOME})
    return load_net(path)


@pytest.mark.parametrize("k", [1, 5, 9, 16])
def test_grid_partition_is_strongly_connected_and_covers(grid_net, k):
    zones = partition_network(grid_net, k)
    assert len(zones) == k  # a two-way grid never needs merging
    assert list(zones) == [f"z{i}" for i in range(k)]
    check_partition(grid_net, zones)
    assert len({e for es in zones.values() for e in es}) == sum(_drivable(e) for e in grid_net.getEdges())


@pytest.mark.parametrize("k", [8, 10, 12])
def test_osm_partition_is_strongly_connected_and_covers(osm_net, k):
    report = partition_network_report(osm_net, k)
    assert abs(len(report.zones) - k) <= 2
    assert report.n_dropped_edges > 0  # the OSM net has dead-end / one-way fragments
    check_partition(osm_net, report.zones)
    assert report.n_drivable_edges - report.n_dropped_edges == sum(len(v) for v in report.zones.values())


def test_random_oneway_network_partition(random_net):
    zones = partition_network(random_net, 6)
    assert 1 <= len(zones) <= 8
    check_partition(random_net, zones)


def test_partition_is_deterministic_and_seed_matters(osm_net):
    a = partition_network(osm_net, 10, seed=0)
    assert partition_network(osm_net, 10, seed=0) == a
    assert partition_network(osm_net, 10, seed=1) != a


def test_partition_rejects_bad_k(grid_net):
    with pytest.raises(InputError, match="zones"):
        partition_network(grid_net, 0)
    with pytest.raises(InputError, match="zones"):
        partition_network(grid_net, 10**6)


def test_write_taz_round_trips_through_read_taz(osm_net, tmp_path):
    zones = partition_network(osm_net, 8)
    path = write_taz(zones, osm_net, tmp_path / "osm.taz.xml")
    assert read_taz(path, osm_net) == zones
    assert 'shape="' in path.read_text()


def test_cli_writes_taz_and_zones(tmp_path, capsys):
    prefix = tmp_path / "city"
    assert main([str(REPO / "networks" / "grid3.net.xml"), "--zones", "4", "--out", str(prefix)]) == 0
    net = load_net(REPO / "networks" / "grid3.net.xml")
    zones = read_taz(f"{prefix}.taz.xml", net)
    geo = read_zones_json(f"{prefix}.zones.json")
    assert len(zones) == 4 and geo.edges == zones
    assert "4 zones" in capsys.readouterr().out


def test_cli_bad_input_is_one_line_exit_2(tmp_path, capsys):
    assert main([str(tmp_path / "none.net.xml"), "--zones", "4", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "none.net.xml" in err and err.count("\n") == 1
    garbage = tmp_path / "garbage.net.xml"
    garbage.write_text("this is not xml")
    assert main([str(garbage), "--zones", "4", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "garbage.net.xml" in err and err.count("\n") == 1 and "Traceback" not in err


def test_module_entry_point(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "cdec_sumo.sumo.partition", str(tmp_path / "missing.net.xml"),
                           "--zones", "3", "--out", str(tmp_path / "o")], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "missing.net.xml" in proc.stderr
