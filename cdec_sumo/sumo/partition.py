"""Partition any SUMO network into exactly k strongly connected, balanced zones (TAZ).

The count model assumes a vehicle can drive between any two edges of a zone without leaving
it, and between any two zones. This module produces such zones for an arbitrary network:

1. keep the drivable edges (see :func:`cdec_sumo.sumo.network.is_drivable`) of the largest
   strongly connected component of the edge graph; the rest (dead ends, one-way fragments,
   islands) cannot host a taxi that must come back, and are dropped (and counted);
2. seeds: k-means++ and Lloyd's k-means on edge midpoints weighted by edge length (fixed
   seed); zones are then *peeled* off what is left, outermost centre first, each aiming at
   the road left divided by the zones still to make; the last rest is the last zone;
3. peeling grows a zone from the edge nearest its centre: a cycle through it, then *ears*:
   the cheapest path that leaves the zone and comes back to it through edges still left
   (cost: the path's length plus how far from the seed it starts, which keeps zones
   compact). A strongly connected set plus such a path is strongly connected, so the zone
   stays strongly connected at every step. An ear is kept only if the rest stays strongly
   connected too (pieces it cuts off are taken along when the zone stays strongly
   connected with them), so no edge is ever left over;
4. count: while there are fewer than k zones (a peel found no cycle), the largest zone that
   can be cut is split in two by peeling half of it; InputError if none can be cut;
5. balance: while it lowers the largest/smallest km ratio (or removes a zone whose streets
   are only dead ends), the smallest zone is re-split together with a neighbour, or merged
   into one and the largest zone split instead.

Merging two zones keeps strong connectivity only if each leads into the other, so only such
"two-way" neighbours are merged. Everything is deterministic in ``seed``.

CLI: ``python -m cdec_sumo.sumo.partition NET --zones K --out DIR [--name NAME] [--seed S]``
writes ``DIR/NAME.taz.xml``, ``DIR/NAME.zones.json`` and ``DIR/NAME.zones.png`` and prints the
summary, the per-zone table and what ``cdec-sumo check`` finds (a network a SUMO run refuses is
known at once); bad input prints one line and exits with 2.

Imports: numpy, scipy, sumolib (via network.py), zone_report.py (matplotlib, for the map
only) and the standard library. It must NOT import libsumo / traci, nor rerun / torch.
"""

from __future__ import annotations

import argparse
import heapq
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import sumolib

from cdec_sumo.errors import InputError
from cdec_sumo.sumo.network import (
    _net_label,
    convert_osm,
    drivable_graph,
    is_osm,
    load_net,
    write_taz,
    write_zones_json,
    zone_geometry,
)
from cdec_sumo.sumo.zone_report import ZoneSummary, format_zone_table, write_zone_map, zone_summaries

__all__ = ["PartitionReport", "partition_network", "partition_network_report", "write_taz",
           "write_zone_map", "main"]

# Seed edges (nearest a centre first) tried before a zone is given up.
_SEED_TRIES = 4
# Rebalancing stops once the largest zone has at most this many times the road of the smallest.
_GOOD_RATIO = 1.5
# Above this largest/smallest km ratio the CLI notes the uneven zones (the starter fleet puts at
# least 5 taxis in a zone, and on a few hundred metres of road they have nowhere to circulate).
_UNEVEN_RATIO = 10.0
# Seed draws tried at most (each a whole partition; the most even one is kept).
_DRAWS = 6
# The starter scenario's fleet density. SUMO's Braunschweig game network (11 km of road, 6
# zones) at 40 taxis per zone (21 per km) jammed: 50-74 teleports, every moving policy served
# less than half the requests; at 60 taxis (5 per km) no teleport and repositioning paid.
STARTER_TAXIS_PER_KM = 5.0


# OpenStreetMap road types that only pass through (netconvert's ``highway.*`` edge types).
THROUGH_ROAD_TYPES = frozenset({"highway.motorway", "highway.motorway_link", "highway.trunk", "highway.trunk_link"})


