"""Validation: one policy, one demand, two simulators -- how far does SUMO drift from the model?

:func:`prepare` draws the demand realisation ``d [H, Z, Z]`` with the domain's own
``sample_global`` and the initial counts ``n_s(0) ~ Mul(M, b0)``, and turns them into SUMO
passengers and taxis (:mod:`.demand`); both simulators get exactly these. :func:`run_in_sumo`
runs one policy (or SUMO's own dispatch, ``native=True``) through the :class:`~.bridge.Bridge`
and writes its outputs after every finished period, atomically, so a crash keeps them:

* ``counts_s.parquet``, ``counts_sa.parquet``, ``counts_sas.parquet`` -- the abstract
  simulator's long count tables (:meth:`~cdec_sumo.counts.CountTable.to_long`, domain labels);
* ``kpis.parquet`` -- per period: the abstract simulator's KPI columns plus lost passengers,
  empty km, teleports, waits, moves;
* ``trips.parquet`` -- per passenger: zones, request / pickup / drop-off time, taxi, fare,
  route length, status;
* ``summary.json`` and SUMO's own ``sumo.tripinfo.xml``, ``sumo.stats.xml``, ``sumo.log``.

:func:`model_rollout` runs the count model (``sample_episodes``) with the same policy, demand
and ``n_s(0)`` for several episodes; :func:`compare` sets the two side by side per period
(served, revenue, ``n_s`` per zone) with relative errors.

Imports the count model and this package's SUMO modules; no Rerun, no torch (a checkpoint
policy brings its own).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from ..counts import CountTable
from ..outputs import sigint_deferred, write_json, write_table
from ..domains.taxi import TaxiDomain
from ..sampler import Rollout, sample_episodes
from .bridge import Bridge, BridgeResult, Observer, finalise
from .demand import ZoneMap, load_zone_map, make_passengers, place_taxis, write_routes
from .runner import SumoRunner, SumoSettings
from .background import cache_dir, make_background_routes
from .worker import run_in_child

NATIVE = "sumo-native"

# exit codes of a SUMO run (2 is reserved for bad input)
EXIT_OK, EXIT_TELEPORTS, EXIT_CRASHED, EXIT_GRIDLOCK = 0, 1, 3, 4


@dataclass
class Setup:
    """Everything both simulators share for one seed."""

    scenario: object
    domain: TaxiDomain
    zmap: ZoneMap
    settings: SumoSettings
    seed: int
    demand: np.ndarray  # [H, Z, Z] int, the realisation
    n_s0: np.ndarray  # [S] initial counts
    passengers: pd.DataFrame
    taxis: pd.DataFrame


def prepare(scenario, seed: int, place_seed: int | None = None) -> Setup:
    """Demand, initial counts, passengers and taxis of ``seed`` (checks the network first).

    ``place_seed``: the same demand and initial counts, but passengers (edges, request times)
    and taxis (edges) placed with that seed: what the count model cannot see, so two such runs
    differ by SUMO's own noise below the zone level."""
    settings = SumoSettings.from_scenario(scenario)
    zmap = load_zone_map(scenario)
    domain = TaxiDomain(scenario)
    demand_rng, place_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    if place_seed is not None:
        place_rng = np.random.default_rng(np.random.SeedSequence(place_seed).spawn(2)[1])
    demand = domain.sample_global(demand_rng, 1)[0]
    n_s0 = demand_rng.multinomial(domain.fleet_size, domain.initial_distribution())
    passengers = make_passengers(zmap, demand, scenario.period_s, place_rng)
    taxis = place_taxis(zmap, n_s0[: domain.n_zones], place_rng)
    return Setup(scenario, domain, zmap, settings, seed, demand, n_s0, passengers, taxis)


