"""The `cdec-sumo` command line: simulate, train, evaluate, validate, view.

Each subcommand's work lives in its own module (``simulate``, ``learn.commands``,
``sumo.commands``, ``viz.commands``), imported only when that subcommand runs so that
``simulate`` never loads torch or SUMO. User errors (:class:`~cdec_sumo.errors.InputError`)
become one line on stderr and exit code 2; Ctrl-C exits 130 after the command has saved
what it finished.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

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


def load_with_overrides(args):
    from .scenario import load_scenario

    overrides = {}
    if getattr(args, "max_var", None) is not None:
        if args.max_var < 0:
            raise InputError("--max-var", None, f"must be >= 0 (got {args.max_var})")
        overrides["max_var"] = args.max_var
    if getattr(args, "qos_weight", None) is not None:
        if args.qos_weight < 0:
            raise InputError("--qos-weight", None, f"must be >= 0 (got {args.qos_weight})")
        overrides["qos_weight"] = args.qos_weight
    if getattr(args, "fleet_size", None) is not None:
        if args.fleet_size <= 0:
            raise InputError("--fleet-size", None, f"must be positive (got {args.fleet_size})")
        overrides["fleet_size"] = args.fleet_size
    scen = load_scenario(args.scenario, **overrides)
    seed = scen.seed if getattr(args, "seed", None) is None else args.seed
    return scen, seed


def _simulate(args) -> int:
    from .domains.taxi import TaxiDomain
    from .registry import make_policy
    from .counts import write_json
    from .simulate import format_summary, run_simulation, summarise

    if args.episodes <= 0:
        raise InputError("--episodes", None, f"must be positive (got {args.episodes})")
    scen, seed = load_with_overrides(args)
    domain = TaxiDomain(scen)
    policy = make_policy(args.policy, scen, domain)
    out = Path(args.out) if args.out else Path("runs") / f"simulate-{scen.name}-{args.policy.replace('/', '_')}"
    out.mkdir(parents=True, exist_ok=True)
    recorder = None
    if args.rerun:
        from .viz.record import ModelRecorder

        recorder = ModelRecorder(args.rerun, scen, domain, application="simulate")
    try:
        result = run_simulation(domain, policy, args.episodes, seed, out, batch=args.batch,
                                on_batch=recorder.log_rollout if recorder else None)
    finally:
        if recorder is not None:
            recorder.close()
    summary = summarise(result.kpis)
    write_json(out / "summary.json", {"scenario": scen.name, "policy": args.policy, "seed": seed,
                                      "episodes": args.episodes, "summary": summary.to_dict(orient="index")})
    print(f"{scen.name}: policy {args.policy}, {args.episodes} episodes of {scen.horizon} periods, "
          f"{scen.fleet_size} taxis, seed {seed}")
    print(format_summary(summary))
    print(f"outputs: {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .registry import POLICY_NAMES

    parser = _Parser(prog="cdec-sumo", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="run a policy on the abstract count model")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help="scenario .toml, directory with scenario.toml, or builtin:NAME (default: builtin:tiny)")
    p.add_argument("--policy", default="greedy", help=f"{'|'.join(POLICY_NAMES)} or a checkpoint path")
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
    ):
        p = sub.add_parser(name, help=help_text)
        try:
            mod = __import__(f"cdec_sumo.{module}", fromlist=[adder])
        except ImportError as err:  # a part not installed: the subcommand says so when used
            p.set_defaults(run=lambda args, err=err, name=name: _missing(name, err))
            continue
        getattr(mod, adder)(p)
        p.set_defaults(run=getattr(mod, runner))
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
        if getattr(args, "rerun", None):
            check_recording_path(args.rerun)
        return int(args.run(args) or 0)
    except InputError as err:
        print(f"cdec-sumo {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cdec-sumo {args.command}: interrupted; finished work was saved", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
