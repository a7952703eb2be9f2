"""Average-flow propagation (D-SPAIT, thesis §2.2 and §5.6) and individual values on the flow.

The average-flow approximation replaces the count distribution by its deterministic "mean"
flow: with expected counts ``x_t[i]`` and ``x_sa[i, j] = x_t[i] pi(j | i)``::

    x_{t+1}[i'] = sum_{i,j} x_t[i] pi(j | i) P_l(i' | i, j, x_sa, d_t)

where the count-dependent model is evaluated at the mean flow and the expected demand. It is
exact where the model is linear (``P_l`` and ``r`` independent of the counts) and biased
otherwise: ``f(E[n]) != E[f(n)]``, which is why the thesis's average-flow baselines lose as
stochasticity grows. :func:`flow_values` runs the dynamic program of Thm 5.2 on the flow with
``phi = P_l`` and ``pihat = pi``. Knows the domain and policy interfaces only; imports numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Flow:
    """A deterministic flow over H periods for a batch of demand tables B."""

    x_s: np.ndarray  # [B, H + 1, S] expected agents per state
    x_sa: np.ndarray  # [B, H, S, A]
    pi: np.ndarray  # [B, H, S, A] the policy on the flow
    P: np.ndarray  # [B, H, S, A, S] P_l(i' | i, j, x_sa, d_t)
    r: np.ndarray  # [B, H, S, A] mean local rewards r_t(i, j) at the flow
    r_global: np.ndarray  # [B, H] global reward at the flow

    @property
    def objective(self) -> np.ndarray:
        """The average-flow estimate of the objective, ``sum_t sum_ij x_sa r + global``: [B]."""
        return (self.x_sa * self.r).sum((1, 2, 3)) + self.r_global.sum(1)


def expected_global(domain, samples: int = 256, seed: int = 0) -> np.ndarray:
    """``E[d]`` [1, H, ...] (:meth:`cdec_sumo.domain.Domain.expected_global`)."""
    return domain.expected_global(samples, seed)


def average_flow(domain, policy, demand: np.ndarray, x0: np.ndarray | None = None) -> Flow:
    """Propagate the mean flow of ``policy`` (numpy interface) under ``demand`` [B, H, ...]."""
    B, H = demand.shape[:2]
    S, A = domain.n_states, domain.n_actions
    x_s = np.zeros((B, H + 1, S))
    x_s[:, 0] = domain.fleet_size * domain.initial_distribution() if x0 is None else x0
    x_sa = np.zeros((B, H, S, A))
    pis = np.zeros((B, H, S, A))
    P = np.zeros((B, H, S, A, S))
    r = np.zeros((B, H, S, A))
    r_glob = np.zeros((B, H))
    for t in range(H):
        d_t = demand[:, t]
        obs = domain.observation(x_s[:, t], d_t, t)
        pis[:, t] = policy.probs(domain, obs, x_s[:, t], d_t, t)
        x_sa[:, t] = x_s[:, t, :, None] * pis[:, t]
        P[:, t] = np.where(domain.valid[None, :, :, None], domain.transition(x_sa[:, t], d_t, t), 0.0)
        r[:, t] = domain.local_reward(x_sa[:, t], d_t, t)
        r_glob[:, t] = domain.global_reward(x_sa[:, t], d_t, t)
        x_s[:, t + 1] = np.einsum("bij,bijk->bk", x_sa[:, t], P[:, t])  # the mean-flow update
    return Flow(x_s, x_sa, pis, P, r, r_glob)


def flow_values(flow: Flow) -> tuple[np.ndarray, np.ndarray]:
    """Individual values on the flow: ``Q [B, H, S, A]``, ``V [B, H + 1, S]`` (Thm 5.2, phi = P_l)."""
    B, H, S, A = flow.x_sa.shape
    Q = np.zeros((B, H, S, A))
    V = np.zeros((B, H + 1, S))
    for t in reversed(range(H)):
        Q[:, t] = flow.r[:, t] + np.einsum("bijk,bk->bij", flow.P[:, t], V[:, t + 1])  # eq. 5.17
        V[:, t] = (flow.pi[:, t] * Q[:, t]).sum(-1)  # eq. 5.18
    return Q, V
