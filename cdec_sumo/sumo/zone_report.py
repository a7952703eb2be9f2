"""What a user needs to judge a zone partition: a per-zone table and a PNG map.

:func:`zone_summaries` gives, for each zone, its edge count, road length (km of edges, each
edge counted once whatever its lanes), centroid (the mean of edge midpoints, as in the zones
sidecar) and the zones it leads into by one connection; :func:`format_zone_table` prints them
as a fixed-width table. :func:`write_zone_map` draws the network with edges coloured by zone.

Imports: numpy, sumolib (via network.py), and matplotlib (Agg backend, only inside
:func:`write_zone_map`, so the table costs no plotting import). It must NOT import libsumo /
traci, nor rerun / torch.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sumolib

from cdec_sumo.errors import InputError
from cdec_sumo.sumo.network import DrivableGraph, _net_label, drivable_graph

__all__ = ["ZoneSummary", "zone_summaries", "format_zone_table", "write_zone_map"]

# Twelve well separated colours; zones sharing a border get different ones (greedy colouring).
_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
            "#e377c2", "#17becf", "#bcbd22", "#393b79", "#637939", "#843c39")


@dataclass(frozen=True)
class ZoneSummary:
    """One row of the per-zone table."""

    zone_id: str
    n_edges: int
    length_km: float  # sum of edge lengths
    centroid_x_m: float
    centroid_y_m: float
    neighbours: tuple[str, ...]  # zones an edge of this zone leads into, in zone order


def zone_summaries(g: DrivableGraph, zones: dict[str, list[str]]) -> list[ZoneSummary]:
    """Per-zone numbers of ``zones`` (edge ids of ``g``), in the order of ``zones``."""
    zone_ids = list(zones)
    zone_of = np.full(g.n, -1, dtype=np.int64)
    for zi, zid in enumerate(zone_ids):
        zone_of[[g.index[e] for e in zones[zid]]] = zi
    zs, zd = zone_of[g.src], zone_of[g.dst]
    cross = (zs >= 0) & (zd >= 0) & (zs != zd)
    leads_to: list[set[int]] = [set() for _ in zone_ids]
    for a, b in zip(zs[cross].tolist(), zd[cross].tolist()):
        leads_to[a].add(b)
    rows = []
    for zi, zid in enumerate(zone_ids):
        members = zone_of == zi
        x, y = g.mid_xy[members].mean(axis=0)
        rows.append(ZoneSummary(zid, int(members.sum()), float(g.length_m[members].sum()) / 1000.0,
                                float(x), float(y), tuple(zone_ids[j] for j in sorted(leads_to[zi]))))
    return rows


def format_zone_table(rows: list[ZoneSummary]) -> str:
    """Fixed-width text table, one line per zone, with a header line."""
    wid = max([4] + [len(r.zone_id) for r in rows])
    head = f"{'zone':<{wid}}  {'edges':>6}  {'km':>8}  {'x_m':>10}  {'y_m':>10}  neighbours"
    lines = [head]
    for r in rows:
        lines.append(f"{r.zone_id:<{wid}}  {r.n_edges:>6d}  {r.length_km:>8.2f}  {r.centroid_x_m:>10.1f}  "
                     f"{r.centroid_y_m:>10.1f}  {' '.join(r.neighbours) or '-'}")
    return "\n".join(lines)


def write_zone_map(net: sumolib.net.Net, zones: dict[str, list[str]], path: str | os.PathLike,
                   title: str | None = None) -> Path:
    """Draw ``zones`` on ``net`` as a PNG: zone edges coloured by zone, other edges grey,
    each zone id at its centroid; the title names the network and the counts."""
    import matplotlib

    matplotlib.use("Agg")  # files only: never needs a display
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    path = Path(path)
    rows = zone_summaries(drivable_graph(net), zones)
    colour = _colour_zones(rows)
    in_zone = {e for es in zones.values() for e in es}
    other = [_xy(e.getShape()) for e in net.getEdges(withInternal=False) if e.getID() not in in_zone]
    xs = np.concatenate([s[:, 0] for s in other] + [_xy(net.getEdge(e).getShape())[:, 0] for e in in_zone])
    ys = np.concatenate([s[:, 1] for s in other] + [_xy(net.getEdge(e).getShape())[:, 1] for e in in_zone])
    span_x, span_y = max(float(np.ptp(xs)), 1.0), max(float(np.ptp(ys)), 1.0)
    # about 10 inches on the long side, keeping the map's aspect ratio
    scale = 10.0 / max(span_x, span_y)
    fig, ax = plt.subplots(figsize=(max(span_x * scale, 4.0), max(span_y * scale, 4.0) + 0.6))
    if other:
        ax.add_collection(LineCollection(other, colors="#c8c8c8", linewidths=0.4, zorder=1))
    for row in rows:
        segs = [_xy(net.getEdge(e).getShape()) for e in zones[row.zone_id]]
        ax.add_collection(LineCollection(segs, colors=colour[row.zone_id], linewidths=1.0, zorder=2))
    for row in rows:
        ax.text(row.centroid_x_m, row.centroid_y_m, row.zone_id, ha="center", va="center", fontsize=8,
                zorder=3, bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": colour[row.zone_id], "alpha": 0.85})
    km = sum(r.length_km for r in rows)
    name = Path(_net_label(net)).name
    ax.set_title(title or f"{name}: {len(rows)} zones, {len(in_zone)} edges, {km:.1f} km of road")
    ax.set_xlim(float(xs.min()), float(xs.max()))
    ax.set_ylim(float(ys.min()), float(ys.max()))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=120)
    except OSError as exc:
        raise InputError(path, None, f"cannot write zone map: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return path


def _xy(shape) -> np.ndarray:
    return np.asarray([(p[0], p[1]) for p in shape], dtype=float)  # [P, 2]


def _colour_zones(rows: list[ZoneSummary]) -> dict[str, str]:
    """Greedy colouring, largest zones first, so that neighbouring zones differ where 12 colours allow."""
    touching: dict[str, set[str]] = {r.zone_id: set(r.neighbours) for r in rows}
    for r in rows:
        for nb in r.neighbours:
            touching[nb].add(r.zone_id)
    colour: dict[str, str] = {}
    for r in sorted(rows, key=lambda r: (-len(touching[r.zone_id]), r.zone_id)):
        used = {colour[nb] for nb in touching[r.zone_id] if nb in colour}
        free = [c for c in _PALETTE if c not in used]
        colour[r.zone_id] = free[0] if free else _PALETTE[len(colour) % len(_PALETTE)]
    return colour