@dataclass
class PartitionReport:
    """Result of :func:`partition_network_report`, with the numbers worth telling a user."""

    zones: dict[str, list[str]]
    k_requested: int
    n_drivable_edges: int  # drivable edges in the whole network
    n_dropped_edges: int  # drivable edges outside the largest strongly connected component
    per_zone: list[ZoneSummary] = field(default_factory=list)  # in the order of ``zones``

    @property
    def largest_km(self) -> float:
        return max(r.length_km for r in self.per_zone)

    @property
    def smallest_km(self) -> float:
        return min(r.length_km for r in self.per_zone)

    def summary(self) -> str:
        kept = self.n_drivable_edges - self.n_dropped_edges
        km = sum(r.length_km for r in self.per_zone)
        return (f"{len(self.zones)} zones (asked {self.k_requested}) over {kept} drivable edges, {km:.1f} km; "
                f"largest {self.largest_km:.2f} km, smallest {self.smallest_km:.2f} km "
                f"(ratio {self.largest_km / self.smallest_km:.2f}); "
                f"dropped {self.n_dropped_edges} edges outside the largest strongly connected component")

    def table(self) -> str:
        """Fixed-width per-zone table: edges, km of road, centroid, neighbour zones."""
        return format_zone_table(self.per_zone)


def partition_network(net: sumolib.net.Net, k: int, seed: int = 0) -> dict[str, list[str]]:
    """Exactly ``k`` zones ``{"z0": [edge_id, ...], ...}``, each strongly connected on its own edges.

    Every drivable edge of the largest strongly connected component is in exactly one zone;
    zone ids are ordered by centroid (south to north, then west to east). Raises
    :class:`InputError` if ``k`` is not a positive integer or the network cannot be cut into
    ``k`` strongly connected zones.
    """
    return partition_network_report(net, k, seed).zones


def partition_network_report(net: sumolib.net.Net, k: int, seed: int = 0) -> PartitionReport:
    """:func:`partition_network` plus the per-zone table and how many edges were dropped."""
    label = _net_label(net)
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
        raise InputError(label, "zones", f"must be a positive integer, got {k!r}")
    k = int(k)
    full = drivable_graph(net)
    if full.n == 0:
        raise InputError(label, None, "network has no edges that passenger cars and taxis may use")
    # Motorways carry taxis between zones but nobody gets in or out there: zones are made of
    # the other roads (unless the network has nothing else).
    street = [eid for eid in full.edge_ids if net.getEdge(eid).getType() not in THROUGH_ROAD_TYPES]
    if street and len(street) < full.n:
        full = drivable_graph(net, street)
    # largest strongly connected component of the drivable edge graph
    _, comp = scipy.sparse.csgraph.connected_components(full.adjacency(), directed=True, connection="strong")
    big = int(np.argmax(np.bincount(comp)))  # argmax: first of equal sizes -> deterministic
    keep_ids = [eid for eid, c in zip(full.edge_ids, comp) if c == big]
    if k > len(keep_ids):
        raise InputError(label, "zones", f"asked for {k} zones but only {len(keep_ids)} edges are usable "
                                         f"(the largest strongly connected part of the network)")
    g = drivable_graph(net, keep_ids)
    roads = _Roads.build(g.src, g.dst, g.length_m, g.mid_xy,
                         [(net.getEdge(e).getFromNode().getID(), net.getEdge(e).getToNode().getID())
                          for e in keep_ids])
    # The cut depends on the seed points; a few draws are tried and the most even kept (first
    # draw of the seed's stream first, so the result is deterministic in the seed). On
    # Luxembourg (16 zones) single draws gave largest/smallest road ratios from 1.35 to 30.
    best = None
    for attempt in range(_DRAWS):
        parts = _Partitioner(roads, np.random.default_rng(np.random.SeedSequence([seed, k, attempt])))
        labels = parts.rebalance(parts.reach_count(parts.grow(k), k, label))
        km = np.bincount(labels, weights=roads.length_m)
        ratio = float(km.max() / km.min())
        if best is None or ratio < best[0]:
            best = (ratio, labels)
        if ratio <= _GOOD_RATIO:
            break
    labels = best[1]

    # order zones by centroid, south-west first, for ids that read roughly like a map
    n_zones = int(labels.max()) + 1
    cent = np.stack([g.mid_xy[labels == z].mean(axis=0) for z in range(n_zones)])
    order = sorted(range(n_zones), key=lambda z: (round(float(cent[z, 1]), 3), round(float(cent[z, 0]), 3)))
    zones = {f"z{new}": [g.edge_ids[i] for i in np.flatnonzero(labels == old)] for new, old in enumerate(order)}
    return PartitionReport(zones, k, full.n, full.n - len(keep_ids), zone_summaries(g, zones))


