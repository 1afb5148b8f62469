"""offshift.stats against rliable itself (a test-only dependency) on the same score matrices."""

from __future__ import annotations

import numpy as np
import pytest

rliable_metrics = pytest.importorskip("rliable.metrics")
rliable_library = pytest.importorskip("rliable.library")

from offshift import stats  # noqa: E402

RUNS, TASKS = 5, 4


def _matrices():
    rng = np.random.default_rng(11)
    # [runs, tasks], on a normalized-score scale, with ties and a ceiling
    x = np.clip(rng.normal([20, 50, 80, 95], 15, size=(RUNS, TASKS)), 0, 100).round(1)
    y = np.clip(rng.normal([25, 40, 60, 95], 15, size=(RUNS, TASKS)), 0, 100).round(1)
    x[:, 3] = 100.0
    return x, y


def _strata(m):
    return [m[:, t] for t in range(m.shape[1])]


def test_point_estimates_equal_rliable():
    x, y = _matrices()
    s = _strata(x)
    assert stats.agg_iqm([v[None] for v in s])[0] == pytest.approx(rliable_metrics.aggregate_iqm(x), abs=1e-12)
    assert stats.agg_mean([v[None] for v in s])[0] == pytest.approx(rliable_metrics.aggregate_mean(x), abs=1e-12)
    assert stats.agg_median([v[None] for v in s])[0] == pytest.approx(rliable_metrics.aggregate_median(x), abs=1e-12)
    gap = stats.optimality_gap(100.0)([v[None] for v in s])[0]
    assert gap == pytest.approx(rliable_metrics.aggregate_optimality_gap(x, gamma=100.0), abs=1e-12)
    poi = np.mean([stats.probability_of_improvement(a, b) for a, b in zip(_strata(x), _strata(y))])
    assert poi == pytest.approx(rliable_metrics.probability_of_improvement(x, y), abs=1e-12)
    print(f"IQM {rliable_metrics.aggregate_iqm(x):.4f}, mean {rliable_metrics.aggregate_mean(x):.4f}, "
          f"gap {gap:.4f}, P(X>Y) {poi:.4f}: offshift == rliable")


def test_interval_estimates_agree_with_rliable():
    """Different random streams, same estimator: bounds agree to Monte Carlo precision."""
    x, _ = _matrices()
    reps = 10_000
    np.random.seed(0)  # rliable draws from numpy's global stream; only this test touches it
    funcs = {"iqm": rliable_metrics.aggregate_iqm, "mean": rliable_metrics.aggregate_mean,
             "gap": lambda m: rliable_metrics.aggregate_optimality_gap(m, gamma=100.0)}
    points, cis = rliable_library.get_interval_estimates(
        {"x": x}, lambda m: np.array([f(m) for f in funcs.values()]), reps=reps)
    ours = {"iqm": stats.agg_iqm, "mean": stats.agg_mean, "gap": stats.optimality_gap(100.0)}
    for i, (name, fn) in enumerate(ours.items()):
        point, lo, hi = stats.stratified_bootstrap(_strata(x), fn, reps=reps, seed=1)
        assert point == pytest.approx(points["x"][i], abs=1e-9), name
        width = cis["x"][1, i] - cis["x"][0, i]
        print(f"{name}: offshift [{lo:.3f}, {hi:.3f}], rliable [{cis['x'][0, i]:.3f}, {cis['x'][1, i]:.3f}]")
        assert lo == pytest.approx(cis["x"][0, i], abs=0.05 * width), name
        assert hi == pytest.approx(cis["x"][1, i], abs=0.05 * width), name


def test_probability_of_improvement_interval_agrees_with_rliable():
    x, y = _matrices()
    np.random.seed(1)
    points, cis = rliable_library.get_interval_estimates(
        {"x,y": (x, y)}, lambda a, b: rliable_metrics.probability_of_improvement(a, b), reps=1000)
    point, lo, hi = stats.probability_of_improvement_ci(_strata(x), _strata(y), reps=4000, seed=2)
    assert point == pytest.approx(float(points["x,y"]), abs=1e-12)
    ci = np.ravel(cis["x,y"])
    print(f"P(X>Y): offshift {point:.4f} [{lo:.3f}, {hi:.3f}], rliable [{ci[0]:.3f}, {ci[1]:.3f}]")
    assert lo == pytest.approx(ci[0], abs=0.05) and hi == pytest.approx(ci[1], abs=0.05)


def test_performance_profile_equals_rliable():
    x, _ = _matrices()
    taus = np.linspace(0, 100, 21)
    np.random.seed(2)
    profiles, cis = rliable_library.create_performance_profile({"x": x}, taus, reps=5000)
    prof, lo, hi = stats.performance_profile(_strata(x), taus, reps=5000, seed=3)
    assert prof == pytest.approx(profiles["x"], abs=1e-12)
    assert lo == pytest.approx(cis["x"][0], abs=0.06) and hi == pytest.approx(cis["x"][1], abs=0.06)
