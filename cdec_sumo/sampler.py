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
    """Exact ``Mul(n[r], p[index[r]])`` for every row r -> dense [R, K] counts.

    ``n`` [R] int; ``p`` [G, K] distinct distributions (rows sum to 1); ``index`` [R] says
    which distribution row r uses (default: row r uses ``p[r]``).
    """
    index = np.arange(p.shape[0]) if index is None else np.asarray(index)
    out = np.zeros((len(index), p.shape[1]), np.int64)
    r, k, x = multinomial_rows_sparse(rng, n, p, index)
    out[r, k] = x
    return out


def multinomial_rows_sparse(rng: np.random.Generator, n: np.ndarray, p: np.ndarray, index: np.ndarray):
    """:func:`multinomial_rows` as non-zero cells ``(row, category, count)``, each cell once.

    Sharing distributions (``index``) keeps per-distribution work (cumulative sums) to the G
    distinct rows; returning cells instead of a dense table keeps the cost proportional to
    the draws, not to R x K.
    """
    G, K = p.shape
    R = len(index)
    n = np.asarray(n, np.int64)
    top = p.argmax(1)  # [G]
    p_top = np.clip(p[np.arange(G), top], 0.0, 1.0)
    x_top = rng.binomial(n, p_top[index])
    cells_r, cells_k, cells_x = [np.arange(R)], [top[index]], [x_top]
    rest = n - x_top
    todo = np.flatnonzero(rest > 0)
    if len(todo):
        q = p.copy()
        q[np.arange(G), top] = 0.0  # the top category is done: categorical draws never pick it
        np.maximum(q, 0.0, out=q)
        with np.errstate(divide="ignore", invalid="ignore"):
            q /= q.sum(1, keepdims=True)
        left = rest[todo]
        # A categorical draw per agent costs ~log K each; conditional binomials cost K per row.
        many = left > max(4, K // 4)
        if many.any():
            rows = todo[many]
            x = _conditional_binomials(rng, left[many], q[index[rows]])
            rr, kk = np.nonzero(x)
            cells_r.append(rows[rr]), cells_k.append(kk), cells_x.append(x[rr, kk])
        few = todo[~many]
        if len(few):
            groups, inverse = np.unique(index[few], return_inverse=True)
            row = np.repeat(np.arange(len(few)), rest[few])
            k = draw_rows(rng, row_cdf(q[groups]), inverse[row])
            code, count = np.unique(row * K + k, return_counts=True)
            cells_r.append(few[code // K]), cells_k.append(code % K), cells_x.append(count)
    r, k, x = (np.concatenate(c) for c in (cells_r, cells_k, cells_x))
    keep = x > 0
    return r[keep], k[keep], x[keep]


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


def reuse_table(out: CountTable | None, batch: int, H: int, S: int, A: int,
                transitions: bool = True) -> CountTable:
    """``out`` cleared if it has the right shape, else a new zero table."""
    if out is None or out.n_sas.shape != (batch, H) + ((S, A, S) if transitions else (0, 0, 0)) \
            or out.n_sa.shape != (batch, H, S, A):
        return CountTable.zeros(batch, H, S, A, transitions)
    for arr in (out.n_s, out.n_sa, out.n_sas):
        arr.fill(0)
    return out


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
                       t: int, out: np.ndarray | None = None, store: bool = True) -> tuple[np.ndarray | None, np.ndarray]:
    """``n_sas [B, S, A, S]`` (Algorithm 1, line 6) and ``n_s(t+1) [B, S]``.

    Only rows with agents are drawn; ``out`` (zeros) may be the caller's table slice;
    ``store=False`` draws the same and returns only ``n_s(t+1)`` (None for n_sas).
    """
    B, S, A = n_sa.shape
    if store:
        out = np.zeros((B, S, A, S), COUNT_DTYPE) if out is None else out
    flat_n = n_sa.reshape(-1)
    rows = np.flatnonzero(flat_n)
    # Rows that share a distribution (e.g. all taxis driving to one zone) are drawn from it.
    L, key = domain.transition_groups(n_sa, d_t, t)  # [B, G, S], [S, A]
    G = L.shape[1]
    index = (np.arange(B)[:, None] * G + key.reshape(1, -1)).reshape(-1)
    r, k, x = multinomial_rows_sparse(rng, flat_n[rows], L.reshape(-1, S), index[rows])
    cell = rows[r]
    episode, i, j = np.unravel_index(cell, (B, S, A))
    if store:
        out[episode, i, j, k] = x  # index tuples, so a strided view of the caller's table works too
    else:
        out = None
    n_next = np.bincount(episode * S + k, weights=x, minlength=B * S).reshape(B, S).astype(COUNT_DTYPE)
    return out, n_next


def sample_episodes(domain: Domain, policy, batch: int, rng: np.random.Generator,
                    demand: np.ndarray | None = None, n_s0: np.ndarray | None = None,
                    out: CountTable | None = None, transitions: bool = True) -> Rollout:
    """Algorithm 1 for ``batch`` episodes. ``demand`` [B, H, ...] fixes d; else it is drawn.

    ``out`` reuses the count tables of an earlier rollout of the same shape (a thesis-scale
    ``n_sas`` is half a gigabyte; fresh memory costs more to touch than to clear).
    """
    H, S, A = domain.horizon, domain.n_states, domain.n_actions
    d = domain.sample_global(rng, batch) if demand is None else demand
    table = reuse_table(out, batch, H, S, A, transitions)
    table.n_s[:, 0] = domain.initial_counts(rng, batch) if n_s0 is None else n_s0
    r_loc = np.zeros((batch, H))
    r_glob = np.zeros((batch, H))
    for t in range(H):
        n_s, d_t = table.n_s[:, t], d[:, t]
        n_sa = sample_policy_counts(rng, domain, policy, n_s, d_t, t)
        table.n_sa[:, t] = n_sa
        r_loc[:, t], r_glob[:, t] = domain.reward(n_sa, d_t, t)
        _, table.n_s[:, t + 1] = sample_transitions(rng, domain, n_sa, d_t, t,
                                                    out=table.n_sas[:, t] if transitions else None, store=transitions)
        domain.advance_global(rng, d, n_sa, t)  # P_g where it depends on the agents (in place)
    return Rollout(table, d, r_loc, r_glob)
