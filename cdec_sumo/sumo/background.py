"""Background traffic: ordinary cars on the network so that the taxis drive in congestion.

A scenario's ``[sumo.background]`` table (see :class:`BackgroundSettings`) asks for private
cars inserted at ``vehicles_per_hour`` over the whole network, optionally shaped per period by
``profile``. :func:`make_background_routes` has SUMO's own ``tools/randomTrips.py`` draw random
origin/destination edges (passenger class, at least ``min_distance_m`` apart, fringe edges
weighted by ``fringe_factor``) and route them with ``duarouter``, and writes one route file
``background.rou.xml``: ids ``bg0, bg1, ...``, vehicle type ``background``, sorted by departure.
The bridge tells these cars from taxis by that type (or the ``bg`` prefix).

The count model does not see these cars: they are not taxis, not passengers and not counted in
``n_s``, ``n_sa`` or ``n_sas``. Their only effect is on the taxis' travel times: queues at
lights and slower links make moving between zones and reaching a pickup take longer in SUMO
than at free flow.

How ``vehicles_per_hour`` relates to density: in a steady state the number of background cars
on the road is, by Little's law, ``N = vehicles_per_hour / 3600 * T`` with ``T`` the mean trip
time in seconds (a 10 min mean trip at 3000 veh/h keeps about 500 cars driving); the density is
``N`` over the network's lane length (``N / lane_km`` cars per lane-km). Longer trips
(``min_distance_m``) or slower traffic raise ``T`` and so the density at the same rate. Within
a period the number inserted is exact (``ceil(duration * rate / 3600)``, departure times drawn
uniformly in the period), less the few trips without a route.

Imports the standard library only; SUMO's tools run as child processes (randomTrips with this
interpreter, duarouter from the eclipse-sumo wheel). Must not import libsumo, traci or the
count model.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from ..errors import InputError, did_you_mean

VTYPE_ID = "background"  # the bridge's mark for a background car
ID_PREFIX = "bg"
METHODS = ("randomTrips",)  # "od2trips" (a TAZ matrix) is not implemented yet
ROUTE_FILE = "background.rou.xml"


@dataclass
class BackgroundSettings:
    """Background traffic, read from a scenario's ``[sumo.background]`` table."""

    enabled: bool = True
    """Whether to add background cars (present table: yes unless ``enabled = false``)."""
    vehicles_per_hour: float = 1000.0
    """Mean insertion rate over the whole network (cars per hour, > 0)."""
    profile: list[float] | None = None
    """Multipliers of ``vehicles_per_hour`` per period of ``period_s`` from the run's start (the
    last one holds for the rest of the run, e.g. the drain); None: a flat rate."""
    method: str = "randomTrips"
    """How trips are drawn: "randomTrips" (uniform random edges); "od2trips" is not implemented."""
    min_distance_m: float = 500.0
    """Trips with origin and destination closer than this are not drawn (randomTrips --min-distance)."""
    fringe_factor: float = 1.0
    """Weight of fringe edges as origin/destination (randomTrips --fringe-factor; > 1: more through traffic)."""
    seed: int | None = None
    """Seed of the trip draw (default: the run's seed)."""

    @classmethod
    def from_table(cls, table: dict, source: str) -> "BackgroundSettings":
        """Check and read a ``[sumo.background]`` table; any bad field raises :class:`InputError`."""
        if not isinstance(table, dict):
            raise InputError(source, "sumo.background", f"must be a table (got {table!r})")
        known = [f.name for f in fields(cls)]
        out = cls()
        for key, val in table.items():
            name = f"sumo.background.{key}"
            if key not in known:
                hint = did_you_mean(key, known) or f" (known: {', '.join(known)})"
                raise InputError(source, name, f"unknown key {key!r}{hint}")
            setattr(out, key, _check(key, val, lambda reason: InputError(source, name, reason)))
        return out


def _number(val: Any, fail, positive: bool) -> float:
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
        raise fail(f"must be a finite number (got {val!r})")
    if val < 0 or (positive and val == 0):
        raise fail(f"must be {'positive' if positive else 'non-negative'} (got {val!r})")
    return float(val)


