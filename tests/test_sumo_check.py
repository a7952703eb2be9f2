"""Tests for cdec_sumo.sumo.check: each finding on a real network that has exactly that problem.

The networks are the shipped grid3/grid4 ones (edited in tmp where a test breaks them) and a
small one built by SUMO's netconvert from hand-written nodes and edges. SUMO itself is the
referee for traffic lights: its "Missing green phase" warning must name the same tlLogic.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import textwrap
from pathlib import Path

import pytest

from cdec_sumo.cli import main
from cdec_sumo.scenario import load_scenario
from cdec_sumo.sumo.check import MIN_EDGE_M, check_network, check_traffic_lights, preflight
from cdec_sumo.sumo.network import load_net, sumo_binary, write_taz

REPO = Path(__file__).resolve().parent.parent
NETWORKS = REPO / "networks"


def _sumo_env() -> dict:
    import sumo

    return dict(os.environ, SUMO_HOME=sumo.SUMO_HOME)


def write_scenario(tmp: Path, net: Path, taz: Path, zones_file: Path) -> Path:
    """A network scenario in ``tmp`` over these files (absolute paths)."""
    path = tmp / "scenario.toml"
    path.write_text(textwrap.dedent(f"""
        name = "check"
        seed = 0
        fleet_size = 10
        horizon = 2
        period_s = 600
        start_hour = 7.5
        [zones]
        [network]
        zones_file = "{zones_file}"
        net = "{net}"
        taz = "{taz}"
        [demand]
        trips_per_period = 5
        business_zones = ["z0"]
        max_var = 0.5
    """))
    return path


def write_sidecar(path: Path, zones: dict[str, list[str]]) -> Path:
    """A zones JSON naming ``zones``; distances are placeholders (the checks do not use them)."""
    z = len(zones)
    path.write_text(json.dumps({
        "zone_ids": list(zones), "centroid_xy": [[100.0 * k, 0.0] for k in range(z)],
        "adjacency": [[j for j in range(z) if j != k] for k in range(z)],
        "dist_m": [[500.0] * z for _ in range(z)], "time_s": [[60.0] * z for _ in range(z)],
        "edges": zones}))
    return path


def assert_one_line_naming(finding, name: str) -> None:
    text = str(finding)
    assert "\n" not in text and name in text and finding.fix and finding.fix in text


@pytest.fixture(scope="module")
def spur_net(tmp_path_factory) -> Path:
    """A two-way square loop a-b-c-d (200 m sides) with, at b, a two-way spur of under 10 m to a
    dead end s, a one-way edge into a sink t, a one-way edge from a source u into d, and a
    footpath from d."""
    out = tmp_path_factory.mktemp("spur")
    (out / "n.nod.xml").write_text(textwrap.dedent("""\
        <nodes>
          <node id="a" x="0" y="0" type="priority"/>   <node id="b" x="200" y="0" type="priority"/>
          <node id="c" x="200" y="200" type="priority"/> <node id="d" x="0" y="200" type="priority"/>
          <node id="s" x="200" y="-10" type="priority"/> <node id="t" x="400" y="0" type="priority"/>
          <node id="u" x="-200" y="200" type="priority"/> <node id="f" x="0" y="400" type="priority"/>
        </nodes>"""))
    loop = [("a", "b"), ("b", "c"), ("c", "d"), ("d", "a")]
    edges = [f'<edge id="{x}{y}" from="{x}" to="{y}" numLanes="1" speed="13.89"/>'
             for p, q in loop for x, y in ((p, q), (q, p))]
    edges += ['<edge id="bs" from="b" to="s" numLanes="1" speed="13.89"/>',
              '<edge id="sb" from="s" to="b" numLanes="1" speed="13.89"/>',
              '<edge id="bt" from="b" to="t" numLanes="1" speed="13.89"/>',
              '<edge id="ud" from="u" to="d" numLanes="1" speed="13.89"/>',
              '<edge id="df" from="d" to="f" numLanes="1" speed="5" allow="pedestrian"/>']
    (out / "n.edg.xml").write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    net = out / "spur.net.xml"
    subprocess.run([str(sumo_binary("netconvert")), "-n", str(out / "n.nod.xml"), "-e", str(out / "n.edg.xml"),
                    "-o", str(net)], check=True, capture_output=True, env=_sumo_env())
    return net


def spur_scenario(tmp: Path, net: Path, zones: dict[str, list[str]]):
    taz = write_taz(zones, load_net(net), tmp / "spur.taz.xml")
    return load_scenario(write_scenario(tmp, net, taz, write_sidecar(tmp / "spur.zones.json", zones)))


LOOP = ["ab", "ba", "bc", "cb", "cd", "dc", "da", "ad"]


def grid3_copy(tmp: Path, edit_net=None, edit_taz=None):
    """grid3's scenario files copied to ``tmp``, the net / TAZ text passed through the edits."""
    net, taz = tmp / "grid3.net.xml", tmp / "grid3.taz.xml"
    net.write_text((edit_net or str)((NETWORKS / "grid3.net.xml").read_text()))
    taz.write_text((edit_taz or str)((NETWORKS / "grid3.taz.xml").read_text()))
    zones = shutil.copy(NETWORKS / "grid3.zones.json", tmp / "grid3.zones.json")
    return write_scenario(tmp, net, taz, Path(zones))


