"""RL4AMOD's zonal city files -> cdec-sumo scenarios (its one reader).

RL4AMOD (StanfordASL, MIT) ships, for 13 city areas, the zonal demand its "macro" simulator
runs on: ``scenario_<city>.json`` (regions, per-minute OD demand with trip times and prices,
fleet by hour, empty-driving times, the region graph) and ``calibrated_parameters.json`` (per
city: demand multiplier, start hour, rebalancing cost, minutes per step). Fields as read from
the files: ``shared/data/rl4amod/NOTICE.md``, copied next to the data in ``scenarios/_sources``.

:func:`import_city` writes one scenario folder per city, modelling the window the peer
evaluates on (its ``setup_macro``/``AMoD``: 20 steps of the city's step, 3 minutes, 4 for
Brooklyn, from its start hour), in periods of two of its steps (6 min; 8 for Brooklyn). Why
two: the count tables grow as the period's inverse cube (periods H, and busy states C per
zone squared in n_sas), and at the peer's own 3 min MCAC ran 18 iterations in 30 CPU s on
shenzhen_north (23 zones, C = 20); at 6 min the median trip of the short-trip cities
(Manhattan, Porto: 6-8 min) still lasts about one period, so the model's one trip per free
taxi and period does not cap their service. Busy states cover trips up to the 99th
percentile of trip duration (a longer trip frees its taxi at that length: < 1% of trips).
Within that window:

- demand: the per-minute rates times ``demand_ratio``, summed over each period (the peer's
  ``demand_input``; both draw Poisson counts with these means);
- fares: per pair, the demand-weighted mean price over the window *net of the peer's operating
  cost* ``beta`` per minute of the trip, so that our objective (fares - move costs) is its
  reward (served revenue - beta x trip minutes - beta x rebalancing minutes);
- trip durations per pair: the demand-weighted mean ``travel_time`` (the busy-state extension:
  a trip of k periods keeps its taxi busy k - 1 more periods; C is the longest trip's);
- empty driving: ``rebTime`` at the start hour (the peer holds it fixed too), at ``beta`` per
  minute; zones are adjacent along ``topology_graph`` (the peer's graph network; its own
  rebalancing may reach any region, ours moves one neighbour per period);
- fleet: the peer's rule, ``acc`` at the hour of the window's middle, split equally (int) over
  the regions.

The files have no distances or coordinates: ``dist_m`` is the empty-driving time at a nominal
25 km/h and ``centroid_xy`` a classical-MDS layout of those distances (for the Rerun view
only; nothing else in the model reads them here: fares and costs come from the tables above).

Imports numpy and pandas only.
"""

from __future__ import annotations

import gzip
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import InputError
from .zones_file import write_zones_file

NOMINAL_KMH = 25.0  # distances from times, for the layout only (the files have no distances)
PEER_STEPS = 20  # the peer's episode (src/config/simulator/macro.yaml: max_steps)
PEER_STEP_MIN = 3  # its minutes per step where calibrated_parameters.json names none
STEPS_PER_PERIOD = 2  # our period: two of the peer's steps (6 min; 8 for Brooklyn), see below
BUSY_QUANTILE = 0.99  # C covers the trips up to this quantile of trip duration (demand-weighted)


def read_json(path: str | Path) -> dict:
    """A JSON object from ``path`` (``.gz`` read as gzip)."""
    path = Path(path)
    try:
        raw = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
        doc = json.loads(raw)
    except FileNotFoundError:
        raise InputError(path, None, "file not found") from None
    except (OSError, EOFError, ValueError, UnicodeDecodeError) as err:
        raise InputError(path, None, f"not valid JSON: {str(err).splitlines()[0]}") from None
    if not isinstance(doc, dict):
        raise InputError(path, None, "top level must be a JSON object")
    return doc


@dataclass
class City:
    """One RL4AMOD city over the peer's window, as plain arrays (zone k is the peer's region k)."""

    name: str
    source: str
    step_min: int  # our period
    peer_step_min: int  # the peer's step (its demand window and fleet rule use it)
    start_min: int  # minute of the day the window starts
    steps: int
    demand_ratio: float
    beta: float  # rebalancing/operating cost per minute of driving
    fleet: int
    zone_ids: list[str]
    adjacency: list[list[int]]
    reb_min: np.ndarray  # [Z, Z] empty-driving minutes at the start hour
    demand: np.ndarray  # [H, Z, Z] expected trips per period
    price: np.ndarray  # [Z, Z] demand-weighted mean price over the window (0: no trip)
    trip_min: np.ndarray  # [Z, Z] demand-weighted mean trip minutes (0: no trip)

    @property
    def fare(self) -> np.ndarray:
        """What a trip earns in our model: its price less the peer's operating cost."""
        return np.maximum(self.price - self.beta * self.trip_min, 0.0)


