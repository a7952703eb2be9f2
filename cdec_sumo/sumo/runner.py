"""The one place where SUMO is started: a microscopic simulation per process, cleanly closed.

:class:`SumoRunner` builds the SUMO command line from a :class:`SumoSettings` (the scenario's
``[sumo]`` table), starts it in-process through libsumo (default) or as a child process
through traci, and closes it on leaving the ``with`` block, whatever happened inside. Every
run has an explicit seed and its own output prefix (``OUT/PREFIX.tripinfo.xml``,
``.stats.xml``, ``.log``). Taxis use SUMO's taxi device; a *bridged* run lets the caller
dispatch (``--device.taxi.dispatch-algorithm traci``), a *native* run uses SUMO's own
dispatcher and idle behaviour. Passenger patience is the bridge's, not SUMO's (see
``SumoSettings.patience_s``). Never
``--mesosim``: repositioning an idle taxi (resume + insertStop) needs the microscopic model.

The runner also watches the simulation: vehicle teleports (count and ids), gridlock (no
taxi moved for ``gridlock_s`` while some were busy) and crashes (an exception out of a
simulation step) become :attr:`SumoRunner.status` and :class:`SumoTrouble`.

Only this module imports libsumo / traci. It must not import the count model, pandas, torch
or rerun.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from ..errors import InputError, did_you_mean

# SUMO's own dispatchers and idle behaviours (sumo --help, "Taxi Device Options").
NATIVE_DISPATCH = ("greedy", "greedyClosest", "greedyShared", "routeExtension")
IDLE_ALGORITHMS = ("stop", "randomCircling")
DISPATCH_SCOPES = ("zone", "neighbours")
ROUTING_ALGORITHMS = ("astar", "dijkstra", "CH", "CHWrapper")

_active_libsumo: list["SumoRunner"] = []  # libsumo holds one simulation per process
_labels = itertools.count()


@dataclass
class SumoSettings:
    """SUMO-side settings of a scenario, read from its ``[sumo]`` table (all optional)."""

    seed: int | None = None
    """SUMO's random seed (default: the run's seed)."""
    step_length_s: float = 1.0
    """Simulation step."""
    patience_s: float = 300.0
    """A passenger with no taxi assigned this long after the request gives up; one whose taxi is
    on its way waits for it (applied between steps by the bridge, see ``Fleet.give_up``, not by
    ``--time-to-teleport.ride``)."""
    dispatch_interval_s: float = 10.0
    """Seconds between dispatch rounds, the bridge's and SUMO's own (``--device.taxi.dispatch-period``)."""
    dispatch_scope: str = "zone"
    """Bridged dispatch: "zone" (a passenger gets a free taxi of their zone, as in the count
    model) or "neighbours" (failing that, the nearest free taxi of a neighbour zone)."""
    native_dispatch: str = "greedy"
    """SUMO's dispatch algorithm for the SUMO-native peer."""
    native_idle: str = "stop"
    """SUMO's idle behaviour of empty taxis (both runs; the bridge's movers leave it)."""
    impatience_s: float = 30.0
    """A driver waiting this long to enter a junction accepts ever smaller gaps (SUMO's
    ``--time-to-impatience``; its default 180 s left cars from side roads of Luxembourg's busy
    arterials waiting until SUMO teleported them)."""
    junction_blocker_s: float = 20.0
    """A vehicle standing this long inside a junction no longer blocks the others (SUMO's
    ``--ignore-junction-blocker``): it cut the jams in the junction clusters of SUMO's DRT town
    (teleports in 6 test runs: 34 -> 4); <= 0: SUMO's default (never)."""
    time_to_teleport_s: float = 300.0
    """A vehicle stuck this long is teleported by SUMO (counted as trouble); <= 0 disables."""
    gridlock_s: float = 900.0
    """No taxi moved for this long while some were busy: the run stops as gridlocked."""
    drain_s: float = 900.0
    """After the last period: seconds of dispatch for the passengers still waiting (no decisions);
    then the taxis that have passengers deliver them (at most an hour more)."""
    taxi_speed_factor: float = 1.0
    """Speed factor of the taxi vehicle type."""
    pickup_s: float = 10.0
    """Time a taxi stands to let a passenger board (taxi ``device.taxi.pickUpDuration``)."""
    dropoff_s: float = 30.0
    """Time a taxi stands at the destination (``device.taxi.dropOffDuration``; SUMO's default 60)."""
    routing_algorithm: str = "astar"
    """SUMO's router (``--routing-algorithm``) for taxi dispatch and repositioning: A* is twice
    as fast as Dijkstra on Luxembourg (same routes); contraction hierarchies (CH) were 4x slower."""
    background: Any = None
    """Ordinary cars from ``[sumo.background]`` (:class:`~.background.BackgroundSettings`), or None."""

    @classmethod
    def from_scenario(cls, scenario) -> "SumoSettings":
        """Check and read ``scenario.sumo``; unknown keys and bad values raise :class:`InputError`."""
        raw: dict[str, Any] = dict(getattr(scenario, "sumo", {}) or {})
        src = getattr(scenario, "source", "scenario")
        known = {f.name: f for f in fields(cls)}
        out = cls()
        for key, val in raw.items():
            if key not in known:
                raise InputError(src, f"sumo.{key}",
                                 f"unknown setting{did_you_mean(key, known)} (known: {', '.join(known)})")
            if key == "background":
                from .background import BackgroundSettings

                val = BackgroundSettings.from_table(val, src)
                out.background = val if val.enabled else None
                continue
            if key == "seed":
                if not isinstance(val, int) or isinstance(val, bool) or not 0 <= val < 2**31:
                    raise InputError(src, "sumo.seed", f"must be an integer in [0, 2147483647] (got {val!r})")
            elif key in ("native_dispatch", "native_idle", "dispatch_scope", "routing_algorithm"):
                allowed = {"native_dispatch": NATIVE_DISPATCH, "native_idle": IDLE_ALGORITHMS,
                           "dispatch_scope": DISPATCH_SCOPES, "routing_algorithm": ROUTING_ALGORITHMS}[key]
                if val not in allowed:
                    raise InputError(src, f"sumo.{key}", f"must be one of {', '.join(allowed)} (got {val!r})")
            else:
                if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
                    raise InputError(src, f"sumo.{key}", f"must be a number (got {val!r})")
                val = float(val)
                if key not in ("time_to_teleport_s", "junction_blocker_s") and val <= 0:
                    raise InputError(src, f"sumo.{key}", f"must be positive (got {val!r})")
            setattr(out, key, val)
        return out


