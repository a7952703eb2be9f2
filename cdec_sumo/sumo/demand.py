"""Zones as SUMO edges, passengers and the taxi fleet of one SUMO run, written as a route file.

* :func:`load_zone_map` reads a scenario's network and TAZ file into a :class:`ZoneMap`
  (zone -> drivable edges, edge -> zone, lengths, lane shapes) and checks that they are the
  zones the scenario's count model uses; every mismatch is a one-line
  :class:`~cdec_sumo.errors.InputError`.
* :func:`make_passengers` turns an integer OD table ``d[t, z, z'']`` (the same realisation
  the abstract model gets: ``TaxiDomain.sample_global``) into passengers: one SUMO person per
  trip with a taxi ride from a random edge of z to a random edge of z'', appearing at a
  uniform time inside period t.
* :func:`place_taxis` puts ``n_s(0)[z]`` taxis on edges of each zone z (spread over the
  zone's edges, never two on one spot, so all are inserted at t = 0).
* :func:`write_routes` writes both as a SUMO route file: a taxi vType
  (``has.taxi.device``), vehicles with ``line="taxi"``, persons with
  ``<ride ... lines="taxi"/>``, sorted by departure.

Imports numpy, pandas and sumolib (through :mod:`.network`); never libsumo / traci.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import pandas as pd
from sumolib.geomhelper import positionAtShapeOffset

from ..errors import InputError
from ..zones_file import read_zones_file
from .network import load_net, read_taz

TAXI_VTYPE = "taxi"
TAXI_VCLASS = "taxi"
# Shortest edge a taxi is inserted on, parks on, or a passenger rides from or to: a taxi
# (5 m) plus its gap (2.5 m) and room to stop. Shorter zone edges still count for the zone.
MIN_EDGE_M = 10.0
# Lane changing of taxis and background cars: a taxi given a new route mid-edge must reach its
# turning lane in dense traffic; with SUMO's defaults it could wait there until SUMO teleported
# it ("waited too long (wrong lane)", lux). lcImpatience makes a waiting driver accept ever
# smaller gaps (lcAssertive = 3 for all drivers instead caused collisions).
LANE_CHANGE = 'lcImpatience="1"'
PERSON_PREFIX = "p"
TAXI_PREFIX = "taxi"


@dataclass
class ZoneMap:
    """The zones of a scenario as SUMO edges. Zone indices follow ``scenario.zone_ids``."""

    zone_ids: list[str]
    edges: list[list[str]]  # [Z] drivable edges of each zone
    edge_zone: dict[str, int]
    length_m: dict[str, float]  # of each zone edge's stop lane
    shape: dict[str, list[tuple[float, float]]]  # the stop lane's centre line
    net_path: Path
    taz_path: Path
    usable: list[list[str]] = None  # [Z] zone edges of at least MIN_EDGE_M (all of them if none is)
    # lane index a taxi stops on, per zone edge: its first (rightmost) lane that allows taxis;
    # lane 0 of a street with a sidewalk or a bike lane is not one (SUMO refuses the stop)
    stop_lane: dict[str, int] = None

    def __post_init__(self):
        if self.stop_lane is None:
            self.stop_lane = {}
        if self.usable is None:
            self.usable = [[e for e in es if self.length_m[e] >= MIN_EDGE_M] or list(es) for es in self.edges]

    @property
    def n_zones(self) -> int:
        return len(self.zone_ids)

    def zone_of(self, edge: str) -> int:
        """Zone index of an edge, -1 for an edge outside every zone (e.g. a junction)."""
        return self.edge_zone.get(edge, -1)

    def position(self, edge: str, pos_m: float) -> tuple[float, float]:
        """x, y of a position along an edge (its stop lane)."""
        return positionAtShapeOffset(self.shape[edge], pos_m)

    def stop_pos(self, edge: str) -> float:
        """Where a repositioned taxi parks on an edge: near its end, as idle taxis do."""
        length = self.length_m[edge]
        return max(0.5 * length, length - 5.0)


def load_zone_map(scenario) -> ZoneMap:
    """Read and cross-check the network, TAZ file and zones sidecar of a network scenario."""
    net_info = getattr(scenario, "network", None) or {}
    if "net" not in net_info or "taz" not in net_info:
        raise InputError(scenario.source, "network", "a SUMO run needs [network] net = ... and taz = ...")
    net_path, taz_path = Path(net_info["net"]).resolve(), Path(net_info["taz"]).resolve()
    net = load_net(net_path)
    zones = read_taz(taz_path, net)
    want = list(scenario.zone_ids)
    if set(zones) != set(want):
        extra = sorted(set(zones) - set(want))
        missing = sorted(set(want) - set(zones))
        what = f"TAZ {extra[0]!r} is not a scenario zone" if extra else f"scenario zone {missing[0]!r} has no TAZ"
        raise InputError(taz_path, "taz", f"zones do not match the scenario's ({what})")
    sidecar = net_info.get("zones_file")
    if sidecar:
        # The count model's zones come from the sidecar JSON; the TAZ file must say the same.
        side_edges = read_zones_file(sidecar).edges or {}
        for z in want:
            if z in side_edges and set(side_edges[z]) != set(zones[z]):
                raise InputError(taz_path, f"taz[{z}].edges",
                                 f"differ from the scenario's zones file {Path(sidecar).name}")
    edges, edge_zone, length_m, shape, stop_lane = [], {}, {}, {}, {}
    for k, z in enumerate(want):
        edges.append(list(zones[z]))
        for e in zones[z]:
            edge_zone[e] = k
            lanes = net.getEdge(e).getLanes()
            lane = next((ln for ln in lanes if ln.allows(TAXI_VCLASS)), lanes[0])
            stop_lane[e] = lane.getIndex()
            length_m[e] = float(lane.getLength())
            shape[e] = [(float(p[0]), float(p[1])) for p in lane.getShape()]
    return ZoneMap(want, edges, edge_zone, length_m, shape, net_path, taz_path, stop_lane=stop_lane)


def make_passengers(zmap: ZoneMap, d: np.ndarray, period_s: float, rng: np.random.Generator,
                    start_s: float = 0.0) -> pd.DataFrame:
    """One row per passenger of the OD tables ``d`` [H, Z, Z] (int), sorted by departure.

    Columns: ``person`` (SUMO id), ``period``, ``origin``, ``destination`` (zone indices),
    ``from_edge``, ``to_edge``, ``depart_pos``, ``arrival_pos``, ``request_s``.
    """
    d = np.asarray(d)
    H, Z, _ = d.shape
    if Z != zmap.n_zones:
        raise ValueError(f"demand has {Z} zones, the zone map {zmap.n_zones}")
    if (d < 0).any() or not np.issubdtype(d.dtype, np.integer):
        raise ValueError("demand must be a non-negative integer OD table")
    t, o, dd = np.nonzero(d)
    reps = d[t, o, dd]
    t, o, dd = np.repeat(t, reps), np.repeat(o, reps), np.repeat(dd, reps)
    n = len(t)
    # departures strictly inside the period, on a 0.1 s grid
    request = start_s + (t + rng.uniform(0.01, 0.99, n)) * period_s
    request = np.round(request, 1)
    from_edge = np.empty(n, object)
    to_edge = np.empty(n, object)
    for k in range(n):
        src = zmap.usable[o[k]]
        dst = zmap.usable[dd[k]]
        a = src[rng.integers(len(src))]
        b = dst[rng.integers(len(dst))]
        while b == a and len(dst) > 1:  # a ride needs somewhere to go
            b = dst[rng.integers(len(dst))]
        from_edge[k], to_edge[k] = a, b
    lf = np.array([zmap.length_m[e] for e in from_edge]) if n else np.zeros(0)
    lt = np.array([zmap.length_m[e] for e in to_edge]) if n else np.zeros(0)
    df = pd.DataFrame({
        "period": t.astype(np.int64), "origin": o.astype(np.int64), "destination": dd.astype(np.int64),
        "from_edge": from_edge.astype(str), "to_edge": to_edge.astype(str),
        "depart_pos": np.round(lf * rng.uniform(0.1, 0.9, n), 2),
        "arrival_pos": np.round(lt * rng.uniform(0.1, 0.9, n), 2),
        "request_s": request,
    })
    df = df.sort_values("request_s", kind="stable").reset_index(drop=True)
    df.insert(0, "person", [f"{PERSON_PREFIX}{k}" for k in range(n)])
    return df


def place_taxis(zmap: ZoneMap, n_zone: np.ndarray, rng: np.random.Generator) -> pd.DataFrame:
    """``n_zone[z]`` taxis on edges of zone z: columns ``taxi``, ``zone``, ``edge``, ``pos``.

    Taxis of a zone go to distinct edges (of at least ``MIN_EDGE_M``) while there are edges
    left, then share edges at distinct positions, so every insertion at t = 0 finds room.
    """
    n_zone = np.asarray(n_zone, int)
    rows = []
    for z, count in enumerate(n_zone):
        edges = list(zmap.usable[z])
        order = rng.permutation(len(edges))
        per_edge = -(-count // len(edges)) if count else 0  # ceil
        for k in range(count):
            e = edges[order[k % len(edges)]]
            slot = k // len(edges)
            length = zmap.length_m[e]
            pos = length * (slot + 0.5) / max(per_edge, 1)
            rows.append((z, e, round(min(max(pos, 1.0), length - 1.0), 2)))
    df = pd.DataFrame(rows, columns=["zone", "edge", "pos"])
    df.insert(0, "taxi", [f"{TAXI_PREFIX}{k}" for k in range(len(df))])
    return df


def write_routes(path: str | Path, taxis: pd.DataFrame, passengers: pd.DataFrame,
                 speed_factor: float = 1.0, pickup_s: float = 10.0, dropoff_s: float = 30.0) -> Path:
    """Write the taxi fleet and the passengers as one SUMO route file (sorted by departure).

    ``pickup_s`` / ``dropoff_s``: how long a taxi stands to let a passenger in / out.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    q = quoteattr
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<routes>",
             f'    <vType id="{TAXI_VTYPE}" vClass="{TAXI_VCLASS}" speedFactor="{speed_factor:g}" speedDev="0.1" '
             f'{LANE_CHANGE}>',
             '        <param key="has.taxi.device" value="true"/>',
             f'        <param key="device.taxi.pickUpDuration" value="{pickup_s:g}"/>',
             f'        <param key="device.taxi.dropOffDuration" value="{dropoff_s:g}"/>', "    </vType>"]
    for row in taxis.itertuples(index=False):
        lines.append(f'    <vehicle id={q(row.taxi)} type="{TAXI_VTYPE}" depart="0" line="taxi" '
                     f'departPos="{row.pos:g}" departSpeed="0"><route edges={q(row.edge)}/></vehicle>')
    for row in passengers.itertuples(index=False):
        lines.append(f'    <person id={q(row.person)} depart="{row.request_s:.1f}" departPos="{row.depart_pos:g}">'
                     f'<ride from={q(row.from_edge)} to={q(row.to_edge)} arrivalPos="{row.arrival_pos:g}" '
                     f'lines="taxi"/></person>')
    lines.append("</routes>")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path


__all__ = ["ZoneMap", "load_zone_map", "make_passengers", "place_taxis", "write_routes"]
