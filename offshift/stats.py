"""Statistics for few-seed RL results: paired verdicts with a stated error rate, intervals with
measured coverage, and rliable's aggregates across tasks (Agarwal et al., 2021, "Deep RL at
the Edge of the Statistical Precipice").

**Verdicts** (does shift b beat b = 0 in one cell?) use the paired design of the sweeps --
the shifts of one (task, algorithm, terminal mode, seed) share minibatches and
initialisation, and every arm of an online sweep shares its seed -- so a cell's evidence is
its per-seed differences ``d_i = x_i - y_i``:

* :func:`sign_flip_pvalue` -- the exact two-sided sign-flip (paired permutation) test of
  "the differences are symmetric about 0", statistic ``|mean(d)|``, over all ``2^n`` sign
  vectors (a seeded Monte Carlo sample beyond ``n = 16``). Its smallest attainable p is
  ``2 / 2^n``: 0.0625 at n = 5, so five seeds cannot make a 5 % verdict on their own.
* :func:`holm` -- Holm's step-down adjustment over every cell a leaderboard tests, which
  keeps the chance of *any* false verdict in the leaderboard at or below alpha whatever the
  true effects are (family-wise error rate; Benjamini-Hochberg would control the false
  discovery proportion instead).
* :func:`t_interval` -- the Student-t interval ``mean ± t_{n-1} s / sqrt(n)``, used for the
  paired effect and for each cell's mean. The percentile bootstrap covered 74 % at n = 3;
  the t interval is exact for normal scores and its coverage is measured in the tests.

**Aggregates** follow rliable's estimators on per-task score arrays (one stratum per task,
runs may differ in number between tasks): IQM of all runs pooled, mean of the task means,
optimality gap ``gamma - mean(min(x, gamma))``, probability of improvement averaged over
tasks, and performance profiles (fraction of runs above tau, averaged over tasks), each
with a stratified percentile bootstrap over runs within tasks. With the same number of runs
on every task these are rliable's numbers (``metrics.aggregate_*``,
``library.create_performance_profile``); the tests check that against rliable itself.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

Statistic = Callable[[Sequence[np.ndarray]], np.ndarray]
"""Maps per-task resamples ``[reps, n_t]`` (one per task) to ``[reps]`` values."""

ALPHA = 0.05
"""Family-wise error rate of a leaderboard's verdicts."""
MIN_PAIRS = 5
"""A cell is judged only with at least this many seeds paired with its baseline."""
MAX_EXACT_FLIPS = 16
"""Enumerate all 2^n sign vectors up to this n; beyond it, a seeded Monte Carlo sample."""
MC_FLIPS = 50_000


