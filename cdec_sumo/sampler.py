"""Collective sampling (thesis Algorithm 1, §2.3.1): simulate a domain in counts, not agents.

``n_s(1) ~ Mul(M, b0)``; each period ``n_sa[i,:] ~ Mul(n_s[i], pi(.|i,o))``,
``n_sas[i,j,:] ~ Mul(n_sa[i,j], P_l(.|i,j,n_sa,d_t))``, ``n_s(t+1) = sum_ij n_sas``.
Vectorised over states and over a batch of episodes.

The multinomials are drawn exactly but cheaply (:func:`multinomial_rows`): the most likely
category of a row gets one binomial draw; the rest of the row is split either by one
categorical draw per agent (few agents left) or by conditional binomials over the categories
(many agents left). A row thus costs ``1 + min(agents left, categories)`` draws, so the cost
of a period is bounded independently of the fleet size M while the full ``n_sas`` table is
still produced.

Knows the :class:`~cdec_sumo.domain.Domain` interface and the policy interface only; imports
numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .counts import COUNT_DTYPE, CountTable
from .domain import Domain


def multinomial_rows(rng: np.random.Generator, n: np.ndarray, p: np.ndarray,
                     index: np.ndarray | None = None) -> np.ndarray:
    """Exact ``Mul(n[r], p[index[r]])`` for every row r -> [R, K] counts.

    ``n`` [R] int; ``p`` [G, K] distinct distributions (rows sum to 1); ``index`` [R] says
    which distribution row r uses (default: row r uses ``p[r]``). Sharing distributions keeps
    the per-distribution work (cumulative sums) to G rows when many rows draw alike.
    """
    G, K = p.shape
    index = np.arange(G) if index is None else np.asarray(index)
    R = len(index)
    out = np.zeros((R, K), np.int64)
    if R == 0:
        return out
    n = np.asarray(n, np.int64)
    rows = np.arange(R)
    top = p.argmax(1)  # [G]
    p_top = np.clip(p[np.arange(G), top], 0.0, 1.0)
    x_top = rng.binomial(n, p_top[index])
    out[rows, top[index]] = x_top
    rest = n - x_top
    todo = np.flatnonzero(rest > 0)
    if len(todo) == 0:
        return out
    q = p.copy()
    q[np.arange(G), top] = 0.0
    q = np.maximum(q, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        q /= q.sum(1, keepdims=True)
    left = rest[todo]
    # A categorical draw per agent costs ~log K each; conditional binomials cost K per row.
    many = left > max(4, K // 4)
    if many.any():
        out[todo[many]] += _conditional_binomials(rng, left[many], q[index[todo[many]]])
    few = todo[~many]
    if len(few):
        groups, inverse = np.unique(index[few], return_inverse=True)
        row = np.repeat(np.arange(len(few)), rest[few])
        k = draw_rows(rng, row_cdf(q[groups]), inverse[row])
        out[few] += np.bincount(row * K + k, minlength=len(few) * K).reshape(len(few), K)
    return out


def _conditional_binomials(rng, n: np.ndarray, q: np.ndarray) -> np.ndarray:
    R, K = q.shape
    out = np.zeros((R, K), np.int64)
    left = n.copy()
    mass = np.ones(R)
    for k in range(K - 1):
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(mass > 0, np.clip(q[:, k] / mass, 0.0, 1.0), 0.0)
        x = rng.binomial(left, frac)
        out[:, k] = x
        left -= x
        mass -= q[:, k]
        if not left.any():
            return out
    out[:, K - 1] = left
    return out


def row_cdf(p: np.ndarray) -> np.ndarray:
    """Cumulative rows of ``p`` [..., K], exactly 1 from each row's last possible category on.

    Draws with ``u < 1`` then never land on a category after the last one with p > 0, whatever
    the round-off of the cumulative sum.
    """
    cdf = np.cumsum(p, -1)
    K = p.shape[-1]
    last = K - 1 - np.argmax(p[..., ::-1] > 0, axis=-1)
    cdf[np.arange(K) >= last[..., None]] = 1.0
    return cdf


def draw_rows(rng: np.random.Generator, cdf: np.ndarray, row: np.ndarray) -> np.ndarray:
    """One category per draw m from row ``row[m]`` of ``cdf`` [R, K], all in one ``searchsorted``.

    Row r's cumulative values are offset by r, which keeps the flattened array sorted.
    """
    R, K = cdf.shape
    flat = (cdf + np.arange(R)[:, None]).ravel()
    pos = np.searchsorted(flat, rng.random(len(row)) + row, side="right")
    return np.minimum(pos - row * K, K - 1)


@dataclass
class Rollout:
    """A batch of sampled episodes: counts, the global component and the rewards per period."""

    counts: CountTable
    demand: np.ndarray  # [B, H, ...] global component d_t
    reward_local: np.ndarray  # [B, H] sum_ij n_sa r_t(i, j)
    reward_global: np.ndarray  # [B, H] the non-decomposable part

    @property
    def reward(self) -> np.ndarray:
        return self.reward_local + self.reward_global


def sample_policy_counts(rng: np.random.Generator, domain: Domain, policy, n_s: np.ndarray,
                         d_t: np.ndarray, t: int) -> np.ndarray:
    """``n_sa [B, S, A]``: each agent in i draws its action from ``pi(.|i, o)`` (Algorithm 1, line 5)."""
    if getattr(policy, "centralised", False):
        return policy.counts(rng, domain, n_s, d_t, t).astype(COUNT_DTYPE)
    B, S = n_s.shape
    obs = domain.observation(n_s, d_t, t)
    pi = policy.probs(domain, obs, n_s, d_t, t)  # [B, S, A]
    return multinomial_rows(rng, n_s.reshape(-1), pi.reshape(B * S, -1)).reshape(pi.shape).astype(COUNT_DTYPE)


def sample_transitions(rng: np.random.Generator, domain: Domain, n_sa: np.ndarray, d_t: np.ndarray,
                       t: int) -> np.ndarray:
    """``n_sas [B, S, A, S]`` (Algorithm 1, line 6): only rows with agents are drawn."""
    B, S, A = n_sa.shape
    out = np.zeros((B, S, A, S), COUNT_DTYPE)
    flat_n = n_sa.reshape(-1)
    rows = np.flatnonzero(flat_n)
    if hasattr(domain, "transition_groups"):
        # Rows that share a distribution (e.g. all taxis driving to one zone) are drawn from it.
        L, key = domain.transition_groups(n_sa, d_t, t)  # [B, G, S], [S, A]
        G = L.shape[1]
        index = (np.arange(B)[:, None] * G + key.reshape(1, -1)).reshape(-1)
        out.reshape(-1, S)[rows] = multinomial_rows(rng, flat_n[rows], L.reshape(-1, S), index[rows])
    else:
        P = domain.transition(n_sa, d_t, t)
        out.reshape(-1, S)[rows] = multinomial_rows(rng, flat_n[rows], P.reshape(-1, S)[rows])
    return out


def sample_episodes(domain: Domain, policy, batch: int, rng: np.random.Generator,
                    demand: np.ndarray | None = None, n_s0: np.ndarray | None = None) -> Rollout:
    """Algorithm 1 for ``batch`` episodes. ``demand`` [B, H, ...] fixes d; else it is drawn."""
    H, S, A, M = domain.horizon, domain.n_states, domain.n_actions, domain.fleet_size
    d = domain.sample_global(rng, batch) if demand is None else demand
    table = CountTable.zeros(batch, H, S, A)
    table.n_s[:, 0] = rng.multinomial(M, domain.initial_distribution(), size=batch) if n_s0 is None else n_s0
    r_loc = np.zeros((batch, H))
    r_glob = np.zeros((batch, H))
    for t in range(H):
        n_s, d_t = table.n_s[:, t], d[:, t]
        n_sa = sample_policy_counts(rng, domain, policy, n_s, d_t, t)
        table.n_sa[:, t] = n_sa
        r_loc[:, t], r_glob[:, t] = domain.reward(n_sa, d_t, t)
        n_sas = sample_transitions(rng, domain, n_sa, d_t, t)
        table.n_sas[:, t] = n_sas
        table.n_s[:, t + 1] = n_sas.sum((1, 2))
    return Rollout(table, d, r_loc, r_glob)