# ---------------------------------------------------------------------------------------------
# The edge graph as Python lists (the searches below walk it one edge at a time)
# ---------------------------------------------------------------------------------------------


@dataclass
class _Roads:
    """Edges as nodes: ``succ[i]`` are the edges a vehicle on edge ``i`` may continue onto."""

    src: np.ndarray  # int64 [M]
    dst: np.ndarray  # int64 [M]
    succ: list[list[int]]
    pred: list[list[int]]
    length_m: np.ndarray  # [N]
    mid_xy: np.ndarray  # [N, 2]
    street: np.ndarray  # int64 [N, 2] junction numbers (from, to) of each edge

    @property
    def n(self) -> int:
        return len(self.succ)

    @classmethod
    def build(cls, src, dst, length_m, mid_xy, ends) -> _Roads:
        junction: dict = {}
        street = np.asarray([[junction.setdefault(a, len(junction)), junction.setdefault(b, len(junction))]
                             for a, b in ends], dtype=np.int64).reshape(-1, 2)
        return cls._from_arrays(np.asarray(src), np.asarray(dst), length_m, mid_xy, street)

    @classmethod
    def _from_arrays(cls, src, dst, length_m, mid_xy, street) -> _Roads:
        n = len(length_m)
        succ: list[list[int]] = [[] for _ in range(n)]
        pred: list[list[int]] = [[] for _ in range(n)]
        for a, b in zip(src.tolist(), dst.tolist()):
            succ[a].append(b)
            pred[b].append(a)
        return cls(src, dst, succ, pred, length_m, mid_xy, street)

    def sub(self, nodes: np.ndarray) -> _Roads:
        """The subgraph induced by ``nodes`` (sorted indices), indexed 0..len(nodes)-1."""
        local = np.full(self.n, -1, dtype=np.int64)
        local[nodes] = np.arange(len(nodes))
        keep = (local[self.src] >= 0) & (local[self.dst] >= 0)
        return _Roads._from_arrays(local[self.src[keep]], local[self.dst[keep]], self.length_m[nodes],
                                   self.mid_xy[nodes], self.street[nodes])

    def adjacency(self, keep: np.ndarray | None = None) -> scipy.sparse.csr_matrix:
        src, dst = (self.src, self.dst) if keep is None else (self.src[keep], self.dst[keep])
        return scipy.sparse.csr_matrix((np.ones(len(src)), (src, dst)), shape=(self.n, self.n))


# ---------------------------------------------------------------------------------------------
# Growing, splitting and rebalancing zones
# ---------------------------------------------------------------------------------------------