# -- per-cell estimators ----------------------------------------------------------------
def iqm(x: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """Interquartile mean: the 25 %-trimmed mean (``scipy.stats.trim_mean(x, 0.25)``).

    Note that it trims ``floor(0.25 n)`` values from each end: nothing for n < 4, where it is
    the plain mean -- the leaderboard shows a cell's IQM only from n = 4.
    """
    return sps.trim_mean(np.asarray(x, dtype=np.float64), 0.25, axis=axis)


def t_interval(x: np.ndarray, confidence: float = 0.95) -> tuple[float, float, float]:
    """``(mean, lo, hi)``: Student-t interval ``mean ± t_{n-1, (1+c)/2} · s / sqrt(n)``.

    n = 1 has no interval (``nan`` bounds); constant values give a zero-width one.
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    if x.size == 0:
        raise ValueError("t_interval needs at least one value")
    m = float(x.mean())
    if x.size == 1:
        return m, math.nan, math.nan
    half = float(sps.t.ppf(0.5 + confidence / 2.0, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return m, m - half, m + half


def _sign_matrix(n: int) -> np.ndarray:
    """All 2^n sign vectors ``[2^n, n]`` (first row all +1: the observed assignment)."""
    return np.array(list(itertools.product((1.0, -1.0), repeat=n)))


def sign_flip_pvalues(d: np.ndarray, *, seed: int = 0) -> np.ndarray:
    """Two-sided sign-flip p-values of ``mean(d) = 0`` for many cells at once: ``d [cells, n]``.

    Under the null each difference is as likely to be ``+d_i`` as ``-d_i`` (the two arms of a
    pair are exchangeable). ``p = #{s : |sum(s·d)| >= |sum(d)|} / 2^n``, exact (the observed
    assignment counts), so ``P(p <= alpha) <= alpha``. For n > 16, ``(1 + #hits) / (1 + B)``
    over B = 50,000 seeded random sign vectors, which is also valid.
    """
    d = np.atleast_2d(np.asarray(d, dtype=np.float64))  # [cells, n]
    if not np.isfinite(d).all():  # a NaN would compare false everywhere and give p = 0
        raise ValueError("sign_flip_pvalues: the differences must be finite")
    cells, n = d.shape
    if n == 0:
        return np.ones(cells)
    obs = np.abs(d.sum(axis=1))  # [cells]
    # A relative tolerance so that float round-off never hides a tie with the observed sum.
    tol = 1e-9 * np.maximum(np.abs(d).sum(axis=1), 1e-300)
    if n <= MAX_EXACT_FLIPS:
        signs = _sign_matrix(n)  # [F, n]
        hits = np.zeros(cells)
        step = max(1, 4_000_000 // signs.shape[0])
        for i in range(0, cells, step):
            sums = np.abs(d[i:i + step] @ signs.T)  # [chunk, F]
            hits[i:i + step] = (sums >= obs[i:i + step, None] - tol[i:i + step, None]).sum(axis=1)
        return hits / signs.shape[0]
    rng = np.random.default_rng(seed)
    signs = rng.choice((-1.0, 1.0), size=(MC_FLIPS, n))
    sums = np.abs(d @ signs.T)  # [cells, B]
    hits = (sums >= obs[:, None] - tol[:, None]).sum(axis=1)
    return (1.0 + hits) / (1.0 + MC_FLIPS)


def sign_flip_pvalue(d: np.ndarray, *, seed: int = 0) -> float:
    """Two-sided exact sign-flip p-value of one cell's paired differences (see :func:`sign_flip_pvalues`)."""
    return float(sign_flip_pvalues(np.asarray(d, dtype=np.float64).ravel()[None, :], seed=seed)[0])


def stratified_paired(diffs: Sequence[np.ndarray], *, seed: int = 0) -> tuple[float, int, float]:
    """A paired test pooled over tasks: ``(delta, pairs, p)`` for per-task paired differences.

    ``delta`` is the mean over tasks of each task's mean paired difference (every task weighs
    the same, whatever its seeds), the difference of rliable's "mean of task means". ``p`` is the
    two-sided sign-flip test of ``delta = 0``: under the null each pair's two runs are
    exchangeable, so every difference flips sign independently; the statistic is the sum of
    ``d_ts / n_t``, hence exactly :func:`sign_flip_pvalues` on the weighted differences (exact
    up to 16 pairs, else 50,000 seeded draws). Valid whatever the tasks' scales and spreads.
    """
    parts = [np.asarray(d, dtype=np.float64).ravel() for d in diffs]
    parts = [d for d in parts if d.size]
    if not parts:
        return math.nan, 0, 1.0
    weighted = np.concatenate([d / d.size for d in parts])
    delta = float(weighted.sum() / len(parts))
    return delta, int(weighted.size), float(sign_flip_pvalues(weighted[None, :], seed=seed)[0])


def min_attainable_p(n: int) -> float:
    """The smallest two-sided sign-flip p with n pairs: ``2 / 2^n`` (1 for n = 0)."""
    return min(1.0, 2.0 / 2.0 ** n)


def pairs_needed(cells: int, alpha: float = ALPHA) -> int:
    """The fewest pairs with which one of ``cells`` Holm-adjusted sign-flip tests can reject:
    the smallest n with ``2 / 2^n <= alpha / cells`` (and at least :data:`MIN_PAIRS`)."""
    return max(MIN_PAIRS, math.ceil(math.log2(2.0 * max(1, cells) / alpha)))


def holm(pvalues: Sequence[float] | np.ndarray) -> np.ndarray:
    """Holm's step-down adjusted p-values: ``p_(i)·(m - i + 1)``, made monotone, capped at 1.

    Rejecting where the adjusted p is <= alpha keeps the family-wise error rate <= alpha.
    A 2-D array is one family per row (``[families, m]``).
    """
    p = np.asarray(pvalues, dtype=np.float64)
    flat = p.ndim == 1
    p2 = np.atleast_2d(p)  # [families, m]
    m = p2.shape[-1]
    if m == 0:
        return p.copy()
    order = np.argsort(p2, axis=-1, kind="stable")
    ranked = np.take_along_axis(p2, order, axis=-1) * (m - np.arange(m))
    adj_sorted = np.minimum(1.0, np.maximum.accumulate(ranked, axis=-1))
    adj = np.empty_like(p2)
    np.put_along_axis(adj, order, adj_sorted, axis=-1)
    return adj[0] if flat else adj


@dataclass(frozen=True)
class Paired:
    """A paired comparison of one cell with its baseline over the seeds both have."""

    n: int
    """Number of seed pairs."""
    diff: tuple[float, float, float]
    """Mean paired difference and its 95 % Student-t interval (nan bounds for n < 2)."""
    p: float
    """Two-sided exact sign-flip p-value (before the multiplicity adjustment)."""


def paired(x: np.ndarray, y: np.ndarray) -> Paired:
    """Differences ``x_i - y_i`` of aligned seed pairs: effect interval and sign-flip p."""
    d = np.asarray(x, dtype=np.float64) - np.asarray(y, dtype=np.float64)
    if d.size == 0:
        return Paired(0, (math.nan, math.nan, math.nan), 1.0)
    return Paired(int(d.size), t_interval(d), sign_flip_pvalue(d))


# -- aggregates across tasks (rliable's estimators) ----------------------------------------
def _strata(strata: Sequence[np.ndarray]) -> list[np.ndarray]:
    out = [np.asarray(s, dtype=np.float64).ravel() for s in strata]
    if not out or any(len(s) == 0 for s in out):
        raise ValueError("every stratum (task) needs at least one score")
    return out


def agg_iqm(samples: Sequence[np.ndarray]) -> np.ndarray:
    """IQM of every run of every task pooled (rliable ``aggregate_iqm``)."""
    return sps.trim_mean(np.concatenate(samples, axis=-1), 0.25, axis=-1)


def agg_mean(samples: Sequence[np.ndarray]) -> np.ndarray:
    """Mean over tasks of the task means (rliable ``aggregate_mean``)."""
    return np.mean([s.mean(axis=-1) for s in samples], axis=0)


def agg_median(samples: Sequence[np.ndarray]) -> np.ndarray:
    """Median over tasks of the task means (rliable ``aggregate_median``)."""
    return np.median([s.mean(axis=-1) for s in samples], axis=0)


def optimality_gap(gamma: float) -> Statistic:
    """``gamma - mean(min(x, gamma))``, the mean taken per task then over tasks (rliable
    ``aggregate_optimality_gap``; equal to its pooled mean when every task has the same runs)."""

    def gap(samples: Sequence[np.ndarray]) -> np.ndarray:
        return gamma - np.mean([np.minimum(s, gamma).mean(axis=-1) for s in samples], axis=0)

    return gap


STATISTICS: dict[str, Statistic] = {"iqm": agg_iqm, "mean": agg_mean, "median": agg_median}


def stratified_bootstrap(
    strata: Sequence[np.ndarray],
    statistic: Statistic,
    *,
    reps: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Point estimate and percentile interval of ``statistic`` (rliable's default method).

    ``strata`` holds one 1-D array of run scores per task. Each bootstrap replicate draws
    ``len(s)`` runs with replacement from every stratum ``s`` independently.
    """
    strata = _strata(strata)
    point = float(statistic([s[None, :] for s in strata])[0])
    rng = np.random.default_rng(seed)
    resampled = [s[rng.integers(0, len(s), size=(reps, len(s)))] for s in strata]  # each [reps, n_s]
    values = statistic(resampled)  # [reps]
    tail = (1.0 - confidence) / 2.0 * 100.0
    lo, hi = np.percentile(values, [tail, 100.0 - tail])
    return point, float(lo), float(hi)


def performance_profile(
    strata: Sequence[np.ndarray],
    taus: np.ndarray,
    *,
    reps: int = 2_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Score distribution ``P(score > tau)`` -- per task, averaged over tasks -- at each tau,
    with a stratified percentile-bootstrap band: ``(profile, lo, hi)``, each ``[len(taus)]``."""
    strata = _strata(strata)
    taus = np.asarray(taus, dtype=np.float64)

    def frac(samples: Sequence[np.ndarray]) -> np.ndarray:  # -> [reps, T]
        return np.mean([(s[..., None] > taus).mean(axis=-2) for s in samples], axis=0)

    point = frac([s[None, :] for s in strata])[0]
    rng = np.random.default_rng(seed)
    values = frac([s[rng.integers(0, len(s), size=(reps, len(s)))] for s in strata])  # [reps, T]
    tail = (1.0 - confidence) / 2.0 * 100.0
    lo, hi = np.percentile(values, [tail, 100.0 - tail], axis=0)
    return point, lo, hi


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """``P(X > Y) + 0.5 P(X = Y)`` for independent draws from the two score samples
    (the Mann-Whitney U statistic over ``n·m``). Descriptive: it decides no verdict."""
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    diff = x[:, None] - y[None, :]
    return float(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)


def _poi_batched(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Vectorized over resamples: ``x [reps, n]``, ``y [reps, m]`` -> ``[reps]``."""
    diff = x[:, :, None] - y[:, None, :]
    return ((diff > 0).sum(axis=(1, 2)) + 0.5 * (diff == 0).sum(axis=(1, 2))) / (x.shape[1] * y.shape[1])


def probability_of_improvement_ci(
    x_strata: Sequence[np.ndarray],
    y_strata: Sequence[np.ndarray],
    *,
    reps: int = 2_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Average over tasks of ``P(X_task > Y_task)``, with a stratified-bootstrap interval that
    resamples X and Y independently within each task (rliable's ``StratifiedIndependentBootstrap``)."""
    if len(x_strata) != len(y_strata) or not x_strata:
        raise ValueError("x and y need the same, non-zero number of strata")
    xs, ys = _strata(x_strata), _strata(y_strata)
    point = float(np.mean([probability_of_improvement(a, b) for a, b in zip(xs, ys)]))
    rng = np.random.default_rng(seed)
    per_task = []
    for a, b in zip(xs, ys):
        ra = a[rng.integers(0, len(a), size=(reps, len(a)))]
        rb = b[rng.integers(0, len(b), size=(reps, len(b)))]
        per_task.append(_poi_batched(ra, rb))
    values = np.mean(per_task, axis=0)
    tail = (1.0 - confidence) / 2.0 * 100.0
    lo, hi = np.percentile(values, [tail, 100.0 - tail])
    return point, float(lo), float(hi)
