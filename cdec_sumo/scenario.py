"""Scenario files: one TOML file describes a taxi city for both simulators.

A scenario gives the zones and their adjacency (an explicit list, a generated grid, or a SUMO
network with a TAZ file via its zones sidecar JSON), the fleet, the horizon and period length,
the initial distribution, the demand (OD tables by period from CSV/Parquet, or a generator with
a daily profile), fares, move costs, the QoS reward and the optional busy-state extension.
The format is documented in README.md ("Scenario format"). Every problem is raised as an
:class:`~cdec_sumo.errors.InputError` naming the file and the field.

Imports numpy, pandas and tomllib only; it never imports SUMO (a network scenario reads the
zones sidecar JSON that ``networks/build.py`` or ``cdec_sumo.sumo.partition`` writes).
"""

from __future__ import annotations

import importlib.util
import json
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .errors import InputError

BUILTIN_DIR = Path(__file__).parent / "data"


@dataclass
class Scenario:
    """A fully resolved scenario: plain arrays, ready for a domain."""

    name: str
    source: str
    seed: int
    fleet_size: int
    horizon: int
    period_s: float
    start_hour: float
    zone_ids: list[str]
    xy_km: np.ndarray  # [Z, 2] zone centroids
    neighbors: list[list[int]]  # zone -> sorted neighbour zone indices (no self)
    dist_km: np.ndarray  # [Z, Z] travel distance between zones (diagonal: mean intra-zone trip)
    time_s: np.ndarray  # [Z, Z] free-flow travel time between zones
    initial: np.ndarray  # [Z] initial distribution b0
    demand_mean: np.ndarray  # [H, Z, Z] expected passengers per period and OD pair
    max_var: float
    demand_sampling: str  # "poisson" | "round"
    sigma: np.ndarray  # [Z] per-zone std of the demand multiplier, sigma_z ~ U[0, MaxVar]
    fare: np.ndarray  # [Z, Z] pbar[z, z''] of one trip
    move_cost: np.ndarray  # [Z, Z] cost of driving empty from z to z'
    qos_alpha: float
    qos_weight: float
    qos_zones: np.ndarray  # [Z] bool, zones with the QoS penalty
    max_busy_periods: int  # C: 0 is exactly the thesis model
    network: dict[str, str] = field(default_factory=dict)  # net/taz paths for SUMO, if any
    sumo: dict[str, Any] = field(default_factory=dict)  # SUMO-side settings, passed through
    learning: dict[str, Any] = field(default_factory=dict)  # learning hyper-parameters

    @property
    def n_zones(self) -> int:
        return len(self.zone_ids)

    def with_overrides(self, **kw: Any) -> "Scenario":
        """A copy with some fields replaced (e.g. ``fleet_size``, ``max_var``, ``qos_weight``)."""
        import dataclasses

        new = dataclasses.replace(self, **{k: v for k, v in kw.items() if k != "max_var"})
        if "max_var" in kw:
            new.max_var = float(kw["max_var"])
            new.sigma = _sigma(new.seed, new.n_zones, new.max_var)
        return new

    def fingerprint(self) -> dict[str, Any]:
        """What a trained policy depends on: zones, adjacency, horizon, busy states."""
        return {
            "zone_ids": list(self.zone_ids),
            "neighbors": [list(map(int, n)) for n in self.neighbors],
            "horizon": int(self.horizon),
            "max_busy_periods": int(self.max_busy_periods),
        }


def _sigma(seed: int, n_zones: int, max_var: float) -> np.ndarray:
    # The problem setting (thesis §5.6.1) is fixed by the scenario seed, not by the episode.
    return np.random.default_rng([seed, 7]).uniform(0.0, max_var, n_zones)