class _Partitioner:
    """Steps 2-5 of the module docstring on one network; ``rng`` is the only source of chance."""

    def __init__(self, roads: _Roads, rng: np.random.Generator):
        self.roads = roads
        self.rng = rng

    # steps 2-4 ------------------------------------------------------------------------------

    def grow(self, k: int) -> np.ndarray:
        """Labels 0..Z-1 (Z <= k) of strongly connected zones peeled one by one off the network."""
        h = self.roads
        labels = np.zeros(h.n, dtype=np.int64)
        if k == 1:
            return labels
        centres = _kmeans_centres(h.mid_xy, h.length_m, k, self.rng)
        # outermost centres first: each zone is peeled off the rim of what is left
        middle = np.average(h.mid_xy, axis=0, weights=h.length_m)
        order = np.argsort(-np.hypot(*(centres - middle).T), kind="stable")
        rest = np.ones(h.n, dtype=bool)
        made = 0
        for i, c in enumerate(centres[order[:-1]].tolist()):
            zone = self._peel_near(rest, c, float(h.length_m[rest].sum()) / (k - i))
            if zone is not None:
                made += 1
                labels[zone] = made
                rest &= ~zone
        _, labels = np.unique(labels, return_inverse=True)  # the rest is zone 0
        return labels.astype(np.int64)

    def _peel_near(self, members: np.ndarray, xy, target_m: float) -> np.ndarray | None:
        """:func:`_peel` from the edge of ``members`` nearest ``xy``, trying the next nearest if it fails."""
        h = self.roads
        cand = np.flatnonzero(members)
        near = cand[np.argsort(np.hypot(*(h.mid_xy[cand] - np.asarray(xy)).T), kind="stable")]
        for seed in near[:_SEED_TRIES].tolist():
            zone = _peel(h, members, seed, target_m)
            if zone is not None and zone.sum() < members.sum():
                return zone
        return None

    def split(self, labels: np.ndarray, z: int) -> np.ndarray | None:
        """``labels`` with zone ``z`` cut into two strongly connected zones, or None if it would not cut."""
        h = self.roads
        members = labels == z
        if members.sum() < 2:
            return None
        nodes = np.flatnonzero(members)
        centres = _kmeans_centres(h.mid_xy[nodes], h.length_m[nodes], 2, self.rng)
        for c in centres.tolist():
            zone = self._peel_near(members, c, float(h.length_m[members].sum()) / 2.0)
            if zone is not None:
                out = labels.copy()
                out[zone] = labels.max() + 1
                return out
        return None

    # step 5 ---------------------------------------------------------------------------------

    def reach_count(self, labels: np.ndarray, k: int, label: str) -> np.ndarray:
        """Split the largest splittable zone until there are k zones (InputError if none splits)."""
        unsplittable: set[tuple[int, ...]] = set()  # zones (as edge tuples) known not to cut
        while labels.max() + 1 < k:
            km = np.bincount(labels, weights=self.roads.length_m)
            for z in np.argsort(-km, kind="stable").tolist():
                key = tuple(np.flatnonzero(labels == z).tolist())
                if key in unsplittable:
                    continue
                new = self.split(labels, z)
                if new is not None:
                    labels = new
                    break
                unsplittable.add(key)
            else:
                raise InputError(label, "zones", f"asked for {k} zones but the network's strongly connected "
                                                 f"structure allows only {labels.max() + 1} here (every zone is "
                                                 f"a loop that cannot be cut into two strongly connected parts)")
        return labels

    def rebalance(self, labels: np.ndarray) -> np.ndarray:
        """Improve the largest/smallest km ratio (and remove dead-end zones) keeping the count."""
        n_zones = int(labels.max()) + 1
        if n_zones == 1:
            return labels
        score = self._score(labels)
        for _ in range(4 * n_zones):
            if score[0] == 0 and score[1] <= _GOOD_RATIO:
                break
            best = None
            for cand in self._moves(labels):
                s = self._score(cand)
                if s < score and (best is None or s < best[0]):
                    best = (s, cand)
            if best is None:
                break
            score, labels = best
        return labels

    def _moves(self, labels: np.ndarray):
        """Candidate relabellings around the worst zone (a dead-end zone, else the smallest)."""
        km = np.bincount(labels, weights=self.roads.length_m)
        stubs = [z for z in range(len(km)) if self._is_stub(labels == z)]
        worst = min(stubs, key=lambda z: (km[z], z)) if stubs else int(np.argmin(km))
        both = self._two_way_neighbours(labels, worst)
        # re-split the worst zone together with a neighbour (largest neighbours first)
        for b in sorted(both, key=lambda b: (-km[b], b))[:3]:
            merged = _merge(labels, worst, b)
            new = self.split(merged, int(merged[np.flatnonzero(labels == b)[0]]))
            if new is not None:
                yield new
        # merge it into its smallest neighbour and split the largest zone instead
        if both:
            b = min(both, key=lambda b: (km[b], b))
            merged = _merge(labels, worst, b)
            mkm = np.bincount(merged, weights=self.roads.length_m)
            new = self.split(merged, int(np.argmax(mkm)))
            if new is not None:
                yield new

    def _two_way_neighbours(self, labels: np.ndarray, z: int) -> list[int]:
        a, b = labels[self.roads.src], labels[self.roads.dst]
        out = set(b[(a == z) & (b != z)].tolist())
        back = set(a[(b == z) & (a != z)].tolist())
        return sorted(out & back)

    def _score(self, labels: np.ndarray) -> tuple[int, float, float]:
        """(dead-end zones, largest/smallest km, spread): lower is better."""
        km = np.bincount(labels, weights=self.roads.length_m)
        n_stubs = sum(self._is_stub(labels == z) for z in range(len(km)))
        return n_stubs, float(km.max() / km.min()), float(km.std() / km.mean())

    def _is_stub(self, members: np.ndarray) -> bool:
        """True if the zone's streets contain no loop: it is one or more dead ends (a tree).

        Streets are junction pairs (both directions of a road are one street); a street graph
        is a forest exactly when streets = junctions - components.
        """
        ends = self.roads.street[members]
        streets = {(min(a, b), max(a, b)) for a, b in ends.tolist() if a != b}
        junctions, inverse = np.unique(ends, return_inverse=True)
        inverse = inverse.reshape(-1, 2)
        if len(streets) == 0:
            return True
        adj = scipy.sparse.csr_matrix((np.ones(len(inverse)), (inverse[:, 0], inverse[:, 1])),
                                      shape=(len(junctions), len(junctions)))
        n_comp, _ = scipy.sparse.csgraph.connected_components(adj, directed=False)
        return len(streets) == len(junctions) - n_comp