def _check(key: str, val: Any, fail) -> Any:
    if key == "enabled":
        if not isinstance(val, bool):
            raise fail(f"must be true or false (got {val!r})")
        return val
    if key == "method":
        if val == "od2trips":
            raise fail("od2trips is not implemented yet (use randomTrips)")
        if val not in METHODS:
            raise fail(f"must be one of {', '.join(METHODS)} (got {val!r})")
        return val
    if key == "seed":
        if isinstance(val, bool) or not isinstance(val, int) or val < 0:
            raise fail(f"must be a non-negative integer (got {val!r})")
        return val
    if key == "profile":
        if not isinstance(val, list) or not val:
            raise fail(f"must be a non-empty list of multipliers (got {val!r})")
        return [_number(v, lambda reason: fail(f"entry {i}: {reason}"), positive=False) for i, v in enumerate(val)]
    return _number(val, fail, positive=key == "vehicles_per_hour")


def period_rates(settings: BackgroundSettings, begin_s: float, end_s: float,
                 period_s: float | None) -> tuple[float, list[float]]:
    """The insertion rate (veh/h) of each period from ``begin_s`` and the end those periods span.

    Flat: one period ``[begin_s, end_s)``. With a profile: ``ceil((end_s - begin_s) / period_s)``
    periods of ``period_s`` (the last may reach past ``end_s``; its cars after ``end_s`` are
    dropped), period ``k`` at ``vehicles_per_hour * profile[min(k, len(profile) - 1)]``.
    """
    if settings.profile is None:
        return end_s, [settings.vehicles_per_hour]
    if period_s is None or not period_s > 0:
        raise ValueError("a background profile needs the period length period_s > 0")
    n = max(1, math.ceil((end_s - begin_s) / period_s - 1e-9))
    prof = settings.profile
    return begin_s + n * period_s, [settings.vehicles_per_hour * prof[min(k, len(prof) - 1)] for k in range(n)]


def cache_dir() -> Path:
    """Where drawn background routes are kept for reuse: ``$CDEC_SUMO_CACHE/background``
    (default ``~/.cache/cdec-sumo/background``)."""
    root = os.environ.get("CDEC_SUMO_CACHE") or Path.home() / ".cache" / "cdec-sumo"
    return Path(root) / "background"


def make_background_routes(settings: BackgroundSettings, net_path: str | Path, out_dir: str | Path, *,
                           begin_s: float, end_s: float, seed: int, period_s: float | None = None,
                           cache_dir: str | Path | None = None) -> Path:
    """Draw and route the background cars departing in ``[begin_s, end_s)``; return the route file.

    Writes ``out_dir/background.rou.xml`` atomically. The file depends only on the settings, the
    network, the times and the seed (``settings.seed`` if set, else ``seed``): the same request
    gives a byte-identical file. With ``cache_dir``, a request made before (same settings, seed,
    times and network path, size and mtime) is copied from there instead of drawn again (on a
    city network drawing takes tens of seconds). A failing SUMO tool raises :class:`InputError`
    naming the network. ``settings.enabled`` is the caller's to check.
    """
    net_path, out_dir = Path(net_path), Path(out_dir)
    if not end_s > begin_s:
        raise ValueError(f"background traffic needs end_s > begin_s (got {begin_s}, {end_s})")
    if not net_path.is_file():
        raise InputError(net_path, "sumo.background", "network file not found")
    seed = settings.seed if settings.seed is not None else seed
    out_dir.mkdir(parents=True, exist_ok=True)
    cached = None
    if cache_dir is not None:
        key = _request_key(settings, net_path, begin_s, end_s, seed, period_s)
        cached = Path(cache_dir) / f"background-{key}.rou.xml"
        if cached.is_file():
            return _write_atomic(out_dir / ROUTE_FILE, cached.read_bytes())
    span_end_s, rates = period_rates(settings, begin_s, end_s, period_s)
    vehicles: list[ET.Element] = []
    if any(r > 0 for r in rates):
        with tempfile.TemporaryDirectory(dir=out_dir, prefix=".background-") as tmp:
            routed = _random_trips(settings, net_path, Path(tmp), begin_s, span_end_s, rates, seed)
            # duarouter's header comment repeats the paths, and a path with "--" in it is not a
            # valid XML comment: the comments go before parsing.
            text = re.sub(r"<!--.*?-->", "", routed.read_text(), flags=re.S)
            vehicles = [v for v in ET.fromstring(text).iter("vehicle") if float(v.get("depart")) < end_s]
    data = _route_xml(vehicles, settings, seed)
    if cached is not None:
        cached.parent.mkdir(parents=True, exist_ok=True)
        _write_atomic(cached, data)
    return _write_atomic(out_dir / ROUTE_FILE, data)


