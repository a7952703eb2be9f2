"""Scenario files: one TOML file describes a taxi city for both simulators.

A scenario gives the zones and their adjacency (an explicit list, a generated grid, or a SUMO
network with a TAZ file via its zones sidecar JSON), the fleet, the horizon and period length,
the initial distribution, the demand (OD tables by period from CSV/Parquet, or a generator with
a daily profile), fares, move costs, the QoS reward, the optional busy-state extension and an
optional calibration file. The format is documented in README.md ("Scenario format").

Every table is read strictly through :class:`cdec_sumo.config.Table`: unknown keys (with the
nearest known one suggested), wrong types, non-finite numbers and values out of range are an
:class:`~cdec_sumo.errors.InputError` naming the file and the field, and so are zone graphs
that are not connected, and sizes whose count tables would not fit in memory (checked before
anything of that size is allocated; :func:`check_memory`).

Imports numpy, pandas and tomllib only; it never imports SUMO (a network scenario reads the
zones sidecar JSON that ``networks/build.py`` or ``cdec_sumo.sumo.partition`` writes, through
:mod:`cdec_sumo.zones_file`).
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .config import MAX_FLEET, MAX_SEED, Table
from .errors import InputError, did_you_mean
from .zones_file import read_zones_file

BUILTIN_DIR = Path(__file__).parent / "data"
MAX_MONEY = 1e9  # a fare, cost or QoS weight beyond this is a typo (and revenue sums would overflow)
MAX_TRIPS = 1e9  # passengers per period or table row (the Poisson sampler's limit is far above)
MAX_KM = 1e4  # a zone size or spacing beyond this is a typo (a city is not wider than a continent)
MEMORY_ENV = "CDEC_SUMO_MEMORY_GB"

TOP_KEYS = ("name", "domain", "seed", "fleet_size", "horizon", "period_s", "start_hour", "zones", "network",
            "initial", "demand", "fares", "costs", "qos", "busy", "learning", "sumo", "calibration")
GENERATOR_KEYS = ("generator", "trips_per_period", "business_zones", "residential_zones", "peak_factor",
                  "night_factor", "hub_weight")
DEMAND_KEYS = ("file", "max_var", "sampling", "distance_decay_km", "events") + GENERATOR_KEYS
DEMAND_COLUMNS = ("period", "origin", "destination", "count")
PAIR_COLUMNS = ("origin", "destination", "fare", "time_s")  # a zone-pair table ([fares] / [busy] file)
CALIBRATION_SUFFIXES = (".toml",)  # what cdec-sumo calibrate writes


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
    calibration: Path | None = None  # [calibration] file (Parquet or TOML), resolved; None: none
    trip_time_s: np.ndarray | None = None  # [Z, Z] a passenger trip's duration ([busy] file); None: time_s
    domain: str = "taxi"  # the registered domain this scenario builds (cdec_sumo.domains)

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
        """What a trained policy depends on: zones, adjacency, horizon, busy states (and, where
        there is one, the calibration: the file as the scenario names it and the SHA-256 of its
        bytes, so that a checkpoint trained before a recalibration does not load after it)."""
        out: dict[str, Any] = {
            "zone_ids": list(self.zone_ids),
            "neighbors": [list(map(int, n)) for n in self.neighbors],
            "horizon": int(self.horizon),
            "max_busy_periods": int(self.max_busy_periods),
        }
        if self.calibration is not None:
            out["calibration"] = Path(os.path.relpath(self.calibration, Path(self.source).parent)).as_posix()
            out["calibration_sha256"] = file_digest(self.calibration)
        return out

    def check_memory(self, batch: int, flag: str = "--batch", transitions: bool = True) -> None:
        """Refuse a batch of episodes whose count tables would not fit (see :func:`check_memory`;
        ``transitions=False``: a run that keeps no ``n_sas``)."""
        n_actions = 1 + max((len(n) for n in self.neighbors), default=0)
        check_memory(flag, None, self.horizon, self.n_zones, self.max_busy_periods, n_actions, batch, transitions)


def file_digest(path: Path) -> str:
    """The SHA-256 of a file's bytes, in hex."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclass
