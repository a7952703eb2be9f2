"""Individual values by dynamic programming on one count sample (thesis §5.2.2, Thm 5.2).

For one sampled count table per episode, with ``r_t(i, j)`` the mean local reward of an agent
in (i, j)::

    phi_t(i' | i, j) = n_sas[i, j, i'] / n_sa[i, j]        pihat_t(j | i) = n_sa[i, j] / n_s[i]
    Q_H(i, j) = r_H(i, j)
    Q_t(i, j) = r_t(i, j) + sum_i' phi_t(i' | i, j) V_{t+1}(i')      (eq. 5.17)
    V_t(i)    = sum_j pihat_t(j | i) Q_t(i, j)                          (eq. 5.18)

so that ``R_t = sum_ij n_sa[i, j] Q_t(i, j)`` is exactly the episode's return from t (Lemma
5.1). Cells without agents get the reward alone (``Q``) or 0 (``V``); they carry no weight in
any loss. Vectorised over the batch; the backward recursion over periods is inherent.
Imports numpy only.
"""

from __future__ import annotations

import numpy as np


def _safe_div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    return np.divide(num, den, out=np.zeros(np.broadcast_shapes(num.shape, den.shape)), where=den > 0)


def individual_values(n_s: np.ndarray, n_sa: np.ndarray, n_sas: np.ndarray,
                      r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Q [B, H, S, A]`` and ``V [B, H + 1, S]`` (``V_{H+1} = 0``) of Thm 5.2.

    ``n_s [B, H + 1, S]``, ``n_sa [B, H, S, A]``, ``n_sas [B, H, S, A, S]`` are one count sample
    per episode; ``r [B, H, S, A]`` the mean local rewards ``r_t(i, j)``.
    """
    B, H, S, A = n_sa.shape
    Q = np.zeros((B, H, S, A))
    V = np.zeros((B, H + 1, S))
    for t in reversed(range(H)):
        # sum_i' n_sas[i, j, i'] V_{t+1}(i'), then / n_sa[i, j] (phi, eq. 5.19)
        to_go = (n_sas[:, t].reshape(B, S * A, S).astype(np.float64) @ V[:, t + 1, :, None])
        Q[:, t] = r[:, t] + _safe_div(to_go.reshape(B, S, A), n_sa[:, t])  # eq. 5.16 / 5.17
        V[:, t] = _safe_div((n_sa[:, t] * Q[:, t]).sum(-1), n_s[:, t])  # eq. 5.18 with pihat
    return Q, V


def returns_to_go(reward: np.ndarray) -> np.ndarray:
    """``R_t = sum_{t' >= t} r_t'`` along the last axis ([B, H] -> [B, H])."""
    return np.flip(np.cumsum(np.flip(reward, -1), -1), -1).copy()


def mean_local_rewards(domain, n_sa: np.ndarray, demand: np.ndarray) -> np.ndarray:
    """``r_t(i, j)`` of every period: [B, H, S, A] from ``n_sa [B, H, S, A]`` and ``d [B, H, ...]``."""
    return np.stack([domain.local_reward(n_sa[:, t], demand[:, t], t) for t in range(n_sa.shape[1])], 1)