class SumoTrouble(RuntimeError):
    """SUMO crashed or the traffic gridlocked; ``kind`` is ``"crashed"`` or ``"gridlock"``."""

    def __init__(self, kind: str, message: str):
        self.kind = kind
        super().__init__(f"SUMO {kind}: {message}")


@dataclass
class RunnerStats:
    """What the runner saw of the simulation."""

    steps: int = 0
    teleports: int = 0
    teleported: list[tuple[float, str]] = field(default_factory=list)  # (time_s, vehicle id)
    collisions: int = 0
    wall_step_s: float = 0.0  # wall time inside SUMO's simulation steps


def _import_api(use_traci: bool):
    if use_traci:
        import traci

        return traci
    # libsumo prints a pyarrow version note on import; it is not ours to show.
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo
    return libsumo


class SumoRunner:
    """A SUMO simulation as a context manager: ``with SumoRunner(...) as run: run.step()``.

    ``api`` is the libsumo or traci module (same functions), valid inside the block.
    """

    def __init__(self, net: str | Path, routes: list[str | Path], out_dir: str | Path, prefix: str,
                 seed: int, settings: SumoSettings | None = None, native: bool = False,
                 use_traci: bool = False, end_s: float | None = None, extra_args: list[str] | None = None):
        self.net = Path(net)
        self.routes = [Path(r) for r in routes]
        self.out_dir = Path(out_dir)
        self.prefix = prefix
        self.settings = settings or SumoSettings()
        self.seed = int(self.settings.seed if self.settings.seed is not None else seed)
        self.native = native
        self.use_traci = use_traci
        self.end_s = end_s
        self.extra_args = list(extra_args or [])
        self.api = None
        self.status = "not started"  # "running" | "ok" | "crashed" | "gridlock"
        self.message = ""
        self.stats = RunnerStats()
        self._label = f"cdec{next(_labels)}"
        self._last_move_s = 0.0
        self._last_odometer: dict[str, float] = {}
        self._wall_start = 0.0
        self.wall_s = 0.0

    # ------------------------------------------------------------------ files
    def output(self, kind: str) -> Path:
        """Path of one of this run's outputs: ``tripinfo``, ``stats`` or ``log``."""
        suffix = {"tripinfo": "tripinfo.xml", "stats": "stats.xml", "log": "log"}[kind]
        return self.out_dir / f"{self.prefix}.{suffix}"

    def command(self) -> list[str]:
        """The SUMO command line of this run."""
        s = self.settings
        import sumo  # the eclipse-sumo wheel: locate the binary traci starts

        binary = str(Path(sumo.SUMO_HOME) / "bin" / "sumo")
        cmd = [
            binary,
            "--net-file", str(self.net),
            "--route-files", ",".join(str(r) for r in self.routes),
            "--seed", str(self.seed),
            "--step-length", f"{s.step_length_s:g}",
            "--device.taxi.dispatch-algorithm", s.native_dispatch if self.native else "traci",
            "--device.taxi.dispatch-period", f"{s.dispatch_interval_s:g}",
            "--device.taxi.idle-algorithm", s.native_idle,
            "--routing-algorithm", s.routing_algorithm,
            # Patience is the bridge's (Fleet.give_up): SUMO's ride teleport also cancels pickups
            # under way, and a taxi cut short that way can drive off the network.
            "--time-to-teleport.ride", "-1",
            "--time-to-teleport", f"{s.time_to_teleport_s:g}",
            "--time-to-impatience", f"{s.impatience_s:g}",
            "--ignore-junction-blocker", f"{s.junction_blocker_s:g}" if s.junction_blocker_s > 0 else "-1",
            # A collision (a lane-change or braking glitch of the car-following model, a few per
            # city-hour on Luxembourg) is counted (RunnerStats.collisions), not "solved" by
            # teleporting one of the two cars.
            "--collision.action", "warn",
            "--tripinfo-output", str(self.output("tripinfo")),
            "--tripinfo-output.write-unfinished", "true",
            "--statistic-output", str(self.output("stats")),
            # warnings and errors go to the log, not the console
            "--error-log", str(self.output("log")),
            "--no-warnings", "true",
            "--no-step-log", "true",
            "--duration-log.disable", "true",
        ]
        if self.end_s is not None:
            cmd += ["--end", f"{self.end_s:g}"]
        return cmd + self.extra_args

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "SumoRunner":
        self.out_dir.mkdir(parents=True, exist_ok=True)
        api = _import_api(self.use_traci)
        if not self.use_traci and _active_libsumo:
            raise RuntimeError("a libsumo simulation is already running in this process (one per process)")
        self._wall_start = time.perf_counter()
        try:
            if self.use_traci:
                api.start(self.command(), label=self._label)
            else:
                api.start(self.command())
                _active_libsumo.append(self)
        except Exception as err:  # SUMO refused the inputs: show its own first error line
            raise InputError(self.net, None, f"SUMO did not start: {_first_line(err, self.output('log'))}") from None
        if self.use_traci:
            self.api = api.getConnection(self._label)
        else:
            self.api = api
        self.status = "running"
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if isinstance(exc, SumoTrouble):
            self.status, self.message = exc.kind, str(exc)
        elif exc is not None and self.status == "running":
            self.status, self.message = "crashed", f"{type(exc).__name__}: {exc}"
        elif self.status == "running":
            self.status = "ok"
        self.close()
        return False

    def close(self) -> None:
        """Close SUMO (writes its outputs); safe to call twice and after a crash."""
        if self.api is None:
            return
        with contextlib.suppress(Exception):
            self.api.close()
        if self in _active_libsumo:
            _active_libsumo.remove(self)
        self.api = None
        self.wall_s = time.perf_counter() - self._wall_start

    # ------------------------------------------------------------------ stepping
    @property
    def time_s(self) -> float:
        return self.api.simulation.getTime()

    def step(self) -> tuple[str, ...]:
        """One simulation step; returns the ids of persons that arrived in it.

        Raises :class:`SumoTrouble` ("crashed") when SUMO fails inside the step.
        """
        api = self.api
        t0 = time.perf_counter()
        try:
            api.simulationStep()
        except Exception as err:
            raise SumoTrouble("crashed", f"at t={self._safe_time()}: {_first_line(err, self.output('log'))}") from None
        self.stats.wall_step_s += time.perf_counter() - t0
        self.stats.steps += 1
        sim = api.simulation
        if sim.getCollidingVehiclesNumber():
            self.stats.collisions += sim.getCollidingVehiclesNumber()
        if sim.getStartingTeleportNumber():
            now = sim.getTime()
            for v in sim.getStartingTeleportIDList():
                self.stats.teleported.append((now, v))
                self.stats.teleports += 1
        return sim.getArrivedPersonIDList()

    def check_progress(self, vehicle_ids, busy: bool) -> None:
        """Raise :class:`SumoTrouble` ("gridlock") when no vehicle moved for ``gridlock_s``.

        ``busy``: some taxi has work (a passenger to fetch or deliver); idle taxis standing
        still are no gridlock. Call it every few simulated minutes with the taxi ids.
        """
        now = self.time_s
        get = self.api.vehicle.getDistance
        present = set(self.api.vehicle.getIDList())
        moved = False
        for v in vehicle_ids:
            if v not in present:
                continue
            d = get(v)
            if d != self._last_odometer.get(v):
                moved = True
                self._last_odometer[v] = d
        if moved or not busy:
            self._last_move_s = now
        elif now - self._last_move_s >= self.settings.gridlock_s:
            raise SumoTrouble("gridlock", f"no taxi moved between t={self._last_move_s:g} s and t={now:g} s")

    def _safe_time(self) -> str:
        try:
            return f"{self.api.simulation.getTime():g}"
        except Exception:
            return "?"


def _first_line(err: Exception, log: Path) -> str:
    """SUMO's own error line: from the exception, else the first ``Error:`` line of the log."""
    msg = str(err).strip().splitlines()
    if msg and msg[0]:
        return msg[0]
    with contextlib.suppress(OSError):
        for line in log.read_text(errors="replace").splitlines():
            if line.startswith("Error"):
                return line
    return type(err).__name__


__all__ = ["SumoRunner", "SumoSettings", "SumoTrouble", "RunnerStats", "NATIVE_DISPATCH", "IDLE_ALGORITHMS"]
