"""The one interval formula of the project: a mean and the half-width of its 95% t-interval
(and the one rank correlation, Kendall's tau).

Every report of a mean over episodes or seeds (``simulate``, ``evaluate``, ``sweep``, the
training log, the benchmarks) uses it: Student's t quantile with n - 1 degrees of freedom,
which at the small n of SUMO seeds (3) is 4.30, not the normal 1.96. Imports numpy and scipy.
"""

from __future__ import annotations

import math

import numpy as np


def t_halfwidth(values, axis: int = 0, level: float = 0.95) -> np.ndarray | float:
    """Half-width of the ``level`` t-interval of the mean of ``values`` along ``axis`` (nan for n < 2)."""
    from scipy.stats import t

    a = np.asarray(values, float)
    n = a.shape[axis] if a.ndim else 1
    if n < 2:
        out = np.full(np.delete(a.shape, axis) if a.ndim else (), math.nan)
        return float(out) if out.ndim == 0 else out
    half = t.ppf(0.5 + level / 2, n - 1) * a.std(axis=axis, ddof=1) / math.sqrt(n)
    return float(half) if np.ndim(half) == 0 else half


def mean_ci(values) -> tuple[float, float]:
    """``(mean, half-width of its 95% t-interval)`` of a 1-d sample."""
    a = np.asarray(values, float).ravel()
    return float(a.mean()), float(t_halfwidth(a))


def welch(a, b, level: float = 0.95) -> tuple[float, float, float]:
    """``(mean(a) - mean(b), lo, hi)``: the difference of two means and its Welch t-interval.

    A side with one value (a rule's single mean) adds no variance of its own; both single: the
    point difference, lo = hi.
    """
    from scipy.stats import t

    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    va = a.var(ddof=1) / len(a) if len(a) > 1 else 0.0
    vb = b.var(ddof=1) / len(b) if len(b) > 1 else 0.0
    diff, se = float(a.mean() - b.mean()), math.sqrt(va + vb)
    if se == 0:
        return diff, diff, diff
    df = (va + vb) ** 2 / ((va**2 / (len(a) - 1) if len(a) > 1 else 0.0) + (vb**2 / (len(b) - 1) if len(b) > 1 else 0.0))
    h = float(t.ppf(0.5 + level / 2, df)) * se
    return diff, diff - h, diff + h


def kendall_tau(a, b) -> float:
    """Kendall's tau (tau-b) between two rankings' scores (nan for fewer than two items)."""
    from scipy.stats import kendalltau

    return float(kendalltau(a, b).statistic) if len(a) > 1 else math.nan


__all__ = ["t_halfwidth", "mean_ci", "welch", "kendall_tau"]
