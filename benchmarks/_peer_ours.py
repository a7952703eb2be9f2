"""Our policies inside RL4AMOD's macro simulator: count-model flows -> its desired distribution.

A policy of ours acts once per period of our count model (two of the peer's steps: the
imported scenario's ``period_s``). At a peer step that starts one of our periods, its state is
read as our counts: the idle vehicles of each region are the free taxis of zone ``r<k>``, and
the vehicles under way (a passenger trip or a rebalancing drive ending at a later step) are the
busy taxis that will be free after that many of our periods. The period's demand is the
peer's *expected* demand of the period's two steps (its ``demand_input``: a forecast, as MPC
is given). The policy's moves to neighbour zones give a target distribution of idle vehicles
(free - out + in), which the peer's own ``solveRebFlow`` realises at least driving time: the
adapter of ``benchmarks/_peer_adapter.py`` (its ``desired(env)`` hook). On the other step
the vehicles stay where they are. Our moves land within the period in our model; here they
take the peer's rebalancing time.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


class OurDesired:
    """``desired(env)`` for the peer's simulator from one of our policies on ``scenarios/<city>``."""

    def __init__(self, city: str, spec: str, seed: int = 0):
        import torch

        torch.set_num_threads(1)
        from cdec_sumo.domains import make_domain
        from cdec_sumo.registry import make_policy
        from cdec_sumo.scenario import load_scenario

        self.scenario = scen = load_scenario(ROOT / "scenarios" / city)
        self.domain = make_domain(scen)
        self.policy = make_policy(spec, scen, self.domain)
        self.rng = np.random.default_rng(seed)
        self.steps_per_period = None  # set from the env at the first call

    def counts(self, env, period: int) -> tuple[np.ndarray, np.ndarray]:
        """Our ``n_s`` [S] and ``d_t`` [Z, Z] at peer step ``env.time``, which starts ``period``."""
        dom, Z, k = self.domain, self.domain.n_zones, self.steps_per_period
        t = env.time
        n_s = np.zeros(dom.n_states, np.int64)
        for n in env.region:
            n_s[n] = int(env.acc[n][t + 1])
            for when, count in env.dacc[n].items():
                if when > t + 1 and count > 0:  # under way: free after this many of our periods
                    c = min(dom.max_busy, max(1, math.ceil((when - t - 1) / k)))
                    n_s[dom.state_index(n, c)] += int(round(count))
        d = np.zeros((Z, Z))
        for (i, j), per_step in env.scenario.demand_input.items():
            d[i, j] = sum(per_step.get(s, 0.0) for s in range(t + 1, t + 1 + k))
        return n_s, d

    def __call__(self, env) -> dict[int, int]:
        from _peer_adapter import available

        have = available(env)
        if self.steps_per_period is None:
            self.steps_per_period = max(1, round(self.scenario.period_s / 60 / env.tstep))
        if env.time % self.steps_per_period:
            return have
        from cdec_sumo.sampler import sample_policy_counts

        period = min(env.time // self.steps_per_period, self.domain.horizon - 1)
        n_s, d = self.counts(env, period)
        n_sa = sample_policy_counts(self.rng, self.domain, self.policy, n_s[None], d[None], period)[0]
        Z = self.domain.n_zones
        target = np.zeros(Z, np.int64)
        np.add.at(target, self.domain.slot_zone[:Z].ravel(), n_sa[:Z].ravel())  # free taxis by zone driven to
        assert target.sum() == sum(have.values())
        return {n: int(target[n]) for n in env.region}


__all__ = ["OurDesired"]
