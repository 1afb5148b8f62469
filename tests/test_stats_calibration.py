"""Calibration of the leaderboard's verdicts and intervals, by seeded simulation.

Each test prints the rate it measured (run with ``-s`` to see them; they are also in the
assertion messages). A planted bug that each one catches: dropping the Holm adjustment
(false-verdict rate ~44 % at 12 cells), a one-sided or unpaired test, a percentile
bootstrap instead of the t interval (coverage ~75 % at n = 3), a verdict below five pairs.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from offshift import stats

LEADERBOARDS = 2000  # simulated leaderboards per setting: a rate's s.e. is about 0.5 %


def _paired_scores(rng, cells, n, effect=0.0, noise="normal"):
    """Seed effect shared by both arms (the paired design) plus per-arm noise."""
    seed_effect = rng.normal(0.0, 3.0, size=(cells, n))  # large, and cancelled by pairing
    draw = (lambda: rng.normal(size=(cells, n))) if noise == "normal" else (lambda: rng.standard_t(3, size=(cells, n)))
    x = seed_effect + draw() + effect
    y = seed_effect + draw()
    return x, y


def _verdicts(x, y, leaderboards, cells, holm=True):
    p = stats.sign_flip_pvalues((x - y).reshape(leaderboards * cells, -1)).reshape(leaderboards, cells)
    adj = stats.holm(p) if holm else p
    return adj <= stats.ALPHA  # [leaderboards, cells]


@pytest.mark.parametrize("noise", ["normal", "t3"])
@pytest.mark.parametrize("n", [5, 10])
@pytest.mark.parametrize("cells", [1, 12, 64])
def test_false_verdict_rate_under_the_null(n, cells, noise):
    rng = np.random.default_rng(1000 * n + cells)
    x, y = _paired_scores(rng, LEADERBOARDS * cells, n, noise=noise)
    any_false = _verdicts(x, y, LEADERBOARDS, cells).any(axis=1).mean()
    uncorrected = _verdicts(x, y, LEADERBOARDS, cells, holm=False).any(axis=1).mean()
    msg = (f"n = {n} pairs, {cells} cells, {noise} noise: P(any false verdict in a leaderboard) = {any_false:.4f} "
           f"with Holm (level {stats.ALPHA}); {uncorrected:.4f} without the correction")
    print(msg)
    assert any_false <= stats.ALPHA + 0.01, msg  # 0.01 = two s.e. of the simulation
    if n == 10 and cells == 1:
        # the exact test uses its level: 50/1024 = 0.0488 for continuous scores
        assert any_false == pytest.approx(50 / 1024, abs=0.012), msg
    if n == 10 and cells == 12:
        assert uncorrected > 0.3, msg  # what the correction prevents


@pytest.mark.parametrize("noise", ["normal", "t3"])
@pytest.mark.parametrize("n", [3, 5, 10])
def test_t_interval_coverage(n, noise):
    """The 95 % interval of a cell's mean and of a paired effect (the same t interval)."""
    rng = np.random.default_rng(n)
    sims = 4000
    x = rng.normal(size=(sims, n)) if noise == "normal" else rng.standard_t(3, size=(sims, n))
    m = x.mean(axis=1)
    half = sps.t.ppf(0.975, n - 1) * x.std(axis=1, ddof=1) / np.sqrt(n)
    cover = float(np.mean((m - half <= 0) & (m + half >= 0)))
    # the old rule for contrast: the percentile bootstrap of the mean
    boot = np.array([stats.stratified_bootstrap([row], stats.agg_mean, reps=400, seed=i)[1:]
                     for i, row in enumerate(x[:400])])
    boot_cover = float(np.mean((boot[:, 0] <= 0) & (boot[:, 1] >= 0)))
    # one row checked against the function the leaderboard calls
    assert stats.t_interval(x[0]) == pytest.approx((m[0], m[0] - half[0], m[0] + half[0]))
    msg = (f"n = {n}, {noise} scores: t-interval coverage {cover:.4f} over {sims} samples "
           f"(percentile bootstrap: {boot_cover:.3f} over 400)")
    print(msg)
    assert 0.93 <= cover <= 0.97, msg


def test_t_interval_coverage_on_skewed_scores_is_reported():
    """Not asserted to 93-97 %: for strongly skewed scores (lognormal) no small-n interval is
    exact; the number is measured so the docs can state it."""
    rng = np.random.default_rng(7)
    out = []
    for n in (3, 5, 10):
        x = rng.lognormal(size=(4000, n))
        m, half = x.mean(axis=1), sps.t.ppf(0.975, n - 1) * x.std(axis=1, ddof=1) / np.sqrt(n)
        out.append(f"n = {n}: {np.mean((m - half <= np.exp(0.5)) & (np.exp(0.5) <= m + half)):.3f}")
    print("t-interval coverage, lognormal scores: " + ", ".join(out))
    assert float(out[0].split(": ")[1]) > 0.75


@pytest.mark.parametrize("n", [5, 10, 12])
def test_power_under_a_known_effect(n):
    """One real effect (1 s.d. of the paired differences) among 12 cells, the others null."""
    rng = np.random.default_rng(50 + n)
    cells = 12
    sd_diff = np.sqrt(2.0)  # the noise of x - y
    x, y = _paired_scores(rng, LEADERBOARDS * cells, n)
    x = x.reshape(LEADERBOARDS, cells, n)
    x[:, 0, :] += sd_diff  # cell 0 has the effect
    rejected = _verdicts(x.reshape(-1, n), y, LEADERBOARDS, cells)
    power = rejected[:, 0].mean()
    false = rejected[:, 1:].any(axis=1).mean()
    single = _verdicts(x[:, 0, :], y.reshape(LEADERBOARDS, cells, n)[:, 0, :], LEADERBOARDS, 1)[:, 0].mean()
    msg = (f"n = {n} pairs, effect = 1 s.d. of the differences: power {power:.3f} among {cells} cells "
           f"(Holm), {single:.3f} alone; false verdicts in the other 11 cells {false:.4f}")
    print(msg)
    assert false <= stats.ALPHA + 0.01, msg
    if n == 5:
        # 2/2^5 = 0.0625 > 0.05: five pairs can never reach a verdict with an exact test
        assert power == 0.0 and single == 0.0, msg
    else:
        assert power > 0.2 and single > 0.6, msg
