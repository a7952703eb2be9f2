"""Rerun recordings of the count model and of SUMO runs (entity tree: :mod:`cdec_sumo.viz.layout`).

A :class:`FleetRecording` is one explicit ``rr.RecordingStream`` saved to one ``.rrd`` file: the
static map, the blueprint, and one root per simulator ("side"). :class:`ModelRecorder` logs
sampled episodes of the count model (the ``on_batch`` hook of
:func:`~cdec_sumo.simulate.run_simulation`); :class:`SumoRecorder` is an observer of the SUMO
bridge (:class:`~cdec_sumo.sumo.bridge.Observer`: ``on_step`` / ``on_period``). Validation puts
both into one recording::

    rec = FleetRecording(path, scenario, domain, "validate", sides=("model", "sumo"))
    run_in_sumo(setup, ..., observer=SumoRecorder(rec))   # under sumo/...
    ModelRecorder(rec).log_prediction(model_rollout(...))  # under model/...: the mean over episodes
    rec.close()                                            # flushes every side, writes the footer

Logging is cheap: per-zone scalars, zone colours and flows of many periods go out in one
``send_columns`` call per entity (an episode at a time for the model, a period at a time for
SUMO), and vehicle point batches of a period's observed steps likewise. The automatic
``log_time`` / ``log_tick`` timelines and the wall-clock recording properties are off, so the
same seed records the same data.

Imports numpy, rerun and :mod:`cdec_sumo.viz.layout`; not the SUMO bridge (the observer
protocol is duck-typed) nor torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from ..errors import InputError
from .layout import (KPIS, SERIES, STATE_NAMES, Z_FLOW, Z_VEHICLE, blueprint, entity, gap_colors,
                     log_static_map, log_static_side, map_geometry)

APPLICATION_PREFIX = "cdec-sumo"  # application ids allow letters, digits, "-" and "_"


class FleetRecording:
    """One ``.rrd`` file: static map, blueprint, and a root per simulator in ``sides``."""

    def __init__(self, path: str | Path, scenario, domain, application: str, sides=("model",)):
        self.path = Path(path)
        self.scenario, self.domain = scenario, domain
        self.sides = list(sides)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "wb"):
                pass
        except OSError as err:
            raise InputError(self.path, None, f"cannot write the recording: {err.strerror or err}") from None
        self.geo = map_geometry(scenario)
        # Mean fleet per zone: the gap (and flow width) at which colours saturate.
        self.scale = max(1.0, scenario.fleet_size / max(1, scenario.n_zones))
        self.stream = rr.RecordingStream(f"{APPLICATION_PREFIX}-{application}", send_properties=False)
        self.stream.set_log_time_enabled(False)
        self.stream.set_log_tick_enabled(False)
        self.stream.save(self.path)
        self.stream.send_recording_name(f"{application} {scenario.name} (seed {scenario.seed})")
        self.stream.send_blueprint(blueprint(self.geo, self.sides), make_active=True, make_default=True)
        log_static_map(self.stream, self.geo)
        for root in self.sides:
            log_static_side(self.stream, self.geo, root, vehicles=root != "model")
        self._flows = _FlowGeometry(self.geo, domain, self.scale)
        self._recorders: list[_Side] = []
        self.closed = False

    def close(self) -> None:
        """Send what the recorders still buffer and write the file footer: the file is complete."""
        if not self.closed:
            self.closed = True
            for side in self._recorders:
                side.flush()
            self.stream.flush()
            self.stream.disconnect()

    def __enter__(self) -> "FleetRecording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _FlowGeometry:
    """Arrows of every (zone, action slot) that moves to another zone, precomputed once."""

    def __init__(self, geo, domain, scale: float):
        Z = domain.n_zones
        target = domain.target[:Z]  # [Z, A]; free states only: busy taxis keep driving (slot 0)
        self.moves = (target >= 0) & (target != np.arange(Z)[:, None])
        zi, j = np.nonzero(self.moves)
        a, b = geo.centroid_km[zi], geo.centroid_km[target[zi, j]]
        d = b - a
        unit = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        right = np.column_stack([unit[:, 1], -unit[:, 0]])  # so that z->z' and z'->z do not overlap
        h = geo.layer(Z_FLOW)
        self.origins = np.column_stack([a + 0.2 * d + 0.08 * geo.zone_size_km * right, np.full(len(zi), h)])
        self.vectors = np.column_stack([0.6 * d, np.zeros(len(zi))])
        self.zone, self.slot = zi, j
        self.size, self.scale = geo.zone_size_km, scale

    def arrows(self, n_sa: np.ndarray):
        """Arrows of ``n_sa`` [T, S, A] per period: (origins, vectors, radii, labels, lengths [T])."""
        Z = len(self.moves)
        count = np.asarray(n_sa, float)[:, :Z][:, self.zone, self.slot]  # [T, M] movers per arrow
        t, m = np.nonzero(count > 0)
        c = count[t, m]
        radii = self.size * (0.006 + 0.03 * np.minimum(1.0, c / self.scale))
        whole = np.allclose(c, np.round(c))
        labels = [f"{int(round(x))}" if whole else f"{x:.1f}" for x in c]
        lengths = np.bincount(t, minlength=count.shape[0])
        return self.origins[m].astype(np.float32), self.vectors[m].astype(np.float32), radii, labels, lengths


class _Side:
    """Logging of one simulator's period-level data under ``root``."""

    def __init__(self, target, scenario, domain, application: str, root: str):
        if isinstance(target, FleetRecording):
            self.recording, self._own = target, False
            if root not in target.sides:
                raise ValueError(f"recording has no side {root!r} (sides: {target.sides})")
        else:
            if scenario is None or domain is None:
                raise ValueError("a new recording needs the scenario and the domain")
            self.recording, self._own = FleetRecording(target, scenario, domain, application, sides=(root,)), True
        self.root = root
        self.stream = self.recording.stream
        self.scenario, self.domain, self.geo = self.recording.scenario, self.recording.domain, self.recording.geo
        self.period_s = float(self.scenario.period_s)
        self.horizon = int(self.scenario.horizon)
        self.recording._recorders.append(self)

    def flush(self) -> None:
        """Send anything buffered (nothing, unless a subclass buffers)."""

    def _indexes(self, periods: np.ndarray) -> list[rr.TimeColumn]:
        periods = np.asarray(periods, np.int64)
        return [rr.TimeColumn("period", sequence=periods),
                rr.TimeColumn("sim_time_s", duration=periods.astype(float) * self.period_s)]

    def log_periods(self, periods: np.ndarray, n_sa: np.ndarray, series: dict[str, np.ndarray],
                    kpis: dict[str, np.ndarray]) -> None:
        """Periods ``periods`` [T] (timeline values): ``n_sa`` [T, S, A], ``series`` [T, Z], ``kpis`` [T]."""
        rec, root, geo = self.stream, self.root, self.geo
        index = self._indexes(periods)
        T = len(periods)
        series = {k: np.asarray(v, float).reshape(T, -1) for k, v in series.items()}
        if "incoming" not in series:
            series["incoming"] = self.domain.incoming(np.asarray(n_sa, float))
        gap = series["incoming"] - series["demand"]
        colors = gap_colors(gap, self.recording.scale)[:, geo.fill_zone]  # [T, V, 3]
        V = len(geo.fill_zone)
        rec.send_columns(entity(root, "zones", "fill"), indexes=index,
                         columns=rr.Mesh3D.columns(vertex_colors=colors.reshape(-1, 3)).partition([V] * T))
        for name in SERIES:
            if name in series:
                rec.send_columns(entity(root, "zones", name), indexes=index,
                                 columns=rr.Scalars.columns(scalars=series[name]))
        values = _kpi_values(kpis, T)
        for name in KPIS:
            if name in values:
                rec.send_columns(entity(root, "kpis", name), indexes=index,
                                 columns=rr.Scalars.columns(scalars=values[name]))
        origins, vectors, radii, labels, lengths = self.recording._flows.arrows(n_sa)
        rec.send_columns(entity(root, "flows"), indexes=index,
                         columns=rr.Arrows3D.columns(origins=origins, vectors=vectors, radii=radii,
                                                     labels=labels).partition(lengths))

    def close(self) -> None:
        """Send what is buffered; close the recording if this recorder opened it (else its owner does)."""
        self.flush()
        if self._own:
            self.recording.close()