@dataclass
class SumoOutcome:
    """One finished (or broken-off) SUMO run."""

    name: str
    result: BridgeResult
    out_dir: Path
    wall_s: float  # whole run: start, periods, drain, close

    @property
    def real_time_factor(self) -> float:
        return self.result.sim_s / self.result.wall_s if self.result.wall_s > 0 else math.nan

    @property
    def exit_code(self) -> int:
        return {"crashed": EXIT_CRASHED, "gridlock": EXIT_GRIDLOCK}.get(
            self.result.status, EXIT_TELEPORTS if self.result.teleports else EXIT_OK)

    def totals(self) -> dict[str, float]:
        k = self.result.kpis
        tot = {c: float(k[c].sum()) for c in ("requests", "served", "lost", "revenue", "empty_km", "move_cost",
                                               "objective", "teleports")}
        tot["served_rate"] = tot["served"] / tot["requests"] if tot["requests"] else math.nan
        return tot


def make_runner(setup: Setup, out: Path, *, native: bool = False, use_traci: bool = False):
    """The SUMO run of ``setup`` (route files written to ``out``: taxis, passengers, background
    cars) not yet started, and the generator of the taxis' action draws."""
    policy_rng = np.random.default_rng(np.random.SeedSequence(setup.seed).spawn(3)[2])
    routes = write_routes(out / "routes.xml", setup.taxis, setup.passengers, setup.settings.taxi_speed_factor,
                          setup.settings.pickup_s, setup.settings.dropoff_s)
    route_files = [routes]
    bg = setup.settings.background
    if bg is not None:  # the same cars for every policy of this seed
        end_s = setup.domain.horizon * setup.scenario.period_s + setup.settings.drain_s
        route_files.append(make_background_routes(bg, setup.zmap.net_path, out, begin_s=0.0, end_s=end_s,
                                                  seed=setup.seed, period_s=setup.scenario.period_s,
                                                  cache_dir=cache_dir()))
    runner = SumoRunner(setup.zmap.net_path, route_files, out, "sumo", seed=setup.seed, settings=setup.settings,
                        native=native, use_traci=use_traci)
    return runner, policy_rng


def run_in_sumo(setup: Setup, policy_spec: str | None, out_dir: str | Path, *, native: bool = False,
                use_traci: bool = False, observer: Observer | None = None, policy=None,
                write: bool = True, isolate: bool = True, progress: bool = False) -> SumoOutcome:
    """Run ``policy_spec`` (a registry name or checkpoint) or SUMO's own dispatch in SUMO.

    With ``isolate`` (default) SUMO runs in a forked worker process (:mod:`.worker`): if SUMO
    dies there (a segmentation fault in libsumo), the outcome says so (status ``crashed``,
    the signal and the period) and keeps every finished period. ``progress``: a bar of the
    finished periods and the passengers delivered so far, of those who asked (on stderr).
    """
    from ..registry import make_policy

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if write:  # an earlier run's summary and comparison must not pass for this run's
        for stale in ("summary.json", "compare.parquet"):
            (out / stale).unlink(missing_ok=True)
    dom = setup.domain
    name = NATIVE if native else str(policy_spec)
    if not native and policy is None:
        policy = make_policy(policy_spec, setup.scenario, dom)
    t0 = time.perf_counter()
    runner, policy_rng = make_runner(setup, out, native=native, use_traci=use_traci)

    def work(watch: Observer | None, report) -> BridgeResult:
        def period_end(bridge: Bridge) -> None:
            snap = bridge.result()  # the finished periods: written here, and the parent's if SUMO dies
            if write:
                _write_outputs(out, dom, snap.counts, snap.kpis, snap.trips)
            report(snap)

        with runner:
            bridge = Bridge(runner, dom, policy, setup.zmap, setup.taxis, setup.passengers, setup.demand,
                            policy_rng, native=native, observer=watch)
            report(bridge.result())
            result = bridge.run(on_period_end=period_end)
        return finalise(bridge, result, runner.output("tripinfo"))

    bar = tqdm(total=dom.horizon, unit="period", desc=f"SUMO {Path(name).name}", leave=False, disable=not progress,
               mininterval=0)  # a period is seconds of work: each one drawn

    def advance(snap: BridgeResult) -> None:
        if len(snap.kpis):
            bar.set_postfix(delivered=f"{snap.kpis['served'].sum():.0f}/{snap.kpis['requests'].sum():.0f}",
                            refresh=False)
        bar.update(snap.periods_done - bar.n)

    if isolate:
        try:
            child = run_in_child(work, observer, on_snapshot=advance)
        finally:
            bar.close()
        if child.interrupted:  # Ctrl-C: the finished periods' files, all from one snapshot
            if write and child.last is not None:
                with sigint_deferred():
                    _write_outputs(out, dom, child.last.counts, child.last.kpis, child.last.trips)
            raise KeyboardInterrupt
        result = child.final
        if child.died:  # SUMO took the worker with it: keep what the worker reported last
            result = child.last
            result.status = "crashed"
            result.message = f"SUMO crashed ({child.death()}) in period {result.periods_done}"
    else:
        try:
            result = work(observer, advance)
        finally:
            bar.close()
    outcome = SumoOutcome(name, result, out, time.perf_counter() - t0)
    if write:
        with sigint_deferred():
            _write_outputs(out, dom, result.counts, result.kpis, result.trips)
        write_json(out / "summary.json", {
            "scenario": setup.scenario.name, "policy": name, "seed": setup.seed, "status": result.status,
            "message": result.message, "periods_done": result.periods_done, "teleports": result.teleports,
            "collisions": result.collisions,
            "totals": outcome.totals(), "sim_s": result.sim_s, "wall_s": outcome.wall_s,
            "real_time_factor": outcome.real_time_factor, "sumo_command": runner.command(),
        })
    return outcome


