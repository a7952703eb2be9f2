"""The rerun side of a recording: one ``rr.RecordingStream`` saved to one ``.rrd`` file.

:class:`Writer` does every rerun call of a recording (:mod:`cdec_sumo.viz.record` holds the
recorders that feed it): the static map and the blueprint when it opens, then a few commands,
each a method: ``periods`` (zone fills, per-zone series, KPIs and flows of many periods),
``rollout`` / ``prediction`` (the count model's episodes, or their mean), ``sumo_period`` and
``vehicles`` (a SUMO period and the vehicle point batches of its observed steps), ``close``.
Per-zone scalars, colours, flows and vehicle points of many periods or steps go out in one
``send_columns`` call per entity. The automatic ``log_time`` / ``log_tick`` timelines and the
wall-clock recording properties are off, so the same commands write the same data.

A writer runs in the recording process, or in a forked worker process (:func:`serve`) that
reads its commands from a pipe, so that importing rerun and encoding the data overlap the
simulation (see :class:`~cdec_sumo.viz.record.FleetRecording`). Imports numpy, rerun and
:mod:`cdec_sumo.viz.layout`.
"""

from __future__ import annotations

import signal
import traceback

import numpy as np
import rerun as rr

from .layout import (APPLICATION_PREFIX, KPIS, SERIES, STATE_NAMES, Z_FLOW, Z_VEHICLE, blueprint, entity,
                     gap_colors, log_static_map, log_static_side, map_geometry)


def fleet_scale(scenario) -> float:
    """Mean fleet per zone: the gap (and flow width) at which colours saturate."""
    return max(1.0, scenario.fleet_size / max(1, scenario.n_zones))