def _merge(labels: np.ndarray, a: int, b: int) -> np.ndarray:
    """Labels with zone ``a`` joined to zone ``b``, renumbered 0..Z-2 in order."""
    out = np.where(labels == a, b, labels)
    _, out = np.unique(out, return_inverse=True)
    return out.astype(np.int64)


def _kmeans_centres(xy: np.ndarray, w: np.ndarray, k: int, rng: np.random.Generator,
                    iters: int = 50) -> np.ndarray:
    """k centres [k, 2]: k-means++ seeding then Lloyd's iterations, points weighted by ``w``."""
    n = len(xy)
    w = np.maximum(w, 1e-9)
    centres = np.empty((k, 2))
    centres[0] = xy[rng.choice(n, p=w / w.sum())]
    d2 = ((xy - centres[0]) ** 2).sum(axis=1)
    for c in range(1, k):
        p = w * d2
        # all remaining points coincide with centres: any point will do
        i = int(rng.choice(n, p=p / p.sum())) if p.sum() > 0 else int(rng.integers(n))
        centres[c] = xy[i]
        d2 = np.minimum(d2, ((xy - centres[c]) ** 2).sum(axis=1))
    labels = np.full(n, -1, dtype=np.int64)
    for _ in range(iters):
        new = np.argmin(((xy[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2), axis=1)  # [N]
        if np.array_equal(new, labels):
            break
        labels = new
        for c in range(k):
            m = labels == c
            if m.any():  # an empty cluster keeps its centre
                centres[c] = (xy[m] * w[m, None]).sum(axis=0) / w[m].sum()
    return centres


def _peel(h: _Roads, members: np.ndarray, seed: int, target_m: float) -> np.ndarray | None:
    """Edges (bool [N]) of a zone grown from ``seed`` inside ``members`` up to about ``target_m`` of road.

    The zone starts as a cycle through the seed and grows by ears (see the module docstring);
    an ear is kept only if the rest of ``members`` stays strongly connected, else its first
    edge is barred and the next cheapest ear is tried. None if no cycle through the seed
    leaves a strongly connected rest.
    """
    owner = np.where(members, -1, -2)  # -1: free to take, 0: the zone, -2: not ours, -3: barred
    length = h.length_m.tolist()
    seed_xy = h.mid_xy[seed]
    owner[seed] = 0
    frontier = {v for v in h.succ[seed] if owner[v] == -1}
    zone_m = length[seed]
    grown = False
    while zone_m < target_m or not grown:
        frontier = {v for v in frontier if owner[v] == -1}
        ear = _cheapest_ear(h, owner, 0, frontier, seed_xy, length)
        if ear is None:
            break
        owner[ear] = 0
        cut_off = _cut_off(h, (owner == -1) | (owner == -3))
        if len(cut_off):
            # the ear cut pieces off the rest: take them too if the zone stays strongly connected
            owner[cut_off] = 0
            if _strongly_connected(h, owner == 0):
                ear = ear + cut_off.tolist()
            else:
                owner[cut_off] = -1
                owner[ear] = -1
                owner[ear[-1]] = -3  # the ear's first edge: the path starts there
                continue
        grown = True
        owner[owner == -3] = -1  # the zone changed: barred ears may fit now
        zone_m += sum(length[e] for e in ear)
        frontier.update(v for e in np.flatnonzero(owner == 0).tolist() for v in h.succ[e] if owner[v] == -1)
    return owner == 0 if grown else None


def _cut_off(h: _Roads, nodes: np.ndarray) -> np.ndarray:
    """Edges of ``nodes`` (bool [N]) outside their largest strongly connected component (empty if none)."""
    keep = nodes[h.src] & nodes[h.dst]
    _, comp = scipy.sparse.csgraph.connected_components(h.adjacency(keep), directed=True, connection="strong")
    idx = np.flatnonzero(nodes)
    if len(idx) == 0:
        return idx
    sel = comp[idx]
    return idx[sel != np.argmax(np.bincount(sel))]


def _strongly_connected(h: _Roads, nodes: np.ndarray) -> bool:
    """True if the edges ``nodes`` (bool [N], not empty) are strongly connected on their own."""
    keep = nodes[h.src] & nodes[h.dst]
    _, comp = scipy.sparse.csgraph.connected_components(h.adjacency(keep), directed=True, connection="strong")
    sel = comp[nodes]
    return bool(len(sel)) and bool((sel == sel[0]).all())


def _cheapest_ear(h: _Roads, owner: np.ndarray, z: int, frontier: set[int], seed_xy: np.ndarray,
                  length: list[float]) -> list[int] | None:
    """Unassigned edges of the cheapest path zone z -> ... -> zone z, or None if there is none.

    Multi-source Dijkstra from the unassigned edges zone z leads into; a path's cost is its
    length plus the distance from the seed to where it starts (compact zones).
    """
    if not frontier:
        return None
    starts = sorted(frontier)
    off = np.hypot(*(h.mid_xy[starts] - seed_xy).T).tolist()
    dist: dict[int, float] = {}
    parent: dict[int, int] = {}
    heap = []
    for v, o in zip(starts, off):
        dist[v] = o + length[v]
        parent[v] = -1
        heap.append((dist[v], v))
    heapq.heapify(heap)
    done: set[int] = set()
    while heap:
        d, u = heapq.heappop(heap)
        if u in done:
            continue
        done.add(u)
        if any(owner[w] == z for w in h.succ[u]):
            path = [u]
            while parent[path[-1]] != -1:
                path.append(parent[path[-1]])
            return path
        for w in h.succ[u]:
            if owner[w] == -1:
                nd = d + length[w]
                if nd < dist.get(w, math.inf):
                    dist[w] = nd
                    parent[w] = u
                    heapq.heappush(heap, (nd, w))
    return None


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad command line as one InputError line, not a usage block."""

    def error(self, message: str):
        raise InputError("command line", None, message)


def _net_stem(path: Path) -> str:
    name = path.name
    for suffix in (".net.xml.gz", ".net.xml", ".osm.xml.gz", ".osm.xml", ".osm.gz", ".osm", ".xml.gz", ".xml", ".gz"):
        if name.endswith(suffix) and len(name) > len(suffix):
            return name[: -len(suffix)]
    return path.stem


def _starter_scenario(path: Path, name: str, net_path: Path, report: PartitionReport) -> Path:
    """``scenario.toml`` next to the zones: the two zones nearest the centre as business zones,
    the farthest third as residential; ``STARTER_TAXIS_PER_KM`` taxis per km of zone road (at
    least 5, at most 40 per zone) and 0.7 trips per period per taxi."""
    from cdec_sumo.scenario import scenario_template

    ids = list(report.zones)
    xy = np.array([[r.centroid_x_m, r.centroid_y_m] for r in report.per_zone])
    km = np.array([r.length_km for r in report.per_zone])
    centre = (xy * km[:, None]).sum(0) / km.sum()
    order = [ids[i] for i in np.argsort(((xy - centre) ** 2).sum(1), kind="stable")]
    n_res = max(1, len(ids) // 3)
    business, residential = order[: min(2, len(ids))], order[::-1][:n_res]
    residential = [z for z in residential if z not in business]
    try:  # relative when the network sits in the scenario's folder, else where it is
        net_ref = os.path.relpath(net_path.resolve(), path.parent.resolve())
    except ValueError:  # another drive (Windows)
        net_ref = str(net_path.resolve())
    if net_ref.startswith(".."):
        net_ref = str(net_path.resolve())
    fleet = int(np.clip(round(STARTER_TAXIS_PER_KM * km.sum()), 5 * len(ids), 40 * len(ids)))
    text = scenario_template(name, net_ref, f"{name}.taz.xml", f"{name}.zones.json", business, residential,
                             fleet, max(1, round(0.7 * fleet)))
    path.write_text(text)
    return path


def _out_dir(out: str) -> Path:
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise InputError(path, "--out", "is an existing file; --out names a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(path, "--out", f"cannot create folder: {exc.strerror or exc}") from None
    return path


def main(argv: list[str] | None = None) -> int:
    ap = _Parser(prog="python -m cdec_sumo.sumo.partition",
                 description="Partition a SUMO network into strongly connected zones.")
    ap.add_argument("net", help="SUMO .net.xml(.gz) file, or an OpenStreetMap extract (.osm, .osm.gz) to convert first")
    ap.add_argument("--zones", type=int, required=True, help="number of zones wanted")
    ap.add_argument("--out", required=True,
                    help="output folder (created if missing): NAME.taz.xml, NAME.zones.json, NAME.zones.png, a starter "
                         "scenario.toml (if none is there) and, from OSM, NAME.net.xml.gz")
    ap.add_argument("--name", help="file name stem of the outputs (default: the network file's, e.g. osm)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the k-means seeding (default 0)")
    try:
        args = ap.parse_args(argv)
        if args.zones < 1:
            raise InputError("command line", "--zones", f"must be >= 1, got {args.zones}")
        name = args.name if args.name is not None else _net_stem(Path(args.net))
        if not name or Path(name).name != name or name in (".", ".."):
            raise InputError("command line", "--name", f"must be a plain file name, got {name!r}")
        out = _out_dir(args.out)
        written = []
        net_path = Path(args.net)
        if is_osm(net_path):  # an OpenStreetMap extract: make the SUMO network first
            net_path = convert_osm(net_path, out / f"{name}.net.xml.gz")
            written.append(net_path)
        net = load_net(net_path)
        report = partition_network_report(net, args.zones, args.seed)
        written += [write_taz(report.zones, net, out / f"{name}.taz.xml"),
                    write_zones_json(zone_geometry(net, report.zones), out / f"{name}.zones.json"),
                    write_zone_map(net, report.zones, out / f"{name}.zones.png")]
        scenario = out / "scenario.toml"
        starter = not scenario.exists()
        if starter:  # a starter scenario; never written over
            written.append(_starter_scenario(scenario, name, net_path, report))
        found = _check_lines(net_path, out, scenario, starter)
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(report.summary())
    if report.largest_km > _UNEVEN_RATIO * report.smallest_km:
        small = min(report.per_zone, key=lambda r: r.length_km)
        print(f"note: zone {small.zone_id} has {small.length_km:.2f} km of road, 1/{report.largest_km / small.length_km:.0f} "
              f"of the largest zone's: its taxis have little road to wait and circulate on; fewer zones (--zones) or "
              f"a larger extract give more even ones")
    print(report.table())
    for path in written:
        print(f"wrote {path}")
    for line in found:
        print(line)
    return 0


def _check_lines(net_path: Path, out: Path, scenario: Path, starter: bool) -> list[str]:
    """What ``cdec-sumo check`` finds, run here so that a network no SUMO run accepts (e.g. a
    traffic light that never gives some link green) is known before the scenario is edited: the
    whole check of the starter scenario just written, else the network's traffic lights (a
    scenario already in the folder may name other files)."""
    from cdec_sumo.sumo.check import ERROR, check_network, check_traffic_lights

    if starter:
        from cdec_sumo.scenario import load_scenario

        findings = check_network(load_scenario(scenario))
    else:
        findings = check_traffic_lights(net_path, fixed_in=out)
    errors = [f for f in findings if f.level == ERROR]
    if not errors:
        return []
    return [f"check: {f}" for f in errors] + [
        f"{len(errors)} findings: validate and calibrate refuse this network until they are fixed "
        f"(then `cdec-sumo check {scenario}`)"]


if __name__ == "__main__":
    sys.exit(main())