def _write_outputs(out: Path, domain, counts: CountTable, kpis: pd.DataFrame, trips: pd.DataFrame) -> None:
    for level in ("s", "sa", "sas"):
        write_table(counts.to_long(level, domain.state_labels, domain.action_labels), out / f"counts_{level}.parquet")
    write_table(kpis, out / "kpis.parquet")
    write_table(trips, out / "trips.parquet")


# ---------------------------------------------------------------------- the model side
def model_rollout(setup: Setup, policy, episodes: int = 16) -> Rollout:
    """The count model with the same policy, demand realisation and ``n_s(0)``, ``episodes`` times."""
    rng = np.random.default_rng(np.random.SeedSequence(setup.seed).spawn(4)[3])
    d = np.repeat(setup.demand[None], episodes, axis=0)
    n0 = np.repeat(setup.n_s0[None], episodes, axis=0)
    return sample_episodes(setup.domain, policy, episodes, rng, demand=d, n_s0=n0)


def rollout_served(domain, rollout: Rollout, periods: int | None = None) -> float:
    """The passengers served in a rollout's first ``periods`` periods (default all), mean over its episodes."""
    h = domain.horizon if periods is None else periods
    return float(sum(domain.period_kpis(rollout.counts.n_sa[:, t].astype(float), rollout.demand[:, t], t)["served"]
                     .mean() for t in range(h)))


def _rel(a, b):
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.abs(b) > 1e-12, (a - b) / np.abs(b), np.where(np.abs(a) > 1e-12, np.inf, 0.0))


