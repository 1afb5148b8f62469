import itertools
import math

import numpy as np
import pytest

from offshift import stats


def test_iqm_is_mean_of_middle_half():
    x = np.arange(8.0)  # middle half: 2, 3, 4, 5
    assert stats.iqm(x) == pytest.approx(3.5)
    x = np.array([0.0, 0.0, 10.0, 10.0, 10.0, 10.0, 1000.0, -1000.0])
    assert stats.iqm(x) == pytest.approx(7.5)  # sorted middle half: 0, 10, 10, 10
    # n = 3 trims nothing: the "IQM" is the mean (why cells show IQM only from n = 4)
    assert stats.iqm(np.array([0.0, 1.0, 100.0])) == pytest.approx(101 / 3)


def test_t_interval_closed_form():
    m, lo, hi = stats.t_interval(np.array([1.0, 2.0, 3.0]))
    half = 4.302652729911275 * 1.0 / math.sqrt(3)  # t_{2, 0.975} * s / sqrt(n), s = 1
    assert (m, lo, hi) == pytest.approx((2.0, 2.0 - half, 2.0 + half))
    assert stats.t_interval(np.array([5.0, 5.0])) == (5.0, 5.0, 5.0)
    m, lo, hi = stats.t_interval(np.array([4.0]))
    assert m == 4.0 and math.isnan(lo) and math.isnan(hi)


def test_sign_flip_pvalue_equals_a_plain_enumeration():
    rng = np.random.default_rng(3)
    for n in (1, 3, 6, 9):
        d = rng.normal(size=n).round(1)  # rounded: ties between sign vectors occur
        obs = abs(d.sum())
        hits = sum(abs(sum(s * v for s, v in zip(signs, d))) >= obs - 1e-9
                   for signs in itertools.product((1, -1), repeat=n))
        assert stats.sign_flip_pvalue(d) == pytest.approx(hits / 2 ** n)


def test_sign_flip_pvalue_extremes():
    assert stats.sign_flip_pvalue(np.full(5, 2.0)) == pytest.approx(2 / 32)  # the smallest at n = 5
    assert stats.min_attainable_p(5) == pytest.approx(0.0625) and stats.min_attainable_p(10) == pytest.approx(2 / 1024)
    assert stats.sign_flip_pvalue(np.zeros(6)) == 1.0  # no difference at all
    # 8 of 9 pairwise wins is not evidence; nor is the sign of one big difference
    assert stats.sign_flip_pvalue(np.array([5.0, 0.1, -0.2])) > 0.5
    # the Monte Carlo branch (n > 16) agrees with the exact value where that is known
    assert stats.sign_flip_pvalue(np.full(20, 1.0)) == pytest.approx(1 / (1 + stats.MC_FLIPS), abs=1e-4)
    d = np.random.default_rng(0).normal(size=20)
    assert stats.sign_flip_pvalue(d) == stats.sign_flip_pvalue(d)  # seeded


def test_holm_closed_form():
    adj = stats.holm([0.01, 0.04, 0.03, 0.5])
    # sorted 0.01, 0.03, 0.04, 0.5 -> 0.04, 0.09, 0.09 (monotone), 0.5
    assert adj == pytest.approx([0.04, 0.09, 0.09, 0.5])
    assert stats.holm([0.6, 0.6]) == pytest.approx([1.0, 1.0])
    two = stats.holm(np.array([[0.01, 0.04, 0.03, 0.5], [0.5, 0.5, 0.5, 0.001]]))
    assert two[0] == pytest.approx(adj) and two[1] == pytest.approx([1.0, 1.0, 1.0, 0.004])


def test_paired_uses_the_pairs():
    x = np.array([10.0, 20.0, 30.0, 40.0, 50.0])
    y = x - 1.0  # every pair differs by exactly +1: the paired effect is sharp
    p = stats.paired(x, y)
    assert p.n == 5 and p.diff == pytest.approx((1.0, 1.0, 1.0)) and p.p == pytest.approx(2 / 32)


def test_bootstrap_of_constant_collapses():
    point, lo, hi = stats.stratified_bootstrap([np.full(5, 3.0), np.full(3, 3.0)], stats.agg_iqm)
    assert point == lo == hi == 3.0


def test_bootstrap_mean_interval_matches_normal_theory():
    # For n large the percentile interval of the mean approaches mean +- 1.96 s/sqrt(n).
    rng = np.random.default_rng(1)
    x = rng.normal(10.0, 2.0, size=400)
    point, lo, hi = stats.stratified_bootstrap([x], stats.agg_mean, reps=4000, seed=3)
    half = 1.96 * x.std() / np.sqrt(len(x))
    assert point == pytest.approx(x.mean())
    assert lo == pytest.approx(x.mean() - half, abs=0.03)
    assert hi == pytest.approx(x.mean() + half, abs=0.03)


def test_bootstrap_is_stratified():
    # Two strata far apart: each replicate keeps 2 runs from each, so the mean of task means
    # stays within [50, 51]; an unstratified resample would leave it.
    low, high = np.array([0.0, 1.0]), np.array([100.0, 101.0])
    _, lo, hi = stats.stratified_bootstrap([low, high], stats.agg_mean, reps=2000)
    assert lo >= 50.0 - 1e-9 and hi <= 51.0 + 1e-9


def test_aggregates_with_unequal_runs_per_task():
    a, b = np.array([0.0, 10.0]), np.array([100.0, 100.0, 100.0, 40.0])
    assert stats.agg_mean([a[None], b[None]])[0] == pytest.approx((5.0 + 85.0) / 2)  # mean of task means
    assert stats.agg_iqm([a[None], b[None]])[0] == pytest.approx(stats.iqm(np.r_[a, b]))  # pooled
    assert stats.optimality_gap(50.0)([a[None], b[None]])[0] == pytest.approx(50 - (5.0 + 47.5) / 2)


def test_bootstrap_is_seeded():
    x = np.random.default_rng(0).normal(size=7)
    a = stats.stratified_bootstrap([x], stats.agg_iqm, seed=5)
    b = stats.stratified_bootstrap([x], stats.agg_iqm, seed=5)
    assert a == b


def test_performance_profile_closed_form():
    prof, lo, hi = stats.performance_profile([np.array([0.0, 1.0, 2.0, 3.0]), np.array([5.0, 5.0])],
                                             np.array([-1.0, 0.5, 4.0, 6.0]), reps=200)
    assert prof == pytest.approx([1.0, (0.75 + 1) / 2, (0 + 1) / 2, 0.0])
    assert np.all(lo <= prof + 1e-12) and np.all(prof <= hi + 1e-12)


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


def test_pairs_needed_for_a_holm_verdict():
    assert stats.pairs_needed(1) == 6  # 2/64 <= 0.05 < 2/32
    assert stats.pairs_needed(12) == 9 and stats.pairs_needed(80) == 12
    for m in (1, 8, 80):
        n = stats.pairs_needed(m)
        assert stats.min_attainable_p(n) <= stats.ALPHA / m < stats.min_attainable_p(n - 1)
