"""Aggregate statistics for few-seed RL results (Agarwal et al., 2021, "Deep RL at the Edge
of the Statistical Precipice"), implemented with numpy/scipy.

The estimators follow rliable's definitions:

* IQM -- the 25%-trimmed mean of all runs pooled (``scipy.stats.trim_mean(x, 0.25)``).
* Stratified bootstrap -- resample runs with replacement *within* each task (stratum),
  recompute the statistic on the pooled resample; 95% percentile interval.
* Probability of improvement ``P(X > Y)`` -- the Mann-Whitney U statistic divided by
  ``n*m`` (ties count one half), averaged over tasks.

rliable itself is not a dependency: its 1.2.0 release needs ``arch < 8``, which fails to
import beside pandas 3 (``deprecate_kwarg`` signature change), so it cannot be installed
next to a current scientific stack. The tests check these functions on inputs whose
answers are known in closed form.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from scipy import stats as sps

Statistic = Callable[[np.ndarray], np.ndarray]
"""Maps ``[reps, n]`` pooled samples to ``[reps]`` values (vectorized over resamples)."""


def iqm(x: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """Interquartile mean: the mean of the middle 50% of values."""
    return sps.trim_mean(np.asarray(x, dtype=np.float64), 0.25, axis=axis)


def _mean(samples: np.ndarray) -> np.ndarray:
    return samples.mean(axis=-1)


def _iqm(samples: np.ndarray) -> np.ndarray:
    return sps.trim_mean(samples, 0.25, axis=-1)


def _median(samples: np.ndarray) -> np.ndarray:
    return np.median(samples, axis=-1)


STATISTICS: dict[str, Statistic] = {"mean": _mean, "iqm": _iqm, "median": _median}


def stratified_bootstrap(
    strata: Sequence[np.ndarray],
    statistic: Statistic,
    *,
    reps: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Point estimate and percentile interval of ``statistic`` over pooled strata.

    ``strata`` holds one 1-D array of run scores per task. Each bootstrap replicate draws
    ``len(s)`` runs with replacement from every stratum ``s`` independently.
    """
    strata = [np.asarray(s, dtype=np.float64).ravel() for s in strata]
    if not strata or any(len(s) == 0 for s in strata):
        raise ValueError("every stratum needs at least one score")
    pooled = np.concatenate(strata)
    point = float(statistic(pooled[None, :])[0])
    rng = np.random.default_rng(seed)
    resampled = [s[rng.integers(0, len(s), size=(reps, len(s)))] for s in strata]  # each [reps, n_s]
    values = statistic(np.concatenate(resampled, axis=1))  # [reps]
    tail = (1.0 - confidence) / 2.0 * 100.0
    lo, hi = np.percentile(values, [tail, 100.0 - tail])
    return point, float(lo), float(hi)


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """``P(X > Y) + 0.5 P(X = Y)`` for independent draws from the two score samples."""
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
    """Average over tasks of ``P(X_task > Y_task)``, with a stratified-bootstrap interval."""
    if len(x_strata) != len(y_strata) or not x_strata:
        raise ValueError("x and y need the same, non-zero number of strata")
    xs = [np.asarray(s, dtype=np.float64).ravel() for s in x_strata]
    ys = [np.asarray(s, dtype=np.float64).ravel() for s in y_strata]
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