class DomainScenario:
    """A scenario of a domain other than taxis (``domain = "police"`` ...): its name, seed,
    ``[learning]`` table and the domain's own parameters (its ``[<domain>]`` table, checked
    against :meth:`~cdec_sumo.domain.Domain.parameters`); ``make_domain`` builds the domain."""

    name: str
    source: str
    domain: str
    seed: int
    params: dict[str, Any]
    learning: dict[str, Any] = field(default_factory=dict)
    fleet_size: int = 0  # the agents and the periods of the domain it builds (filled at load)
    horizon: int = 0
    n_states: int = 0
    n_actions: int = 0
    sumo: dict[str, Any] = field(default_factory=dict)  # no SUMO side
    fleet_param: str | None = None  # the parameter --fleet-size sets ("agents", "cars")

    def with_overrides(self, **kw: Any) -> "DomainScenario":
        bad = [k for k in kw if k != "fleet_size"]
        if bad:
            raise InputError(self.source, bad[0], f"not a parameter of the {self.domain} domain (a taxi override)")
        if "fleet_size" in kw:
            if self.fleet_param is None:
                raise InputError(self.source, "fleet_size", f"the {self.domain} domain has no fleet size to set")
            import dataclasses

            return _domain_scenario_built(dataclasses.replace(
                self, params={**self.params, self.fleet_param: int(kw["fleet_size"])}))
        return self

    def check_memory(self, batch: int, flag: str = "--batch", transitions: bool = True) -> None:
        # n_sas [B, H, S, A, S] int32 (where kept), n_s and n_sa besides: a taxi city's bound
        need = 4 * batch * self.horizon * self.n_states * self.n_actions * ((self.n_states if transitions else 0) + 2)
        limit = memory_limit_bytes()
        if need > limit:
            raise InputError(flag, None, f"{batch} episode(s) would need {_gib(need)} of count tables; "
                                         f"the limit is {_gib(limit)}")


FLEET_PARAMS = ("agents", "cars")  # the parameter names a domain's fleet size goes by
MAX_PARAM = 10_000  # a domain's integer parameter (grid size, cars, periods) beyond this is a typo


def _domain_scenario(r: Table, domain: str, name: str) -> DomainScenario:
    """A non-taxi scenario: top-level name, seed, [learning], and the domain's own table."""
    from .domains import domain_class

    cls = domain_class(domain)
    known = ("name", "domain", "seed", "learning", domain)
    for key in r.table:
        if key not in known and key in TOP_KEYS:
            raise r.error(key, f"a taxi city's table, not used by the {domain} domain "
                               f"(it reads: {', '.join(known)})")
    r.keys(known)
    defaults = cls.parameters()
    t = r.sub(domain, defaults)
    params: dict[str, Any] = {}
    for key, default in defaults.items():
        if not t.has(key):
            continue
        if isinstance(default, bool):
            params[key] = t.flag(key)
        elif isinstance(default, int):
            params[key] = t.integer(key, lo=0, hi=MAX_PARAM)
        elif isinstance(default, float):
            params[key] = t.number(key, lo=0.0)
        elif isinstance(default, tuple):
            v = t.items(key)
            if not (isinstance(v, list) and len(v) == len(default)
                    and all(isinstance(x, type(d)) and not isinstance(x, bool) for x, d in zip(v, default))):
                raise t.error(key, f"must be a list like {list(default)}")
            params[key] = tuple(v)
        else:
            params[key] = t.any(key)
    fleet = next((k for k in FLEET_PARAMS if k in defaults), None)
    scen = DomainScenario(name=name, source=r.source, domain=domain, seed=r.integer("seed", 0, lo=0, hi=MAX_SEED),
                          params=params, learning=r.sub("learning").table, fleet_param=fleet)
    return _domain_scenario_built(scen)


def _domain_scenario_built(scen: DomainScenario) -> DomainScenario:
    """``scen`` with the sizes of the domain it builds (a parameter the domain refuses: one line)."""
    from .domains import domain_class

    try:
        dom = domain_class(scen.domain).from_scenario(scen)
    except (ValueError, TypeError) as err:
        raise InputError(scen.source, scen.domain, str(err)) from None
    scen.fleet_size, scen.horizon = int(dom.fleet_size), int(dom.horizon)
    scen.n_states, scen.n_actions = int(dom.n_states), int(dom.n_actions)
    return scen


