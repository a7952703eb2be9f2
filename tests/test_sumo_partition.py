"""Tests for cdec_sumo.sumo.partition on real networks (netgenerate output and the OSM net
shipped in the eclipse-sumo wheel). Strong connectivity and coverage are checked with an
independent search over sumolib's own connection data, not with the module's graph code.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.csgraph
import sumo
import sumolib
from PIL import Image

from cdec_sumo.errors import InputError
from cdec_sumo.sumo.network import build_grid_city, load_net, read_taz, read_zones_json, sumo_binary
from cdec_sumo.sumo.partition import (
    STARTER_TAXIS_PER_KM,
    main,
    partition_network,
    partition_network_report,
    write_taz,
    write_zone_map,
)

REPO = Path(__file__).resolve().parent.parent
OSM_NET = Path(sumo.SUMO_HOME) / "tools" / "game" / "DRT" / "osm.net.xml"
INGOLSTADT_NET = Path(sumo.SUMO_HOME) / "tools" / "game" / "fkk_in" / "ingolstadt.net.xml.gz"
# Largest/smallest km of road: grids cut almost evenly; the DRT town (one-way streets, a
# river) reaches ~1.6 at 12 zones, so 2.5 leaves room for seeds without hiding a zone that
# is a fraction of the others (the old partitioner gave one zone 80% of the road).
GRID_RATIO = 1.5
OSM_RATIO = 2.5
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


def check_zones_scc_scipy(net, zones: dict[str, list[str]]) -> None:
    """Each zone is one strongly connected component of its induced edge graph (scipy)."""
    for zid, es in zones.items():
        idx = {e: i for i, e in enumerate(es)}
        rows, cols = [], []
        for e in es:
            for v in _next(net.getEdge(e), True):
                if v in idx:
                    rows.append(idx[e])
                    cols.append(idx[v])
        adj = scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(es), len(es)))
        n_comp, _ = scipy.sparse.csgraph.connected_components(adj, directed=True, connection="strong")
        assert n_comp == 1, f"{zid}: {n_comp} strongly connected components"


def dead_end_only(net, edges: list[str]) -> bool:
    """True if every edge touches a junction with a single neighbouring junction (a dead end)."""
    nbrs: dict[str, set[str]] = {}
    for e in net.getEdges():
        if _drivable(e):
            a, b = e.getFromNode().getID(), e.getToNode().getID()
            nbrs.setdefault(a, set()).add(b)
            nbrs.setdefault(b, set()).add(a)
    return all(min(len(nbrs[net.getEdge(e).getFromNode().getID()]),
                   len(nbrs[net.getEdge(e).getToNode().getID()])) <= 1 for e in edges)


def km_ratio(net, zones: dict[str, list[str]]) -> float:
    km = [sum(net.getEdge(e).getLength() for e in es) for es in zones.values()]
    return max(km) / min(km)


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
    if k > 1:
        assert km_ratio(grid_net, zones) <= GRID_RATIO


@pytest.mark.parametrize("name,k", [("grid3", 9), ("grid9", 16), ("grid9", 25)])
def test_generated_grids_give_exact_k_balanced_zones(name, k):
    net = load_net(REPO / "networks" / f"{name}.net.xml")
    report = partition_network_report(net, k)
    assert len(report.zones) == k
    check_zones_scc_scipy(net, report.zones)
    assert report.largest_km / report.smallest_km <= GRID_RATIO


@pytest.mark.parametrize("k", [8, 10, 12])
def test_osm_partition_is_exact_strongly_connected_and_balanced(osm_net, k):
    report = partition_network_report(osm_net, k)
    assert len(report.zones) == k
    assert report.n_dropped_edges > 0  # the OSM net has dead-end / one-way fragments
    check_partition(osm_net, report.zones)
    check_zones_scc_scipy(osm_net, report.zones)
    assert report.n_drivable_edges - report.n_dropped_edges == sum(len(v) for v in report.zones.values())
    assert km_ratio(osm_net, report.zones) <= OSM_RATIO
    assert report.largest_km / report.smallest_km == pytest.approx(km_ratio(osm_net, report.zones), rel=1e-9)
    assert not any(dead_end_only(osm_net, es) for es in report.zones.values())


def test_random_oneway_network_partition(random_net):
    zones = partition_network(random_net, 6)
    assert len(zones) == 6
    check_partition(random_net, zones)
    check_zones_scc_scipy(random_net, zones)


def test_more_zones_than_the_strongly_connected_part_allows_is_an_input_error():
    net = load_net(INGOLSTADT_NET)  # 41 drivable edges, of which only 4 form a cycle
    with pytest.raises(InputError, match="12 zones"):
        partition_network(net, 12)
    zones = partition_network(net, 2)
    assert len(zones) == 2
    check_zones_scc_scipy(net, zones)


def test_report_table_lists_every_zone_with_neighbours(osm_net):
    report = partition_network_report(osm_net, 8)
    lines = report.table().splitlines()
    assert len(lines) == 1 + len(report.zones)
    assert [ln.split()[0] for ln in lines[1:]] == list(report.zones)
    for row in report.per_zone:
        assert row.neighbours and row.zone_id not in row.neighbours
        assert row.n_edges == len(report.zones[row.zone_id])
    assert sum(r.length_km for r in report.per_zone) == pytest.approx(
        sum(osm_net.getEdge(e).getLength() for es in report.zones.values() for e in es) / 1000)
    assert "8 zones (asked 8)" in report.summary() and "ratio" in report.summary()


def test_zone_map_is_a_png(osm_net, tmp_path):
    zones = partition_network(osm_net, 8)
    path = write_zone_map(osm_net, zones, tmp_path / "osm.zones.png")
    with Image.open(path) as img:
        assert img.format == "PNG"
        assert img.size[0] > 100 and img.size[1] > 100
        assert len(img.convert("RGB").getcolors(1 << 20) or []) > 8  # zone colours, not a blank page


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


def test_cli_writes_taz_zones_and_map_into_a_folder(tmp_path, capsys):
    out = tmp_path / "new" / "folder"
    assert main([str(REPO / "networks" / "grid3.net.xml"), "--zones", "4", "--out", str(out)]) == 0
    net = load_net(REPO / "networks" / "grid3.net.xml")
    zones = read_taz(out / "grid3.taz.xml", net)
    geo = read_zones_json(out / "grid3.zones.json")
    assert len(zones) == 4 and geo.edges == zones
    with Image.open(out / "grid3.zones.png") as img:
        assert img.size[0] > 0
    text = capsys.readouterr().out
    assert "4 zones (asked 4)" in text
    assert all(f"\n{z} " in text for z in zones)  # the per-zone table
    assert str(out / "grid3.zones.png") in text


def test_cli_name_overrides_the_stem_and_gz_suffix_is_stripped(tmp_path):
    assert main([str(INGOLSTADT_NET), "--zones", "2", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ingolstadt.taz.xml", "ingolstadt.zones.json",
                                                          "ingolstadt.zones.png", "scenario.toml"]
    assert main([str(INGOLSTADT_NET), "--zones", "2", "--out", str(tmp_path), "--name", "ing"]) == 0
    assert (tmp_path / "ing.zones.png").is_file()


def test_cli_out_that_is_a_file_is_one_line_exit_2(tmp_path, capsys):
    existing = tmp_path / "city"
    existing.write_text("not a folder")
    assert main([str(REPO / "networks" / "grid3.net.xml"), "--zones", "4", "--out", str(existing)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "--out" in err and "city" in err
    assert existing.read_text() == "not a folder"
    assert main([str(REPO / "networks" / "grid3.net.xml"), "--zones", "4", "--out", str(existing / "sub")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_cli_too_many_zones_and_bad_flags_are_one_line_exit_2(tmp_path, capsys):
    assert main([str(INGOLSTADT_NET), "--zones", "12", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "12 zones" in err
    assert main([str(INGOLSTADT_NET), "--zones", "many", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1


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


def test_cli_from_openstreetmap_writes_network_zones_and_a_starter_scenario_it_never_overwrites(tmp_path, capsys):
    from cdec_sumo.scenario import load_scenario
    from cdec_sumo.sumo.check import ERROR, check_network

    osm = Path(__file__).resolve().parents[1] / "networks" / "lux.osm.gz"
    out = tmp_path / "city"
    assert main([str(osm), "--zones", "4", "--out", str(out)]) == 0
    assert (out / "lux.net.xml.gz").is_file() and (out / "lux.zones.png").is_file()
    scen = load_scenario(out / "scenario.toml")
    assert scen.n_zones == 4 and scen.fleet_size > 0
    # a fleet the roads can hold: at most STARTER_TAXIS_PER_KM per km of zone road (SUMO's lengths)
    net = sumolib.net.readNet(str(out / "lux.net.xml.gz"))
    km = sum(net.getEdge(e).getLength() for es in read_taz(out / "lux.taz.xml", net).values() for e in es) / 1000
    assert 5 * 4 <= scen.fleet_size <= max(5 * 4, STARTER_TAXIS_PER_KM * km + 1)
    assert [f for f in check_network(scen) if f.level == ERROR] == []
    text = (out / "scenario.toml").read_text()
    (out / "scenario.toml").write_text(re.sub(r"(?m)^fleet_size = \d+", "fleet_size = 7", text))
    assert main([str(out / "lux.net.xml.gz"), "--zones", "4", "--out", str(out)]) == 0
    assert load_scenario(out / "scenario.toml").fleet_size == 7  # the user's edit stays


def test_cli_says_at_once_what_check_finds_in_the_network(tmp_path, capsys):
    """A network whose traffic light never gives one link green (validate refuses it): the
    partition still writes its zones and starter scenario (exit 0), then prints check's finding
    with its fix; a clean network prints none."""
    from test_sumo_check import never_green_at_0

    net = tmp_path / "grid3.net.xml"
    net.write_text(never_green_at_0("A1")((REPO / "networks" / "grid3.net.xml").read_text()))
    assert main([str(net), "--zones", "4", "--out", str(tmp_path / "city")]) == 0
    lines = capsys.readouterr().out.splitlines()
    found = [line for line in lines if line.startswith("check: ")]
    assert len(found) == 1 and "tls-no-green" in found[0] and "'A1'" in found[0] and "--tls.rebuild" in found[0]
    assert lines[-1].startswith("1 findings: validate and calibrate refuse") and (tmp_path / "city" / "scenario.toml").is_file()
    # the scenario now exists: the network's lights are checked again on a second run
    assert main([str(net), "--zones", "4", "--out", str(tmp_path / "city")]) == 0
    assert sum(line.startswith("check: ") for line in capsys.readouterr().out.splitlines()) == 1
    assert main([str(REPO / "networks" / "grid3.net.xml"), "--zones", "4", "--out", str(tmp_path / "clean")]) == 0
    assert "check: " not in capsys.readouterr().out


def test_cli_notes_zones_far_smaller_than_the_largest(tmp_path, capsys):
    """SUMO's A10KW game network is mostly motorway (no zone's): its 4.7 km of other road cut
    into 8 zones leaves zones of 60 m beside one of 2.7 km; the CLI says so in one line, naming
    the smallest zone; an even partition (grid3 into 4) prints no such note."""
    net = Path(sumo.SUMO_HOME) / "tools" / "game" / "A10KW" / "osm.net.xml"
    assert main([str(net), "--zones", "8", "--out", str(tmp_path / "a10")]) == 0
    notes = [line for line in capsys.readouterr().out.splitlines() if line.startswith("note: ")]
    report = partition_network_report(load_net(net), 8, 0)
    small = min(report.per_zone, key=lambda r: r.length_km)
    assert report.largest_km > 10 * report.smallest_km
    assert len(notes) == 1 and f"zone {small.zone_id} has {small.length_km:.2f} km" in notes[0] and "--zones" in notes[0]
    assert main([str(REPO / "networks" / "grid3.net.xml"), "--zones", "4", "--out", str(tmp_path / "g3")]) == 0
    assert not any(line.startswith("note: ") for line in capsys.readouterr().out.splitlines())