def never_green_at_0(tl_id: str):
    """Edit: in tlLogic ``tl_id`` every phase's link 0 goes red where it was green."""
    def edit(text: str) -> str:
        def phase(m):
            s = m.group(1)
            return f'state="{"r" if s[0] in "Gg" else s[0]}{s[1:]}"'
        return re.sub(rf'<tlLogic id="{tl_id}".*?</tlLogic>',
                      lambda m: re.sub(r'state="([^"]*)"', phase, m.group(0)), text, flags=re.S)
    return edit


# ---------------------------------------------------------------------------------------------


def test_shipped_grid4_event_has_no_findings():
    assert check_network(load_scenario(REPO / "scenarios" / "grid4-event")) == []


def test_never_green_link_is_found_where_sumo_warns_and_tls_rebuild_removes_it(tmp_path):
    scen = load_scenario(grid3_copy(tmp_path, edit_net=never_green_at_0("A1")))
    findings = check_network(scen)
    assert [f.kind for f in findings] == ["tls-no-green"]
    assert_one_line_naming(findings[0], "'A1'")
    assert "tl-index 0 " in findings[0].message and "--tls.rebuild" in findings[0].fix

    net = Path(scen.network["net"])
    fixed = Path(findings[0].fix.split(" -o ")[1].split()[0])  # into the scenario's folder, not over the net
    assert fixed.parent == Path(scen.source).parent and fixed.resolve() != net.resolve()
    sumo = subprocess.run([str(sumo_binary("sumo")), "-n", str(net), "--end", "1"],
                          capture_output=True, text=True, env=_sumo_env())
    warned = set(re.findall(r"Missing green phase in tlLogic '([^']+)'", sumo.stderr + sumo.stdout))
    assert warned == {"A1"}

    # the fix the finding gives, applied in place
    subprocess.run([str(sumo_binary("netconvert")), "-s", str(net), "--tls.rebuild", "-o", str(net)],
                   check=True, capture_output=True, env=_sumo_env())
    assert check_traffic_lights(net) == []
    assert check_network(load_scenario(tmp_path / "scenario.toml")) == []


def test_zone_of_one_short_dead_end_edge_is_found(tmp_path, spur_net):
    assert load_net(spur_net).getEdge("bs").getLanes()[0].getLength() < MIN_EDGE_M
    findings = check_network(spur_scenario(tmp_path, spur_net, {"z0": LOOP + ["sb"], "z1": ["bs"]}))
    by_kind = {f.kind: f for f in findings}
    assert sorted(by_kind) == ["dead-end-zone", "short-edges", "short-zone"]
    assert_one_line_naming(by_kind["dead-end-zone"], "'z1'")
    assert_one_line_naming(by_kind["short-zone"], "'z1'")
    # z0 keeps taxis on its long edges: a note, not an error
    assert by_kind["short-edges"].level == "info" and "'z0'" in by_kind["short-edges"].where
    assert all(f.level == "error" for k, f in by_kind.items() if k != "short-edges")


