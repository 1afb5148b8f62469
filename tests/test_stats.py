import numpy as np
import pytest

from offshift import stats


def test_iqm_is_mean_of_middle_half():
    x = np.arange(8.0)  # middle half: 2, 3, 4, 5
    assert stats.iqm(x) == pytest.approx(3.5)
    x = np.array([0.0, 0.0, 10.0, 10.0, 10.0, 10.0, 1000.0, -1000.0])
    assert stats.iqm(x) == pytest.approx(7.5)  # sorted middle half: 0, 10, 10, 10


def test_bootstrap_of_constant_collapses():
    point, lo, hi = stats.stratified_bootstrap([np.full(5, 3.0), np.full(3, 3.0)], stats.STATISTICS["iqm"])
    assert point == lo == hi == 3.0


def test_bootstrap_mean_interval_matches_normal_theory():
    # For n large the percentile interval of the mean approaches mean +- 1.96 s/sqrt(n).
    rng = np.random.default_rng(1)
    x = rng.normal(10.0, 2.0, size=400)
    point, lo, hi = stats.stratified_bootstrap([x], stats.STATISTICS["mean"], reps=4000, seed=3)
    half = 1.96 * x.std() / np.sqrt(len(x))
    assert point == pytest.approx(x.mean())
    assert lo == pytest.approx(x.mean() - half, abs=0.03)
    assert hi == pytest.approx(x.mean() + half, abs=0.03)


def test_bootstrap_is_stratified():
    # Two strata far apart: each replicate keeps 2 runs from each, so the pooled mean can
    # never leave [mean of lows + mean of highs] bounds that an unstratified resample would.
    low, high = np.array([0.0, 1.0]), np.array([100.0, 101.0])
    _, lo, hi = stats.stratified_bootstrap([low, high], stats.STATISTICS["mean"], reps=2000)
    assert lo >= 50.0 - 1e-9 and hi <= 51.0 + 1e-9


def test_bootstrap_is_seeded():
    x = np.random.default_rng(0).normal(size=7)
    a = stats.stratified_bootstrap([x], stats.STATISTICS["iqm"], seed=5)
    b = stats.stratified_bootstrap([x], stats.STATISTICS["iqm"], seed=5)
    assert a == b


def test_probability_of_improvement_closed_form():
    assert stats.probability_of_improvement([2, 3], [0, 1]) == 1.0
    assert stats.probability_of_improvement([0, 1], [2, 3]) == 0.0
    assert stats.probability_of_improvement([1, 1], [1, 1]) == 0.5
    # 1 > 0 (1), 1 = 1 (0.5), 2 > 0, 2 > 1 -> (1 + 0.5 + 1 + 1) / 4
    assert stats.probability_of_improvement([1, 2], [0, 1]) == pytest.approx(3.5 / 4)


def test_probability_of_improvement_ci_brackets_point():
    rng = np.random.default_rng(2)
    x, y = rng.normal(1.0, 1.0, 10), rng.normal(0.0, 1.0, 10)
    point, lo, hi = stats.probability_of_improvement_ci([x], [y], reps=500)
    assert lo <= point <= hi
    assert 0.5 < point <= 1.0
