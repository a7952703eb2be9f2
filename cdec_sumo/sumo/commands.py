"""`cdec-sumo validate SCENARIO --policy P`: run a policy in SUMO and compare with the count model.

Writes the SUMO run's count tables, trip records and per-period KPIs to ``--out`` (after every
period, so a crash keeps the finished ones; see :mod:`.validate`), runs the count model with
the same policy, demand realisation and initial counts (``--episodes`` times), writes
``compare.parquet`` and prints the per-period comparison. ``--sumo-native`` runs SUMO's own
dispatch instead of a policy (its model counterpart is ``stay``, on the service fitted to SUMO's
dispatch where the scenario's calibration has one, see :mod:`cdec_sumo.calibration`).

Before SUMO starts, the network check of ``cdec-sumo check`` runs; a finding that would
break the run (a traffic light that never gives a link green, a zone of dead ends, ...) stops
it as bad input. Exit status: 0 fine; 1 the run finished but SUMO teleported vehicles; 3 SUMO crashed;
4 gridlock; 2 bad input (one line on stderr, raised as InputError).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from ..errors import InputError


def add_validate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario .toml or directory with a [network] (net, taz, zones_file)")
    p.add_argument("--policy", default="greedy",
                   help="stay|uniform|greedy|plus-one|min-cost-flow|oaa or a checkpoint path (default greedy)")
    p.add_argument("--out", default=None, help="output directory (default runs/validate-<scenario>-<policy>)")
    p.add_argument("--seed", type=int, default=None, help="seed of demand, fleet, policy and SUMO (default: the scenario's)")
    p.add_argument("--traci", action="store_true", help="run SUMO through traci (a child process) instead of libsumo")
    p.add_argument("--sumo-native", action="store_true", help="SUMO's own dispatch and idling, no repositioning")
    p.add_argument("--episodes", type=int, default=16, help="count-model episodes for the comparison (default 16)")
    p.add_argument("--rerun", default=None, metavar="PATH.rrd",
                   help="also write a Rerun recording of the SUMO run and the model's prediction")


def run_validate(args) -> int:
    from ..cli import load_with_overrides
    from ..outputs import write_table
    from ..registry import make_policy
    from .validate import NATIVE, compare, format_comparison, model_rollout, prepare, run_in_sumo

    scen, seed = load_with_overrides(args)  # every table checked, [learning] too (--episodes: config.FLAGS)
    _preflight(scen, args.scenario)
    setup = prepare(scen, seed)
    name = NATIVE if args.sumo_native else args.policy
    # the policy is built (and a checkpoint checked) before SUMO starts
    policy = make_policy("stay" if args.sumo_native else args.policy, scen, setup.domain)
    out = Path(args.out) if args.out else Path("runs") / f"validate-{scen.name}-{Path(name).name}"
    recording = observer = None
    if args.rerun:
        from ..viz.record import FleetRecording, SumoRecorder

        recording = FleetRecording(args.rerun, scen, setup.domain, "validate", sides=("model", "sumo"))
        observer = SumoRecorder(recording)
    try:
        outcome = run_in_sumo(setup, name, out, native=args.sumo_native, use_traci=args.traci,
                              policy=None if args.sumo_native else policy, observer=observer,
                              progress=not args.no_progress)
        if args.sumo_native and scen.calibration is not None:  # the stand-in's own service
            import dataclasses

            from ..domains.taxi import TaxiDomain

            setup = dataclasses.replace(setup, domain=TaxiDomain(scen, native=True))
        rollout = model_rollout(setup, policy, args.episodes)
        if recording is not None:
            from ..viz.record import ModelRecorder

            ModelRecorder(recording).log_prediction(rollout)
    finally:
        if recording is not None:
            recording.close()
    res = outcome.result
    print(f"{scen.name}: {name} in SUMO ({'traci' if args.traci else 'libsumo'}), {scen.fleet_size} taxis, "
          f"{res.periods_done}/{scen.horizon} periods of {scen.period_s:g} s, seed {seed}")
    cmp = compare(setup, outcome.result, rollout)
    write_table(cmp, out / "compare.parquet")
    print(f"SUMO vs count model ({args.episodes} episodes, same demand and n_s(0); err = (model - SUMO) / SUMO):")
    print(format_comparison(cmp))
    tot = outcome.totals()
    rate = tot["served_rate"]
    print(f"served {tot['served']:.0f}/{tot['requests']:.0f} ({rate:.1%})" if not math.isnan(rate) else "no requests",
          f"revenue {tot['revenue']:.1f}, empty {tot['empty_km']:.1f} km, teleports {res.teleports}, "
          f"real-time factor {outcome.real_time_factor:.0f}")
    if line := fleet_time_line(res.kpis):
        print(line)
    print(f"outputs: {out}")
    if res.status != "ok":
        print(f"cdec-sumo validate: {res.message}; the {res.periods_done} finished periods are saved",
              file=sys.stderr)
    elif res.teleports:
        print(f"cdec-sumo validate: SUMO teleported {res.teleports} vehicles (see kpis.parquet)", file=sys.stderr)
    return outcome.exit_code


def fleet_time_line(kpis) -> str:
    """The fleet's time by taxi state over the run (the mean of the periods' ``<state>_share``
    KPIs), one line; "" where no period has them."""
    from .fleet import STATE_NAMES

    cols = [f"{n}_share" for n in STATE_NAMES]
    if not len(kpis) or not set(cols) <= set(kpis.columns) or kpis[cols].isna().all().all():
        return ""
    mean = kpis[cols].mean()
    return "fleet time: " + ", ".join(f"{n.replace('_', ' ')} {mean[c]:.0%}" for n, c in zip(STATE_NAMES, cols))


def _preflight(scen, path, command: str = "validate") -> None:
    """The network check of ``cdec-sumo check``; its first error stops the run as bad input."""
    from ..scenario import require_taxi_city
    from .check import ERROR, preflight

    require_taxi_city(scen, command)

    errors = [f for f in preflight(scen) if f.level == ERROR]
    if errors:
        more = f" ({len(errors) - 1} more: cdec-sumo check {path})" if len(errors) > 1 else ""
        raise InputError("network check", None, f"{errors[0]}{more}")


__all__ = ["add_validate_args", "run_validate"]
