"""Partition any SUMO network into k strongly connected zones (TAZ) for the count model.

The count model assumes a vehicle can drive between any two edges of a zone without leaving
it, and between any two zones. This module produces such zones for an arbitrary network:

1. keep the drivable edges (see :func:`cdec_sumo.sumo.network.is_drivable`) of the largest
   strongly connected component of the edge graph; the rest (dead ends, one-way fragments,
   islands) cannot host a taxi that must come back, and are dropped (and counted);
2. k-means (fixed seed) on edge midpoints gives k compact groups;
3. repair: each group is split into the strongly connected components of its induced edge
   subgraph; its largest component is the zone's core, every other component is an orphan
   that is merged, with the orphans on a connecting cycle, into a core it can both reach and
   be reached from without crossing another core (so each zone stays strongly connected on
   its own edges). When an orphan is reachable only through other cores, the cores on
   its lightest cycle are merged, costing zones; so if the count is not k, k-means is rerun
   (centres adjusted by the shortfall, another seed stream; up to 12 runs) and the count
   closest to k, then the most even zone sizes, is kept.

CLI: ``python -m cdec_sumo.sumo.partition NET --zones K --out PREFIX [--seed S]`` writes
``PREFIX.taz.xml`` and ``PREFIX.zones.json``; bad input prints one line and exits with 2.

Imports: numpy, scipy, sumolib (via network.py) and the standard library. It must NOT import
libsumo / traci, nor rerun / torch.
"""

from __future__ import annotations

import argparse
import heapq
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse.csgraph
import sumolib

from cdec_sumo.errors import InputError
from cdec_sumo.sumo.network import (
    DrivableGraph,
    _net_label,
    drivable_graph,
    load_net,
    write_taz,
    write_zones_json,
    zone_geometry,
)

__all__ = ["PartitionReport", "partition_network", "partition_network_report", "write_taz", "main"]

# How many k-means runs (more centres, other seeds) may be tried to get exactly k zones.
_MAX_ATTEMPTS = 12


@dataclass
class PartitionReport:
    """Result of :func:`partition_network_report`, with the numbers worth telling a user."""

    zones: dict[str, list[str]]
    k_requested: int
    n_drivable_edges: int  # drivable edges in the whole network
    n_dropped_edges: int  # drivable edges outside the largest strongly connected component
    k_used: int  # k-means centres of the kept attempt
    n_orphans_merged: int  # strongly connected fragments merged into a neighbouring zone

    def summary(self) -> str:
        kept = self.n_drivable_edges - self.n_dropped_edges
        return (f"{len(self.zones)} zones (asked {self.k_requested}) over {kept} drivable edges; "
                f"dropped {self.n_dropped_edges} edges outside the largest strongly connected component; "
                f"merged {self.n_orphans_merged} fragments")


def partition_network(net: sumolib.net.Net, k: int, seed: int = 0) -> dict[str, list[str]]:
    """Zones ``{"z0": [edge_id, ...], ...}``: each strongly connected, about ``k`` of them.

    Every drivable edge of the largest strongly connected component is in exactly one zone;
    zone ids are ordered by centroid (south to north, then west to east).
    """
    return partition_network_report(net, k, seed).zones


def partition_network_report(net: sumolib.net.Net, k: int, seed: int = 0) -> PartitionReport:
    """:func:`partition_network` plus how many edges were dropped and fragments merged."""
    label = _net_label(net)
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
        raise InputError(label, "zones", f"must be a positive integer, got {k!r}")
    full = drivable_graph(net)
    if full.n == 0:
        raise InputError(label, None, "network has no edges that passenger cars and taxis may use")
    # largest strongly connected component of the drivable edge graph
    _, comp = scipy.sparse.csgraph.connected_components(full.adjacency(), directed=True, connection="strong")
    sizes = np.bincount(comp)
    big = int(np.argmax(sizes))  # argmax: first of equal sizes -> deterministic
    keep_ids = [eid for eid, c in zip(full.edge_ids, comp) if c == big]
    n_dropped = full.n - len(keep_ids)
    if k > len(keep_ids):
        raise InputError(label, "zones", f"asked for {k} zones but only {len(keep_ids)} edges are usable")
    g = drivable_graph(net, keep_ids)

    # Repair can merge zones (an orphan reachable only through another zone joins the two),
    # so retry with more centres / another seed stream and keep the count closest to k,
    # then the most even zone sizes; the first attempt is plain k-means with k centres.
    best: tuple[tuple[int, float], np.ndarray, int, int] | None = None  # score, labels, k_used, merged
    k_try = int(k)
    for attempt in range(_MAX_ATTEMPTS):
        groups = _kmeans(g.mid_xy, k_try, np.random.SeedSequence([seed, attempt]))
        labels, n_merged = _repair(g, groups, k_try)
        n_zones = int(labels.max()) + 1
        sizes = np.bincount(labels)
        score = (abs(n_zones - k), float(sizes.std() / sizes.mean()))
        if best is None or score < best[0]:
            best = (score, labels, k_try, n_merged)
        if n_zones == k:
            break
        k_try = int(min(g.n, max(1, k_try + (k - n_zones))))
    assert best is not None
    _, labels, k_used, n_merged = best

    # order zones by centroid, south-west first, for ids that read roughly like a map
    n_zones = int(labels.max()) + 1
    cent = np.stack([g.mid_xy[labels == z].mean(axis=0) for z in range(n_zones)])
    order = sorted(range(n_zones), key=lambda z: (round(float(cent[z, 1]), 3), round(float(cent[z, 0]), 3)))
    zones = {f"z{new}": [g.edge_ids[i] for i in np.flatnonzero(labels == old)] for new, old in enumerate(order)}
    return PartitionReport(zones, int(k), full.n, n_dropped, k_used, n_merged)


