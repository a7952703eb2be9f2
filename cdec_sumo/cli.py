"""The `cdec-sumo` command line: simulate, train, evaluate, validate, check, calibrate, sweep, view.

Each subcommand's work lives in its own module (``simulate``, ``learn.commands``,
``sumo.commands``, ``sweep``, ``viz.commands``), imported only when that subcommand runs so that
``simulate`` never loads torch or SUMO. Before a command starts, :func:`check_flags` reads
every flag it has (the one table :data:`~cdec_sumo.config.FLAGS`: integer ranges, finite numbers) and the
output paths (``--out``, ``--rerun``) are checked. User errors
(:class:`~cdec_sumo.errors.InputError`) and outputs that cannot be written (a full disk)
become one line on stderr and exit code 2; Ctrl-C exits 130 after the command has saved
what it finished.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

from .config import FLAGS, check_integer, check_number
from .errors import InputError

DEFAULT_SCENARIO = "builtin:tiny"
class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors: one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_scenario_overrides(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    p.add_argument("--max-var", type=float, default=None, help="demand MaxVar (sigma_z ~ U[0, MaxVar])")
    p.add_argument("--qos-weight", type=float, default=None, help="QoS penalty weight w")
    p.add_argument("--fleet-size", type=int, default=None, help="number of taxis M")


def check_flags(args: argparse.Namespace) -> None:
    """Every numeric flag given, by :data:`FLAGS`; one line naming the flag otherwise."""
    for name, (kind, lo, hi) in FLAGS.items():
        value = getattr(args, name, None)
        if value is None:
            continue
        flag = "--" + name.replace("_", "-")
        fail = lambda reason, flag=flag: InputError(flag, None, reason)  # noqa: E731
        if kind is int:
            check_integer(value, lo, hi, fail)
        else:
            lo_open = isinstance(lo, tuple)
            check_number(value, lo[0] if lo_open else lo, hi, lo_open, fail)


def load_with_overrides(args):
    """The scenario with ``--max-var``, ``--qos-weight``, ``--fleet-size`` applied, its
    ``[learning]`` and ``[sumo]`` tables checked too (every command refuses their typos), and the
    seed (``--seed`` or the scenario's)."""
    from .learn.hparams import from_scenario
    from .scenario import load_scenario
    from .sumo.runner import SumoSettings

    overrides = {key: getattr(args, key) for key in ("max_var", "qos_weight", "fleet_size")
                 if getattr(args, key, None) is not None}
    scen = load_scenario(args.scenario, **overrides)
    from_scenario(scen)
    SumoSettings.from_scenario(scen)
    if getattr(scen, "calibration", None) is not None:  # (the taxi domain's; other domains have none)
        from .calibration import load_calibration, recalibration_notes

        cal = load_calibration(scen.calibration, list(scen.zone_ids), scen.horizon, scen.period_s, scen.start_hour)
        for note in recalibration_notes(cal, scen.fleet_size, scen.demand_mean):
            print(f"cdec-sumo {args.command}: note: {note}: trips per taxi and the neighbours' shares are measured at "
                  f"one fleet and demand level (recalibrate: README, \"Calibrating the count model\")", file=sys.stderr)
    seed = scen.seed if getattr(args, "seed", None) is None else args.seed
    return scen, seed


def _simulate(args) -> int:
    from .domains import make_domain
    from .outputs import make_out_dir, sigint_deferred, write_json
    from .registry import make_policy
    from .simulate import SUMMARY, format_summary, open_outputs, run_simulation, summarise

    scen, seed = load_with_overrides(args)
    scen.check_memory(args.batch)
    domain = make_domain(scen)
    if args.policy is None:
        args.policy = "greedy" if domain.zoned else "stay"
    policy = make_policy(args.policy, scen, domain)
    out = make_out_dir(args.out or Path("runs") / f"simulate-{scen.name}-{args.policy.replace('/', '_')}")
    recorder = None
    if args.rerun:
        from .viz.record import ModelRecorder

        recorder = ModelRecorder(args.rerun, scen, domain, application="simulate")
    tables = open_outputs(out, {"scenario": scen.name, "source": scen.source, "policy": args.policy,
                                "seed": seed, "episodes_asked": args.episodes, "periods": scen.horizon})
    try:
        result = run_simulation(domain, policy, args.episodes, seed, tables, batch=args.batch,
                                progress=not args.no_progress, on_batch=recorder.log_rollout if recorder else None)
    except BaseException:
        with sigint_deferred(), contextlib.suppress(OSError):  # the disk may still be full
            tables.finish("failed")
        raise
    finally:
        if recorder is not None:
            recorder.close()
    with sigint_deferred():
        summary = summarise(result.kpis) if result.episodes else None
        if summary is not None:
            tables.add_file(SUMMARY, lambda path: write_json(path, {
                "scenario": scen.name, "policy": args.policy, "seed": seed, "episodes": result.episodes,
                "complete": not result.interrupted, "summary": summary.to_dict(orient="index")}))
        tables.finish("interrupted" if result.interrupted else "complete")
    print(f"{scen.name}: policy {args.policy}, {result.episodes} episodes of {scen.horizon} periods, "
          f"{scen.fleet_size} {domain.agents_label}, seed {seed}")
    if summary is not None:
        print(format_summary(summary))
    print(f"outputs: {out}")
    if result.interrupted:
        print(f"cdec-sumo simulate: interrupted after {result.episodes} of {args.episodes} episodes; "
              f"those are saved", file=sys.stderr)
        return 130
    return 0


LONG_COMMANDS = ("simulate", "train", "evaluate", "validate", "calibrate", "sweep")  # they take --no-progress


def build_parser() -> argparse.ArgumentParser:
    from .registry import POLICY_NAMES

    parser = _Parser(prog="cdec-sumo", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="run a policy on the abstract count model")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help="scenario .toml, directory with scenario.toml, or builtin:NAME (default: builtin:tiny)")
    p.add_argument("--policy", default=None,
                   help=f"{'|'.join(POLICY_NAMES)} or a checkpoint path (default: greedy; stay where the "
                        f"domain has no zones)")
    p.add_argument("--episodes", type=int, default=16, help="number of episodes (default 16)")
    p.add_argument("--batch", type=int, default=16, help="episodes sampled together (default 16)")
    p.add_argument("--out", default=None, help="output directory (default runs/simulate-<scenario>-<policy>)")
    p.add_argument("--rerun", default=None, metavar="PATH.rrd", help="also write a Rerun recording")
    add_scenario_overrides(p)
    p.set_defaults(run=_simulate)

    for name, module, adder, runner, help_text in (
        ("train", "learn.commands", "add_train_args", "run_train", "train a policy on the count model"),
        ("evaluate", "learn.commands", "add_evaluate_args", "run_evaluate", "evaluate a policy with confidence intervals"),
        ("validate", "sumo.commands", "add_validate_args", "run_validate", "run a policy in SUMO and compare with the model"),
        ("view", "viz.commands", "add_view_args", "run_view", "open a Rerun recording"),
        ("check", "sumo.check", "add_check_args", "run_check", "check a scenario's network and zones before a SUMO run"),
        ("calibrate", "sumo.calibrate", "add_calibrate_args", "run_calibrate",
         "fit the count model's service to SUMO runs (writes a [calibration] file)"),
        ("sweep", "sweep", "add_sweep_args", "run_sweep",
         "a grid of scenario overrides x policies x seeds on the count model (one Parquet table)"),
    ):
        p = sub.add_parser(name, help=help_text)
        try:
            mod = __import__(f"cdec_sumo.{module}", fromlist=[adder])
        except ImportError as err:  # a part not installed: the subcommand says so when used
            p.set_defaults(run=lambda args, err=err, name=name: _missing(name, err))
            continue
        getattr(mod, adder)(p)
        p.set_defaults(run=getattr(mod, runner))
    for name, p in sub.choices.items():
        if name in LONG_COMMANDS:
            p.add_argument("--no-progress", action="store_true", help="no progress bar (logs, scripts)")
    return parser


