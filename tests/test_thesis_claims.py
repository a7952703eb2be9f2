"""The thesis table's decisions (benchmarks/thesis_table.py): a claim holds only when the
interval of its difference is above zero, fails when below, and is "not shown" across it;
episodes are paired across policies (common random numbers) and training seeds compared by
Welch. Checked on cells written here with known values, not on a training run."""

import json
import sys

import numpy as np
import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import thesis_table as T  # noqa: E402


def _write(cells, mv, w, policy, seed, objective):
    tag = "-" if policy in T.FIXED else "best"
    cell = T.Cell(T.TEST, mv, w, policy, seed, tag)
    (cells / f"{cell.key}.json").write_text(json.dumps({"objective": list(map(float, objective)),
                                                         "profit": list(map(float, objective)),
                                                         "served_rate": [0.5] * len(objective),
                                                         "qos_shortfall": [0.0] * len(objective)}))


def test_paired_episodes_decide_what_unpaired_noise_would_hide(tmp_path):
    """Two rules on the same demand draws: a steady +1 per episode under episode noise of +-50
    holds by the paired interval; the same gap on unrelated noise is not shown."""
    rng = np.random.default_rng(0)
    base = 1000 + rng.normal(0, 50, 48)
    _write(tmp_path, 1, 0, "stay", 0, base)
    _write(tmp_path, 1, 0, "greedy", 0, base + 1 + rng.normal(0, 0.1, 48))
    _write(tmp_path, 1, 0, "plus-one", 0, 1001 + rng.normal(0, 50, 48))
    R = T.Results(tmp_path, 3)
    d, lo, hi = R.diff((1, 0, "greedy"), (1, 0, "stay"))
    assert T.verdict(lo, hi) == "HOLDS" and d == pytest.approx(1, abs=0.1)
    _, lo, hi = R.diff((1, 0, "plus-one"), (1, 0, "stay"))
    assert T.verdict(lo, hi) == "not shown"
    _, lo, hi = R.diff((1, 0, "stay"), (1, 0, "greedy"))
    assert T.verdict(lo, hi) == "does not hold"


def test_learner_seeds_against_a_rule_and_against_each_other(tmp_path):
    """Three training seeds against a rule: per seed, on the rule's episodes (OAA ran 16 of
    the 48); two learners: Welch over their seeds, so seed spread widens the interval."""
    rng = np.random.default_rng(1)
    ep = rng.normal(0, 30, 48)
    _write(tmp_path, 1, 0, "oaa", 0, 2000 + ep[:16])
    for s, level in enumerate((1800, 1810, 1790)):
        _write(tmp_path, 1, 0, "mcac", s, level + ep)
    for s, level in enumerate((1700, 1900, 1500)):
        _write(tmp_path, 1, 0, "ccac", s, level + ep)
    R = T.Results(tmp_path, 3)
    d, lo, hi = R.diff((1, 0, "mcac"), (1, 0, "oaa"), 0.85)  # 1800 - 0.85 x 2000 = +100
    assert d == pytest.approx(100, abs=20) and T.verdict(lo, hi) == "HOLDS"
    _, lo, hi = R.diff((1, 0, "mcac"), (1, 0, "oaa"), 0.95)  # 1800 - 1900 = -100
    assert T.verdict(lo, hi) == "does not hold"
    d, lo, hi = R.diff((1, 0, "mcac"), (1, 0, "ccac"))  # +100 on average, but CCAC's seeds spread by 200
    assert d == pytest.approx(100, abs=1) and T.verdict(lo, hi) == "not shown"


def test_missing_cells_are_not_run_never_held(tmp_path):
    R = T.Results(tmp_path, 3)
    _, lo, hi = R.diff((1, 0, "mcac"), (1, 0, "oaa"))
    assert T.verdict(lo, hi) == "not run"
    rows, sanity = T.claims(R)
    assert len(rows) >= 16 and all(v == "not run" for _, v, _ in rows + sanity)
