"""The zones sidecar JSON (``NAME.zones.json``): its one reader and its one writer.

``networks/build.py`` and ``cdec_sumo.sumo.partition`` write it next to a network
(:func:`cdec_sumo.sumo.network.write_zones_json`), the RL4AMOD importer without the SUMO
fields, both through :func:`write_zones_file`; the count model (:mod:`cdec_sumo.scenario`),
the SUMO side (:mod:`cdec_sumo.sumo.network`, :mod:`cdec_sumo.sumo.demand`) and the Rerun layout
all read it through :func:`read_zones_file`. Fields: ``zone_ids`` (unique strings),
``centroid_xy`` [Z, 2] m, ``adjacency`` (per zone the indices of zones one road connection
away), ``dist_m`` / ``time_s`` [Z, Z] (shortest distance, free-flow time; non-negative,
finite), and for the SUMO side ``boundary`` (a polyline per zone), ``edges`` (zone id -> edge
ids, each edge in one zone) and ``rep_edge`` (one edge of each zone). Unknown keys are refused.

Imports numpy and :mod:`cdec_sumo.config` only: reading zones never loads SUMO.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import Table
from .errors import InputError

FORMAT = "cdec_sumo.zones"
VERSION = 1
MODEL_FIELDS = ("zone_ids", "centroid_xy", "adjacency", "dist_m", "time_s")
SUMO_FIELDS = ("boundary", "edges", "rep_edge")
KNOWN = ("format", "version") + MODEL_FIELDS + SUMO_FIELDS


@dataclass
class ZonesFile:
    """A checked zones sidecar. The SUMO fields are None where the file has none."""

    zone_ids: list[str]
    centroid_xy: np.ndarray  # [Z, 2] m
    adjacency: list[list[int]]  # as written: sorted neighbour indices, no self
    dist_m: np.ndarray  # [Z, Z]
    time_s: np.ndarray  # [Z, Z]
    boundary: list[list[list[float]]] | None
    edges: dict[str, list[str]] | None
    rep_edge: list[str] | None


def read_zones_file(path: str | os.PathLike, sumo: bool = False) -> ZonesFile:
    """Read and check a zones sidecar; ``sumo=True`` also requires boundary, edges and rep_edge."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "zones file not found")
    try:
        doc = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError, OSError) as exc:
        raise InputError(path, None, f"not valid JSON: {str(exc).splitlines()[0]}") from None
    if not isinstance(doc, dict):
        raise InputError(path, None, "top level must be a JSON object")
    t = Table(path, doc).keys(KNOWN)
    t.text("format", FORMAT, choices=[FORMAT])
    t.integer("version", VERSION, lo=VERSION, hi=VERSION)
    for name in MODEL_FIELDS + (SUMO_FIELDS if sumo else ()):
        if not t.has(name):
            raise t.error(name, "missing field")

    zone_ids = t.items("zone_ids")
    if not zone_ids or not all(isinstance(z, str) and z for z in zone_ids):
        raise t.error("zone_ids", "must be a non-empty list of non-empty strings")
    if len(set(zone_ids)) != len(zone_ids):
        dup = next(z for z in zone_ids if zone_ids.count(z) > 1)
        raise t.error("zone_ids", f"duplicate zone id {dup!r}")
    n = len(zone_ids)

    def matrix(name: str, shape: tuple[int, int], nonneg: bool) -> np.ndarray:
        try:
            arr = np.asarray(doc[name], dtype=float)
        except (TypeError, ValueError):
            raise t.error(name, "must be an array of numbers") from None
        if arr.shape != shape:
            raise t.error(name, f"expected shape {list(shape)} for {n} zones, got {list(arr.shape)}")
        if not np.isfinite(arr).all():
            raise t.error(name, "contains non-finite values")
        if nonneg and (arr < 0).any():
            i, j = map(int, np.argwhere(arr < 0)[0])
            raise t.error(f"{name}[{i}][{j}]", f"negative value {arr[i, j]:g}")
        return arr

    centroid_xy = matrix("centroid_xy", (n, 2), nonneg=False)
    dist_m = matrix("dist_m", (n, n), nonneg=True)
    time_s = matrix("time_s", (n, n), nonneg=True)

    adjacency = t.items("adjacency")
    if len(adjacency) != n:
        raise t.error("adjacency", f"must be a list of {n} neighbour lists")
    for i, row in enumerate(adjacency):
        if not isinstance(row, list) or not all(
                isinstance(j, int) and not isinstance(j, bool) and 0 <= j < n and j != i for j in row):
            raise t.error(f"adjacency[{i}]", f"must list zone indices in 0..{n - 1} other than {i}")

    boundary = edges = rep_edge = None
    if t.has("boundary"):
        boundary = t.items("boundary")
        if len(boundary) != n:
            raise t.error("boundary", f"must be a list of {n} polylines")
        for i, poly in enumerate(boundary):
            try:
                arr = np.asarray(poly, dtype=float)
            except (TypeError, ValueError):
                raise t.error(f"boundary[{i}]", "must be a list of [x, y] points") from None
            if arr.ndim != 2 or arr.shape[1] != 2 or not np.isfinite(arr).all():
                raise t.error(f"boundary[{i}]", "must be a list of finite [x, y] points")
        boundary = [[[float(p[0]), float(p[1])] for p in poly] for poly in boundary]
    if t.has("edges"):
        edges = t.any("edges")
        if not isinstance(edges, dict) or set(edges) != set(zone_ids):
            raise t.error("edges", "must map exactly the zone ids to edge lists")
        seen: dict[str, str] = {}
        for zid in zone_ids:
            lst = edges[zid]
            if not isinstance(lst, list) or not lst or not all(isinstance(e, str) for e in lst):
                raise t.error(f"edges[{zid}]", "must be a non-empty list of edge ids")
            for e in lst:
                if e in seen:
                    raise t.error(f"edges[{zid}]", f"edge {e!r} is already in zone {seen[e]!r}")
                seen[e] = zid
        edges = {zid: list(edges[zid]) for zid in zone_ids}
    if t.has("rep_edge"):
        rep_edge = t.items("rep_edge")
        if len(rep_edge) != n:
            raise t.error("rep_edge", f"must list {n} edge ids")
        for zid, e in zip(zone_ids, rep_edge):
            if edges is not None and e not in edges[zid]:
                raise t.error("rep_edge", f"{e!r} is not an edge of zone {zid!r}")
    return ZonesFile(list(zone_ids), centroid_xy, [list(r) for r in adjacency], dist_m, time_s,
                     boundary, edges, None if rep_edge is None else list(rep_edge))