class _Reader:
    """Typed access to a TOML table that names the file and the dotted field in errors."""

    def __init__(self, source: str, table: dict, prefix: str = ""):
        self.source, self.table, self.prefix = source, table, prefix

    def _name(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def error(self, key: str, reason: str) -> InputError:
        return InputError(self.source, self._name(key), reason)

    def has(self, key: str) -> bool:
        return key in self.table

    def sub(self, key: str, required: bool = False) -> "_Reader":
        if key not in self.table:
            if required:
                raise self.error(key, "missing table")
            return _Reader(self.source, {}, f"{self._name(key)}.")
        val = self.table[key]
        if not isinstance(val, dict):
            raise self.error(key, "must be a table")
        return _Reader(self.source, val, f"{self._name(key)}.")

    def get(self, key: str, kind: type | tuple, default: Any = ..., check=None, why: str = "") -> Any:
        if key not in self.table:
            if default is ...:
                raise self.error(key, "missing field")
            return default
        val = self.table[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(val, int) and not isinstance(val, bool):
            val = float(val)
        if isinstance(val, bool) and bool not in kinds or not isinstance(val, kinds):
            names = " or ".join(k.__name__ for k in kinds)
            raise self.error(key, f"must be {names}, got {type(val).__name__} {val!r}")
        if check is not None and not check(val):
            raise self.error(key, f"{why} (got {val!r})")
        return val


def resolve_path(spec: str | Path) -> Path:
    """A scenario argument: a .toml file, a directory with ``scenario.toml``, or ``builtin:NAME``."""
    spec = str(spec)
    if spec.startswith("builtin:"):
        path = BUILTIN_DIR / f"{spec.split(':', 1)[1]}.toml"
        if not path.exists():
            names = sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))
            raise InputError(spec, None, f"no such built-in scenario (have: {', '.join(names)})")
        return path
    path = Path(spec)
    if path.is_dir():
        path = path / "scenario.toml"
    if not path.exists():
        raise InputError(path, None, "scenario file not found")
    return path


