"""A mainstream deep-RL peer: Stable-Baselines3 PPO against MCAC, same CPU minutes, model and SUMO.

For each scenario, PPO (SB3's defaults, ``MlpPolicy``) trains on :class:`cdec_sumo.envs.FleetEnv`
(the whole fleet as one agent: counts, zone demand and period in, logits of every state's
moves out) and MCAC on the count model, each for ``--minutes`` CPU minutes with seed 0 (one
thread each, as Ray tasks beside each other). Both, and the rules stay (the sanity floor) and
min-cost-flow (the strongest rule), are then evaluated

- in the count model: ``--episodes`` episodes of the same seed for every policy (common demand
  draws), the objective's mean and 95% t-interval;
- in SUMO (scenarios with a network, ``--sumo``): one bridged run per policy and SUMO seed
  (``--seeds``), served passengers.

    python benchmarks/peer_sb3.py [--scenarios grid4-event grid9 thesis81 lux] [--sumo grid4-event grid9 lux]
                                  [--minutes 3] [--seeds 2 3 4] [--episodes 32] [--workers 2] [--cache DIR]

Writes ``results/peer_sb3.md``; last line ``mcac_vs_ppo_model=<a> mcac_vs_ppo_sumo=<b>``: a, the
mean over scenarios of MCAC's model objective / PPO's; b, the mean over SUMO scenarios and seeds
of MCAC's served passengers / PPO's.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from cdec_sumo.outputs import write_text  # noqa: E402
from cdec_sumo.stats import mean_ci  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, map_jobs, run_jobs  # noqa: E402

SCENARIOS = ("grid4-event", "grid9", "thesis81", "lux")
SUMO = ("grid4-event", "grid9", "lux")
POLICIES = ("stay", "min-cost-flow", "mcac", "ppo")


def train(scenario: str, algo: str, minutes: float, path: str) -> tuple[str, int, float]:
    """Train ``algo`` (mcac or ppo) on ``scenario`` for ``minutes`` CPU minutes into ``path``."""
    import torch

    torch.set_num_threads(1)
    from cdec_sumo.scenario import load_scenario

    scen = load_scenario(ROOT / "scenarios" / scenario)
    t0 = time.process_time()
    if algo == "mcac":
        from cdec_sumo.domains import make_domain
        from sumo_validate import learned_policy

        _, how = learned_policy("mcac", scen, make_domain(scen), None, minutes, 0, Path(path))
        steps = int(how.split()[1])
    else:
        from stable_baselines3 import PPO
        from stable_baselines3.common.callbacks import BaseCallback

        from cdec_sumo.envs import FleetEnv

        class CpuBudget(BaseCallback):
            def _on_step(self) -> bool:
                return time.process_time() - t0 < 60.0 * minutes

        model = PPO("MlpPolicy", FleetEnv(scen), seed=0, device="cpu", verbose=0)
        model.learn(total_timesteps=10**9, callback=CpuBudget())
        model.save(path)
        steps = int(model.num_timesteps)
    return algo, steps, time.process_time() - t0


def load(spec: str, scen, domain):
    """A policy from ``spec``: a rule's name, an MCAC checkpoint (.pt) or a PPO model (.zip)."""
    if spec.endswith(".zip"):
        from stable_baselines3 import PPO

        from cdec_sumo.envs import FleetAgentPolicy

        return FleetAgentPolicy(PPO.load(spec, device="cpu"), name="ppo")
    from cdec_sumo.registry import make_policy

    return make_policy(spec, scen, domain)


def model_eval(scenario: str, policy: str, spec: str, episodes: int) -> dict:
    """The policy's objective per episode in the count model (episodes of seed 0)."""
    import torch

    torch.set_num_threads(1)
    from cdec_sumo.domains import make_domain
    from cdec_sumo.scenario import load_scenario
    from cdec_sumo.simulate import episode_totals, run_simulation

    scen = load_scenario(ROOT / "scenarios" / scenario)
    domain = make_domain(scen)
    kpis = run_simulation(domain, load(spec, scen, domain), episodes, 0, progress=False).kpis
    per_ep = episode_totals(kpis)
    return dict(scenario=scenario, policy=policy, objective=per_ep["objective"].tolist(),
                served=per_ep["served"].tolist(), requests=per_ep["requests"].tolist())


def sumo_eval(scenario: str, policy: str, seed: int, spec: str) -> dict:
    """One bridged SUMO run of the policy on the passengers and fleet of ``seed``."""
    import torch

    torch.set_num_threads(1)
    from cdec_sumo.scenario import load_scenario
    from cdec_sumo.sumo.validate import prepare, run_in_sumo

    scen = load_scenario(ROOT / "scenarios" / scenario)
    setup = prepare(scen, seed)
    with tempfile.TemporaryDirectory() as tmp:
        out = run_in_sumo(setup, policy, Path(tmp), policy=load(spec, scen, setup.domain), write=False)
    tot = out.totals()
    return dict(scenario=scenario, policy=policy, seed=seed, status=out.result.status, served=tot["served"],
                requests=tot["requests"], revenue=tot["revenue"])