def _kpi_values(kpis: dict, T: int) -> dict[str, np.ndarray]:
    out = {k: np.asarray(v, float).reshape(T) for k, v in kpis.items() if k in KPIS}
    if "served" in kpis and "requests" in kpis:
        served = np.asarray(kpis["served"], float).reshape(T)
        req = np.asarray(kpis["requests"], float).reshape(T)
        with np.errstate(divide="ignore", invalid="ignore"):
            out["served_rate"] = np.where(req > 0, served / req, 1.0)  # no request: nobody left waiting
    return out


class ModelRecorder(_Side):
    """Episodes of the count model under ``model/`` (or ``root``).

    ``target`` is a path (a new recording with this side only, closed by :meth:`close`) or a
    :class:`FleetRecording` shared with other sides.
    """

    def __init__(self, target, scenario=None, domain=None, application: str = "simulate", root: str = "model"):
        super().__init__(target, scenario, domain, application, root)

    def log_rollout(self, rollout, episode_offset: int = 0) -> None:
        """Every episode of a :class:`~cdec_sumo.sampler.Rollout`; episode b is ``episode_offset + b``."""
        c = rollout.counts
        for b in range(c.batch):
            self.log_episode(c.n_s[b], c.n_sa[b], rollout.demand[b], episode=episode_offset + b)

    def log_prediction(self, rollout, episode: int = 0) -> None:
        """The count model's prediction: per period the mean over a rollout's episodes.

        Series and KPIs are episode means of the per-episode values (as
        :func:`~cdec_sumo.sumo.validate.compare` takes them); the flows are the mean ``n_sa``.
        """
        c, d = rollout.counts, rollout.demand
        H = c.horizon
        series: dict[str, list] = {}
        kpis: dict[str, list] = {}
        for t in range(H):
            zs = self.domain.zone_series(c.n_s[:, t], c.n_sa[:, t], d[:, t])
            zs["incoming"] = self.domain.incoming(c.n_sa[:, t].astype(float))
            for k, v in zs.items():
                series.setdefault(k, []).append(v.mean(0))
            for k, v in self.domain.period_kpis(c.n_sa[:, t], d[:, t]).items():
                kpis.setdefault(k, []).append(v.mean())
        self.log_periods(episode * self.horizon + np.arange(H), c.n_sa.mean(0),
                         {k: np.stack(v) for k, v in series.items()}, {k: np.array(v) for k, v in kpis.items()})

    def log_episode(self, n_s: np.ndarray, n_sa: np.ndarray, demand: np.ndarray, episode: int = 0) -> None:
        """One episode's counts ``n_s`` [H(+1), S], ``n_sa`` [H, S, A] and demand ``d`` [H, Z, Z].

        Counts may be expected (float) counts, e.g. a prediction averaged over samples.
        """
        H = n_sa.shape[0]
        n_s, n_sa, demand = np.asarray(n_s)[:H], np.asarray(n_sa), np.asarray(demand)
        # The domain's per-period functions take a batch; the periods of one episode are that batch.
        series = self.domain.zone_series(n_s, n_sa, demand)
        series["incoming"] = self.domain.incoming(n_sa.astype(float))
        kpis = self.domain.period_kpis(n_sa, demand)
        self.log_periods(episode * self.horizon + np.arange(H), n_sa, series, kpis)