def write_zones_file(path: str | os.PathLike, zone_ids, centroid_xy, adjacency, dist_m, time_s,
                     boundary=None, edges=None, rep_edge=None) -> Path:
    """Write a zones sidecar (floats rounded to 1e-3: millimetres and milliseconds); the SUMO
    fields only where given."""
    def r(x) -> float:
        return round(float(x), 3)

    doc = {"format": FORMAT, "version": VERSION, "zone_ids": list(zone_ids),
           "centroid_xy": [[r(x), r(y)] for x, y in np.asarray(centroid_xy)],
           "adjacency": [[int(j) for j in row] for row in adjacency]}
    if boundary is not None:  # the fields in the order the committed files have them
        doc["boundary"] = [[[r(p[0]), r(p[1])] for p in poly] for poly in boundary]
    doc["dist_m"] = [[r(v) for v in row] for row in np.asarray(dist_m)]
    doc["time_s"] = [[r(v) for v in row] for row in np.asarray(time_s)]
    if edges is not None:
        doc["edges"] = {z: list(edges[z]) for z in zone_ids}
    if rep_edge is not None:
        doc["rep_edge"] = list(rep_edge)
    path = Path(path)
    path.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    return path


__all__ = ["ZonesFile", "read_zones_file", "write_zones_file", "FORMAT", "VERSION"]