def _request_key(settings: BackgroundSettings, net_path: Path, begin_s: float, end_s: float, seed: int,
                 period_s: float | None) -> str:
    stat = net_path.stat()
    request = [asdict(settings), seed, begin_s, end_s, period_s,
               str(net_path.resolve()), stat.st_size, stat.st_mtime_ns]
    return hashlib.sha256(json.dumps(request, sort_keys=True).encode()).hexdigest()[:16]


def _write_atomic(path: Path, data: bytes) -> Path:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, 0o644)  # mkstemp's 0600 would hide the file from other users of the run
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def _random_trips(settings: BackgroundSettings, net_path: Path, tmp: Path, begin_s: float,
                  end_s: float, rates: list[float], seed: int) -> Path:
    import sumo  # the eclipse-sumo wheel; only used to locate SUMO_HOME

    home = Path(sumo.SUMO_HOME)
    tmp = tmp.resolve()  # the tool runs in tmp: a relative path would be looked up inside it
    routes = tmp / "routed.rou.xml"
    cmd = [sys.executable, str(home / "tools" / "randomTrips.py"),
           "-n", str(net_path.resolve()), "-o", str(tmp / "trips.xml"), "-r", str(routes),
           "--vclass", "passenger", "--vehicle-class", "passenger", "--prefix", ID_PREFIX,
           "--seed", str(seed), "--min-distance", f"{settings.min_distance_m:g}",
           "--fringe-factor", f"{settings.fringe_factor:g}",
           "-b", f"{begin_s:g}", "-e", f"{end_s:g}",
           # one interval of equal length per rate; departures uniform within each
           "--insertion-rate", *(repr(r) for r in rates), "--random-depart",
           # enter on the best lane at full speed, as a car from outside the network would
           "--trip-attributes", 'departLane="best" departSpeed="max"']
    # randomTrips finds duarouter through SUMO_HOME; duarouter writes "NUL" into the cwd.
    env = dict(os.environ, SUMO_HOME=str(home))
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp)
    if proc.returncode != 0 or not routes.exists():
        raise InputError(net_path, "sumo.background", _first_error(proc))
    return routes


def _first_error(proc: subprocess.CompletedProcess) -> str:
    lines = [ln.strip() for ln in (proc.stderr + "\n" + proc.stdout).splitlines() if ln.strip()]
    for ln in lines:
        if "Error" in ln or "error:" in ln:
            return f"randomTrips failed: {ln}"
    return f"randomTrips failed: {lines[-1] if lines else f'exit code {proc.returncode}'}"


def _route_xml(vehicles: list[ET.Element], settings: BackgroundSettings, seed: int) -> bytes:
    # Rebuilt rather than copied: duarouter's header holds a date and absolute paths, so the
    # file is reproducible byte for byte only without it.
    root = ET.Element("routes")
    root.append(ET.Comment(f" background traffic (cdec_sumo): {settings.vehicles_per_hour:g} veh/h,"
                           f" profile {settings.profile}, seed {seed} "))
    ET.SubElement(root, "vType", id=VTYPE_ID, vClass="passenger", lcImpatience="1")
    for veh in sorted(vehicles, key=lambda v: float(v.get("depart"))):  # stable: ids stay in order
        veh.set("type", VTYPE_ID)
        root.append(veh)
    ET.indent(root, space="    ")
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="utf-8") + b"\n"