def _missing(name: str, err: Exception) -> int:
    print(f"cdec-sumo {name}: unavailable ({err})", file=sys.stderr)
    return 2


def check_recording_path(path: str) -> None:
    """``--rerun PATH``: a new ``.rrd`` file, or an existing Rerun recording (replaced); never
    any other existing file, checked before the command starts (a scenario, a checkpoint or a
    network given there by mistake would otherwise be written over)."""
    p = Path(path)
    if p.suffix != ".rrd":
        raise InputError("--rerun", None, f"{path}: a recording is a .rrd file")
    if p.exists():
        if not p.is_file():
            raise InputError("--rerun", None, f"{path} exists and is not a file")
        with open(p, "rb") as f:
            magic = f.read(3)
        if magic != b"RRF":
            raise InputError("--rerun", None, f"{path} exists and is not a Rerun recording; it is left as it is")
    parent = p.parent
    if parent.exists() and not parent.is_dir():
        raise InputError("--rerun", None, f"{parent} is a file, not a folder")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_flags(args)
        if getattr(args, "rerun", None):
            check_recording_path(args.rerun)
        if getattr(args, "out", None):
            from .outputs import check_out_dir

            check_out_dir(args.out)
        return int(args.run(args) or 0)
    except InputError as err:
        print(f"cdec-sumo {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # an output that cannot be written: a full disk, a folder made read-only
        where = f"{err.filename}: " if err.filename else ""
        print(f"cdec-sumo {args.command}: error: {where}{err.strerror or err}; finished work was saved",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cdec-sumo {args.command}: interrupted; finished work was saved", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