class SumoRecorder(_Side):
    """A SUMO run under ``sumo/`` (or ``root``): the bridge's observer.

    ``on_step`` buffers the taxis' positions and states; ``on_period`` sends them with the
    period's counts, series and KPIs. On the ``period`` timeline the vehicles show where they
    were at the period start, on ``sim_time_s`` at every observed step.
    """

    def __init__(self, target, scenario=None, domain=None, application: str = "validate", root: str = "sumo",
                 episode: int = 0, step_stride_s: float = 10.0):
        super().__init__(target, scenario, domain, application, root)
        self.episode = int(episode)
        self.step_stride_s = float(step_stride_s)
        self._t0 = self.episode * self.horizon * self.period_s
        self._steps: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._period_seen: set[int] = set()
        self._height = self.geo.layer(Z_VEHICLE)

    # ------------------------------------------------------------------ observer hooks
    def on_step(self, time_s: float, vehicle_ids, xy: np.ndarray, state: np.ndarray) -> None:
        """``xy`` [N, 2] metres (NaN: off the network), ``state`` [N] codes of STATE_NAMES."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        keep = np.isfinite(xy).all(1)
        pos = np.empty((int(keep.sum()), 3), np.float32)
        pos[:, :2] = xy[keep] / 1000.0
        pos[:, 2] = self._height
        code = np.clip(np.asarray(state)[keep], 0, len(STATE_NAMES) - 1).astype(np.uint16)
        self._steps.append((float(time_s), pos, code))

    def on_period(self, period: int, n_s: np.ndarray, n_sa: np.ndarray, zone_series: dict, kpis: dict) -> None:
        """End of ``period``: its start counts ``n_s`` [S], ``n_sa`` [S, A], ``zone_series`` [Z], ``kpis``."""
        self.flush_steps()
        series = {k: np.asarray(v, float)[None] for k, v in zone_series.items() if k in SERIES}
        self.log_periods(np.array([self.episode * self.horizon + int(period)]), np.asarray(n_sa)[None],
                         series, {k: np.array([float(v)]) for k, v in kpis.items()})

    # ------------------------------------------------------------------ vehicles
    def flush(self) -> None:
        self.flush_steps()

    def flush_steps(self) -> None:
        """Send the buffered vehicle batches: a period's first step also on the ``period`` timeline."""
        if not self._steps:
            return
        first, rest = [], []
        for step in self._steps:
            p = int(np.floor(step[0] / self.period_s + 1e-9))
            if p < self.horizon and p not in self._period_seen:
                self._period_seen.add(p)
                first.append((p, step))
            else:
                rest.append(step)
        self._steps = []
        path = entity(self.root, "vehicles")
        if first:
            periods = np.array([self.episode * self.horizon + p for p, _ in first])
            times = self._t0 + np.array([s[0] for _, s in first])
            self.stream.send_columns(path, indexes=[rr.TimeColumn("period", sequence=periods),
                                                    rr.TimeColumn("sim_time_s", duration=times)],
                                     columns=_points([s for _, s in first]))
        if rest:
            times = self._t0 + np.array([s[0] for s in rest])
            self.stream.send_columns(path, indexes=[rr.TimeColumn("sim_time_s", duration=times)],
                                     columns=_points(rest))


def _points(steps):
    pos = np.concatenate([s[1] for s in steps])
    code = np.concatenate([s[2] for s in steps])
    return rr.Points3D.columns(positions=pos, class_ids=code).partition([len(s[2]) for s in steps])


__all__ = ["FleetRecording", "ModelRecorder", "SumoRecorder", "APPLICATION_PREFIX"]
