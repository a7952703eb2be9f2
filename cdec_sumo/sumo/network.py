"""SUMO road networks and their zones (TAZ): build, read, and summarise for the count model.

This module turns a SUMO network plus a zone assignment (a TAZ file) into what the abstract
zone "count" model needs, and writes it as a sidecar JSON so that model can run without
SUMO installed:

* :func:`build_grid_city` generates a grid city with SUMO's ``netgenerate`` and tiles it into
  square zones (``.net.xml``, ``.taz.xml`` and ``.zones.json``);
* :func:`load_net` / :func:`read_taz` read a network and a zone file, turning every problem a
  user can fix into one-line :class:`~cdec_sumo.errors.InputError`;
* :func:`zone_geometry` computes centroids, adjacency, borders and zone-to-zone shortest-path
  distance / free-flow time; :func:`write_zones_json` / :func:`read_zones_json` persist it.

Only edges that both passenger cars and taxis may use count as *drivable* (see
:func:`is_drivable`), so that a route planned for either vehicle class exists in SUMO.

Imports: numpy, scipy, sumolib and the standard library. It must NOT import libsumo / traci
(no running simulation is needed here) nor rerun / torch (kept light for the model side).
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import xml.etree.ElementTree as ET
import xml.sax
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import sumolib

from cdec_sumo.errors import InputError

# A zone edge must be usable by both classes: the fleet drives as "taxi", background traffic
# and many tools default to "passenger"; an edge only one of them may use would make a
# planned route fail for the other.
DRIVABLE_VCLASSES: tuple[str, ...] = ("passenger", "taxi")

# Dijkstra edge weights must be strictly positive: scipy drops explicit zeros from sparse
# graphs, which would silently delete zero-length (e.g. degenerate) connections.
_MIN_WEIGHT = 1e-3

ZONES_JSON_FORMAT = "cdec_sumo.zones"
ZONES_JSON_VERSION = 1


# ---------------------------------------------------------------------------------------------
# Small helpers shared with partition.py
# ---------------------------------------------------------------------------------------------


def sumo_binary(name: str) -> Path:
    """Path of a SUMO executable (``netgenerate``, ``netconvert``, ...) from the eclipse-sumo wheel."""
    import sumo  # the wheel package; only used to locate SUMO_HOME

    path = Path(sumo.SUMO_HOME) / "bin" / name
    if os.name == "nt":
        path = path.with_suffix(".exe")
    if not path.exists():
        raise InputError(path, None, f"SUMO executable {name!r} not found (is eclipse-sumo installed?)")
    return path


# netconvert options for an OpenStreetMap city (those of the LuST notice): roads passenger cars
# may use, no islands, guessed roundabouts, ramps and signals, joined junction clusters.
OSM_OPTIONS = ("--keep-edges.by-vclass", "passenger", "--remove-edges.isolated", "--geometry.remove",
               "--roundabouts.guess", "--ramps.guess", "--junctions.join", "--tls.guess-signals",
               "--tls.discard-simple", "--tls.join",
               # Vehicles cross junctions without junction-internal lanes: SUMO runs Luxembourg with
               # 1000 taxis and background traffic about twice as fast, and no taxi can be left
               # on (or be given a stop on) a lane inside a junction.
               "--no-internal-links")


def is_osm(path: str | os.PathLike) -> bool:
    """An OpenStreetMap extract (``.osm``, ``.osm.xml``, ``.osm.gz``, ...) rather than a SUMO network."""
    name = Path(path).name.lower()
    return any(name.endswith(s) for s in (".osm", ".osm.xml", ".osm.gz", ".osm.xml.gz"))


def convert_osm(osm: str | os.PathLike, net_path: str | os.PathLike) -> Path:
    """``net_path`` (``.net.xml.gz``) from an OSM extract with netconvert and :data:`OSM_OPTIONS`.

    Traffic lights with a link that never gets green (SUMO teleports the cars waiting there)
    are rebuilt with ``--tls.rebuild``. The same input gives the same bytes: no timestamp in the
    gzip header, none (nor this machine's paths) in netconvert's comment.
    """
    import gzip

    from .check import check_traffic_lights

    osm, net_path = Path(osm).resolve(), Path(net_path)
    if not osm.is_file():
        raise InputError(osm, None, "OpenStreetMap file not found")
    out = net_path.parent
    plain = out / f".{net_path.name}.tmp.net.xml"
    try:
        _netconvert(["--osm-files", str(osm), *OSM_OPTIONS, "-o", plain.name], osm, cwd=out)
        if check_traffic_lights(plain):
            _netconvert(["-s", plain.name, "--tls.rebuild", "-o", plain.name], osm, cwd=out)
            if check_traffic_lights(plain):
                raise InputError(osm, "tlLogic", "traffic lights without green remain after --tls.rebuild")
        text = plain.read_text()
    finally:
        plain.unlink(missing_ok=True)
    text = re.sub(r"generated on \S+ by", "generated by", text, count=1)
    text = text.replace(str(osm), osm.name, 1)
    tmp = out / f".{net_path.name}.tmp"
    with gzip.GzipFile(tmp, "wb", mtime=0) as dst:
        dst.write(text.encode())
    os.replace(tmp, net_path)
    return net_path


def _netconvert(args: list[str], source: Path, cwd: Path) -> None:
    cmd = [str(sumo_binary("netconvert")), *args, "--no-warnings", "true"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    if done.returncode != 0:
        lines = (done.stderr + done.stdout).splitlines()
        first = next((ln for ln in lines if ln.startswith("Error")), lines[-1] if lines else "failed")
        raise InputError(source, None, f"netconvert: {first.strip()}")


def is_drivable(edge: sumolib.net.edge.Edge) -> bool:
    """True for a normal (non-internal, non-connector) edge that passenger cars and taxis may use."""
    if edge.getFunction() != "":
        return False
    return all(edge.allows(vc) for vc in DRIVABLE_VCLASSES)


def edge_midpoint_xy(edge: sumolib.net.edge.Edge) -> tuple[float, float]:
    """Midpoint (metres) of the edge's lanes, halfway along each lane centre line.

    Lane shapes (not the edge's node-to-node line) are used on purpose: the two directions of
    a street lying exactly on a zone border then fall on opposite sides of it (each lane is
    offset to the right of the street axis), so a border street gives one direction to each
    zone instead of putting both on an arbitrary side of a float tie.
    """
    xs: list[float] = []
    ys: list[float] = []
    for lane in edge.getLanes():
        x, y = _polyline_point_at_fraction(lane.getShape(), 0.5)
        xs.append(x)
        ys.append(y)
    if not xs:  # an edge without lanes cannot come from SUMO, but stay robust
        x, y = _polyline_point_at_fraction(edge.getShape(), 0.5)
        return x, y
    return float(np.mean(xs)), float(np.mean(ys))


def _polyline_point_at_fraction(shape: Sequence[Sequence[float]], frac: float) -> tuple[float, float]:
    pts = np.asarray([(p[0], p[1]) for p in shape], dtype=float)
    if len(pts) == 1:
        return float(pts[0, 0]), float(pts[0, 1])
    seg_m = np.hypot(*(pts[1:] - pts[:-1]).T)
    total_m = float(seg_m.sum())
    if total_m <= 0.0:
        return float(pts[0, 0]), float(pts[0, 1])
    target_m = frac * total_m
    cum_m = np.concatenate([[0.0], np.cumsum(seg_m)])
    i = int(np.clip(np.searchsorted(cum_m, target_m, side="right") - 1, 0, len(seg_m) - 1))
    t = 0.0 if seg_m[i] == 0 else (target_m - cum_m[i]) / seg_m[i]
    p = pts[i] + t * (pts[i + 1] - pts[i])
    return float(p[0]), float(p[1])


def convex_hull(points: Iterable[Sequence[float]]) -> list[list[float]]:
    """Closed convex hull polygon (first point repeated last) of 2-D points, counter-clockwise."""
    pts = sorted({(float(p[0]), float(p[1])) for p in points})
    if len(pts) <= 2:
        return [list(p) for p in pts] + ([list(pts[0])] if pts else [])

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    hull = lower[:-1] + upper[:-1]
    return [list(p) for p in hull] + [list(hull[0])]


@dataclass
class DrivableGraph:
    """The drivable edges of a network as a directed graph whose *nodes are edges*.

    ``src[k] -> dst[k]`` means a vehicle on edge ``src[k]`` can continue onto edge ``dst[k]``
    (a connection that passenger cars and taxis may both take). Arrays are indexed like
    ``edge_ids``.
    """

    edge_ids: list[str]
    index: dict[str, int]
    src: np.ndarray  # int64 [M]
    dst: np.ndarray  # int64 [M]
    length_m: np.ndarray  # float [N]
    speed_mps: np.ndarray  # float [N]
    mid_xy: np.ndarray  # float [N, 2]

    @property
    def n(self) -> int:
        return len(self.edge_ids)

    def adjacency(self, weights: np.ndarray | None = None, keep: np.ndarray | None = None) -> scipy.sparse.csr_matrix:
        """Sparse [N, N] matrix of the transitions (optionally only those with ``keep``)."""
        src, dst = self.src, self.dst
        w = np.ones(len(src)) if weights is None else weights
        if keep is not None:
            src, dst, w = src[keep], dst[keep], w[keep]
        return scipy.sparse.csr_matrix((w, (src, dst)), shape=(self.n, self.n))


def drivable_graph(net: sumolib.net.Net, edge_ids: Iterable[str] | None = None) -> DrivableGraph:
    """Build the :class:`DrivableGraph` of ``net`` (restricted to ``edge_ids`` if given)."""
    if edge_ids is None:
        edges = [e for e in net.getEdges(withInternal=False) if is_drivable(e)]
    else:
        edges = [net.getEdge(eid) for eid in edge_ids]
    ids = [e.getID() for e in edges]
    index = {eid: i for i, eid in enumerate(ids)}
    pairs: set[tuple[int, int]] = set()
    for i, e in enumerate(edges):
        # A transition counts only if every drivable class may take some connection; a
        # connection closed to taxis would make a planned taxi route impossible in SUMO.
        targets: set | None = None
        for vc in DRIVABLE_VCLASSES:
            allowed = set(e.getAllowedOutgoing(vc).keys())
            targets = allowed if targets is None else targets & allowed
        for t in targets or ():
            j = index.get(t.getID())
            if j is not None:
                pairs.add((i, j))
    # sorted -> deterministic arrays; a set -> parallel connections (several lanes) collapse
    # to one transition, which matters because scipy sums duplicate sparse entries.
    ordered = sorted(pairs)
    src = np.asarray([p[0] for p in ordered], dtype=np.int64)
    dst = np.asarray([p[1] for p in ordered], dtype=np.int64)
    length_m = np.asarray([e.getLength() for e in edges], dtype=float)
    speed_mps = np.asarray([max(e.getSpeed(), 0.1) for e in edges], dtype=float)
    mid_xy = np.asarray([edge_midpoint_xy(e) for e in edges], dtype=float).reshape(-1, 2)
    return DrivableGraph(ids, index, src, dst, length_m, speed_mps, mid_xy)


def _net_label(net: sumolib.net.Net) -> str:
    """A name for error messages: the file :func:`load_net` read, else a generic label."""
    return getattr(net, "_cdec_source", "network")


# ---------------------------------------------------------------------------------------------
# Reading networks and TAZ files
# ---------------------------------------------------------------------------------------------


_NET_CACHE: dict[tuple, sumolib.net.Net] = {}


def load_net(net_path: str | os.PathLike) -> sumolib.net.Net:
    """Read a SUMO ``.net.xml`` (or ``.net.xml.gz``) without internal edges.

    The bridge, the zone checks and the Rerun map all need the network of one run; a parsed
    network is kept (per path, size and modification time) so it is read once. Callers treat
    it as read-only. Raises :class:`InputError` (one line) for a missing, unparsable or
    edge-less file.
    """
    path = Path(net_path)
    if not path.is_file():
        raise InputError(path, None, "network file not found")
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if key not in _NET_CACHE:
        if len(_NET_CACHE) >= 4:
            _NET_CACHE.pop(next(iter(_NET_CACHE)))
        _NET_CACHE[key] = _read_net(path)
    return _NET_CACHE[key]


def _read_net(path: Path) -> sumolib.net.Net:
    try:
        net = sumolib.net.readNet(str(path), withInternal=False)
    # sumolib parses with xml.sax (or lxml if installed, whose errors derive from SyntaxError)
    # and converts attributes on the fly, so a broken file surfaces as any of these.
    except (xml.sax.SAXException, SyntaxError, OSError, ValueError, KeyError, TypeError,
            AttributeError, IndexError, EOFError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(path, None, f"cannot parse SUMO network: {reason}") from None
    if not net.getEdges(withInternal=False):
        raise InputError(path, None, "network has no edges (is this a SUMO .net.xml?)")
    net._cdec_source = str(path)  # remembered for error messages of later checks
    return net


def read_taz(taz_path: str | os.PathLike, net: sumolib.net.Net) -> dict[str, list[str]]:
    """Read a SUMO TAZ file into ``{zone_id: [edge_id, ...]}`` (file order).

    Edges come from the ``edges`` attribute and/or ``tazSource``/``tazSink`` children.
    Raises :class:`InputError` for an unparsable file, a TAZ without id or duplicated, an edge
    not in ``net`` or not drivable, an edge in two zones, an empty zone, or no zones at all.
    """
    zones, _shapes = read_taz_with_shapes(taz_path, net)
    return zones


def parse_taz_xml(path: Path) -> ET.Element:
    """The root element of a TAZ file; a missing or unparsable file is one-line :class:`InputError`."""
    if not path.is_file():
        raise InputError(path, None, "TAZ file not found")
    try:
        return ET.parse(path).getroot()
    except (ET.ParseError, OSError, UnicodeDecodeError) as exc:
        raise InputError(path, None, f"cannot parse TAZ XML: {str(exc).splitlines()[0]}") from None


def read_taz_with_shapes(
    taz_path: str | os.PathLike, net: sumolib.net.Net
) -> tuple[dict[str, list[str]], dict[str, list[list[float]]]]:
    """Like :func:`read_taz`, also returning each TAZ's ``shape`` polygon (absent -> not in dict)."""
    path = Path(taz_path)
    root = parse_taz_xml(path)
    zones: dict[str, list[str]] = {}
    shapes: dict[str, list[list[float]]] = {}
    owner: dict[str, str] = {}
    for taz in root.iter("taz"):
        zid = taz.get("id")
        if not zid:
            raise InputError(path, "taz.id", "a <taz> element has no id")
        if zid in zones:
            raise InputError(path, f"taz[{zid}]", "duplicate TAZ id")
        names = (taz.get("edges") or "").split()
        names += [c.get("id", "") for c in taz if c.tag in ("tazSource", "tazSink")]
        edges: list[str] = []
        for eid in names:
            if eid in edges:  # listed as both source and sink: one membership
                continue
            if not net.hasEdge(eid):
                raise InputError(path, f"taz[{zid}].edges", f"edge {eid!r} is not in the network")
            if not is_drivable(net.getEdge(eid)):
                raise InputError(path, f"taz[{zid}].edges",
                                 f"edge {eid!r} does not allow {'/'.join(DRIVABLE_VCLASSES)}")
            if eid in owner:
                raise InputError(path, f"taz[{zid}].edges",
                                 f"edge {eid!r} is already in zone {owner[eid]!r}")
            owner[eid] = zid
            edges.append(eid)
        if not edges:
            raise InputError(path, f"taz[{zid}].edges", "zone has no edges")
        zones[zid] = edges
        if taz.get("shape"):
            try:
                shapes[zid] = [[float(v) for v in p.split(",")[:2]] for p in taz.get("shape").split()]
            except ValueError:
                raise InputError(path, f"taz[{zid}].shape", "not a list of x,y points") from None
    if not zones:
        raise InputError(path, None, "no <taz> elements found")
    return zones, shapes


def write_taz(
    zones: dict[str, list[str]],
    net: sumolib.net.Net,
    path: str | os.PathLike,
    shapes: dict[str, Sequence[Sequence[float]]] | None = None,
) -> Path:
    """Write ``zones`` as a SUMO TAZ file; a zone's ``shape`` is ``shapes[zid]`` or its edges' hull."""
    path = Path(path)
    lines = ["<?xml version=\"1.0\" encoding=\"UTF-8\"?>", "<tazs>"]
    for zid, edge_ids in zones.items():
        shape = (shapes or {}).get(zid)
        if shape is None:
            shape = convex_hull(p for eid in edge_ids for lane in net.getEdge(eid).getLanes()
                                for p in lane.getShape())
        shape_s = " ".join(f"{x:.2f},{y:.2f}" for x, y in ((p[0], p[1]) for p in shape))
        lines.append(f'    <taz id="{zid}" shape="{shape_s}" edges="{" ".join(edge_ids)}"/>')
    lines.append("</tazs>")
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------------------------
# Zone geometry
# ---------------------------------------------------------------------------------------------


@dataclass
class ZoneGeometry:
    """Everything the count model needs to know about zones, in metres and seconds.

    ``dist_m[i, j]`` / ``time_s[i, j]`` run from the midpoint of zone i's representative edge
    to the midpoint of zone j's (shortest distance and fastest free-flow time respectively;
    junction crossing time is not counted). The diagonal is the mean intra-zone trip: the
    mean of the trips from the representative edge to every other zone edge and back.
    """

    zone_ids: list[str]
    centroid_xy: np.ndarray  # [Z, 2] mean of edge midpoints
    adjacency: list[list[int]]  # sorted neighbour indices (reachable by one connection)
    boundary: list[list[list[float]]]  # per zone a closed polyline [[x, y], ...]
    dist_m: np.ndarray  # [Z, Z]
    time_s: np.ndarray  # [Z, Z]
    edges: dict[str, list[str]]  # zone id -> edge ids
    rep_edge: list[str] = field(default_factory=list)  # representative edge per zone

    @property
    def n_zones(self) -> int:
        return len(self.zone_ids)

    def index(self, zone_id: str) -> int:
        return self.zone_ids.index(zone_id)


def zone_geometry(
    net: sumolib.net.Net,
    zones: dict[str, list[str]],
    shapes: dict[str, Sequence[Sequence[float]]] | None = None,
) -> ZoneGeometry:
    """Compute :class:`ZoneGeometry` of ``zones`` (as from :func:`read_taz`) on ``net``.

    Shortest paths run on the whole drivable network (a trip may leave its zones). ``shapes``
    gives border polygons (e.g. grid tiles); otherwise each border is the convex hull of the
    zone's lane shapes. Raises :class:`InputError` if some zone cannot reach another.
    """
    label = _net_label(net)
    zone_ids = list(zones)
    if not zone_ids:
        raise InputError(label, "zones", "no zones given")
    g = drivable_graph(net)
    zone_of = np.full(g.n, -1, dtype=np.int64)
    members: list[np.ndarray] = []
    for zi, zid in enumerate(zone_ids):
        idx = []
        for eid in zones[zid]:
            j = g.index.get(eid)
            if j is None:
                raise InputError(label, f"zones[{zid}]", f"edge {eid!r} is not a drivable edge of the network")
            if zone_of[j] >= 0:
                raise InputError(label, f"zones[{zid}]", f"edge {eid!r} is already in zone {zone_ids[zone_of[j]]!r}")
            zone_of[j] = zi
            idx.append(j)
        if not idx:
            raise InputError(label, f"zones[{zid}]", "zone has no edges")
        members.append(np.asarray(idx, dtype=np.int64))

    centroid_xy = np.stack([g.mid_xy[m].mean(axis=0) for m in members])

    # adjacency: one connection from a zone-i edge onto a zone-j edge
    zs, zd = zone_of[g.src], zone_of[g.dst]
    cross = (zs >= 0) & (zd >= 0) & (zs != zd)
    nbrs: list[set[int]] = [set() for _ in zone_ids]
    for a, b in zip(zs[cross].tolist(), zd[cross].tolist()):
        nbrs[a].add(b)
    adjacency = [sorted(s) for s in nbrs]

    # representative edge: the zone edge whose midpoint is nearest the centroid (ties -> order)
    rep = np.asarray([m[int(np.argmin(np.hypot(*(g.mid_xy[m] - c).T)))]
                      for m, c in zip(members, centroid_xy)], dtype=np.int64)

    # Edge-to-edge weights are half of each edge, so that path costs run midpoint to midpoint.
    half_len = g.length_m / 2.0
    half_time = half_len / g.speed_mps
    dist_m = _zone_matrix(g, half_len, rep, members)
    time_s = _zone_matrix(g, half_time, rep, members)
    bad = ~np.isfinite(dist_m) | ~np.isfinite(time_s)
    if bad.any():
        i, j = map(int, np.argwhere(bad)[0])
        raise InputError(label, f"zones[{zone_ids[j]}]",
                         f"not reachable from zone {zone_ids[i]!r} by car (network not strongly connected?)")

    if shapes is not None:
        boundary = [[[float(p[0]), float(p[1])] for p in shapes[z]] for z in zone_ids]
    else:
        boundary = [convex_hull(p for eid in zones[z] for lane in net.getEdge(eid).getLanes()
                                for p in lane.getShape()) for z in zone_ids]
    return ZoneGeometry(
        zone_ids=zone_ids,
        centroid_xy=centroid_xy,
        adjacency=adjacency,
        boundary=boundary,
        dist_m=dist_m,
        time_s=time_s,
        edges={z: list(zones[z]) for z in zone_ids},
        rep_edge=[g.edge_ids[r] for r in rep],
    )


def _zone_matrix(g: DrivableGraph, half_cost: np.ndarray, rep: np.ndarray, members: list[np.ndarray]) -> np.ndarray:
    """[Z, Z] midpoint-to-midpoint path costs between representative edges (diagonal: intra-zone mean)."""
    w = np.maximum(half_cost[g.src] + half_cost[g.dst], _MIN_WEIGHT)
    adj = g.adjacency(w)
    # one Dijkstra per zone forward and one on the reversed graph (trips *into* the rep edge)
    fwd = scipy.sparse.csgraph.dijkstra(adj, directed=True, indices=rep)
    bwd = scipy.sparse.csgraph.dijkstra(adj.T.tocsr(), directed=True, indices=rep)
    out = fwd[:, rep].copy()
    for zi, m in enumerate(members):
        others = m[m != rep[zi]]
        if len(others) == 0:
            # a one-edge zone: a trip inside it is on average half the edge
            out[zi, zi] = half_cost[rep[zi]]
        else:
            out[zi, zi] = 0.5 * (fwd[zi, others].mean() + bwd[zi, others].mean())
    return out


# ---------------------------------------------------------------------------------------------
# Zone sidecar JSON
# ---------------------------------------------------------------------------------------------


def _r(x: float) -> float:
    # millimetre / millisecond precision: plenty for a zone model, and keeps the file small
    return round(float(x), 3)


def write_zones_json(geometry: ZoneGeometry, path: str | os.PathLike) -> Path:
    """Write ``geometry`` as the zone sidecar JSON (floats rounded to 1e-3)."""
    path = Path(path)
    doc = {
        "format": ZONES_JSON_FORMAT,
        "version": ZONES_JSON_VERSION,
        "zone_ids": list(geometry.zone_ids),
        "centroid_xy": [[_r(x), _r(y)] for x, y in np.asarray(geometry.centroid_xy)],
        "adjacency": [[int(j) for j in row] for row in geometry.adjacency],
        "boundary": [[[_r(p[0]), _r(p[1])] for p in poly] for poly in geometry.boundary],
        "dist_m": [[_r(v) for v in row] for row in np.asarray(geometry.dist_m)],
        "time_s": [[_r(v) for v in row] for row in np.asarray(geometry.time_s)],
        "edges": {z: list(geometry.edges[z]) for z in geometry.zone_ids},
        "rep_edge": list(geometry.rep_edge),
    }
    path.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    return path


def read_zones_json(path: str | os.PathLike) -> ZoneGeometry:
    """Read a zone sidecar JSON written by :func:`write_zones_json` (every field checked by the one
    reader, :func:`cdec_sumo.zones_file.read_zones_file`)."""
    from ..zones_file import read_zones_file

    doc = read_zones_file(path, sumo=True)
    return ZoneGeometry(
        zone_ids=doc.zone_ids,
        centroid_xy=doc.centroid_xy,
        adjacency=doc.adjacency,
        boundary=doc.boundary,
        dist_m=doc.dist_m,
        time_s=doc.time_s,
        edges=doc.edges,
        rep_edge=doc.rep_edge,
    )


# ---------------------------------------------------------------------------------------------
# Grid city builder
# ---------------------------------------------------------------------------------------------


def build_grid_city(
    out_dir: str | os.PathLike,
    name: str,
    zones_x: int,
    zones_y: int,
    blocks_per_zone: int = 3,
    block_length_m: float = 200.0,
    lanes: int = 1,
    speed_mps: float = 13.89,
    seed: int = 0,
    junction_type: str = "traffic_light",
    internal_links: bool = True,
) -> tuple[Path, Path, Path]:
    """Generate a grid city and its square zones; return ``(net_path, taz_path, zones_path)``.

    The grid has ``(zones_x*blocks_per_zone+1) x (zones_y*blocks_per_zone+1)`` junctions
    ``block_length_m`` apart, two-way streets with ``lanes`` lanes per direction at
    ``speed_mps``. Zone ``z{row*zones_x+col}`` is the square tile of ``blocks_per_zone``
    blocks at (col, row) counted from the bottom-left; an edge belongs to the tile holding
    its midpoint. ``internal_links=False`` omits junction-internal lanes (much smaller files,
    vehicles cross junctions instantly). Output is deterministic for equal arguments.
    """
    for fname, value, low in (("zones_x", zones_x, 1), ("zones_y", zones_y, 1),
                              ("blocks_per_zone", blocks_per_zone, 1), ("lanes", lanes, 1)):
        if not isinstance(value, int) or value < low:
            raise InputError("build_grid_city", fname, f"must be an integer >= {low}, got {value!r}")
    if not (block_length_m > 10.0):
        raise InputError("build_grid_city", "block_length_m", f"must be > 10 m, got {block_length_m!r}")
    if not (speed_mps > 0.0):
        raise InputError("build_grid_city", "speed_mps", f"must be > 0, got {speed_mps!r}")
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise InputError("build_grid_city", "name", f"must be a plain file stem, got {name!r}")

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    net_path = out / f"{name}.net.xml"
    taz_path = out / f"{name}.taz.xml"
    zones_path = out / f"{name}.zones.json"
    nx = zones_x * blocks_per_zone + 1
    ny = zones_y * blocks_per_zone + 1

    args = [
        "--grid",
        "--grid.x-number", str(nx), "--grid.y-number", str(ny),
        "--grid.length", f"{block_length_m:g}",
        "--default.lanenumber", str(lanes),
        "--default.speed", f"{speed_mps:g}",
        "--default.junctions.type", junction_type,
        # U-turns stay allowed everywhere: a taxi that misses its pickup can turn back
        # instead of looping around a block, and no junction can become a trap.
        "--no-turnarounds", "false",
        "--seed", str(seed),
    ]
    if not internal_links:
        args += ["--no-internal-links", "true"]
    import sumo  # locate SUMO_HOME for the child (silences its XML-validation warning)

    env = dict(os.environ, SUMO_HOME=sumo.SUMO_HOME)
    cmd = [str(sumo_binary("netgenerate")), *args, "--output-file", str(net_path)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0 or not net_path.exists():
        msg = (proc.stderr or proc.stdout).strip().splitlines()
        raise InputError(net_path, None, f"netgenerate failed: {msg[-1] if msg else proc.returncode}")
    # netgenerate's header holds a timestamp and the absolute output path; replace it with a
    # stable one so the committed networks are byte-for-byte reproducible.
    text = net_path.read_text()
    # ("--" may not appear inside an XML comment, hence the stripped option names)
    header = "netgenerate " + " ".join(a.lstrip("-") for a in args)
    text = re.sub(r"<!-- generated on.*?-->", lambda _m: f"<!-- generated by cdec_sumo build_grid_city: {header} -->",
                  text, count=1, flags=re.S)
    net_path.write_text(text)

    net = load_net(net_path)
    tile_m = blocks_per_zone * block_length_m
    x0 = min(n.getCoord()[0] for n in net.getNodes())
    y0 = min(n.getCoord()[1] for n in net.getNodes())
    zone_ids = [f"z{i}" for i in range(zones_x * zones_y)]
    zones: dict[str, list[str]] = {z: [] for z in zone_ids}
    for edge in sorted(net.getEdges(withInternal=False), key=lambda e: e.getID()):
        if not is_drivable(edge):
            continue
        mx, my = edge_midpoint_xy(edge)
        # clamp: the outer streets' outer lanes lie just outside the outermost tiles
        col = min(max(int(math.floor((mx - x0) / tile_m)), 0), zones_x - 1)
        row = min(max(int(math.floor((my - y0) / tile_m)), 0), zones_y - 1)
        zones[zone_ids[row * zones_x + col]].append(edge.getID())
    shapes = {}
    for row in range(zones_y):
        for col in range(zones_x):
            ax, ay = x0 + col * tile_m, y0 + row * tile_m
            shapes[zone_ids[row * zones_x + col]] = [[ax, ay], [ax + tile_m, ay], [ax + tile_m, ay + tile_m],
                                                     [ax, ay + tile_m], [ax, ay]]
    write_taz(zones, net, taz_path, shapes)
    # re-read through the public reader so the written TAZ is validated like any user file
    zones = read_taz(taz_path, net)
    write_zones_json(zone_geometry(net, zones, shapes), zones_path)
    return net_path, taz_path, zones_path
