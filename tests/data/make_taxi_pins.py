"""Write ``taxi_pins.json``: per-episode KPI totals of a few taxi runs, made by the code of the
commit it names (the domain refactor must not move them; ``tests/test_taxi_pins.py``).

    python tests/data/make_taxi_pins.py     # only to pin a deliberate change of the taxi model
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

BUSY_QOS = textwrap.dedent("""
    name = "busy-qos"
    seed = 3
    fleet_size = 40
    horizon = 5
    period_s = 300
    start_hour = 7.0
    [zones.grid]
    nx = 3
    ny = 2
    spacing_km = 2.0
    [demand]
    trips_per_period = 25
    business_zones = ["z4"]
    residential_zones = ["z0"]
    max_var = 2.0
    [qos]
    weight = 1.0
    zones = 2
    [busy]
    max_periods = 2
""")
# (scenario, policy): a rule on every kind of scenario, and two learners after a few iterations.
RUNS = [("scenarios/tiny", p) for p in ("stay", "uniform", "greedy", "plus-one", "min-cost-flow", "oaa")]
RUNS += [("busy-qos", p) for p in ("stay", "greedy", "min-cost-flow", "oaa", "fafc:3", "mcac:3", "ccac:3")]
RUNS += [("scenarios/porto", p) for p in ("greedy", "min-cost-flow")]
EPISODES, SEED = 6, 11
COLUMNS = ("requests", "served", "revenue", "move_cost", "qos_penalty", "objective")


def scenario(name: str, tmp: Path):
    from cdec_sumo.scenario import load_scenario

    if name == "busy-qos":
        (tmp / "busy-qos.toml").write_text(BUSY_QOS)
        return load_scenario(tmp / "busy-qos.toml")
    return load_scenario(ROOT / name)


def run(scen, policy: str) -> dict[str, list[float]]:
    """Per-episode KPI totals of ``policy`` ("algo:iters" trains that learner first)."""
    import torch

    torch.manual_seed(0)
    torch.set_num_threads(1)
    from cdec_sumo.domains.taxi import TaxiDomain
    from cdec_sumo.learn.commands import evaluate_policy
    from cdec_sumo.registry import make_policy

    domain = TaxiDomain(scen)
    if ":" in policy:
        from cdec_sumo.learn.algorithms import make_learner
        from cdec_sumo.learn.hparams import from_scenario
        from cdec_sumo.learn.loop import run as train

        algo, iters = policy.split(":")
        learner = make_learner(algo, domain, from_scenario(scen), 0)
        for _ in train(learner, iters=int(iters)):
            pass
        pol = learner.as_policy()
    else:
        pol = make_policy(policy, scen, domain)
    per_ep = evaluate_policy(domain, pol, EPISODES, SEED)
    return {c: [float(v) for v in per_ep[c]] for c in COLUMNS}


def main() -> int:
    import tempfile

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        pins = {f"{s} {p}": run(scenario(s, Path(tmp)), p) for s, p in RUNS}
    (HERE / "taxi_pins.json").write_text(json.dumps({"commit": commit, "episodes": EPISODES, "seed": SEED,
                                                      "runs": pins}, indent=1) + "\n")
    print(f"{len(pins)} runs pinned at {commit}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