def _rows(doc: dict, src: str, key: str, fields: tuple[str, ...]) -> pd.DataFrame:
    rows = doc.get(key)
    if not isinstance(rows, list) or not rows:
        raise InputError(src, key, "missing or empty (need a list of records)")
    df = pd.DataFrame(rows)
    for f in fields:
        if f not in df.columns:
            raise InputError(src, f"{key}.{f}", "missing field")
        v = pd.to_numeric(df[f], errors="coerce")
        if not np.isfinite(v).all() or (v < 0).any():
            k = int(np.argmax(~np.isfinite(v) | (v < 0)))
            raise InputError(src, f"{key}[{k}].{f}", f"must be a finite number >= 0 (got {df[f].iloc[k]!r})")
        df[f] = v
    return df


def read_city(scenario_json: str | Path, params: dict, name: str, peer_steps: int = PEER_STEPS,
              steps_per_period: int = STEPS_PER_PERIOD) -> City:
    """Read ``scenario_<name>.json`` with ``params`` (its entry of calibrated_parameters.json):
    the peer's window of ``peer_steps`` steps, in periods of ``steps_per_period`` steps."""
    src = str(scenario_json)
    doc = read_json(scenario_json)
    for key in ("demand_ratio", "json_hr", "beta"):
        if not isinstance(params.get(key), (int, float)) or not math.isfinite(params[key]) or params[key] < 0:
            raise InputError("calibrated_parameters.json", f"{name}.{key}", f"missing or not a number >= 0 (got {params.get(key)!r})")
    step = int(params.get("test_tstep", PEER_STEP_MIN))
    if step < 1 or peer_steps < 1 or steps_per_period < 1 or peer_steps % steps_per_period:
        raise InputError(src, None, f"need steps >= 1 in whole periods and minutes per step >= 1 "
                                    f"(got {peer_steps} steps of {step} min, {steps_per_period} per period)")
    period_min = step * steps_per_period
    steps = peer_steps // steps_per_period
    try:
        n = int(doc["nlat"]) * int(doc["nlon"])
    except (KeyError, TypeError, ValueError):
        raise InputError(src, "nlat", "need integer nlat and nlon (the region grid)") from None
    if n < 2:
        raise InputError(src, "nlat", f"need at least 2 regions (got {n})")
    dem = _rows(doc, src, "demand", ("time_stamp", "origin", "destination", "demand", "travel_time", "price"))
    reb = _rows(doc, src, "rebTime", ("time_stamp", "origin", "destination", "reb_time"))
    acc = _rows(doc, src, "totalAcc", ("hour", "acc"))
    topo = _rows(doc, src, "topology_graph", ("i", "j"))
    for df, key, cols in ((dem, "demand", ("origin", "destination")), (reb, "rebTime", ("origin", "destination")),
                          (topo, "topology_graph", ("i", "j"))):
        for c in cols:
            bad = (df[c] >= n) | (df[c] != df[c].round())
            if bad.any():
                raise InputError(src, f"{key}[{int(np.argmax(bad))}].{c}", f"not a region in 0..{n - 1}")
            df[c] = df[c].astype(int)

    hour = int(params["json_hr"])
    start = hour * 60
    ratio = float(params["demand_ratio"])
    win = dem[(dem.time_stamp >= start) & (dem.time_stamp < start + peer_steps * step)]
    if win.empty:
        raise InputError(src, "demand", f"no trips in the window {hour}:00 + {peer_steps * step} min")
    period = ((win.time_stamp - start) // period_min).astype(int).to_numpy()
    o, d = win.origin.to_numpy(), win.destination.to_numpy()
    w = win.demand.to_numpy() * ratio
    demand = np.zeros((steps, n, n))
    np.add.at(demand, (period, o, d), w)
    tot, price, trip = (np.zeros((n, n)) for _ in range(3))
    np.add.at(tot, (o, d), w)
    np.add.at(price, (o, d), w * win.price.to_numpy())
    np.add.at(trip, (o, d), w * win.travel_time.to_numpy())
    with np.errstate(invalid="ignore", divide="ignore"):
        price = np.where(tot > 0, price / tot, 0.0)
        trip = np.where(tot > 0, trip / tot, 0.0)

    at = reb[reb.time_stamp == hour]
    reb_min = np.full((n, n), np.nan)
    reb_min[at.origin.to_numpy(), at.destination.to_numpy()] = at.reb_time.to_numpy()
    np.fill_diagonal(reb_min, np.where(np.isnan(np.diag(reb_min)), 0.0, np.diag(reb_min)))
    if np.isnan(reb_min).any():
        i, j = map(int, np.argwhere(np.isnan(reb_min))[0])
        raise InputError(src, "rebTime", f"no time from region {i} to {j} at hour {hour}")

    mid = hour + int(round(step / 2 * peer_steps / 60))  # the peer's rule (macro_env.Scenario)
    row = acc[acc.hour == mid]
    if row.empty:
        raise InputError(src, "totalAcc", f"no fleet size for hour {mid}")
    fleet = int(row.acc.iloc[0]) // n * n

    nb = [set() for _ in range(n)]
    for i, j in zip(topo.i, topo.j):
        if i != j:
            nb[i].add(j)
            nb[j].add(i)
    return City(name=name, source=src, step_min=period_min, peer_step_min=step, start_min=start, steps=steps, demand_ratio=ratio,
                beta=float(params["beta"]), fleet=fleet, zone_ids=[f"r{k}" for k in range(n)],
                adjacency=[sorted(s) for s in nb], reb_min=reb_min, demand=demand, price=price, trip_min=trip)


def mds_layout(dist: np.ndarray) -> np.ndarray:
    """Classical multidimensional scaling: [Z, 2] points whose distances approximate ``dist``."""
    d = (dist + dist.T) / 2.0
    n = len(d)
    j = np.eye(n) - 1.0 / n
    b = -0.5 * j @ (d**2) @ j
    val, vec = np.linalg.eigh(b)
    top = np.argsort(val)[::-1][:2]
    return vec[:, top] * np.sqrt(np.maximum(val[top], 0.0))


def write_city(city: City, out: str | Path) -> Path:
    """Write ``scenario.toml``, ``zones.json``, ``demand.csv`` and ``pairs.csv`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    Z = len(city.zone_ids)
    dist_m = city.reb_min / 60.0 * NOMINAL_KMH * 1000.0
    xy = mds_layout(dist_m)
    write_zones_file(out / "zones.json", city.zone_ids, xy, city.adjacency, dist_m, np.asarray(city.reb_min) * 60.0)

    t, o, d = np.nonzero(city.demand)
    ids = np.asarray(city.zone_ids)
    pd.DataFrame({"period": t, "origin": ids[o], "destination": ids[d],
                  "count": np.round(city.demand[t, o, d], 6)}).to_csv(out / "demand.csv", index=False)
    o, d = np.nonzero(city.trip_min > 0)
    pd.DataFrame({"origin": ids[o], "destination": ids[d], "fare": np.round(city.fare[o, d], 4),
                  "time_s": np.round(city.trip_min[o, d] * 60.0, 1)}).to_csv(out / "pairs.csv", index=False)

    period_s = city.step_min * 60
    w = city.demand.sum(0)[city.trip_min > 0]
    tt = city.trip_min[city.trip_min > 0]
    order = np.argsort(tt, kind="stable")
    longest = float(tt[order][np.searchsorted(np.cumsum(w[order]) / w.sum(), BUSY_QUANTILE)]) * 60.0
    max_busy = max(0, int(math.ceil(longest / period_s - 1e-9)) - 1)
    h, m = divmod(city.start_min, 60)
    trips = city.demand.sum()
    toml = f"""# {city.name}: RL4AMOD's zonal demand (real trip records; MIT, see ../_sources/rl4amod/NOTICE.md),
# imported by `python scenarios/build.py` from {Path(city.source).name}; do not edit by hand.
# The peer's evaluation window ({city.steps * city.step_min // city.peer_step_min} steps of {city.peer_step_min} min from {h:02d}:{m:02d}) in {city.steps} periods of two steps:
# its demand, trip durations, fleet and costs (why two steps: see cdec_sumo/rl4amod.py).
# {Z} regions, {city.fleet} vehicles ({city.fleet // Z} per region, the peer's split), {trips:.0f} expected trips
# (demand_ratio {city.demand_ratio:g}); fares are prices net of {city.beta:g} per driving minute.
name = "{city.name}"
seed = 0
fleet_size = {city.fleet}
horizon = {city.steps}
period_s = {period_s}
start_hour = {city.start_min / 60:g}

[zones]
file = "zones.json"           # adjacency: the peer's topology_graph; time_s: its rebTime at {h:02d}:00

[initial]
distribution = "uniform"

[demand]
file = "demand.csv"
sampling = "poisson"

[fares]
file = "pairs.csv"            # fare per pair: mean price less beta x mean trip minutes
base = 0.0
per_km = 0.0

[costs]
move_per_km = 0.0
move_per_min = {city.beta:g}          # the peer's beta

[qos]
weight = 0.0

[busy]
file = "pairs.csv"            # time_s: mean trip duration per pair
max_periods = {max_busy}             # trips up to {longest / 60:.0f} min ({BUSY_QUANTILE:.0%} of them) in {city.step_min}-min periods
"""
    (out / "scenario.toml").write_text(toml)
    return out / "scenario.toml"


def import_city(scenario_json: str | Path, params_json: str | Path, name: str, out: str | Path) -> Path:
    """Read one city and write its scenario folder; returns the scenario file."""
    params = read_json(params_json)
    if name not in params or not isinstance(params[name], dict):
        raise InputError(params_json, name, f"no parameters for this city (have: {', '.join(sorted(params))})")
    return write_city(read_city(scenario_json, params[name], name), out)


__all__ = ["City", "read_city", "write_city", "import_city", "read_json", "mds_layout"]