class Writer:
    """A recording file with the static map, the blueprint, and a root per simulator in ``sides``.

    ``geo``: the scenario's :func:`~cdec_sumo.viz.layout.map_geometry`, if already computed.
    """

    def __init__(self, path, scenario, domain, application: str, sides, geo=None):
        self.scenario, self.domain = scenario, domain
        self.sides = list(sides)
        self.geo = geo = map_geometry(scenario) if geo is None else geo
        self.scale = fleet_scale(scenario)
        self.period_s = float(scenario.period_s)
        self.horizon = int(scenario.horizon)
        self.stream = rr.RecordingStream(f"{APPLICATION_PREFIX}-{application}", send_properties=False)
        self.stream.set_log_time_enabled(False)
        self.stream.set_log_tick_enabled(False)
        self.stream.save(path)
        self.stream.send_recording_name(f"{application} {scenario.name} (seed {scenario.seed})")
        self.stream.send_blueprint(blueprint(geo, self.sides), make_active=True, make_default=True)
        log_static_map(self.stream, geo)
        for root in self.sides:
            log_static_side(self.stream, geo, root, vehicles=root != "model")
        self._flows = _FlowGeometry(geo, domain, self.scale)
        self._vehicle_height = geo.layer(Z_VEHICLE)
        self._period_seen: dict[tuple[str, int], set[int]] = {}  # (root, episode) -> periods with vehicles

    def close(self) -> None:
        """Write everything out and the file footer: the file is complete."""
        self.stream.flush()
        self.stream.disconnect()

    # ------------------------------------------------------------------ periods
    def _indexes(self, periods: np.ndarray) -> list[rr.TimeColumn]:
        periods = np.asarray(periods, np.int64)
        return [rr.TimeColumn("period", sequence=periods),
                rr.TimeColumn("sim_time_s", duration=periods.astype(float) * self.period_s)]

    def periods(self, root: str, periods: np.ndarray, n_sa: np.ndarray, series: dict[str, np.ndarray],
                kpis: dict[str, np.ndarray]) -> None:
        """Periods ``periods`` [T] (timeline values): ``n_sa`` [T, S, A], ``series`` [T, Z], ``kpis`` [T]."""
        rec, geo = self.stream, self.geo
        index = self._indexes(periods)
        T = len(periods)
        series = {k: np.asarray(v, float).reshape(T, -1) for k, v in series.items()}
        if "incoming" not in series:
            series["incoming"] = self.domain.incoming(np.asarray(n_sa, float))
        gap = series["incoming"] - series["demand"]
        colors = gap_colors(gap, self.scale)[:, geo.fill_zone]  # [T, V, 3]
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
        origins, vectors, radii, labels, lengths = self._flows.arrows(n_sa)
        rec.send_columns(entity(root, "flows"), indexes=index,
                         columns=rr.Arrows3D.columns(origins=origins, vectors=vectors, radii=radii,
                                                     labels=labels).partition(lengths))

    # ------------------------------------------------------------------ the count model
    def rollout(self, root: str, n_s: np.ndarray, n_sa: np.ndarray, demand: np.ndarray, episode_offset: int) -> None:
        """Episodes ``n_s`` [B, H(+1), S], ``n_sa`` [B, H, S, A], ``demand`` [B, H, Z, Z]; b is ``episode_offset + b``."""
        for b in range(len(n_sa)):
            self.episode(root, n_s[b], n_sa[b], demand[b], episode_offset + b)

    def episode(self, root: str, n_s: np.ndarray, n_sa: np.ndarray, demand: np.ndarray, episode: int) -> None:
        """One episode's counts ``n_s`` [H(+1), S], ``n_sa`` [H, S, A] and demand [H, Z, Z]."""
        H = n_sa.shape[0]
        n_s, n_sa, demand = np.asarray(n_s)[:H], np.asarray(n_sa), np.asarray(demand)
        # The domain's per-period functions take a batch; the periods of one episode are that batch.
        series, kpis = self._zone_values(n_s, n_sa, demand, np.arange(H))
        self.periods(root, episode * self.horizon + np.arange(H), n_sa, series, kpis)

    def _zone_values(self, n_s: np.ndarray, n_sa: np.ndarray, demand: np.ndarray,
                     t: np.ndarray) -> tuple[dict, dict]:
        """Per-zone series (with ``incoming``) and KPIs of a batch of periods ``t`` [B]: ([B, Z] each, [B] each)."""
        series = self.domain.zone_series(n_s, n_sa, demand, t)
        series["incoming"] = self.domain.incoming(n_sa.astype(float))
        return series, self.domain.period_kpis(n_sa, demand, t)

    def prediction(self, root: str, n_s: np.ndarray, n_sa: np.ndarray, demand: np.ndarray, episode: int) -> None:
        """Per period the mean over episodes ``n_s`` [B, H(+1), S], ``n_sa`` [B, H, S, A], ``demand`` [B, H, Z, Z].

        Series and KPIs are episode means of the per-episode values (as
        :func:`~cdec_sumo.sumo.validate.compare` takes them); the flows are the mean ``n_sa``.
        """
        H = n_sa.shape[1]
        series: dict[str, list] = {}
        kpis: dict[str, list] = {}
        for t in range(H):
            zs, kp = self._zone_values(n_s[:, t], n_sa[:, t], demand[:, t], t)  # the batch: episodes
            for k, v in zs.items():
                series.setdefault(k, []).append(v.mean(0))
            for k, v in kp.items():
                kpis.setdefault(k, []).append(v.mean())
        self.periods(root, episode * self.horizon + np.arange(H), n_sa.mean(0),
                     {k: np.stack(v) for k, v in series.items()}, {k: np.array(v) for k, v in kpis.items()})

    # ------------------------------------------------------------------ SUMO
    def sumo_period(self, root: str, episode: int, period: int, n_sa: np.ndarray, zone_series: dict,
                    kpis: dict) -> None:
        """A finished SUMO period: its ``n_sa`` [S, A], ``zone_series`` [Z] and ``kpis`` (floats)."""
        series = {k: np.asarray(v, float)[None] for k, v in zone_series.items() if k in SERIES}
        self.periods(root, np.array([episode * self.horizon + int(period)]), np.asarray(n_sa)[None],
                     series, {k: np.array([float(v)]) for k, v in kpis.items()})

    def vehicles(self, root: str, episode: int, steps: list) -> None:
        """Vehicle batches of observed steps ``(time_s, xy [N, 2] metres, state [N])``, in time order.

        Every step goes on ``sim_time_s``; the first step of each period also on ``period``. A
        vehicle with a NaN position (off the network) is left out of its step.
        """
        if not steps:
            return
        K = len(steps)
        times = np.array([s[0] for s in steps], float)
        sizes = np.array([len(s[2]) for s in steps])
        xy = np.concatenate([np.asarray(s[1], float).reshape(-1, 2) for s in steps])
        code = np.concatenate([np.asarray(s[2]).reshape(-1) for s in steps])
        keep = np.isfinite(xy).all(1)
        step = np.repeat(np.arange(K), sizes)[keep]
        pos = np.empty((len(step), 3), np.float32)
        pos[:, :2] = xy[keep] / 1000.0
        pos[:, 2] = self._vehicle_height
        code = np.clip(code[keep], 0, len(STATE_NAMES) - 1).astype(np.uint16)
        period = np.floor(times / self.period_s + 1e-9).astype(np.int64)
        seen = self._period_seen.setdefault((root, int(episode)), set())
        first = np.zeros(K, bool)
        for k in range(K):
            p = int(period[k])
            if p < self.horizon and p not in seen:
                seen.add(p)
                first[k] = True
        path = entity(root, "vehicles")
        times = episode * self.horizon * self.period_s + times
        counts = np.bincount(step, minlength=K)
        for sel, with_period in ((first, True), (~first, False)):
            if not sel.any():
                continue
            rows = sel[step]
            index = [rr.TimeColumn("sim_time_s", duration=times[sel])]
            if with_period:
                index.insert(0, rr.TimeColumn("period", sequence=episode * self.horizon + period[sel]))
            self.stream.send_columns(path, indexes=index, columns=rr.Points3D.columns(
                positions=pos[rows], class_ids=code[rows]).partition(counts[sel]))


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


def _kpi_values(kpis: dict, T: int) -> dict[str, np.ndarray]:
    out = {k: np.asarray(v, float).reshape(T) for k, v in kpis.items() if k in KPIS}
    if "served" in kpis and "requests" in kpis:
        served = np.asarray(kpis["served"], float).reshape(T)
        req = np.asarray(kpis["requests"], float).reshape(T)
        with np.errstate(divide="ignore", invalid="ignore"):
            out["served_rate"] = np.where(req > 0, served / req, 1.0)  # no request: nobody left waiting
    return out


def serve(commands, status, args) -> None:
    """The worker process: open a :class:`Writer` on ``args``, run the commands ``(method, *args)``
    read from the connection ``commands`` until ``close`` or end of file, then send on ``status``
    ``None`` (the file is complete) or the traceback of the first failure (later commands are read
    and dropped, so that the recording process never blocks on a full pipe)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the run; its recorder closes the file
    failure = None
    writer = None
    try:
        writer = Writer(*args)
    except BaseException:
        failure = traceback.format_exc()
    closed = False
    while not closed:
        try:
            cmd = commands.recv()
        except (EOFError, OSError):  # the recording process went away: finish the file
            cmd = ("close",)
        closed = cmd[0] == "close"
        if failure is None:
            try:
                getattr(writer, cmd[0])(*cmd[1:])
            except BaseException:
                failure = traceback.format_exc()
    status.send(failure)


__all__ = ["Writer", "serve", "fleet_scale", "APPLICATION_PREFIX"]
