"""Collective sampler vs agent-based simulator on thesis81 (81 zones, H = 48, batch 48).

Prints episodes/s of both at M = 8000 and M = 1e6 (the agent-based one on a single episode at
1e6), their ratio, and the collective sampler's time per episode at M = 1e2, 1e4, 1e6. Both
simulators produce the full count tables (n_sas included), get the same demand realisation
(the demand of the scenario, whatever M) and the same policy, and reuse their table buffers
after a warm-up batch, so the figures are steady-state throughput. Timings are the best of
``--repeats`` runs, taken in this one process.

    python benchmarks/sampler.py [--policy uniform] [--repeats 3]

Last line: ``speedup_m8000=<a> speedup_m1e6=<b> m_scaling=<y>``, y = t(1e6) / t(1e4).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from cdec_sumo.agent_based import simulate_agents
from cdec_sumo.domains import make_domain
from cdec_sumo.policies import heuristic
from cdec_sumo.sampler import sample_episodes
from cdec_sumo.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def best_time(run, repeats: int) -> float:
    run()  # warm-up: allocates the table buffers
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return min(times)


def time_per_episode(simulate, domain, policy, demand, repeats, seed=1) -> float:
    """Seconds per episode of ``simulate`` (sample_episodes or simulate_agents) on ``demand``."""
    state = {"out": None}

    def run():
        ro = simulate(domain, policy, len(demand), np.random.default_rng(seed), demand, out=state["out"])
        state["out"] = ro.counts

    return best_time(run, repeats) / len(demand)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="uniform", help="stay|uniform|greedy (default uniform: most spread)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=48)
    args = ap.parse_args()
    base = load_scenario(ROOT / "scenarios/thesis81")
    policy = heuristic(args.policy)
    demand = make_domain(base).sample_global(np.random.default_rng(0), args.batch)

    print(f"thesis81: {base.n_zones} zones, H = {base.horizon}, batch {args.batch}, policy {args.policy}")
    print(f"{'M':>9} {'collective ep/s':>16} {'agent-based ep/s':>17} {'speedup':>8}")
    speedup = {}
    for M, agent_eps in ((8000, args.batch), (1_000_000, 1)):
        dom = make_domain(base.with_overrides(fleet_size=M))
        t_coll = time_per_episode(sample_episodes, dom, policy, demand, args.repeats)
        t_agent = time_per_episode(simulate_agents, dom, policy, demand[:agent_eps],
                                   1 if M > 10_000 else args.repeats)
        speedup[M] = t_agent / t_coll
        print(f"{M:>9} {1 / t_coll:>16.2f} {1 / t_agent:>17.2f} {speedup[M]:>8.1f}"
              + ("   (agent-based on 1 episode)" if agent_eps == 1 else ""))

    print(f"{'M':>9} {'collective s/episode':>21}")
    per_ep = {}
    for M in (100, 10_000, 1_000_000):
        dom = make_domain(base.with_overrides(fleet_size=M))
        per_ep[M] = time_per_episode(sample_episodes, dom, policy, demand, args.repeats)
        print(f"{M:>9} {per_ep[M]:>21.4f}")
    print(f"speedup_m8000={speedup[8000]:.2f} speedup_m1e6={speedup[1_000_000]:.1f} "
          f"m_scaling={per_ep[1_000_000] / per_ep[10_000]:.2f}")


if __name__ == "__main__":
    main()