def load_scenario(spec: str | Path, **overrides: Any) -> Scenario:
    """Read and check a scenario; ``overrides`` replace fields after loading."""
    path = resolve_path(spec)
    src = str(path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise InputError(src, None, f"not valid TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(src, None, f"cannot read: {err}") from None
    scen = _build(_Reader(src, raw), path.parent)
    return scen.with_overrides(**overrides) if overrides else scen


def _positive(x) -> bool:
    return x > 0


def _nonneg(x) -> bool:
    return x >= 0


def _build(r: _Reader, base: Path) -> Scenario:
    name = r.get("name", str, default=Path(r.source).parent.name)
    seed = r.get("seed", int, default=0)
    fleet = r.get("fleet_size", int, check=_positive, why="must be a positive number of taxis")
    horizon = r.get("horizon", int, check=_positive, why="must be a positive number of periods")
    period_s = r.get("period_s", float, default=1800.0, check=_positive, why="must be positive")
    start_hour = r.get("start_hour", float, default=0.0, check=lambda h: 0 <= h < 24, why="must be in [0, 24)")

    network: dict[str, str] = {}
    zone_ids, xy_km, neighbors, dist_km, time_s = _zones(r, base, network)
    n_z = len(zone_ids)
    index = {z: k for k, z in enumerate(zone_ids)}

    busy = r.sub("busy")
    max_busy = busy.get("max_periods", int, default=0, check=_nonneg, why="must be >= 0")
    speed_kmh = busy.get("speed_kmh", float, default=25.0, check=_positive, why="must be positive")
    if not network:
        # Without a network, free-flow time is distance over the nominal taxi speed.
        time_s = dist_km / speed_kmh * 3600.0

    demand = r.sub("demand", required=True)
    demand_mean = _demand(demand, base, zone_ids, index, horizon, period_s, start_hour, dist_km)
    max_var = demand.get("max_var", float, default=0.0, check=_nonneg, why="must be >= 0")
    sampling = demand.get("sampling", str, default="poisson", check=lambda s: s in ("poisson", "round"),
                          why="must be 'poisson' or 'round'")

    initial = _initial(r.sub("initial"), zone_ids, index, demand_mean)

    fares = r.sub("fares")
    base_fare = fares.get("base", float, default=3.0, check=_nonneg, why="must be >= 0")
    per_km = fares.get("per_km", float, default=1.5, check=_nonneg, why="must be >= 0")
    fare = base_fare + per_km * dist_km
    costs = r.sub("costs")
    move_per_km = costs.get("move_per_km", float, default=0.3, check=_nonneg, why="must be >= 0")
    move_cost = move_per_km * dist_km * (1.0 - np.eye(n_z))

    qos = r.sub("qos")
    alpha = qos.get("alpha", float, default=0.95, check=lambda a: 0 <= a <= 1, why="must be in [0, 1]")
    weight = qos.get("weight", float, default=0.0, check=_nonneg, why="must be >= 0")
    sel = qos.get("zones", (int, list), default=15)
    qos_zones = np.zeros(n_z, bool)
    if isinstance(sel, int):
        if sel < 0:
            raise qos.error("zones", f"must be >= 0 (got {sel})")
        busiest = np.argsort(-demand_mean.sum((0, 2)), kind="stable")[: min(sel, n_z)]
        qos_zones[busiest] = True
    else:
        for z in sel:
            if z not in index:
                raise qos.error("zones", f"unknown zone {z!r}")
            qos_zones[index[z]] = True

    return Scenario(
        name=name, source=r.source, seed=seed, fleet_size=fleet, horizon=horizon, period_s=period_s,
        start_hour=start_hour, zone_ids=zone_ids, xy_km=xy_km, neighbors=neighbors, dist_km=dist_km,
        time_s=time_s, initial=initial, demand_mean=demand_mean, max_var=max_var,
        demand_sampling=sampling, sigma=_sigma(seed, n_z, max_var), fare=fare, move_cost=move_cost,
        qos_alpha=alpha, qos_weight=weight, qos_zones=qos_zones, max_busy_periods=max_busy,
        network=network, sumo=dict(r.table.get("sumo", {})), learning=dict(r.table.get("learning", {})),
    )


def scenario_template(name: str, net: str, taz: str, zones_file: str, business: list[str],
                      residential: list[str], fleet_size: int, trips_per_period: int) -> str:
    """A starter ``scenario.toml`` for a network's zones (paths relative to the scenario file):
    the morning peak in 12 ten-minute periods, generated demand between the given zones, the
    SUMO settings of the benchmark cities. Every value is meant to be edited."""
    q = lambda ids: ", ".join(f'"{z}"' for z in ids)  # noqa: E731
    return f"""# Starter scenario for {name}, written by `python -m cdec_sumo.sumo.partition`: edit it.
# Check it with `cdec-sumo check`, then `cdec-sumo train` / `validate` (README, "Your own city").
name = "{name}"
seed = 0
fleet_size = {fleet_size}           # M taxis
horizon = 12               # 12 periods of 10 minutes from 7:00: the morning peak
period_s = 600
start_hour = 7.0

[zones]

[network]
net = "{net}"
taz = "{taz}"
zones_file = "{zones_file}"

[initial]
distribution = "uniform"

[demand]
# Generated morning/evening peaks from residential to business zones (guessed here from the
# zones' distance to the network's centre: put your own), or a table: file = "demand.csv".
generator = "daily_profile"
trips_per_period = {trips_per_period}    # mean over the horizon
business_zones = [{q(business)}]
residential_zones = [{q(residential)}]
max_var = 0.5
sampling = "poisson"
distance_decay_km = 3.0

[fares]
base = 3.0
per_km = 1.5

[costs]
move_per_km = 0.3

[sumo]
dispatch_scope = "neighbours"   # a passenger with no free taxi in the zone gets one from next door
patience_s = 180
drain_s = 600
# [sumo.background]             # ordinary cars on the roads (README, "Background traffic")
# vehicles_per_hour = 1000
"""


SUMO_PREFIX = "sumo:"


def _network_path(base: Path, value: str) -> Path:
    """A ``[network]`` path: relative to the scenario, or ``sumo:PATH`` inside SUMO's own
    installation (SUMO_HOME, e.g. ``sumo:tools/game/DRT/osm.net.xml``: its example networks are
    used from there, never copied)."""
    if not value.startswith(SUMO_PREFIX):
        return base / value
    # The eclipse-sumo wheel, located without loading SUMO; SUMO_HOME only without the wheel
    # (importing libsumo sets SUMO_HOME to its own data folder, which has no tools/).
    spec = importlib.util.find_spec("sumo")
    home = str(Path(spec.origin).parent) if spec and spec.origin else os.environ.get("SUMO_HOME", "")
    return Path(home) / value[len(SUMO_PREFIX):]


def _zones(r: _Reader, base: Path, network: dict[str, str]):
    zones = r.sub("zones", required=True)
    net = r.sub("network")
    if net.has("zones_file") or zones.has("file"):
        key_reader, key = (net, "zones_file") if net.has("zones_file") else (zones, "file")
        zpath = base / key_reader.get(key, str)
        for k in ("net", "taz"):
            if net.has(k):
                network[k] = str(_network_path(base, net.get(k, str)))
        network["zones_file"] = str(zpath)
        return _zones_from_json(zpath)
    if zones.has("grid"):
        g = zones.sub("grid")
        nx = g.get("nx", int, check=_positive, why="must be positive")
        ny = g.get("ny", int, check=_positive, why="must be positive")
        spacing = g.get("spacing_km", float, default=2.0, check=_positive, why="must be positive")
        diag = g.get("diagonals", bool, default=False)
        ids = [f"z{k}" for k in range(nx * ny)]
        xy = np.array([[(k % nx) * spacing, (k // nx) * spacing] for k in range(nx * ny)], float)
        neighbors = []
        for k in range(nx * ny):
            x, y = k % nx, k // nx
            nb = []
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    if (dx, dy) == (0, 0) or (dx and dy and not diag):
                        continue
                    if 0 <= x + dx < nx and 0 <= y + dy < ny:
                        nb.append((y + dy) * nx + x + dx)
            neighbors.append(sorted(nb))
        dist = _centroid_dist(xy, spacing / 2)
        return ids, xy, neighbors, dist, dist * 0.0
    ids = zones.get("ids", list, check=lambda v: len(v) > 0, why="must list at least one zone")
    if len(set(ids)) != len(ids) or not all(isinstance(z, str) for z in ids):
        raise zones.error("ids", "must be distinct strings")
    index = {z: k for k, z in enumerate(ids)}
    xy = np.asarray(zones.get("xy_km", list), float) if zones.has("xy_km") else None
    if xy is None or xy.shape != (len(ids), 2):
        raise zones.error("xy_km", f"must give one [x, y] per zone ({len(ids)} zones)")
    adj = zones.get("adjacency", dict)
    neighbors = [set() for _ in ids]
    for z, nbs in adj.items():
        if z not in index:
            raise zones.error(f"adjacency.{z}", "unknown zone")
        if not isinstance(nbs, list):
            raise zones.error(f"adjacency.{z}", "must be a list of zone ids")
        for n in nbs:
            if n not in index:
                raise zones.error(f"adjacency.{z}", f"unknown zone {n!r}")
            if n != z:  # adjacency is symmetric: a road from z to n is a road back here
                neighbors[index[z]].add(index[n])
                neighbors[index[n]].add(index[z])
    intra = zones.get("intra_km", float, default=1.0, check=_positive, why="must be positive")
    return list(ids), xy, [sorted(n) for n in neighbors], _centroid_dist(xy, intra), None


def _centroid_dist(xy: np.ndarray, intra_km: float) -> np.ndarray:
    dist = np.sqrt(((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(dist, intra_km)
    return dist


def _zones_from_json(path: Path):
    src = str(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(src, None, "zones file not found") from None
    except (OSError, ValueError) as err:
        raise InputError(src, None, f"not a readable zones JSON: {err}") from None
    for key in ("zone_ids", "centroid_xy", "adjacency", "dist_m", "time_s"):
        if key not in raw:
            raise InputError(src, key, "missing field")
    ids = [str(z) for z in raw["zone_ids"]]
    n = len(ids)
    try:
        xy = np.asarray(raw["centroid_xy"], float).reshape(n, 2) / 1000.0
        dist = np.asarray(raw["dist_m"], float).reshape(n, n) / 1000.0
        time_s = np.asarray(raw["time_s"], float).reshape(n, n)
    except ValueError as err:
        raise InputError(src, "centroid_xy/dist_m/time_s", f"wrong shape for {n} zones: {err}") from None
    neighbors = []
    for k, nb in enumerate(raw["adjacency"]):
        if any(not (0 <= int(j) < n) for j in nb):
            raise InputError(src, f"adjacency[{k}]", "names a zone index out of range")
        neighbors.append(sorted({int(j) for j in nb} - {k}))
    if len(neighbors) != n:
        raise InputError(src, "adjacency", f"must have one entry per zone ({n})")
    # Zones adjacent in either direction can be reached by a short drive.
    sym = [set(nb) for nb in neighbors]
    for k, nb in enumerate(neighbors):
        for j in nb:
            sym[j].add(k)
    return ids, xy, [sorted(s) for s in sym], dist, time_s


# --------------------------------------------------------------------------- demand

def _demand(d: _Reader, base: Path, zone_ids, index, horizon, period_s, start_hour, dist_km) -> np.ndarray:
    n_z = len(zone_ids)
    decay_km = d.get("distance_decay_km", float, default=5.0, check=_positive, why="must be positive")
    if d.has("file"):
        out = _demand_file(d, base / d.get("file", str), index, horizon)
    else:
        gen = d.get("generator", str, default="daily_profile",
                    check=lambda s: s == "daily_profile", why="the only generator is 'daily_profile'")
        assert gen == "daily_profile"
        trips = d.get("trips_per_period", float, check=_nonneg, why="must be >= 0")
        business = _zone_list(d, "business_zones", index)
        residential = _zone_list(d, "residential_zones", index)
        peak_factor = d.get("peak_factor", float, default=2.5, check=_positive, why="must be positive")
        night_factor = d.get("night_factor", float, default=0.3, check=_positive, why="must be positive")
        hours = (start_hour + (np.arange(horizon) + 0.5) * period_s / 3600.0) % 24.0
        out = daily_profile_demand(n_z, hours, trips, business, residential, dist_km,
                                   peak_factor, night_factor, decay_km)
    events = d.get("events", list, default=[])
    for k, ev in enumerate(events):
        if not isinstance(ev, dict):
            raise d.error(f"events[{k}]", "must be a table (zone, periods, trips)")
        _add_event(out, _Reader(d.source, ev, f"{d.prefix}events[{k}]."), index, dist_km, decay_km)
    return out


def _add_event(demand: np.ndarray, ev: _Reader, index, dist_km: np.ndarray, decay_km: float) -> None:
    """Add an event's crowd to ``demand`` [H, Z, Z] in place: ``trips`` extra passengers per period
    leaving ``zone`` in each of ``periods``, to the other zones by ``exp(-dist / decay_km)``.

    A venue letting out (a stadium, a concert hall, a station at a train's arrival): demand
    that is known in advance, so a policy that sees the period can bring taxis in before it.
    """
    zone = ev.get("zone", str)
    if zone not in index:
        raise ev.error("zone", f"unknown zone {zone!r}")
    horizon = demand.shape[0]
    periods = ev.get("periods", list)
    if not periods or not all(isinstance(t, int) and not isinstance(t, bool) and 0 <= t < horizon for t in periods):
        raise ev.error("periods", f"must be a non-empty list of periods in [0, {horizon}) (got {periods!r})")
    trips = ev.get("trips", float, check=_nonneg, why="must be >= 0")
    z = index[zone]
    w = np.exp(-dist_km[z] / decay_km)
    w[z] = 0.0
    if w.sum() <= 0:
        raise ev.error("zone", f"{zone!r} has no other zone to send its crowd to")
    for t in sorted(set(periods)):
        demand[t, z] += trips * w / w.sum()


def _zone_list(d: _Reader, key: str, index) -> np.ndarray:
    names = d.get(key, list, default=[])
    out = []
    for z in names:
        if z not in index:
            raise d.error(key, f"unknown zone {z!r}")
        out.append(index[z])
    return np.asarray(out, int)


def daily_profile_demand(n_z, hours, trips, business, residential, dist_km,
                         peak_factor=2.5, night_factor=0.3, decay_km=5.0) -> np.ndarray:
    """Expected OD demand [H, Z, Z] with a morning and an evening peak.

    In the morning peak (around 8h) trips go mostly from residential to business zones, in the
    evening peak (around 18h) back; at night demand drops to ``night_factor``. Longer trips are
    rarer (``exp(-dist / decay_km)``). ``trips`` is the mean total over a day's periods.
    """
    def bump(h, centre, width=1.5):
        return np.exp(-0.5 * ((h - centre) / width) ** 2)

    morning, evening = bump(hours, 8.0), bump(hours, 18.0)
    night = bump(hours, 3.0, 2.5)
    level = 1.0 + (peak_factor - 1.0) * (morning + evening) - (1.0 - night_factor) * night
    level = level / level.mean()
    w_home, w_work = np.ones(n_z), np.ones(n_z)
    w_home[residential] = 3.0
    w_work[business] = 3.0
    decay = np.exp(-dist_km / decay_km)
    out = np.empty((len(hours), n_z, n_z))
    for t in range(len(hours)):
        m, e = morning[t], evening[t]
        orig = (1 - m - e) + m * w_home + e * w_work + 0.5 * (w_home + w_work) * 0.2
        dest = (1 - m - e) + m * w_work + e * w_home + 0.5 * (w_home + w_work) * 0.2
        od = orig[:, None] * dest[None, :] * decay
        out[t] = trips * level[t] * od / od.sum()
    return out


def _demand_file(d: _Reader, path: Path, index, horizon) -> np.ndarray:
    src = str(path)
    try:
        if path.suffix == ".parquet":
            df = pd.read_parquet(path)
        else:
            df = pd.read_csv(path)
    except FileNotFoundError:
        raise InputError(src, None, "demand file not found") from None
    except Exception as err:  # pandas/pyarrow raise many types for a broken file
        raise InputError(src, None, f"unreadable demand table: {str(err).splitlines()[0]}") from None
    for col in ("period", "origin", "destination", "count"):
        if col not in df.columns:
            raise InputError(src, col, "missing column (need period, origin, destination, count)")
    out = np.zeros((horizon, len(index), len(index)))
    for col in ("origin", "destination"):
        unknown = sorted(set(df[col].astype(str)) - set(index))
        if unknown:
            raise InputError(src, col, f"unknown zone {unknown[0]!r}")
    count = pd.to_numeric(df["count"], errors="coerce")
    if count.isna().any():
        raise InputError(src, "count", f"not a number in row {int(count.isna().idxmax()) + 2}")
    if (count < 0).any():
        raise InputError(src, "count", f"negative count in row {int((count < 0).idxmax()) + 2}")
    period = pd.to_numeric(df["period"], errors="coerce")
    if period.isna().any() or (period != period.round()).any() or ((period < 0) | (period >= horizon)).any():
        raise InputError(src, "period", f"must be integers in [0, {horizon})")
    o = df["origin"].astype(str).map(index).to_numpy()
    dd = df["destination"].astype(str).map(index).to_numpy()
    np.add.at(out, (period.to_numpy(int), o, dd), count.to_numpy(float))
    return out


def _initial(init: _Reader, zone_ids, index, demand_mean) -> np.ndarray:
    n_z = len(zone_ids)
    kind = init.get("distribution", (str, dict), default="uniform")
    if kind == "uniform":
        return np.full(n_z, 1.0 / n_z)
    if kind == "demand":
        w = demand_mean[0].sum(1) + 1e-9
        return w / w.sum()
    if isinstance(kind, dict):
        w = np.zeros(n_z)
        for z, v in kind.items():
            if z not in index:
                raise init.error("distribution", f"unknown zone {z!r}")
            if not isinstance(v, (int, float)) or v < 0:
                raise init.error(f"distribution.{z}", f"must be a number >= 0 (got {v!r})")
            w[index[z]] = v
        if w.sum() <= 0:
            raise init.error("distribution", "weights must not all be zero")
        return w / w.sum()
    raise init.error("distribution", f"must be 'uniform', 'demand' or a table of zone weights (got {kind!r})")


def period_hours(scen: Scenario) -> np.ndarray:
    """Clock hour at the start of each period."""
    return (scen.start_hour + np.arange(scen.horizon) * scen.period_s / 3600.0) % 24.0


def qos_weights(scen: Scenario) -> np.ndarray:
    """``w_z`` [Z] of the QoS penalty ``w_z min(0, nhat[z] - alpha d[z])`` (eq. A.6).

    As in thesis §6.4.1, ``w = 1`` means a passenger missed below the QoS level costs as much as
    the average fare of a trip from that zone earns: ``w_z = w * mean fare of z`` (over the day's
    expected demand) in the QoS zones, 0 elsewhere.
    """
    dz = scen.demand_mean.sum((0, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        fare = np.where(dz > 0, (scen.demand_mean * scen.fare[None]).sum((0, 2)) / dz, 0.0)
    return scen.qos_weight * fare * scen.qos_zones


def busy_periods(scen: Scenario) -> np.ndarray:
    """Extra periods a trip z -> z'' keeps a taxi busy, clipped to [0, C]: [Z, Z] int."""
    periods = np.ceil(scen.time_s / scen.period_s - 1e-9).astype(int) - 1
    return np.clip(periods, 0, scen.max_busy_periods) if scen.max_busy_periods else np.zeros_like(periods)


__all__ = ["Scenario", "load_scenario", "resolve_path", "daily_profile_demand", "busy_periods", "period_hours",
           "qos_weights"]