def test_zone_whose_every_edge_ends_in_a_dead_end_is_found(tmp_path, spur_net):
    findings = check_network(spur_scenario(tmp_path, spur_net, {"z0": LOOP + ["sb"], "z1": ["bs", "bt"]}))
    dead = [f for f in findings if f.kind == "dead-end-zone"]
    assert len(dead) == 1 and "every one of its 2 edges" in dead[0].message
    assert_one_line_naming(dead[0], "'z1'")
    assert not any(f.kind == "dead-end-zone" for f in check_network(
        spur_scenario(tmp_path, spur_net, {"z0": LOOP[:4], "z1": LOOP[4:] + ["bs", "sb"]})))


def test_zones_without_routes_between_them_are_found(tmp_path, spur_net):
    findings = check_network(spur_scenario(tmp_path, spur_net, {"z0": LOOP, "z1": ["bt"], "z2": ["ud"]}))
    routes = [f for f in findings if f.kind == "no-route"]
    assert len(routes) == 2
    sink, = (f for f in routes if "'z1'" in f.where)
    source, = (f for f in routes if "'z2'" in f.where)
    assert "from this zone to any other" in sink.message
    assert "from any other zone to this" in source.message
    for f in routes:
        assert_one_line_naming(f, f.where.split()[-1])


@pytest.mark.parametrize("edge, kind", [(":B1_0", "internal-edge"), ("nosuch", "unknown-edge")])
def test_taz_naming_an_edge_that_is_not_a_zone_edge_is_found(tmp_path, edge, kind):
    add = lambda text: re.sub(r'(<taz id="z0"[^>]*edges=")', rf"\g<1>{edge} ", text)
    findings = check_network(load_scenario(grid3_copy(tmp_path, edit_taz=add)))
    assert [f.kind for f in findings] == [kind]  # load_zone_map's error for that edge is not repeated
    assert_one_line_naming(findings[0], repr(edge))
    assert "'z0'" in findings[0].where


def test_taz_naming_an_undrivable_edge_is_found(tmp_path, spur_net):
    findings = check_network(spur_scenario(tmp_path, spur_net, {"z0": LOOP + ["df"], "z1": ["sb"]}))
    bad = [f for f in findings if f.kind == "undrivable-edge"]
    assert len(bad) == 1
    assert_one_line_naming(bad[0], "'df'")


def test_taz_differing_from_the_scenario_zones_is_found(tmp_path):
    drop_z8 = lambda text: re.sub(r'\s*<taz id="z8".*?/>', "", text)
    findings = check_network(load_scenario(grid3_copy(tmp_path, edit_taz=drop_z8)))
    assert [f.kind for f in findings] == ["zones-mismatch"]
    assert_one_line_naming(findings[0], "'z8'")


def test_preflight_finds_what_check_network_finds(tmp_path):
    scen = load_scenario(grid3_copy(tmp_path, edit_net=never_green_at_0("B1")))
    assert [f.kind for f in preflight(scen)] == ["tls-no-green"]


def test_cli_exit_codes(tmp_path, capsys):
    assert main(["check", str(REPO / "scenarios" / "grid4-event")]) == 0
    out = capsys.readouterr().out
    assert re.fullmatch(r"no findings: grid4\.net\.xml \(\d+ edges, \d+ traffic lights, 16 zones\)\n", out)

    assert main(["check", str(grid3_copy(tmp_path, edit_net=never_green_at_0("A1")))]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("check: tls-no-green: ") and lines[-1] == "1 findings"

    assert main(["check", "builtin:tiny"]) == 2  # no [network]
    assert "network" in capsys.readouterr().err
    assert main(["check", str(tmp_path / "missing.toml")]) == 2
