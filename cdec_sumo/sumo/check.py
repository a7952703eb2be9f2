"""`cdec-sumo check SCENARIO`: find what in a network and its zones would spoil a SUMO run.

A SUMO run of a scenario goes wrong in ways SUMO reports late, as warnings among thousands,
or not at all: a traffic light that never gives some link green blocks that turn for good
(SUMO warns "Missing green phase in tlLogic"); a zone made only of dead ends or of edges too
short to insert a taxi on cannot hold taxis; a zone no other zone can drive to never gets
them; a TAZ that names edges the network does not have (or that differ from the scenario's
zones) stops the run. :func:`check_network` looks for all of these before SUMO starts and
returns one :class:`Finding` per problem, each a single line that says what is wrong and the
command or step that fixes it:

==================  =======  ==================================================================
kind                level    what
==================  =======  ==================================================================
``tls-no-green``    error    a tlLogic program with link indices that are never green
``internal-edge``   error    a TAZ names an internal (junction) edge, id ``:...``
``unknown-edge``    error    a TAZ names an edge the network does not have
``undrivable-edge`` error    a TAZ names an edge passenger cars or taxis may not use
``zones-mismatch``  error    TAZ vs scenario zones or zones file (from ``load_zone_map``)
``dead-end-zone``   error    a zone of one edge, or whose every edge ends in a dead end
``short-zone``      error    a zone whose every edge is shorter than :data:`MIN_EDGE_M`
``short-edges``     info     a zone with some such edges (the bridge puts no taxi or stop there)
``no-route``        error    a zone that cannot drive to, or be reached from, other zones
==================  =======  ==================================================================

``link never green`` follows SUMO's own test (``MSTrafficLightLogic::init``): a link counts as
green in a phase whose state is ``G``, ``g``, ``o``, ``O`` or ``s``; NEMA programs are skipped.
Unlike SUMO, one-phase programs are checked too (a link red in the only phase never moves).

:func:`preflight` is what ``validate`` runs first (it stops on findings of level ``error``).

Exit status of the command: 0 no error-level findings (info lines may be printed), 1 some,
2 bad input (a scenario without ``[network]``, a missing or unreadable net or TAZ file).

Imports numpy, scipy and sumolib (through :mod:`.network`); never libsumo / traci.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import sumolib
import sumolib.xml

from ..errors import InputError
from .demand import MIN_EDGE_M, load_zone_map
from .network import DrivableGraph, drivable_graph, is_drivable, load_net, parse_taz_xml

__all__ = ["Finding", "MIN_EDGE_M", "min_insert_length_m", "check_network", "check_traffic_lights",
           "preflight", "add_check_args", "run_check"]

ERROR, INFO = "error", "info"

# SUMO's LinkStates that let a vehicle pass: major/minor green, off-blinking, off, stop sign.
_GREEN_STATES = frozenset("GgoOs")


def min_insert_length_m() -> float:
    """Shortest edge (first lane, metres) on which the bridge inserts a taxi or places a stop."""
    return MIN_EDGE_M


@dataclass(frozen=True)
class Finding:
    """One problem: ``kind`` (see the module table), ``where`` (file and object), what, the fix."""

    kind: str
    where: str
    message: str
    fix: str
    level: str = ERROR

    def __str__(self) -> str:
        kind = self.kind if self.level == ERROR else f"{self.kind} ({self.level})"
        return f"{kind}: {self.where}: {self.message}; fix: {self.fix}".replace("\n", " ")


# ---------------------------------------------------------------------------------------------
# Traffic lights
# ---------------------------------------------------------------------------------------------


def _fixed_name(net_path: Path, folder: Path | None = None) -> Path:
    """Where a repaired copy of a network goes: in ``folder`` (the scenario's), else beside
    it; never over it (it may be SUMO's own, inside the installed wheel)."""
    name = net_path.name
    for suffix in (".net.xml.gz", ".net.xml"):
        if name.endswith(suffix):
            name = name[: -len(suffix)] + ".fixed" + suffix
            break
    else:
        name += ".fixed.net.xml"
    return (folder if folder is not None else net_path.parent) / name


def check_traffic_lights(net_path: str | Path, fixed_in: str | Path | None = None) -> list[Finding]:
    """One finding per tlLogic program that leaves some link index red (or yellow) in every phase
    (``fixed_in``: the folder the suggested repaired copy goes to; default beside the network)."""
    net_path = Path(net_path)
    fixed = _fixed_name(net_path, None if fixed_in is None else Path(fixed_in))
    # (tlLogic id, program id) -> (type, [phase states]). Line-based, as SUMO writes one element
    # per line with id, type, programID in this order: 0.4 s on a 5700-edge network, where a
    # full XML parse takes seconds.
    programs: dict[tuple[str, str], tuple[str, list[str]]] = {}
    for tl, phase in sumolib.xml.parse_fast_nested(str(net_path), "tlLogic", ["id", "type", "programID"],
                                                   "phase", ["duration", "state"]):
        programs.setdefault((tl.id, tl.programID), (tl.type, []))[1].append(phase.state)
    findings = []
    for (tl_id, program), (tl_type, states) in programs.items():
        if tl_type == "NEMA":  # NEMA phases name groups, not links (SUMO skips them too)
            continue
        n_links = max(len(s) for s in states)
        green = np.zeros(n_links, dtype=bool)
        for s in states:
            green[: len(s)] |= np.fromiter((c in _GREEN_STATES for c in s), bool, len(s))
        never = np.flatnonzero(~green).tolist()
        if never:
            shown = ", ".join(map(str, never[:8])) + (", ..." if len(never) > 8 else "")
            findings.append(Finding(
                "tls-no-green", f"{net_path.name}: tlLogic {tl_id!r} program {program!r}",
                f"tl-index {shown} ({len(never)} of {n_links} links) never green in its {len(states)} phases",
                f"netconvert -s {net_path} --tls.rebuild -o {fixed} "
                f"and name that file in [network] net"))
    return findings


# ---------------------------------------------------------------------------------------------
# Zone edges
# ---------------------------------------------------------------------------------------------


def _read_taz_lenient(taz_path: Path) -> dict[str, list[str]]:
    """``{zone: [edge ids]}`` as written, unchecked (``read_taz`` stops at the first bad edge)."""
    root = parse_taz_xml(taz_path)
    zones: dict[str, list[str]] = {}
    for taz in root.iter("taz"):
        names = (taz.get("edges") or "").split()
        names += [c.get("id", "") for c in taz if c.tag in ("tazSource", "tazSink")]
        zones.setdefault(taz.get("id") or "", []).extend(dict.fromkeys(names))
    return zones


def _partition_cmd(net_path: Path, taz_path: Path, n_zones: int) -> str:
    """The command that writes this scenario's TAZ and zones file anew from its network."""
    prefix = taz_path.with_name(taz_path.name.removesuffix(".xml").removesuffix(".taz"))
    return f"python -m cdec_sumo.sumo.partition {net_path} --zones {max(n_zones, 1)} --out {prefix}"


def _check_zone_edges(taz_path: Path, zones: dict[str, list[str]], net: sumolib.net.Net, repartition: str):
    """Findings for TAZ edges that are internal, unknown or undrivable; the zones without them."""
    findings, good, flagged = [], {}, set()
    owner: dict[str, str] = {}
    where = taz_path.name
    for zid, names in zones.items():
        keep = []
        for eid in names:
            if eid.startswith(":"):
                kind, why = "internal-edge", f"edge {eid!r} is an internal (junction) edge"
            elif not net.hasEdge(eid):
                kind, why = "unknown-edge", f"edge {eid!r} is not in the network"
            elif not is_drivable(net.getEdge(eid)):
                kind, why = "undrivable-edge", f"edge {eid!r} is not open to both passenger cars and taxis"
            else:
                if eid not in owner:  # an edge in two zones: load_zone_map reports it
                    owner[eid] = zid
                    keep.append(eid)
                continue
            flagged.add(eid)
            findings.append(Finding(kind, f"{where}: taz {zid!r}", why,
                                    f"remove it from the TAZ, or repartition: {repartition}"))
        if keep:
            good[zid] = keep
    return findings, good, flagged


def _zone_map_finding(scenario, flagged: set[str], repartition: str) -> list[Finding]:
    """``load_zone_map``'s cross-checks (TAZ vs net, scenario zones, zones file) as a finding."""
    try:
        load_zone_map(scenario)
    except InputError as err:
        if any(repr(e) in err.reason for e in flagged):  # the same edge, already reported
            return []
        return [Finding("zones-mismatch", err.source if err.field is None else f"{Path(err.source).name}: {err.field}",
                        err.reason, "make the TAZ, the zones file and the scenario name the same zones "
                        f"and edges, e.g. write both anew: {repartition}")]
    return []


# ---------------------------------------------------------------------------------------------
# Zone structure: dead ends, short edges, routes between zones
# ---------------------------------------------------------------------------------------------


def _dead_end_findings(where: str, zones: dict[str, list[str]], net: sumolib.net.Net,
                       g: DrivableGraph, repartition: str) -> list[Finding]:
    succ: list[list[int]] = [[] for _ in range(g.n)]
    for a, b in zip(g.src.tolist(), g.dst.tolist()):
        succ[a].append(b)
    findings = []
    for zid, edges in zones.items():
        if len(edges) == 1:
            why = f"zone has one edge ({edges[0]!r}): a taxi there cannot circulate"
        else:
            dead = 0
            for eid in edges:
                e = net.getEdge(eid)
                back = (e.getToNode().getID(), e.getFromNode().getID())
                onward = [j for j in succ[g.index[eid]] if (net.getEdge(g.edge_ids[j]).getFromNode().getID(),
                                                            net.getEdge(g.edge_ids[j]).getToNode().getID()) != back]
                dead += not onward
            if dead < len(edges):
                continue
            why = f"every one of its {len(edges)} edges ends in a dead end (only a U-turn leads on)"
        findings.append(Finding("dead-end-zone", f"{where}: taz {zid!r}", why,
                                f"repartition so zones are strongly connected: {repartition}"))
    return findings


def _short_edge_findings(where: str, zones: dict[str, list[str]], net: sumolib.net.Net,
                         repartition: str) -> list[Finding]:
    findings = []
    for zid, edges in zones.items():
        short = [e for e in edges if net.getEdge(e).getLanes()[0].getLength() < MIN_EDGE_M]
        if not short:
            continue
        if len(short) == len(edges):
            findings.append(Finding(
                "short-zone", f"{where}: taz {zid!r}",
                (f"its only edge {short[0]!r} is" if len(edges) == 1 else f"all {len(edges)} edges (e.g. {short[0]!r}) are")
                + f" shorter than {MIN_EDGE_M:g} m: no taxi can be inserted",
                f"merge it into a neighbour zone or repartition: {repartition}"))
        else:
            findings.append(Finding(
                "short-edges", f"{where}: taz {zid!r}",
                f"{len(short)} of {len(edges)} edges are shorter than {MIN_EDGE_M:g} m (e.g. {short[0]!r})",
                "none needed: the bridge inserts no taxi and places no stop there", level=INFO))
    return findings


def _route_findings(where: str, zones: dict[str, list[str]], g: DrivableGraph,
                    repartition: str) -> list[Finding]:
    """Zones that cannot reach, or be reached from, other zones over the whole drivable network."""
    zone_ids = list(zones)
    z = len(zone_ids)
    if z < 2:
        return []
    # One extra source node per zone, with an arc to each of its edges: one BFS per zone then
    # finds every edge reachable from some edge of that zone.
    src = [g.src] + [np.full(len(zones[k]), g.n + i) for i, k in enumerate(zone_ids)]
    dst = [g.dst] + [np.asarray([g.index[e] for e in zones[k]]) for k in zone_ids]
    src, dst = np.concatenate(src), np.concatenate(dst)
    adj = scipy.sparse.csr_matrix((np.ones(len(src)), (src, dst)), shape=(g.n + z, g.n + z))
    member = [np.asarray([g.index[e] for e in zones[k]]) for k in zone_ids]
    reach = np.zeros((z, z), dtype=bool)  # [Z, Z] reach[a, b]: some edge of a reaches some edge of b
    for a in range(z):
        seen = np.zeros(g.n + z, dtype=bool)
        seen[scipy.sparse.csgraph.breadth_first_order(adj, g.n + a, directed=True, return_predecessors=False)] = True
        reach[a] = [seen[m].any() for m in member]
    np.fill_diagonal(reach, True)
    fix = f"remove the zone, or repartition (keeps the largest strongly connected part): {repartition}"
    findings = []
    isolated_out = [a for a in range(z) if not reach[a, np.arange(z) != a].any()]
    isolated_in = [b for b in range(z) if not reach[np.arange(z) != b, b].any()]
    for a in isolated_out:
        findings.append(Finding("no-route", f"{where}: taz {zone_ids[a]!r}",
                                "no route by car from this zone to any other zone", fix))
    for b in isolated_in:
        findings.append(Finding("no-route", f"{where}: taz {zone_ids[b]!r}",
                                "no route by car from any other zone to this zone", fix))
    # the remaining missing pairs, one line per origin zone
    for a in range(z):
        if a in isolated_out:
            continue
        miss = [b for b in range(z) if not reach[a, b] and b not in isolated_in]
        if miss:
            names = ", ".join(repr(zone_ids[b]) for b in miss[:6]) + (", ..." if len(miss) > 6 else "")
            findings.append(Finding("no-route", f"{where}: taz {zone_ids[a]!r}",
                                    f"no route by car to {len(miss)} zone(s): {names}", fix))
    return findings


# ---------------------------------------------------------------------------------------------
# Entry points
# ---------------------------------------------------------------------------------------------


def check_network(scenario, net: sumolib.net.Net | None = None) -> list[Finding]:
    """All findings for ``scenario``'s ``[network]`` (``net``: that network, if already read).

    Raises :class:`InputError` only when there is nothing to check: no ``[network]`` with
    ``net`` and ``taz``, or a net or TAZ file that is missing or cannot be parsed.
    """
    info = getattr(scenario, "network", None) or {}
    if "net" not in info or "taz" not in info:
        raise InputError(scenario.source, "network", "a SUMO run needs [network] net = ... and taz = ...")
    net_path, taz_path = Path(info["net"]), Path(info["taz"])
    net = load_net(net_path) if net is None else net
    findings = check_traffic_lights(net_path, fixed_in=Path(scenario.source).parent)
    raw = _read_taz_lenient(taz_path)
    repartition = _partition_cmd(net_path, taz_path, len(raw))
    edge_findings, zones, flagged = _check_zone_edges(taz_path, raw, net, repartition)
    findings += edge_findings
    findings += _zone_map_finding(scenario, flagged, repartition)
    if zones:
        where = taz_path.name
        g = drivable_graph(net)
        findings += _dead_end_findings(where, zones, net, g, repartition)
        findings += _short_edge_findings(where, zones, net, repartition)
        findings += _route_findings(where, zones, g, repartition)
    return findings


def preflight(scenario) -> list[Finding]:
    """What ``validate`` runs before SUMO: :func:`check_network` (the caller stops on errors)."""
    return check_network(scenario)


def add_check_args(p: argparse.ArgumentParser) -> None:
    p.description = ("Check a scenario's network and zones before a SUMO run. Exit status: 0 no "
                     "problems (notes may be printed), 1 problems found, 2 bad input.")
    p.add_argument("scenario", help="scenario .toml or directory with a [network] (net, taz, zones_file)")
    p.add_argument("--notes", action="store_true", help="also print the notes (facts that need no fix)")


def run_check(args) -> int:
    from ..scenario import load_scenario

    from ..scenario import require_taxi_city

    scenario = load_scenario(args.scenario)
    require_taxi_city(scenario, "check")
    net = load_net(scenario.network["net"]) if "net" in (scenario.network or {}) else None
    findings = check_network(scenario, net)
    errors = [f for f in findings if f.level == ERROR]
    for f in findings:
        if f.level == ERROR or args.notes:
            print(f"check: {f}")
    notes = len(findings) - len(errors)
    tail = f", {notes} notes{'' if args.notes else ' (--notes shows them)'}" if notes else ""
    if errors:
        print(f"{len(errors)} findings{tail}")
        return 1
    n_zones = len(_read_taz_lenient(Path(scenario.network["taz"])))
    print(f"no findings: {Path(scenario.network['net']).name} ({len(net.getEdges(withInternal=False))} edges, "
          f"{len(net.getTrafficLights())} traffic lights, {n_zones} zones){tail}")
    return 0
