"""The one interval formula of the project: a mean and the half-width of its 95% t-interval.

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


__all__ = ["t_halfwidth", "mean_ci"]