def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--sumo", nargs="*", default=list(SUMO), help="scenarios also evaluated in SUMO")
    ap.add_argument("--minutes", type=float, default=3.0, help="CPU minutes of training per learner and scenario")
    ap.add_argument("--seeds", type=int, nargs="+", default=[2, 3, 4], help="SUMO seeds")
    ap.add_argument("--episodes", type=int, default=32, help="count-model episodes per policy")
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "peer_sb3"))
    ap.add_argument("--out", default=str(ROOT / "results" / "peer_sb3.md"))
    add_parallel_args(ap, default=2)
    args = ap.parse_args(argv)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    lines = [f"# python benchmarks/peer_sb3.py --minutes {args.minutes:g} --seeds {' '.join(map(str, args.seeds))} "
             f"--episodes {args.episodes}", ""]

    def say(text: str = "") -> None:
        print(text, flush=True)
        lines.append(text)

    spec = {(s, p): p for s in args.scenarios for p in POLICIES}
    todo = []
    for s in args.scenarios:
        for algo, ext in (("mcac", "pt"), ("ppo", "zip")):
            path = cache / f"{s}-{algo}-{args.minutes:g}min.{ext}"
            spec[(s, algo)] = str(path)
            if not path.exists():
                todo.append((s, algo, args.minutes, str(path)))
    for k, (algo, steps, cpu) in map_jobs(train, todo, workers=args.workers, address=args.address, label="train"):
        say(f"{todo[k][0]}: {algo} trained {steps} {'iterations' if algo == 'mcac' else 'env steps'} in {cpu:.0f} CPU s")

    model = run_jobs(model_eval, [(s, p, spec[(s, p)], args.episodes) for s in args.scenarios for p in POLICIES],
                     cache / "model", workers=args.workers, address=args.address, label="model evaluations",
                     name=lambda job: f"{job[0]}-{job[1]}-{args.minutes:g}min-{job[3]}")
    sumo_s = [s for s in args.scenarios if s in args.sumo]
    sumo = run_jobs(sumo_eval, [(s, p, seed, spec[(s, p)]) for s in sumo_s for p in POLICIES for seed in args.seeds],
                    cache / "sumo", workers=args.workers, address=args.address, label="SUMO runs",
                    name=lambda job: f"{job[0]}-{job[1]}-{args.minutes:g}min-{job[2]}",
                    describe=lambda r: f"served {r['served']:.0f}")

    say()
    say(f"## Count model: objective per episode ({args.episodes} episodes, mean ± 95% CI), "
        f"learners {args.minutes:g} CPU min each")
    say()
    say("| scenario | " + " | ".join(POLICIES) + " | MCAC / PPO |")
    say("|---" * (len(POLICIES) + 2) + "|")
    ratios_model = []
    for s in args.scenarios:
        obj = {r["policy"]: mean_ci(r["objective"]) for r in model if r["scenario"] == s}
        ratio = obj["mcac"][0] / obj["ppo"][0] if obj["ppo"][0] > 0 else math.nan
        ratios_model.append(ratio)
        say(f"| {s} | " + " | ".join(f"{obj[p][0]:.0f} ± {obj[p][1]:.0f}" for p in POLICIES) + f" | {ratio:.3f} |")
    say()
    ratios_sumo = []
    if sumo_s:
        say(f"## SUMO: served passengers (mean over seeds {' '.join(map(str, args.seeds))}, ± 95% CI)")
        say()
        say("| scenario | " + " | ".join(POLICIES) + " | MCAC / PPO (per seed) |")
        say("|---" * (len(POLICIES) + 2) + "|")
        for s in sumo_s:
            served = {p: [next(r["served"] for r in sumo if r["scenario"] == s and r["policy"] == p and r["seed"] == k)
                          for k in args.seeds] for p in POLICIES}
            per_seed = [m / q for m, q in zip(served["mcac"], served["ppo"])]
            ratios_sumo += per_seed
            say(f"| {s} | " + " | ".join("{:.0f} ± {:.0f}".format(*mean_ci(served[p])) for p in POLICIES)
                + " | " + ", ".join(f"{x:.3f}" for x in per_seed) + " |")
        say()
    last = (f"mcac_vs_ppo_model={np.nanmean(ratios_model):.3f} "
            f"mcac_vs_ppo_sumo={np.mean(ratios_sumo) if ratios_sumo else math.nan:.3f}")
    say(last)
    write_text(Path(args.out), "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo  # noqa: F401  (its import prints a pyarrow version note)
    sys.exit(main())
