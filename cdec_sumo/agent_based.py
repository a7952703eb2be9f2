"""Agent-by-agent simulator of a collective domain: the correctness oracle and speed baseline.

It keeps one record per agent (its state) and, every period, lets each agent draw its own
action from ``pi(.|s_m, o)`` and its own next state from ``P_l(.|s_m, a_m, n_sa, d_t)``,
exactly as the model defines them; counts are tallied from the agents afterwards. Its count
distribution must equal the collective sampler's (tests check this). Vectorised over agents
with numpy, one episode at a time. Imports numpy only.
"""

from __future__ import annotations

import numpy as np

from .counts import COUNT_DTYPE, CountTable
from .domain import Domain
from .sampler import Rollout, reuse_table, draw_rows as _draw, row_cdf as _cdf


def simulate_agents(domain: Domain, policy, episodes: int, rng: np.random.Generator,
                    demand: np.ndarray | None = None, out: CountTable | None = None) -> Rollout:
    """Simulate ``episodes`` episodes taxi by taxi; returns the same :class:`Rollout` as the sampler.

    ``out`` reuses count tables as in :func:`~cdec_sumo.sampler.sample_episodes`.
    """
    H, S, A, M = domain.horizon, domain.n_states, domain.n_actions, domain.fleet_size
    d = domain.sample_global(rng, episodes) if demand is None else demand
    table = reuse_table(out, episodes, H, S, A)
    r_loc = np.zeros((episodes, H))
    r_glob = np.zeros((episodes, H))
    for b in range(episodes):
        state = np.repeat(np.arange(S), domain.initial_counts(rng, 1)[0])  # [M], agents as the domain starts them
        for t in range(H):
            n_s = np.bincount(state, minlength=S)[None].astype(COUNT_DTYPE)
            table.n_s[b, t] = n_s[0]
            d_t = d[b : b + 1, t]
            if getattr(policy, "centralised", False):
                # A centralised planner decides counts; which agent of a state takes which of
                # its actions does not matter (agents are exchangeable).
                n_sa = policy.counts(rng, domain, n_s, d_t, t)[0]
                action = np.empty(M, np.int64)
                action[np.argsort(state, kind="stable")] = np.repeat(np.tile(np.arange(A), S), n_sa.ravel())
            else:
                pi = policy.probs(domain, domain.observation(n_s, d_t, t), n_s, d_t, t)[0]  # [S, A]
                action = _draw(rng, _cdf(pi), state)
            n_sa = np.bincount(state * A + action, minlength=S * A).reshape(1, S, A).astype(COUNT_DTYPE)
            table.n_sa[b, t] = n_sa[0]
            r_loc[b, t], r_glob[b, t] = (x[0] for x in domain.reward(n_sa, d_t, t))
            P = domain.transition(n_sa, d_t, t)[0].reshape(S * A, S)
            cell = state * A + action
            nxt = _draw(rng, _cdf(P), cell)
            table.n_sas[b, t] = np.bincount(cell * S + nxt, minlength=S * A * S).reshape(S, A, S)
            domain.advance_global(rng, d[b : b + 1], n_sa, t)
            state = nxt
        table.n_s[b, H] = np.bincount(state, minlength=S)
    return Rollout(table, d, r_loc, r_glob)
