"""The project's interval formulas against scipy's own."""

import numpy as np
import pytest
from scipy import stats as sps

from cdec_sumo.stats import mean_ci, welch


def test_mean_ci_is_scipys_t_interval():
    x = np.random.default_rng(0).normal(3.0, 2.0, 7)
    m, h = mean_ci(x)
    lo, hi = sps.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=sps.sem(x))
    assert m == pytest.approx(x.mean()) and (m - h, m + h) == pytest.approx((lo, hi))


def test_welch_is_scipys_unequal_variance_interval():
    rng = np.random.default_rng(1)
    a, b = rng.normal(1.0, 1.0, 5), rng.normal(0.0, 3.0, 4)
    d, lo, hi = welch(a, b)
    ci = sps.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert d == pytest.approx(a.mean() - b.mean()) and (lo, hi) == pytest.approx((ci.low, ci.high))


def test_welch_against_a_single_value_uses_the_other_sides_spread():
    a = np.array([1.0, 2.0, 3.0])
    d, lo, hi = welch(a, [0.5])
    m, h = mean_ci(a)
    assert d == pytest.approx(m - 0.5) and (lo, hi) == pytest.approx((d - h, d + h))
    assert welch([2.0], [1.0]) == (1.0, 1.0, 1.0)
