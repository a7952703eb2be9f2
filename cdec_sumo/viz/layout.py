"""What a recording shows and where: entity paths, map geometry, colours and the blueprint.

One recording holds one root per simulator, ``model`` (the count model) and ``sumo`` (a SUMO
run), beside a shared static map::

    map/borders            static LineStrips3D: zone borders (tiles round the centroids of grid scenarios)
    map/roads              static LineStrips3D: the road network (network scenarios)
    map/zone_labels        static Points3D at the zone centroids, labelled with the zone ids
    <root>/zones/fill      Mesh3D: static triangles; vertex colours per period, by the supply-demand gap
    <root>/zones/<series>  Scalars, one instance (series line) per zone: SERIES
    <root>/flows           Arrows3D per period: n_sa between zone centroids, radius by count
    <root>/kpis/<kpi>      Scalars per period: KPIS
    <root>/vehicles        Points3D per observed SUMO step, class id = taxi state (STATE_NAMES)

Timelines: ``period`` (sequence; period t of episode e is ``e * H + t``, so episodes follow one
another) and ``sim_time_s`` (duration: simulated seconds, ``e * H * period_s`` added for
episode e). Map coordinates are kilometres, x east and y north; the map view looks straight
down. The supply-demand gap of a zone is ``incoming - demand`` (taxis that look for passengers
there in the period minus requests), scaled by the mean fleet per zone: red is a shortage,
blue a surplus.

Imports numpy; rerun only in the functions that log or build the blueprint (the map geometry is
computed where rerun is not loaded, see :mod:`cdec_sumo.viz.record`); sumolib (through
:mod:`cdec_sumo.sumo.network`) only to draw the roads of a network scenario.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb

APPLICATION_PREFIX = "cdec-sumo"  # of every recording's application id (letters, digits, "-" and "_")
SERIES = ("free", "incoming", "demand", "served", "unserved")
SERIES_TITLES = {"free": "free taxis", "incoming": "taxis looking (incoming)", "demand": "demand",
                 "served": "served", "unserved": "unserved"}
KPIS = ("revenue", "served_rate", "qos_penalty", "served", "unserved")
KPI_TITLES = {"revenue": "revenue per period", "served_rate": "served rate", "qos_penalty": "QoS penalty",
              "served": "served passengers", "unserved": "unserved passengers"}
# Taxi states as the bridge reports them (cdec_sumo.sumo.fleet: FREE, TO_PICKUP, OCCUPIED, REPOSITIONING).
STATE_NAMES = ("free", "to_pickup", "occupied", "repositioning")
STATE_COLORS = ((60, 220, 90), (255, 210, 0), (230, 60, 230), (0, 210, 255))
SIDE_COLORS = {"model": (255, 160, 40), "sumo": (80, 200, 255)}

SHORTAGE, BALANCED, SURPLUS = np.array((215, 48, 39.0)), np.array((120, 120, 120.0)), np.array((60, 110, 220.0))
FLOW_COLOR = (255, 190, 60)
BORDER_COLOR = (235, 235, 235)
ROAD_COLOR = (150, 150, 150)

# Heights of the map layers, as fractions of the zone size: later layers draw over earlier ones.
Z_FILL, Z_BORDER, Z_ROAD, Z_FLOW, Z_VEHICLE, Z_LABEL = 0.0, 0.004, 0.008, 0.02, 0.03, 0.04


def entity(root: str, *parts: str) -> str:
    return "/".join((root,) + parts)


# --------------------------------------------------------------------------- map geometry

@dataclass
class MapGeometry:
    """The static map of a scenario in kilometres."""

    zone_ids: list[str]
    centroid_km: np.ndarray  # [Z, 2]
    borders_km: list[np.ndarray]  # per zone a closed polyline [K, 2]
    roads_km: list[np.ndarray]  # per edge a polyline [K, 2]; empty without a network
    zone_size_km: float  # typical distance between neighbouring centroids
    fill_vertices: np.ndarray  # [V, 3] triangle corners of all zone fills
    fill_triangles: np.ndarray  # [T, 3] vertex indices
    fill_zone: np.ndarray  # [V] zone of each fill vertex

    @property
    def n_zones(self) -> int:
        return len(self.zone_ids)

    def extent_km(self) -> tuple[np.ndarray, np.ndarray]:
        pts = np.concatenate(self.borders_km + [self.centroid_km])
        return pts.min(0), pts.max(0)

    def layer(self, frac: float) -> float:
        """Height of a map layer in km."""
        return frac * self.zone_size_km


def map_geometry(scenario) -> MapGeometry:
    """Zone borders, roads and fill triangles of a scenario (network geometry where it has one)."""
    centroid = np.asarray(scenario.xy_km, float).reshape(-1, 2)
    size = _zone_size(centroid)
    roads: list[np.ndarray] = []
    zones_file = scenario.network.get("zones_file") if scenario.network else None
    if zones_file:
        from ..sumo.network import read_zones_json

        geo = read_zones_json(zones_file)
        borders = [_closed(np.asarray(b, float) / 1000.0) for b in geo.boundary]
        if scenario.network.get("net"):
            roads = road_strips_km(scenario.network["net"])
    else:
        h = size / 2.0
        square = np.array([[-h, -h], [h, -h], [h, h], [-h, h], [-h, -h]])
        borders = [c + square for c in centroid]
    verts, tris, zone = [], [], []
    for z, poly in enumerate(borders):
        ring = poly[:-1] if len(poly) > 1 and _same_point(poly[0], poly[-1]) else poly
        if len(ring) < 3:
            continue
        for tri in triangulate(ring):
            tris.append(np.asarray(tri) + len(verts))
        verts.extend(ring.tolist())
        zone.extend([z] * len(ring))
    v = np.full((len(verts), 3), Z_FILL * size, np.float32)
    if verts:
        v[:, :2] = verts
    return MapGeometry(
        zone_ids=list(scenario.zone_ids), centroid_km=centroid, borders_km=borders, roads_km=roads,
        zone_size_km=size, fill_vertices=v,
        fill_triangles=np.asarray(tris, np.uint32).reshape(-1, 3), fill_zone=np.asarray(zone, int),
    )


def _same_point(a, b) -> bool:
    """``np.allclose(a, b)`` of two points, without its per-call overhead."""
    return all(abs(x - y) <= 1e-8 + 1e-5 * abs(y) for x, y in zip(a, b))


def _zone_size(centroid: np.ndarray) -> float:
    if len(centroid) < 2:
        return 1.0
    d = np.sqrt(((centroid[:, None] - centroid[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    nearest = d.min(1)
    nearest = nearest[np.isfinite(nearest) & (nearest > 0)]
    return float(np.median(nearest)) if len(nearest) else 1.0


def _closed(poly: np.ndarray) -> np.ndarray:
    if len(poly) and not _same_point(poly[0], poly[-1]):
        poly = np.vstack([poly, poly[:1]])
    return poly


def road_strips_km(net_path: str) -> list[np.ndarray]:
    """One polyline per (non-internal) edge of a SUMO network, in km: its lanes' mean centre line."""
    from ..sumo.network import load_net

    net = load_net(net_path)
    return [_edge_shape(e) / 1000.0 for e in net.getEdges(withInternal=False)]