def compare(setup: Setup, result, rollout: Rollout) -> pd.DataFrame:
    """Per finished period: served, revenue and ``n_s`` per zone, SUMO (``result``: a
    :class:`BridgeResult`, or what it holds of one: ``periods_done``, ``counts.n_s``, ``kpis``)
    against the model mean.

    ``*_err`` is the model's relative error, ``(model - SUMO) / SUMO``.
    ``ns_tv`` is the share of the fleet the two put in different zones at the period start
    (total variation of the zone counts, ``sum_z |n_sumo - n_model| / 2M``).
    """
    dom = setup.domain
    res = result
    h = res.periods_done
    served_m = np.zeros(h)
    revenue_m = np.zeros(h)
    for t in range(h):
        k = dom.period_kpis(rollout.counts.n_sa[:, t], rollout.demand[:, t], t)
        served_m[t], revenue_m[t] = k["served"].mean(), k["revenue"].mean()
    kp = res.kpis
    df = pd.DataFrame({
        "period": np.arange(h),
        "requests": kp["requests"].to_numpy(),
        "served_sumo": kp["served"].to_numpy(), "served_model": served_m,
        "revenue_sumo": kp["revenue"].to_numpy(), "revenue_model": revenue_m,
        "ns_tv": ns_tv(dom, res.counts.n_s[0, :h].astype(float), rollout.counts.n_s[:, :h].mean(0)),
    })
    df["served_err"] = _rel(served_m, df["served_sumo"].to_numpy())
    df["revenue_err"] = _rel(revenue_m, df["revenue_sumo"].to_numpy())
    return df[["period", "requests", "served_sumo", "served_model", "served_err", "revenue_sumo",
               "revenue_model", "revenue_err", "ns_tv"]]


def ns_tv(domain, n_s_a: np.ndarray, n_s_b: np.ndarray) -> np.ndarray:
    """Per period, the share of the fleet two state-count series [..., S] put in different
    zones (free and busy together): ``sum_z |a_z - b_z| / 2M``, [...]."""
    za, zb = _zone_counts(domain, np.asarray(n_s_a, float)), _zone_counts(domain, np.asarray(n_s_b, float))
    return np.abs(za - zb).sum(-1) / (2 * domain.fleet_size)


def _zone_counts(domain, n_s: np.ndarray) -> np.ndarray:
    """Taxis per zone (free and busy together) from state counts [..., S] -> [..., Z]."""
    out = np.zeros(n_s.shape[:-1] + (domain.n_zones,))
    for c in range(domain.max_busy + 1):
        out += n_s[..., c * domain.n_zones : (c + 1) * domain.n_zones]
    return out


def total_errors(cmp: pd.DataFrame) -> dict[str, float]:
    """The model's relative errors ``(model - SUMO) / SUMO`` of the totals over all periods."""
    s, m = cmp["served_sumo"].sum(), cmp["served_model"].sum()
    r, rm = cmp["revenue_sumo"].sum(), cmp["revenue_model"].sum()
    return {"served_err": float(_rel(np.array(m), np.array(s))), "revenue_err": float(_rel(np.array(rm), np.array(r))),
            "ns_tv": float(cmp["ns_tv"].mean()) if len(cmp) else math.nan}


def format_comparison(cmp: pd.DataFrame) -> str:
    """The per-period comparison as a fixed-width table, with a totals line."""
    head = (f"{'period':>6} {'requests':>8} {'served':>8} {'model':>8} {'err':>7} "
            f"{'revenue':>9} {'model':>9} {'err':>7} {'n_s TV':>7}")
    lines = [head]
    for r in cmp.itertuples(index=False):
        lines.append(f"{r.period:>6d} {r.requests:>8.0f} {r.served_sumo:>8.0f} {r.served_model:>8.1f} "
                     f"{r.served_err:>+7.1%} {r.revenue_sumo:>9.1f} {r.revenue_model:>9.1f} "
                     f"{r.revenue_err:>+7.1%} {r.ns_tv:>7.1%}")
    tot = total_errors(cmp)
    lines.append(f"{'total':>6} {cmp['requests'].sum():>8.0f} {cmp['served_sumo'].sum():>8.0f} "
                 f"{cmp['served_model'].sum():>8.1f} {tot['served_err']:>+7.1%} {cmp['revenue_sumo'].sum():>9.1f} "
                 f"{cmp['revenue_model'].sum():>9.1f} {tot['revenue_err']:>+7.1%} {tot['ns_tv']:>7.1%}")
    return "\n".join(lines)


__all__ = ["Setup", "SumoOutcome", "prepare", "make_runner", "run_in_sumo", "model_rollout", "compare", "ns_tv", "total_errors",
           "format_comparison", "NATIVE", "EXIT_OK", "EXIT_TELEPORTS", "EXIT_CRASHED", "EXIT_GRIDLOCK"]