def require_taxi_city(scen, command: str) -> None:
    """Refuse a scenario of another domain for a command that runs a taxi city in SUMO."""
    if scen.domain != "taxi":
        raise InputError(scen.source, "domain", f"cdec-sumo {command} runs a taxi city in SUMO; this scenario "
                                                f"is the {scen.domain} domain (train, evaluate, simulate and sweep run it)")


def _sigma(seed: int, n_zones: int, max_var: float) -> np.ndarray:
    # The problem setting (thesis §5.6.1) is fixed by the scenario seed, not by the episode.
    return np.random.default_rng([seed, 7]).uniform(0.0, max_var, n_zones)


# --------------------------------------------------------------------------- memory

def memory_limit_bytes() -> int:
    """Half of this machine's memory, or ``CDEC_SUMO_MEMORY_GB``."""
    env = os.environ.get(MEMORY_ENV)
    if env:
        try:
            gb = float(env)
        except ValueError:
            gb = float("nan")
        if not gb > 0 or gb == float("inf"):
            raise InputError(MEMORY_ENV, None, f"must be a positive number of GiB (got {env!r})")
        return int(gb * 2**30)
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2


def _gib(n: float) -> str:
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n / 2**10:.3g} KiB"


def check_memory(source: object, field: str | None, horizon: int, n_zones: int, max_busy: int,
                 n_actions: int, batch: int = 1, transitions: bool = True) -> None:
    """Refuse sizes whose count tables would not fit, before anything of that size is allocated.

    A batch of B episodes holds ``n_sas`` [B, H, S, A, S] (int32, S = Z (C + 1) states) and its
    sampled demand [B, H, Z, Z] (int64), besides the scenario's expected demand [H, Z, Z].
    """
    S = n_zones * (max_busy + 1)
    per_episode = 4 * (horizon * S * n_actions * ((S if transitions else 0) + 1) + (horizon + 1) * S) \
        + 8 * horizon * n_zones**2
    need = batch * per_episode + 8 * horizon * n_zones**2
    limit = memory_limit_bytes()
    if need > limit:
        why = "" if os.environ.get(MEMORY_ENV) else f"half of this machine's memory; {MEMORY_ENV} sets it"
        raise InputError(source, field,
                         f"{batch} episode(s) x {horizon} periods x {S} states x {n_actions} actions x {S} states "
                         f"would need {_gib(need)} of count tables; the limit is {_gib(limit)}"
                         + (f" ({why})" if why else ""))


# --------------------------------------------------------------------------- loading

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
    if not path.is_file():
        raise InputError(path, None, "scenario file not found")
    return path