def _edge_shape(edge) -> np.ndarray:
    """``edge.getShape()`` [K, 2] (sumolib's segment-wise mean of the lane shapes) from the lane
    shapes the network reader already holds, without sumolib building every edge's shape."""
    lanes = edge.getLanes()
    if not lanes:
        return np.asarray(edge.getShape(), float)[:, :2]
    if len(lanes) % 2:  # sumolib takes the middle lane
        return np.asarray(lanes[len(lanes) // 2].getShape(), float)[:, :2]
    shapes = [np.asarray(lane.getShape(), float)[:, :2] for lane in lanes]
    k = min(len(p) for p in shapes)
    total = np.zeros((k, 2))
    for p in shapes:
        total += p[:k]
    return total / float(len(lanes))


def triangulate(ring: np.ndarray) -> list[tuple[int, int, int]]:
    """Ear clipping of a simple polygon ``ring`` [K, 2] (not closed) into triangles of its indices."""
    pts = np.asarray(ring, float)
    idx = list(range(len(pts)))
    area = 0.5 * sum(pts[i - 1, 0] * pts[i, 1] - pts[i, 0] * pts[i - 1, 1] for i in idx)
    if area < 0:
        idx.reverse()
    out = []

    def cross(a, b, c):
        return (pts[b, 0] - pts[a, 0]) * (pts[c, 1] - pts[a, 1]) - (pts[b, 1] - pts[a, 1]) * (pts[c, 0] - pts[a, 0])

    guard = 0
    while len(idx) > 3 and guard < 10 * len(pts) ** 2:
        guard += 1
        n = len(idx)
        for k in range(n):
            a, b, c = idx[k - 1], idx[k], idx[(k + 1) % n]
            if cross(a, b, c) <= 1e-15:
                continue  # reflex or flat corner: not an ear
            inside = any(cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0
                         for p in idx if p not in (a, b, c))
            if not inside:
                out.append((a, b, c))
                del idx[k]
                break
        else:  # degenerate polygon: fan out what is left
            break
    for k in range(1, len(idx) - 1):
        out.append((idx[0], idx[k], idx[k + 1]))
    return out


# --------------------------------------------------------------------------- colours

def gap_colors(gap: np.ndarray, scale: float) -> np.ndarray:
    """RGB [..., 3] uint8 of a supply-demand gap: red shortage, grey balanced, blue surplus."""
    t = np.clip(np.asarray(gap, float) / max(scale, 1e-9), -1.0, 1.0)[..., None]
    rgb = np.where(t < 0, BALANCED + (SHORTAGE - BALANCED) * -t, BALANCED + (SURPLUS - BALANCED) * t)
    return np.round(rgb).astype(np.uint8)


def zone_palette(n: int) -> np.ndarray:
    """Distinct series colours for n zones [n, 3] uint8 (hues spread by the golden ratio)."""
    import colorsys

    hues = (np.arange(n) * 0.61803398875) % 1.0
    return np.array([[round(255 * c) for c in colorsys.hsv_to_rgb(h, 0.65, 0.95)] for h in hues],
                    np.uint8).reshape(n, 3)


# --------------------------------------------------------------------------- static logging

def log_static_map(rec: rr.RecordingStream, geo: MapGeometry) -> None:
    """Borders, roads and zone labels, once."""
    import rerun as rr

    def lift(polys, height):
        # Strips of one length (grid networks: straight edges, square zones) go as one [K, L, 3]
        # array, which rerun converts at once instead of strip by strip.
        if len({len(p) for p in polys}) == 1:
            out = np.full((len(polys), len(polys[0]), 3), height, np.float32)
            out[:, :, :2] = np.stack(polys)
            return out
        return [np.column_stack([p, np.full(len(p), height)]).astype(np.float32) for p in polys]

    rec.log("map/borders", rr.LineStrips3D(lift(geo.borders_km, geo.layer(Z_BORDER)),
                                           radii=rr.components.Radius.ui_points(1.0), colors=BORDER_COLOR),
            static=True)
    if geo.roads_km:
        rec.log("map/roads", rr.LineStrips3D(lift(geo.roads_km, geo.layer(Z_ROAD)),
                                             radii=rr.components.Radius.ui_points(0.6), colors=ROAD_COLOR),
                static=True)
    labels = np.column_stack([geo.centroid_km, np.full(geo.n_zones, geo.layer(Z_LABEL))])
    rec.log("map/zone_labels", rr.Points3D(labels, labels=geo.zone_ids, radii=rr.components.Radius.ui_points(1.5),
                                           colors=BORDER_COLOR, show_labels=geo.n_zones <= 25),
            static=True)


def log_static_side(rec: rr.RecordingStream, geo: MapGeometry, root: str, vehicles: bool) -> None:
    """A simulator's static parts: fill triangles, series names and colours, vehicle state classes."""
    import rerun as rr

    rec.log(entity(root, "zones", "fill"),
            rr.Mesh3D(vertex_positions=geo.fill_vertices, triangle_indices=geo.fill_triangles), static=True)
    palette = zone_palette(geo.n_zones)
    for name in SERIES:
        rec.log(entity(root, "zones", name),
                rr.SeriesLines(names=geo.zone_ids, colors=palette, interpolation_mode="StepAfter"), static=True)
    # One radius / colour for all instances: the viewer repeats a single value over a batch.
    rec.log(entity(root, "flows"), rr.Arrows3D.from_fields(colors=[FLOW_COLOR]), static=True)
    side = SIDE_COLORS.get(root, (200, 200, 200))
    for name in KPIS:
        rec.log(entity(root, "kpis", name),
                rr.SeriesLines(names=[root], colors=[side], interpolation_mode="StepAfter"), static=True)
    if vehicles:
        rec.log(entity(root, "vehicles"), rr.Points3D.from_fields(radii=rr.components.Radius.ui_points(3.5)),
                static=True)
        rec.log(entity(root, "vehicles"), rr.AnnotationContext(
            [rr.ClassDescription(info=rr.AnnotationInfo(id=k, label=name, color=STATE_COLORS[k]))
             for k, name in enumerate(STATE_NAMES)]), static=True)


# --------------------------------------------------------------------------- blueprint

def blueprint(geo: MapGeometry, sides: list[str]) -> rrb.Blueprint:
    """Map views side by side on top, per-zone series (tabs) and KPIs below."""
    import rerun.blueprint as rrb

    lo, hi = geo.extent_km()
    centre = (lo + hi) / 2.0
    span = float(max(hi - lo)) if len(lo) else 1.0
    eye = rrb.EyeControls3D(kind="Orbital", position=[centre[0], centre[1], 1.1 * span],
                            look_target=[centre[0], centre[1], 0.0], eye_up=[0.0, 1.0, 0.0])
    maps = []
    for root in sides:
        contents = ["+ /map/**", f"+ /{root}/zones/fill", f"+ /{root}/flows", f"+ /{root}/vehicles"]
        maps.append(rrb.Spatial3DView(name=f"map ({root})", origin="/", contents=contents,
                                      eye_controls=eye, line_grid=False))
    series = []
    for root in sides:
        tabs = [rrb.TimeSeriesView(name=f"{SERIES_TITLES[s]} ({root})", origin=f"/{root}/zones/{s}")
                for s in ("free", "demand", "served", "unserved", "incoming")]
        series.append(rrb.Tabs(*tabs, name=f"per zone ({root})"))
    kpis = [rrb.TimeSeriesView(name=KPI_TITLES[k], origin="/", contents=[f"+ /{root}/kpis/{k}" for root in sides])
            for k in ("revenue", "served_rate", "qos_penalty")]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*maps),
            rrb.Horizontal(*series, rrb.Vertical(*kpis), column_shares=[2] * len(series) + [1]),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="period", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