def _kmeans(xy: np.ndarray, k: int, seed: int | np.random.SeedSequence, iters: int = 100) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding; returns a label per point (deterministic in seed)."""
    rng = np.random.default_rng(seed)
    n = len(xy)
    centres = np.empty((k, 2))
    centres[0] = xy[rng.integers(n)]
    d2 = ((xy - centres[0]) ** 2).sum(axis=1)
    for c in range(1, k):
        total = d2.sum()
        # all remaining points coincide with centres: any point will do
        i = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
        centres[c] = xy[i]
        d2 = np.minimum(d2, ((xy - centres[c]) ** 2).sum(axis=1))
    labels = np.zeros(n, dtype=np.int64)
    for _ in range(iters):
        dist = ((xy[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
        new = np.argmin(dist, axis=1)
        for c in range(k):
            members = new == c
            if members.any():
                centres[c] = xy[members].mean(axis=0)
            else:  # empty cluster: restart it at the point farthest from its centre
                far = int(np.argmax(dist[np.arange(n), new]))
                centres[c] = xy[far]
                new[far] = c
        if np.array_equal(new, labels):
            break
        labels = new
    return labels


def _repair(g: DrivableGraph, groups: np.ndarray, k: int) -> tuple[np.ndarray, int]:
    """Turn k-means groups into strongly connected zones; returns (labels 0..Z-1, merges done).

    Works on *parts* (sets of edges, each strongly connected). A part that is a core stays a
    zone; an orphan part is merged along a cycle core -> orphans -> orphan -> orphans -> core,
    whose union is strongly connected because every part on it is and consecutive parts are
    linked. Only if no such cycle exists (the orphan is reached only through other cores) is
    the cycle through it that merges the fewest core edges taken, which joins cores and costs
    a zone. Among candidate cycles the one giving the smallest merged zone wins, which keeps
    zone sizes even.
    """
    n = g.n
    same = groups[g.src] == groups[g.dst]
    _, part = scipy.sparse.csgraph.connected_components(g.adjacency(keep=same), directed=True, connection="strong")
    part = part.astype(np.int64)
    n_parts = int(part.max()) + 1
    size = np.bincount(part, minlength=n_parts)
    # A group's largest fragment is its core unless it is too small to be a useful zone
    # (e.g. a k-means group made only of a few one-way stubs).
    min_core = max(2, int(0.25 * n / k))
    part_group = np.zeros(n_parts, dtype=np.int64)
    part_group[part] = groups
    is_core = np.zeros(n_parts, dtype=bool)
    for grp in np.unique(groups):
        cand = np.flatnonzero((part_group == grp) & (size > 0))
        best = cand[np.argmax(size[cand])]
        if size[best] >= min_core:
            is_core[best] = True
    if not is_core.any():  # every group is tiny: the biggest fragment overall seeds a zone
        is_core[int(np.argmax(size))] = True

    n_merged = 0
    while True:
        size = np.bincount(part, minlength=n_parts)
        orphans = [p for p in np.flatnonzero(size > 0).tolist() if not is_core[p]]
        if not orphans:
            break
        succ, pred, count = _quotient(g, part)
        # cheap pass: orphans linked both ways to a core join the best-linked such core at once
        # (several orphans joining one core each form their own 2-cycle with it: still fine)
        merged_any = False
        for o in orphans:
            both = [c for c in succ.get(o, ()) if is_core[c] and c in pred.get(o, ())]
            if both:
                c = max(both, key=lambda c: (count.get((o, c), 0) + count.get((c, o), 0), -size[c], -c))
                part[part == o] = c
                n_merged += 1
                merged_any = True
        if merged_any:
            continue
        # general pass: one orphan at a time, along a cycle through orphans only if possible
        o = orphans[0]
        cycle = _cycle_via_orphans(o, succ, pred, is_core, size)
        if cycle is None:
            cycle = _lightest_cycle(o, succ, np.where(is_core, size * n, size))
        cores = [p for p in cycle if is_core[p]]
        target = max(cores, key=lambda c: (size[c], -c)) if cores else o
        for p in cycle:
            part[part == p] = target
        n_merged += len([p for p in cycle if not is_core[p]])
        if cores:
            is_core[target] = True
    # relabel 0..Z-1 in order of part id
    _, labels = np.unique(part, return_inverse=True)
    return labels.astype(np.int64), n_merged


def _quotient(g: DrivableGraph, part: np.ndarray):
    """Part-level graph: successors, predecessors and edge-transition counts between parts."""
    a, b = part[g.src], part[g.dst]
    m = a != b
    pairs, counts = np.unique(np.stack([a[m], b[m]], axis=1), axis=0, return_counts=True)
    succ: dict[int, list[int]] = {}
    pred: dict[int, list[int]] = {}
    count: dict[tuple[int, int], int] = {}
    for (x, y), c in zip(pairs.tolist(), counts.tolist()):
        succ.setdefault(x, []).append(y)
        pred.setdefault(y, []).append(x)
        count[(x, y)] = c
    return succ, pred, count


def _dijkstra(start: int, nxt: dict[int, list[int]], weight, expand) -> tuple[dict[int, float], dict[int, int | None]]:
    """Node-weighted Dijkstra over parts (cost of a path = weights of its nodes after start).

    Nodes failing ``expand`` are reached but not expanded (the search stops at them).
    """
    dist: dict[int, float] = {start: 0.0}
    parent: dict[int, int | None] = {start: None}
    heap = [(0.0, start)]
    done: set[int] = set()
    while heap:
        d, u = heapq.heappop(heap)
        if u in done:
            continue
        done.add(u)
        if u != start and not expand(u):
            continue
        for v in nxt.get(u, ()):
            nd = d + float(weight[v])
            if v != start and nd < dist.get(v, math.inf):
                dist[v] = nd
                parent[v] = u
                heapq.heappush(heap, (nd, v))
    return dist, parent


def _path(parent: dict[int, int | None], end: int) -> list[int]:
    out = [end]
    while parent[out[-1]] is not None:
        out.append(parent[out[-1]])
    return out


def _cycle_via_orphans(o, succ, pred, is_core, size) -> list[int] | None:
    """Parts on the lightest cycle o -> orphans -> core -> orphans -> o, or None if none exists."""
    orphan_only = lambda p: not is_core[p]  # noqa: E731
    fwd_d, fwd = _dijkstra(o, succ, size, orphan_only)
    bwd_d, bwd = _dijkstra(o, pred, size, orphan_only)
    both = [c for c in fwd_d if c != o and is_core[c] and c in bwd_d]
    if not both:
        return None
    # merged size = core + orphans on both paths (the core is counted twice, same for all)
    c = min(both, key=lambda c: (fwd_d[c] + bwd_d[c], c))
    return sorted(set(_path(fwd, c)) | set(_path(bwd, c)))


def _lightest_cycle(o, succ, weight) -> list[int]:
    """Parts on the cycle through o of least total weight (exists: the part graph is strongly connected)."""
    dist, parent = _dijkstra(o, succ, weight, lambda _p: True)
    closing = [u for u in dist if o in succ.get(u, ())]
    if not closing:
        raise AssertionError("part graph of a strongly connected edge graph has no cycle through a part")
    u = min(closing, key=lambda u: (dist[u], u))
    return sorted(set(_path(parent, u)))


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdec_sumo.sumo.partition",
                                 description="Partition a SUMO network into strongly connected zones.")
    ap.add_argument("net", help="SUMO .net.xml file")
    ap.add_argument("--zones", type=int, required=True, help="number of zones wanted")
    ap.add_argument("--out", required=True, help="output prefix: writes PREFIX.taz.xml and PREFIX.zones.json")
    ap.add_argument("--seed", type=int, default=0, help="k-means seed (default 0)")
    args = ap.parse_args(argv)
    try:
        if args.zones < 1:
            raise InputError("command line", "--zones", f"must be >= 1, got {args.zones}")
        net = load_net(args.net)
        report = partition_network_report(net, args.zones, args.seed)
        prefix = Path(args.out)
        if prefix.parent and not prefix.parent.exists():
            raise InputError("command line", "--out", f"directory {str(prefix.parent)!r} does not exist")
        taz_path = write_taz(report.zones, net, f"{prefix}.taz.xml")
        zones_path = write_zones_json(zone_geometry(net, report.zones), f"{prefix}.zones.json")
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(report.summary())
    print(f"wrote {taz_path} and {zones_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