def load_scenario(spec: str | Path, **overrides: Any) -> "Scenario | DomainScenario":
    """Read and check a scenario; ``overrides`` replace fields after loading."""
    path = resolve_path(spec)
    src = str(path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise InputError(src, None, f"not valid TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(src, None, f"cannot read: {err}") from None
    table = Table(src, raw)
    scen = _build(table if raw.get("domain", "taxi") != "taxi" else table.keys(TOP_KEYS), path.parent)
    return scen.with_overrides(**overrides) if overrides else scen


def _build(r: Table, base: Path) -> Scenario:
    name = r.text("name", Path(r.source).parent.name)
    from .domains import DOMAINS

    domain = r.text("domain", "taxi", choices=tuple(DOMAINS))
    if domain != "taxi":
        return _domain_scenario(r, domain, name)
    seed = r.integer("seed", 0, lo=0, hi=MAX_SEED)
    fleet = r.integer("fleet_size", lo=1, hi=MAX_FLEET)
    horizon = r.integer("horizon", lo=1)
    period_s = r.number("period_s", 1800.0, lo=1.0, hi=86400.0)
    start_hour = r.number("start_hour", 0.0, lo=0.0, hi=24.0)
    if start_hour == 24.0:
        raise r.error("start_hour", "must be in [0, 24) (got 24.0)")
    busy = r.sub("busy", ("max_periods", "speed_kmh", "file"))
    max_busy = busy.integer("max_periods", 0, lo=0)
    speed_kmh = busy.number("speed_kmh", 25.0, lo=1.0, hi=1000.0)

    network: dict[str, str] = {}
    zone_ids, xy_km, neighbors, dist_km, time_s = _zones(r, base, network, horizon, max_busy)
    n_z = len(zone_ids)
    index = {z: k for k, z in enumerate(zone_ids)}
    check_memory(r.source, None, horizon, n_z, max_busy, 1 + max(map(len, neighbors), default=0))
    if not network:
        # Without a network, free-flow time is distance over the nominal taxi speed.
        time_s = dist_km / speed_kmh * 3600.0

    demand = r.sub("demand", DEMAND_KEYS, required=True)
    demand_mean = _demand(demand, base, index, horizon, period_s, start_hour, dist_km)
    max_var = demand.number("max_var", 0.0, lo=0.0)
    sampling = demand.text("sampling", "poisson", choices=("poisson", "round"))

    initial = _initial(r.sub("initial", ("distribution",)), index, demand_mean)

    fares = r.sub("fares", ("base", "per_km", "file"))
    fare = (fares.number("base", 3.0, lo=0.0, hi=MAX_MONEY)
            + fares.number("per_km", 1.5, lo=0.0, hi=MAX_MONEY) * dist_km)
    if fares.has("file"):  # per-pair fares (e.g. from trip records); the formula for the others
        table_fare, given = _pair_file(fares, "file", base, index, "fare", MAX_MONEY)
        fare = np.where(given, table_fare, fare)
    costs = r.sub("costs", ("move_per_km", "move_per_min"))
    move_cost = (costs.number("move_per_km", 0.3, lo=0.0, hi=MAX_MONEY) * dist_km
                 + costs.number("move_per_min", 0.0, lo=0.0, hi=MAX_MONEY) * time_s / 60.0) * (1.0 - np.eye(n_z))
    trip_time_s = None
    if busy.has("file"):  # trip durations per pair (busy periods); free-flow time for the others
        table_time, given = _pair_file(busy, "file", base, index, "time_s", 7 * 86400.0)
        trip_time_s = np.where(given, table_time, time_s)
    for arr, table, key in ((fare, fares, "per_km"), (move_cost, costs, "move_per_km")):
        if not np.isfinite(arr).all():  # a large rate times a large distance
            raise table.error(key, "gives non-finite amounts with these distances")

    qos = r.sub("qos", ("alpha", "weight", "zones"))
    alpha = qos.number("alpha", 0.95, lo=0.0, hi=1.0)
    weight = qos.number("weight", 0.0, lo=0.0, hi=MAX_MONEY)
    sel = qos.any("zones", 15)
    qos_zones = np.zeros(n_z, bool)
    if isinstance(sel, list):
        for z in sel:
            qos_zones[_zone_index(qos, "zones", z, index)] = True
    else:
        n_busiest = qos.integer("zones", 15, lo=0)
        busiest = np.argsort(-demand_mean.sum((0, 2)), kind="stable")[: min(n_busiest, n_z)]
        qos_zones[busiest] = True

    learning = r.sub("learning").table
    sumo = r.sub("sumo").table
    calibration = _calibration(r, base)

    return Scenario(
        name=name, source=r.source, seed=seed, fleet_size=fleet, horizon=horizon, period_s=period_s,
        start_hour=start_hour, zone_ids=zone_ids, xy_km=xy_km, neighbors=neighbors, dist_km=dist_km,
        time_s=time_s, initial=initial, demand_mean=demand_mean, max_var=max_var,
        demand_sampling=sampling, sigma=_sigma(seed, n_z, max_var), fare=fare, move_cost=move_cost,
        qos_alpha=alpha, qos_weight=weight, qos_zones=qos_zones, max_busy_periods=max_busy,
        network=network, sumo=dict(sumo), learning=dict(learning), calibration=calibration,
        trip_time_s=trip_time_s, domain=domain,
    )


def _zone_index(t: Table, key: str, zone: Any, index: dict[str, int]) -> int:
    if not isinstance(zone, str) or zone not in index:
        hint = did_you_mean(zone, index) if isinstance(zone, str) else ""
        raise t.error(key, f"unknown zone {zone!r}{hint}")
    return index[zone]


def _calibration(r: Table, base: Path) -> Path | None:
    if not r.has("calibration"):
        return None
    cal = r.sub("calibration", ("file",))
    path = base / cal.text("file")
    if path.suffix not in CALIBRATION_SUFFIXES:
        raise cal.error("file", f"must be the .toml file cdec-sumo calibrate writes (got {path.name!r})")
    if not path.is_file():
        raise cal.error("file", f"{path}: calibration file not found")
    return path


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
trips_per_period = {trips_per_period}    # mean over the horizon; where `cdec-sumo calibrate` notes that the
                         # fleet is not short (every request served), raise it: repositioning has nothing to win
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


def _zones(r: Table, base: Path, network: dict[str, str], horizon: int, max_busy: int):
    zones = r.sub("zones", ("grid", "ids", "xy_km", "adjacency", "intra_km", "file"), required=True)
    net = r.sub("network", ("net", "taz", "zones_file"))
    for k in ("net", "taz"):
        if net.has(k):
            network[k] = str(_network_path(base, net.text(k)))
    kinds = [k for k in ("grid", "ids", "file") if zones.has(k)] + (["zones_file"] if net.has("zones_file") else [])
    if len(kinds) > 1:
        raise zones.error(kinds[1], f"give the zones one way: {' or '.join(kinds)}")
    if not kinds:
        raise zones.error("ids", "missing field (or [zones.grid], or [network] zones_file)")
    if kinds[0] in ("file", "zones_file"):
        for key in ("xy_km", "adjacency", "intra_km"):
            if zones.has(key):
                raise zones.error(key, "not used with a zones file (remove it)")
        zpath = base / (net.text("zones_file") if net.has("zones_file") else zones.text("file"))
        network["zones_file"] = str(zpath)
        ids, xy, neighbors, dist, time_s = _zones_from_json(zpath)
    elif kinds[0] == "grid":
        for key in ("xy_km", "adjacency", "intra_km"):
            if zones.has(key):
                raise zones.error(key, "not used with [zones.grid] (remove it)")
        ids, xy, neighbors, dist = _grid(zones.sub("grid", ("nx", "ny", "spacing_km", "diagonals"), required=True),
                                         horizon, max_busy)
        time_s = dist * 0.0
    else:
        ids, xy, neighbors, dist = _explicit_zones(zones)
        time_s = None
    _check_connected(network.get("zones_file", r.source), ids, neighbors)
    return ids, xy, neighbors, dist, time_s


def _grid(g: Table, horizon: int, max_busy: int):
    nx, ny = g.integer("nx", lo=1), g.integer("ny", lo=1)
    spacing = g.number("spacing_km", 2.0, lo=0.0, hi=MAX_KM, lo_open=True)
    diag = g.flag("diagonals", False)
    n = nx * ny
    check_memory(g.source, None, horizon, n, max_busy, 1 + min(n - 1, 8 if diag else 4))
    ids = [f"z{k}" for k in range(n)]
    xy = np.array([[(k % nx) * spacing, (k // nx) * spacing] for k in range(n)], float)
    neighbors = []
    for k in range(n):
        x, y = k % nx, k // nx
        nb = []
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if (dx, dy) == (0, 0) or (dx and dy and not diag):
                    continue
                if 0 <= x + dx < nx and 0 <= y + dy < ny:
                    nb.append((y + dy) * nx + x + dx)
        neighbors.append(sorted(nb))
    return ids, xy, neighbors, _centroid_dist(xy, spacing / 2)


def _explicit_zones(zones: Table):
    ids = zones.items("ids")
    if not ids or not all(isinstance(z, str) and z for z in ids):
        raise zones.error("ids", "must be a non-empty list of zone names")
    if len(set(ids)) != len(ids):
        raise zones.error("ids", f"duplicate zone {next(z for z in ids if ids.count(z) > 1)!r}")
    index = {z: k for k, z in enumerate(ids)}
    points = zones.items("xy_km")
    try:
        xy = np.asarray(points, float)
    except (TypeError, ValueError):
        xy = None
    if xy is None or xy.shape != (len(ids), 2):
        raise zones.error("xy_km", f"must give one [x, y] per zone ({len(ids)} zones)")
    if not np.isfinite(xy).all():
        raise zones.error("xy_km", "must be finite numbers")
    adj = zones.sub("adjacency", ids)
    neighbors = [set() for _ in ids]
    for z, nbs in adj.table.items():
        if not isinstance(nbs, list):
            raise adj.error(z, "must be a list of zone ids")
        for n in nbs:
            j = _zone_index(adj, z, n, index)
            if j != index[z]:  # adjacency is symmetric: a road from z to n is a road back here
                neighbors[index[z]].add(j)
                neighbors[j].add(index[z])
    intra = zones.number("intra_km", 1.0, lo=0.0, hi=MAX_KM, lo_open=True)
    dist = _centroid_dist(xy, intra)
    if not np.isfinite(dist).all():
        raise zones.error("xy_km", "coordinates too large: distances overflow")
    return list(ids), xy, [sorted(n) for n in neighbors], dist


def _check_connected(source: str, ids: list[str], neighbors: list[list[int]]) -> None:
    """Every zone reachable from every other (taxis of one part could never serve the other)."""
    seen, todo = {0}, [0]
    while todo:
        for j in neighbors[todo.pop()]:
            if j not in seen:
                seen.add(j)
                todo.append(j)
    if len(seen) < len(ids):
        cut = next(z for k, z in enumerate(ids) if k not in seen)
        raise InputError(source, "zones", f"the zone graph is not connected: {cut!r} cannot be reached "
                                          f"from {ids[0]!r}")


def _centroid_dist(xy: np.ndarray, intra_km: float) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        dist = np.sqrt(((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(dist, intra_km)
    return dist


def _zones_from_json(path: Path):
    doc = read_zones_file(path)
    # Zones adjacent in either direction can be reached by a short drive.
    sym = [set(nb) for nb in doc.adjacency]
    for k, nb in enumerate(doc.adjacency):
        for j in nb:
            sym[j].add(k)
    return doc.zone_ids, doc.centroid_xy / 1000.0, [sorted(s) for s in sym], doc.dist_m / 1000.0, doc.time_s


# --------------------------------------------------------------------------- demand

def _demand(d: Table, base: Path, index, horizon, period_s, start_hour, dist_km) -> np.ndarray:
    n_z = len(index)
    decay_km = d.number("distance_decay_km", 5.0, lo=0.0, lo_open=True)
    if d.has("file"):
        for key in GENERATOR_KEYS:
            if d.has(key):
                raise d.error(key, "not used with demand.file (remove one of them)")
        out = _demand_file(base / d.text("file"), index, horizon)
    else:
        d.text("generator", "daily_profile", choices=("daily_profile",))
        trips = d.number("trips_per_period", lo=0.0, hi=MAX_TRIPS)
        business = [_zone_index(d, "business_zones", z, index) for z in d.items("business_zones", [])]
        residential = [_zone_index(d, "residential_zones", z, index) for z in d.items("residential_zones", [])]
        peak_factor = d.number("peak_factor", 2.5, lo=1.0, hi=100.0)
        night_factor = d.number("night_factor", 0.3, lo=0.0, hi=1.0, lo_open=True)
        hub_weight = d.number("hub_weight", 3.0, lo=1.0, hi=100.0)
        hours = (start_hour + (np.arange(horizon) + 0.5) * period_s / 3600.0) % 24.0
        with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
            out = daily_profile_demand(n_z, hours, trips, np.asarray(business, int),
                                       np.asarray(residential, int), dist_km, peak_factor, night_factor, decay_km,
                                       hub_weight)
        if not np.isfinite(out).all():  # every trip weight exp(-dist / decay) underflowed to 0
            raise d.error("distance_decay_km", f"too small for distances of {dist_km.min():g} km and more")
    for k, ev in enumerate(d.items("events", [])):
        if not isinstance(ev, dict):
            raise d.error(f"events[{k}]", "must be a table (zone, periods, trips)")
        _add_event(out, Table(d.source, ev, f"{d.prefix}events[{k}].").keys(("zone", "periods", "trips")),
                   index, dist_km, decay_km)
    return out


def _add_event(demand: np.ndarray, ev: Table, index, dist_km: np.ndarray, decay_km: float) -> None:
    """Add an event's crowd to ``demand`` [H, Z, Z] in place: ``trips`` extra passengers per period
    leaving ``zone`` in each of ``periods``, to the other zones by ``exp(-dist / decay_km)``.

    A venue letting out (a stadium, a concert hall, a station at a train's arrival): demand
    that is known in advance, so a policy that sees the period can bring taxis in before it.
    """
    z = _zone_index(ev, "zone", ev.text("zone"), index)
    horizon = demand.shape[0]
    periods = ev.items("periods")
    if not periods or not all(isinstance(t, int) and not isinstance(t, bool) and 0 <= t < horizon for t in periods):
        raise ev.error("periods", f"must be a non-empty list of periods in [0, {horizon}) (got {periods!r})")
    trips = ev.number("trips", lo=0.0, hi=MAX_TRIPS)
    with np.errstate(under="ignore"):
        w = np.exp(-dist_km[z] / decay_km)
    w[z] = 0.0
    if w.sum() <= 0:
        raise ev.error("zone", f"{ev.table['zone']!r} has no other zone near enough to send its crowd to")
    for t in sorted(set(periods)):
        demand[t, z] += trips * w / w.sum()


def daily_profile_demand(n_z, hours, trips, business, residential, dist_km,
                         peak_factor=2.5, night_factor=0.3, decay_km=5.0, hub_weight=3.0) -> np.ndarray:
    """Expected OD demand [H, Z, Z] with a morning and an evening peak.

    In the morning peak (around 8h) trips go mostly from residential to business zones, in the
    evening peak (around 18h) back; at night demand drops to ``night_factor``. Longer trips are
    rarer (``exp(-dist / decay_km)``). ``trips`` is the mean total over a day's periods.
    ``hub_weight``: how many times an ordinary zone a residential zone sends in the morning (and
    a business zone attracts), and the reverse in the evening: how strongly zones differ.
    """
    def bump(h, centre, width=1.5):
        return np.exp(-0.5 * ((h - centre) / width) ** 2)

    morning, evening = bump(hours, 8.0), bump(hours, 18.0)
    night = bump(hours, 3.0, 2.5)
    level = 1.0 + (peak_factor - 1.0) * (morning + evening) - (1.0 - night_factor) * night
    level = level / level.mean()
    w_home, w_work = np.ones(n_z), np.ones(n_z)
    w_home[residential] = hub_weight
    w_work[business] = hub_weight
    decay = np.exp(-dist_km / decay_km)
    out = np.empty((len(hours), n_z, n_z))
    for t in range(len(hours)):
        m, e = morning[t], evening[t]
        orig = (1 - m - e) + m * w_home + e * w_work + 0.5 * (w_home + w_work) * 0.2
        dest = (1 - m - e) + m * w_work + e * w_home + 0.5 * (w_home + w_work) * 0.2
        od = orig[:, None] * dest[None, :] * decay
        out[t] = trips * level[t] * od / od.sum()
    return out


def _demand_file(path: Path, index, horizon) -> np.ndarray:
    src = str(path)
    df = _read_table(path, "demand", DEMAND_COLUMNS)
    for col in DEMAND_COLUMNS:
        if col not in df.columns:
            raise InputError(src, col, f"missing column (need {', '.join(DEMAND_COLUMNS)})")
    zones = {col: _zone_column(df, src, col, index) for col in ("origin", "destination")}
    count = _number_column(df, src, "count", MAX_TRIPS)
    period = pd.to_numeric(df["period"], errors="coerce").astype(float)
    bad = ~np.isfinite(period) | (period != period.round()) | (period < 0) | (period >= horizon)
    if bad.any():
        raise InputError(src, "period", f"must be integers in [0, {horizon}) "
                                        f"(row {_row(bad)}: {str(df['period'].iloc[_row(bad) - 2])!r})")
    out = np.zeros((horizon, len(index), len(index)))
    np.add.at(out, (period.to_numpy(int), zones["origin"], zones["destination"]), count)
    return out


def _read_table(path: Path, what: str, columns: tuple[str, ...]) -> pd.DataFrame:
    """A CSV or Parquet table, every column known (the nearest known one suggested)."""
    src = str(path)
    try:
        df = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
    except FileNotFoundError:
        raise InputError(src, None, f"{what} file not found") from None
    except pd.errors.EmptyDataError:
        raise InputError(src, None, f"empty {what} table (need the columns {', '.join(columns)})") from None
    except Exception as err:  # pandas/pyarrow raise many types for a broken file
        raise InputError(src, None, f"unreadable {what} table: {str(err).splitlines()[0]}") from None
    for col in df.columns:
        if col not in columns:
            raise InputError(src, str(col), f"unknown column{did_you_mean(str(col), columns)} "
                                            f"(have: {', '.join(columns)})")
    if len(df) == 0:
        raise InputError(src, None, "the table has a header and no rows")
    return df


def _row(mask) -> int:
    """The 1-based file row (after the header) of the first True in ``mask``."""
    return int(np.argmax(np.asarray(mask))) + 2


def _zone_column(df: pd.DataFrame, src: str, col: str, index) -> np.ndarray:
    names = pd.Series(["" if pd.isna(v) else str(v) for v in df[col]], dtype=object)
    unknown = ~names.isin(list(index))
    if unknown.any():
        bad = names[unknown].iloc[0]
        raise InputError(src, col, f"unknown zone {bad!r}{did_you_mean(bad, index)} in row {_row(unknown)}")
    return names.map(index).to_numpy(int)


def _number_column(df: pd.DataFrame, src: str, col: str, hi: float) -> np.ndarray:
    value = pd.to_numeric(df[col], errors="coerce").astype(float).to_numpy()
    if not np.isfinite(value).all():
        raise InputError(src, col, f"not a finite number in row {_row(~np.isfinite(value))}")
    if ((value < 0) | (value > hi)).any():
        raise InputError(src, col, f"must be in [0, {hi:g}] in row {_row((value < 0) | (value > hi))}")
    return value


def _pair_file(t: Table, key: str, base: Path, index, column: str, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """(value [Z, Z], given [Z, Z] bool) of ``column`` from the zone-pair table ``t[key]``
    (columns origin, destination and any of fare, time_s; one row per pair)."""
    path = base / t.text(key)
    src = str(path)
    df = _read_table(path, "zone-pair", PAIR_COLUMNS)
    for col in ("origin", "destination", column):
        if col not in df.columns:
            raise InputError(src, col, f"missing column (named by {t.prefix}{key}; need origin, destination, {column})")
    o, d = (_zone_column(df, src, c, index) for c in ("origin", "destination"))
    dup = pd.Series(o * len(index) + d).duplicated().to_numpy()
    if dup.any():
        raise InputError(src, None, f"pair {df['origin'].iloc[_row(dup) - 2]!r} -> "
                                    f"{df['destination'].iloc[_row(dup) - 2]!r} given twice (row {_row(dup)})")
    value = np.zeros((len(index), len(index)))
    given = np.zeros_like(value, bool)
    value[o, d] = _number_column(df, src, column, hi)
    given[o, d] = True
    return value, given


def _initial(init: Table, index, demand_mean) -> np.ndarray:
    n_z = len(index)
    kind = init.any("distribution", "uniform")
    if kind == "uniform":
        return np.full(n_z, 1.0 / n_z)
    if kind == "demand":
        w = demand_mean[0].sum(1) + 1e-9
        return w / w.sum()
    if isinstance(kind, dict):
        weights = Table(init.source, kind, f"{init.prefix}distribution.").keys(index)
        w = np.zeros(n_z)
        for z in kind:
            w[index[z]] = weights.number(z, lo=0.0, hi=1e12)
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
    time_s = scen.time_s if scen.trip_time_s is None else scen.trip_time_s
    periods = np.ceil(time_s / scen.period_s - 1e-9).astype(int) - 1
    return np.clip(periods, 0, scen.max_busy_periods) if scen.max_busy_periods else np.zeros_like(periods)


__all__ = ["Scenario", "DomainScenario", "load_scenario", "require_taxi_city", "resolve_path", "daily_profile_demand", "busy_periods", "period_hours",
           "qos_weights"]
