"""Leaderboards from run records only: tables whose verdicts have a stated error rate,
aggregates across tasks, figures, and the regression check.

A **cell** (row) is one (task, algorithm, preset, terminal mode, shift); its runs are the
seeds. A run's **score** is recomputed from its raw returns -- never read from a stored
normalized score -- and depends on ``metric``:

* ``eval`` (default): the final greedy evaluation, ``R = mean(final.returns)``, normalized
  ``100·(R - ref_min)/(ref_max - ref_min)`` when the record has reference scores, else raw.
* ``train``: the mean raw return of the training episodes that *ended in the last 10 % of
  the run's environment steps* (``step > 0.9 · env_steps``) -- what the reward-shifting
  authors' discrete runs report. Online runs only; a run without such an episode is an error.

**Verdicts** (``offshift.stats``): every cell is paired seed by seed with its baseline --
b = 0 of the same (task, algorithm, preset, terminal mode), or with ``baseline=ALGO`` that
algorithm's b = 0 on the same task -- and tested with the exact two-sided sign-flip test of
the per-seed differences. Holm's adjustment runs over every judged cell of the leaderboard,
so the chance of any false "better"/"worse" in it is at most 5 %. A cell with fewer than 5
seed pairs is "not judged: n < 5". The effect is the mean paired difference with a 95 %
Student-t interval; each cell's mean has the same interval (coverage measured in
``tests/test_stats_calibration.py``). ``P(>0)`` (the Mann-Whitney probability that a run
beats a baseline run) is descriptive and decides nothing.

**Aggregates** (rliable's estimators) per (algorithm, preset, terminal mode, shift) across
the tasks of one score scale: IQM and mean with stratified-bootstrap intervals, optimality
gap, probability of improvement averaged over tasks, and performance profiles.

``check`` is the regression test: it refuses to pass on nothing (no records, all failed,
no row in common with the reference) and, with ``exact=True``, compares every seed's score
with the reference exactly.
"""

from __future__ import annotations

import csv
import dataclasses
import html
import io
import json
import math
import platform
import re
import shlex
import sys
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from offshift import stats
from offshift.atomic import atomic_path, check_writable, write_text_atomic
from offshift.errors import OffshiftError
from offshift.records import EvalPoint, RunRecord, code_version, host_kind, load_records, now_iso, record_files

METRICS = ("eval", "train")
TRAIN_WINDOW = 0.10
"""``--metric train`` averages the training episodes that ended in this last fraction of env steps."""
METRIC_TEXT = {
    "eval": "eval -- the final greedy evaluation: mean raw return over the evaluation episodes at the last "
            "step, normalized `100*(R - ref_min)/(ref_max - ref_min)` where the run has reference scores",
    "train": "train -- the mean raw return of the training episodes that ended in the last 10% of the run's "
             "environment steps (step > 0.9 * env_steps), as the reward-shifting authors report discrete runs",
}
CSV_FIELDS = (
    "task", "algorithm", "preset", "terminal_mode", "shift", "metric", "score_from", "seeds", "seed_list",
    "scores", "mean", "mean_lo", "mean_hi", "iqm", "compared_with", "pairs", "diff", "diff_lo", "diff_hi",
    "p_value", "p_holm", "verdict", "p_improve", "raw_return_mean", "steps",
)
AGG_FIELDS = (
    "scale", "algorithm", "preset", "terminal_mode", "shift", "tasks", "runs", "iqm", "iqm_lo", "iqm_hi",
    "mean", "mean_lo", "mean_hi", "optimality_gap", "gap_lo", "gap_hi", "compared_with", "p_improve",
    "p_improve_lo", "p_improve_hi", "diff", "pairs", "p_value", "p_holm", "verdict",
)
MIN_AGG_TASKS = 2
"""An aggregate verdict pools at least two tasks (one task is its cell's verdict)."""
BOOTSTRAP_REPS = 10_000
MIN_SEEDS_IQM = 4
"""A cell's IQM is shown from 4 seeds (``trim_mean(x, 0.25)`` trims nothing below)."""
MAX_ABS_NORMALIZED = 1e4
"""A normalized score beyond ±10,000 (100x the expert's return) is taken as a broken record."""


class LeaderboardError(OffshiftError):
    """Run records or a reference leaderboard cannot be used as asked."""


@dataclass(frozen=True)
class RowKey:
    task: str
    algorithm: str
    preset: str
    terminal_mode: str
    shift: str

    @property
    def group(self) -> tuple[str, str, str, str]:
        return (self.task, self.algorithm, self.preset, self.terminal_mode)


def shift_label(rec: RunRecord) -> str:
    """``+8``, ``-0.5``, ``k2,+8``, ``+8 (init)``; RRS-style records: ``{-0.5,0,+0.5}``."""
    if rec.shift is None:
        label = "{" + ",".join(f"{b:+g}" if b else "0" for b in rec.shifts) + "}"
    else:
        label = f"{rec.shift:+g}" if rec.shift else "0"
    if rec.scale != 1.0:
        label = f"k{rec.scale:g},{label}"
    if rec.shift_via == "init":
        label += " (init)"
    return label


def shift_value(label: str) -> float | None:
    """The number b of a shift label (``k2,+8`` -> 8, ``+8 (init)`` -> 8, ``{0,0,0}`` -> 0); None
    for a set of different shifts (RRS's ``{-0.5,0,+0.5}``)."""
    core = label.split(" (")[0].split(",", 1)[-1] if label.startswith("k") else label.split(" (")[0]
    if core.startswith("{"):
        vals = {v.strip() for v in core.strip("{}").split(",")}
        core = vals.pop() if len(vals) == 1 else ""
    try:
        return float(core)
    except ValueError:
        return None


def task_name(rec: RunRecord) -> str:
    if rec.dataset is not None and rec.dataset.dataset_id:
        return rec.dataset.dataset_id
    return rec.env_id


SHIFT_FIELDS = frozenset({"shift", "shifts", "reward_shift"})
"""Config fields that hold the shift: a row's shift column, never a variant of its algorithm."""

Variants = Mapping[str, tuple[str, ...]]


def variant_fields(records: Sequence[RunRecord]) -> dict[str, tuple[str, ...]]:
    """Per algorithm, the ``algo_config`` fields whose values differ between its records.

    Records of one algorithm made with different settings (an arm with
    ``rnd_optimizer = "corrected"`` beside the release's RND) must never pool into one row:
    :func:`row_key` names such a row's algorithm with those fields, e.g.
    ``rnd[rnd_optimizer=corrected]``. Shift fields are the shift column and do not count.
    """
    names: dict[str, set[str]] = {}
    for rec in records:
        names.setdefault(rec.algorithm, set()).update(k for k in (rec.algo_config or {}) if k not in SHIFT_FIELDS)
    values: dict[str, dict[str, set[str]]] = {a: {n: set() for n in ns} for a, ns in names.items()}
    for rec in records:
        cfg = rec.algo_config or {}
        for n, seen in values[rec.algorithm].items():
            seen.add(_variant_value(cfg.get(n)))
    return {a: tuple(sorted(n for n, seen in vs.items() if len(seen) > 1)) for a, vs in values.items()}


def _variant_value(value: object) -> str:
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True, separators=(",", ":"))


def row_key(rec: RunRecord, variants: Variants | None = None) -> RowKey:
    """The row a record belongs to; ``variants`` (:func:`variant_fields`) names its algorithm's settings."""
    algorithm = rec.algorithm
    fields = (variants or {}).get(rec.algorithm, ())
    if fields:
        cfg = rec.algo_config or {}
        algorithm += "[" + ", ".join(f"{n}={_variant_value(cfg.get(n))}" for n in fields) + "]"
    return RowKey(task_name(rec), algorithm, rec.preset or "-", rec.terminal_mode, shift_label(rec))


# -- scores, recomputed and checked ---------------------------------------------------------
def _where(rec: RunRecord, source: str | None) -> str:
    return source or f"run record {rec.run_key}"


def _finite(value: object, where: str, name: str) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise LeaderboardError(f"{where}: field {name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise LeaderboardError(f"{where}: field {name} is {x!r} (not finite)")
    return x


def run_score(rec: RunRecord, *, metric: str = "eval", source: str | None = None) -> tuple[float, str, float] | None:
    """``(score, kind, raw_return)`` of a completed run (kind ``normalized`` or ``raw_return``);
    None for runs that did not complete. Raises :class:`LeaderboardError` naming the file and
    field for a non-finite or inconsistent number."""
    if metric not in METRICS:
        raise LeaderboardError(f"--metric must be one of {', '.join(METRICS)}, got {metric!r}")
    if rec.status != "completed" or rec.final is None:
        return None
    where = _where(rec, source)
    if metric == "train":
        env_steps = int(rec.env_steps)
        if env_steps <= 0 or not rec.train_episodes:
            raise LeaderboardError(f"{where}: --metric train needs training episodes of an online run "
                                   f"(env_steps = {env_steps}, {len(rec.train_episodes)} train_episodes)")
        start = (1.0 - TRAIN_WINDOW) * env_steps
        late = [e for e in rec.train_episodes if e.step > start]
        if not late:
            raise LeaderboardError(f"{where}: no training episode ended in the last 10% of the run's env steps "
                                   f"(after step {start:g} of {env_steps}); --metric train cannot score it")
        raw = float(np.mean([_finite(e.episode_return, where, "train_episodes[].episode_return") for e in late]))
        return raw, "raw_return", raw
    fin = rec.final
    if not fin.returns:
        raise LeaderboardError(f"{where}: field final.returns is empty")
    returns = [_finite(r, where, "final.returns[]") for r in fin.returns]
    if len(fin.lengths) != len(returns) or any(int(n) < 1 for n in fin.lengths):
        raise LeaderboardError(f"{where}: field final.lengths must hold one positive length per return "
                               f"({len(returns)} returns, lengths {list(fin.lengths)[:5]})")
    raw = float(np.mean(returns))
    stored = _finite(fin.mean_return, where, "final.mean_return")
    if not math.isclose(stored, raw, rel_tol=1e-6, abs_tol=1e-6):
        raise LeaderboardError(f"{where}: field final.mean_return = {stored!r} is not the mean of final.returns "
                               f"({raw!r})")
    refs = rec.references
    if refs is None:
        if fin.normalized_score is not None:
            raise LeaderboardError(f"{where}: field final.normalized_score is set but the record has no references "
                                   "to recompute it from")
        return raw, "raw_return", raw
    lo = _finite(refs.get("min_score"), where, "references.min_score")
    hi = _finite(refs.get("max_score"), where, "references.max_score")
    if hi == lo:
        raise LeaderboardError(f"{where}: fields references.min_score and max_score are equal ({lo!r})")
    score = 100.0 * (raw - lo) / (hi - lo)
    if abs(score) > MAX_ABS_NORMALIZED:
        raise LeaderboardError(f"{where}: normalized score {score:.4g} from final.returns is impossible "
                               f"(|score| > {MAX_ABS_NORMALIZED:g})")
    if fin.normalized_score is not None:
        ns = float(fin.normalized_score)
        if not (math.isfinite(ns) and math.isclose(ns, score, rel_tol=1e-6, abs_tol=1e-6)):
            raise LeaderboardError(f"{where}: field final.normalized_score = {ns!r} disagrees with "
                                   f"100*(R - ref_min)/(ref_max - ref_min) = {score!r} recomputed from final.returns")
    return score, "normalized", raw


# -- rows ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Row:
    key: RowKey
    metric: str
    """``normalized`` or ``raw_return``."""
    seeds: tuple[int, ...]
    scores: np.ndarray
    raw_returns: np.ndarray
    steps: int
    mean: tuple[float, float, float]
    """Mean and 95 % Student-t interval (nan bounds for one seed)."""
    iqm: float | None
    """Interquartile mean, from 4 seeds."""
    score_from: str = "eval"
    compared_with: str = "b=0"
    """The baseline: ``b=0`` of the same algorithm, or ``ALGO b=0``."""
    paired: stats.Paired | None = None
    """Against the baseline, over the seeds both have; None for the baseline itself."""
    p_improve: float | None = None
    """Descriptive Mann-Whitney ``P(X > Y)`` against the baseline's runs."""
    p_holm: float | None = None
    verdict: str = ""
    """``better``, ``worse``, ``no difference shown``, ``not judged: n < 5``, ``baseline``, ``no baseline``."""

    def as_csv(self) -> dict[str, object]:
        k, pr = self.key, self.paired
        return {
            "task": k.task, "algorithm": k.algorithm, "preset": k.preset, "terminal_mode": k.terminal_mode,
            "shift": k.shift, "metric": self.metric, "score_from": self.score_from, "seeds": len(self.seeds),
            "seed_list": " ".join(map(str, self.seeds)), "scores": " ".join(repr(float(s)) for s in self.scores),
            "mean": _r(self.mean[0]), "mean_lo": _r(self.mean[1]), "mean_hi": _r(self.mean[2]),
            "iqm": _r(self.iqm), "compared_with": self.compared_with,
            "pairs": "" if pr is None else pr.n,
            "diff": "" if pr is None else _r(pr.diff[0]), "diff_lo": "" if pr is None else _r(pr.diff[1]),
            "diff_hi": "" if pr is None else _r(pr.diff[2]),
            "p_value": "" if pr is None or pr.n == 0 else _p(pr.p, 6), "p_holm": _p(self.p_holm, 6),
            "verdict": self.verdict, "p_improve": _r(self.p_improve, 4),
            "raw_return_mean": _r(float(self.raw_returns.mean())), "steps": self.steps,
        }


def _r(x: float | None, nd: int = 6) -> float | str:
    if x is None or not math.isfinite(x):
        return ""
    return round(float(x), nd)


def _p(x: float | None, nd: int = 4) -> float | str:
    """A p-value for a CSV: ``nd`` decimals, but one below ``10^-nd`` keeps 2 significant figures (never 0.0)."""
    if x is not None and 0 < x < 10.0 ** -nd:
        return float(f"{float(x):.2g}")
    return _r(x, nd)


def _is_baseline(label: str) -> bool:
    """b = 0 and k = 1: ``0``, ``0 (init)``, or a K-critic set whose shifts are all zero (Ensemble
    and Bootstrapped TD3's ``{0,0,0}``), so ``--baseline ensemble-td3`` has a row to compare with."""
    return not label.startswith("k") and shift_value(label) == 0


def compare_group(key: RowKey, baseline: str | None = None) -> tuple[str, ...]:
    """The rows a row is compared with: its (task, algorithm, preset, mode) group, or with a
    baseline algorithm every algorithm on the same (task, preset, mode)."""
    return key.group if baseline is None else (key.task, key.preset, key.terminal_mode)


def _is_base_row(key: RowKey, baseline: str | None) -> bool:
    return _is_baseline(key.shift) and (baseline is None or key.algorithm == baseline)


@dataclass
class _Cell:
    key: RowKey
    seeds: list[int] = field(default_factory=list)
    sources: list[str] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    raws: list[float] = field(default_factory=list)
    kinds: set[str] = field(default_factory=set)
    steps: int = 0


def build_rows(records: Sequence[RunRecord], *, reps: int = BOOTSTRAP_REPS, baseline: str | None = None,
               metric: str = "eval", sources: Sequence[str] | None = None) -> tuple[list[Row], list[RunRecord]]:
    """Aggregate completed records into rows with verdicts; also return the records left out
    (not completed). ``sources`` names each record's file in error messages.

    ``baseline``: an algorithm whose b = 0 row every row of the same task is compared with.
    """
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise LeaderboardError(f"--reps (bootstrap replicates) must be an integer >= 1, got {reps!r}")
    if sources is not None and len(sources) != len(records):
        raise ValueError("sources must name every record")
    cells: dict[RowKey, _Cell] = {}
    skipped: list[RunRecord] = []
    variants = variant_fields(records)
    for i, rec in enumerate(records):
        got = run_score(rec, metric=metric, source=None if sources is None else str(sources[i]))
        if got is None:
            skipped.append(rec)
            continue
        key = row_key(rec, variants)
        cell = cells.setdefault(key, _Cell(key))
        where = _where(rec, None if sources is None else str(sources[i]))
        if rec.seed in cell.seeds:
            earlier = cell.sources[cell.seeds.index(rec.seed)]
            raise LeaderboardError(
                f"{where}: seed {rec.seed} of row ({key.task}, {key.algorithm}, preset {key.preset}, "
                f"{key.terminal_mode}, shift {key.shift}) is also in {earlier}; one record per seed and row"
            )
        cell.seeds.append(rec.seed)
        cell.sources.append(where)
        cell.scores.append(got[0])
        cell.raws.append(got[2])
        cell.kinds.add(got[1])
        cell.steps = max(cell.steps, rec.steps_done)
    for cell in cells.values():
        if len(cell.kinds) > 1:
            raise LeaderboardError(f"row {cell.key}: some runs have normalized scores and some only raw returns")
    by_seed = {k: dict(zip(c.seeds, c.scores)) for k, c in cells.items()}
    base_of: dict[RowKey, RowKey | None] = {}
    for key in cells:
        base_of[key] = next((k for k in cells if compare_group(k, baseline) == compare_group(key, baseline)
                             and _is_base_row(k, baseline)), None)
    if baseline is not None and not any(_is_base_row(k, baseline) for k in cells):
        have = ", ".join(sorted({k.algorithm for k in cells}))
        raise LeaderboardError(f"--baseline {baseline}: no completed b = 0 run of that algorithm (algorithms: {have})")
    # paired comparisons, then Holm over every judged cell of the leaderboard
    paired: dict[RowKey, stats.Paired] = {}
    for key, base in base_of.items():
        if base is None or base == key:
            continue
        common = sorted(set(by_seed[key]) & set(by_seed[base]))
        paired[key] = stats.paired(np.array([by_seed[key][s] for s in common]),
                                   np.array([by_seed[base][s] for s in common]))
    judged = [k for k, p in paired.items() if p.n >= stats.MIN_PAIRS]
    adj = dict(zip(judged, stats.holm([paired[k].p for k in judged])))
    rows: list[Row] = []
    for key in sorted(cells, key=_sort_key):
        cell, base, pr = cells[key], base_of[key], paired.get(key)
        order = np.argsort(cell.seeds)
        scores = np.asarray(cell.scores)[order]
        p_improve = None  # against the baseline row, for a paired (hence based) cell
        if pr is not None and base is not None:
            p_improve = stats.probability_of_improvement(scores, np.asarray(cells[base].scores))
        if base is None:
            verdict = "no baseline"
        elif base == key:
            verdict = "baseline"
        elif key not in adj:
            verdict = f"not judged: n < {stats.MIN_PAIRS}"
        elif adj[key] <= stats.ALPHA:
            verdict = "better" if paired[key].diff[0] > 0 else "worse"
        else:
            verdict = "no difference shown"
        rows.append(Row(
            key=key,
            metric=next(iter(cell.kinds)),
            seeds=tuple(sorted(cell.seeds)),
            scores=scores,
            raw_returns=np.asarray(cell.raws)[order],
            steps=cell.steps,
            mean=stats.t_interval(scores),
            iqm=float(stats.iqm(scores)) if len(scores) >= MIN_SEEDS_IQM else None,
            score_from=metric,
            compared_with="b=0" if baseline is None else f"{baseline} b=0",
            paired=pr,
            p_improve=p_improve,
            p_holm=adj.get(key),
            verdict=verdict,
        ))
    return rows, skipped


def _sort_key(k: RowKey) -> tuple:
    v = shift_value(k.shift)
    return (k.task, k.algorithm, k.preset, k.terminal_mode, math.inf if v is None else v, k.shift)


def verdict_counts(rows: Sequence[Row]) -> dict[str, int]:
    names = ("better", "worse", "no difference shown", f"not judged: n < {stats.MIN_PAIRS}")
    return {n: sum(r.verdict == n for r in rows) for n in names}


# -- aggregates across tasks ------------------------------------------------------------
def score_scale(row: Row) -> str:
    """Rows on one scale can be aggregated across tasks: normalized scores; MiniGrid returns
    (each in [0, 1] by the environment's definition); otherwise each task's raw return alone."""
    if row.metric == "normalized":
        return "normalized score"
    if row.key.task.startswith("MiniGrid-"):
        return "MiniGrid return"
    return f"{row.key.task} return"


def scale_gamma(scale: str) -> float | None:
    """The optimality-gap threshold of a scale: 100 (expert) for normalized scores, 1 for MiniGrid."""
    return {"normalized score": 100.0, "MiniGrid return": 1.0}.get(scale)


@dataclass(frozen=True)
class Aggregate:
    scale: str
    algorithm: str
    preset: str
    terminal_mode: str
    shift: str
    tasks: tuple[str, ...]
    runs: tuple[int, ...]
    strata: tuple[np.ndarray, ...]
    iqm: tuple[float, float, float]
    mean: tuple[float, float, float]
    gap: tuple[float, float, float] | None
    compared_with: str
    p_improve: tuple[float, float, float] | None
    """P(this > baseline) averaged over the tasks both have, with a stratified-bootstrap interval."""
    diff: float | None = None
    """Mean over tasks of the mean paired difference from the baseline (seeds both have)."""
    pairs: int = 0
    p: float | None = None
    """Two-sided sign-flip p of ``diff = 0`` over every pair of every task (:func:`stats.stratified_paired`)."""
    p_holm: float | None = None
    verdict: str = ""
    """``better``, ``worse``, ``no difference shown``, ``not judged: ...`` or ``baseline``."""

    def as_csv(self) -> dict[str, object]:
        g, p = self.gap, self.p_improve
        return {
            "scale": self.scale, "algorithm": self.algorithm, "preset": self.preset,
            "terminal_mode": self.terminal_mode, "shift": self.shift, "tasks": " ".join(self.tasks),
            "runs": " ".join(map(str, self.runs)),
            "iqm": _r(self.iqm[0]), "iqm_lo": _r(self.iqm[1]), "iqm_hi": _r(self.iqm[2]),
            "mean": _r(self.mean[0]), "mean_lo": _r(self.mean[1]), "mean_hi": _r(self.mean[2]),
            "optimality_gap": "" if g is None else _r(g[0]), "gap_lo": "" if g is None else _r(g[1]),
            "gap_hi": "" if g is None else _r(g[2]), "compared_with": self.compared_with,
            "p_improve": "" if p is None else _r(p[0], 4), "p_improve_lo": "" if p is None else _r(p[1], 4),
            "p_improve_hi": "" if p is None else _r(p[2], 4),
            "diff": "" if self.diff is None else _r(self.diff), "pairs": self.pairs,
            "p_value": _p(self.p),
            "p_holm": _p(self.p_holm),
            "verdict": self.verdict,
        }


def _agg_key(row: Row) -> tuple[str, str, str, str, str]:
    k = row.key
    return (score_scale(row), k.algorithm, k.preset, k.terminal_mode, k.shift)


def build_aggregates(rows: Sequence[Row], *, reps: int = BOOTSTRAP_REPS,
                     baseline: str | None = None) -> list[Aggregate]:
    """rliable's aggregates per (scale, algorithm, preset, terminal mode, shift) across tasks, each
    with a pooled paired test against the baseline (Holm over the judged aggregates)."""
    groups: dict[tuple[str, ...], list[Row]] = defaultdict(list)
    for row in rows:
        groups[_agg_key(row)].append(row)
    out = []
    for key in sorted(groups, key=lambda k: (k[0], k[1], k[2], k[3], math.inf if shift_value(k[4]) is None
                                             else shift_value(k[4]), k[4])):
        scale, algo, preset, mode, shift = key
        grp = sorted(groups[key], key=lambda r: r.key.task)
        strata = [r.scores for r in grp]
        gamma = scale_gamma(scale)
        base_algo = algo if baseline is None else baseline
        base_rows = {r.key.task: r for r in rows if _agg_key(r)[0] == scale and r.key.algorithm == base_algo
                     and r.key.preset == preset and r.key.terminal_mode == mode and _is_baseline(r.key.shift)}
        p_imp, test, verdict = None, None, "baseline"
        if not (base_algo == algo and _is_baseline(shift)):
            pairs = [(r.scores, base_rows[r.key.task].scores) for r in grp if r.key.task in base_rows]
            if pairs:
                p_imp = stats.probability_of_improvement_ci([a for a, _ in pairs], [b for _, b in pairs],
                                                            reps=min(reps, 2000))
            diffs = [_paired_diffs(r, base_rows[r.key.task]) for r in grp if r.key.task in base_rows]
            with_pairs = sum(1 for d in diffs if d.size)
            test = stats.stratified_paired(diffs) if with_pairs else None
            if not diffs:
                verdict = "no baseline"
            elif test is None:
                verdict = "not judged: no pairs"
            elif with_pairs < MIN_AGG_TASKS:
                verdict = "not judged: 1 task with pairs"
            elif test[1] < stats.MIN_PAIRS:
                verdict = f"not judged: n < {stats.MIN_PAIRS}"
            else:
                verdict = "judged"
        out.append(Aggregate(
            scale=scale, algorithm=algo, preset=preset, terminal_mode=mode, shift=shift,
            tasks=tuple(r.key.task for r in grp), runs=tuple(len(r.scores) for r in grp), strata=tuple(strata),
            iqm=stats.stratified_bootstrap(strata, stats.agg_iqm, reps=reps),
            mean=stats.stratified_bootstrap(strata, stats.agg_mean, reps=reps),
            gap=None if gamma is None else stats.stratified_bootstrap(strata, stats.optimality_gap(gamma), reps=reps),
            compared_with="b=0" if baseline is None else f"{baseline} b=0",
            p_improve=p_imp,
            diff=None if test is None else test[0], pairs=0 if test is None else test[1],
            p=None if test is None else test[2], verdict=verdict,
        ))
    judged = [i for i, a in enumerate(out) if a.verdict == "judged"]
    adjusted = stats.holm([p for i in judged if (p := out[i].p) is not None])
    for i, p_holm in zip(judged, adjusted, strict=True):
        a = out[i]
        word = ("better" if a.diff is not None and a.diff > 0 else "worse") if p_holm <= stats.ALPHA \
            else "no difference shown"
        out[i] = dataclasses.replace(a, p_holm=float(p_holm), verdict=word)
    return out


def _paired_diffs(row: Row, base: Row) -> np.ndarray:
    """``row - base`` for the seeds both rows have, in seed order."""
    mine, theirs = dict(zip(row.seeds, row.scores)), dict(zip(base.seeds, base.scores))
    return np.array([mine[s] - theirs[s] for s in sorted(set(mine) & set(theirs))], dtype=np.float64)


# -- writing ----------------------------------------------------------------------------
def _csv(fields: Sequence[str], items: Iterable[Mapping[str, object]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for item in items:
        w.writerow(item)
    return buf.getvalue()


def rows_csv(rows: Iterable[Row]) -> str:
    return _csv(CSV_FIELDS, (r.as_csv() for r in rows))


_MD_SPECIAL = re.compile(r"([\\`*_\[\]|~])")  # what is Markdown syntax inside a line or table cell


def md(text: object) -> str:
    """A name made safe for Markdown: one line, HTML escaped, Markdown syntax backslash-escaped."""
    one_line = " ".join(str(text).split())
    return _MD_SPECIAL.sub(r"\\\1", html.escape(one_line, quote=False))


def _decimals(values: Iterable[float]) -> int:
    """Decimals that keep about three significant digits of a table's largest value (1 to 3).

    Normalized scores (tens) get one decimal; MiniGrid's returns in [0, 1] get two or three,
    where one would print 0.96 and 0.99 both as 1.0.
    """
    finite = [abs(v) for v in values if v is not None and math.isfinite(v) and v != 0]
    if not finite:
        return 1
    return min(3, max(1, 2 - math.floor(math.log10(max(finite)))))


def _fmt_ci(t: tuple[float, float, float] | None, decimals: int = 1, sign: bool = False) -> str:
    if t is None:
        return "—"
    f = f"{{:{'+' if sign else ''}.{decimals}f}}"
    if not (math.isfinite(t[1]) and math.isfinite(t[2])):
        return f.format(t[0])
    return f"{f.format(t[0])} [{f.format(t[1])}, {f.format(t[2])}]"


def _fmt_p(p: float | None) -> str:
    if p is None:
        return "—"
    return f"{p:.2g}" if p < 0.01 else f"{p:.2f}"


def _stats_paragraph(rows: Sequence[Row], baseline: str | None) -> str:
    what = "b = 0 of the same algorithm, task, preset and terminal mode" if baseline is None else \
        f"{baseline} at b = 0 on the same task, preset and terminal mode"
    judged = [r for r in rows if r.p_holm is not None]
    ns = sorted({r.paired.n for r in judged if r.paired is not None})
    counts = verdict_counts(rows)
    floor = ""
    if ns:
        floors = ", ".join(f"n = {n}: {stats.min_attainable_p(n):.2g}" for n in ns)
        floor = (f" With n pairs the smallest attainable p is 2/2^n ({floors}), and Holm needs the smallest p of the "
                 f"{len(judged)} judged cells below {stats.ALPHA / len(judged):.2g}.")
    compared = sum(r.paired is not None for r in rows)
    if compared:
        need = stats.pairs_needed(compared)
        floor += (f" With all {compared} compared cells of this leaderboard judged, a verdict needs at least {need} "
                  f"seed pairs in a cell (2/2^n <= {stats.ALPHA}/{compared}; fewer judged cells need fewer).")
    return (
        f"**Verdicts** ({len(judged)} judged cells): {counts['better']} better, {counts['worse']} worse, "
        f"{counts['no difference shown']} no difference shown; "
        f"{counts[f'not judged: n < {stats.MIN_PAIRS}']} not judged "
        f"(fewer than {stats.MIN_PAIRS} seeds paired with the baseline). Each cell is compared with {what}, "
        "seed by seed "
        "(the shifts of a sweep share seeds, minibatches and initialisation): `Δ` is the mean paired difference with "
        "a 95% Student-t interval, `p` the exact two-sided sign-flip (paired permutation) test of the per-seed "
        "differences, `Holm p` that p adjusted by Holm's method over every judged cell of this leaderboard, so the "
        f"chance of any false \"better\" or \"worse\" here is at most {stats.ALPHA:.0%}. A verdict needs Holm p <= "
        f"{stats.ALPHA}; the shift of a **better** row is bold, of a worse row italic.{floor} "
        "`mean` is the cell's mean score with a 95% Student-t interval over seeds; `IQM` (25%-trimmed mean) is shown "
        f"from {MIN_SEEDS_IQM} seeds; `P(>0)` is the descriptive probability that a run of the row beats a baseline "
        "run (0.5 = no difference), which decides nothing. `n` is the number of seeds, `pairs` the seeds shared with "
        "the baseline."
    )


def rows_markdown(rows: Sequence[Row], *, title: str, header: Mapping[str, str], summary: str | None = None,
                  baseline: str | None = None, aggregates: Sequence[Aggregate] = ()) -> str:
    out = [f"# {md(title)}", ""]
    for k, v in header.items():
        out.append(f"- **{k}**: {v}")
    out.append("")
    if summary:
        out += [md_paragraph(summary), ""]
    out += [_stats_paragraph(rows, baseline), ""]
    if aggregates:
        out += aggregates_markdown(aggregates, baseline)
    groups: dict[tuple[str, ...], list[Row]] = defaultdict(list)
    for row in rows:
        groups[compare_group(row.key, baseline)].append(row)
    p_head = "P(>0)" if baseline is None else "P(>base)"
    out += ["## Cells", ""]
    for group, grp in groups.items():
        metric = grp[0].metric.replace("_", " ")
        if baseline is None:
            task, algo, preset, mode = group
            out += [f"### {md(task)} · {md(algo)} · preset {md(preset)} · terminal mode {md(mode)} ({metric})", "",
                    "| shift | n | mean [95% CI] | IQM | pairs | Δ vs b = 0 [95% CI] | p | Holm p "
                    f"| {p_head} | verdict | raw return |",
                    "|---|---|---|---|---|---|---|---|---|---|---|"]
        else:
            task, preset, mode = group
            out += [f"### {md(task)} · preset {md(preset)} · terminal mode {md(mode)} ({metric})", "",
                    f"| algorithm | shift | n | mean [95% CI] | IQM | pairs | Δ vs {md(baseline)} b = 0 [95% CI] "
                    "| p | Holm p "
                    f"| {p_head} | verdict | raw return |",
                    "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        d = _decimals([v for r in grp for v in r.mean])
        dr = _decimals([float(r.raw_returns.mean()) for r in grp])
        for row in grp:
            pr = row.paired
            name = md(row.key.shift)
            if row.verdict == "better":
                name = f"**{name}**"
            elif row.verdict == "worse":
                name = f"_{name}_"
            cells = [name] if baseline is None else [md(row.key.algorithm), name]
            out.append(
                f"| {' | '.join(cells)} | {len(row.seeds)} | {_fmt_ci(row.mean, d)} | "
                f"{'—' if row.iqm is None else f'{row.iqm:.{d}f}'} | {'—' if pr is None else pr.n} | "
                f"{'—' if pr is None or pr.n == 0 else _fmt_ci(pr.diff, d, sign=True)} | "
                f"{'—' if pr is None or pr.n == 0 else _fmt_p(pr.p)} | {_fmt_p(row.p_holm)} | "
                f"{'—' if row.p_improve is None else f'{row.p_improve:.2f}'} | {row.verdict} | "
                f"{row.raw_returns.mean():.{dr}f} |"
            )
        out.append("")
        out.append(verdict(grp, baseline))
        out.append("")
    return "\n".join(out)


def md_paragraph(text: str) -> str:
    """A user's summary paragraph: kept as Markdown, folded to one line, with ``<`` escaped so
    that it cannot open an HTML tag."""
    return " ".join(text.split()).replace("<", "&lt;")


def aggregates_markdown(aggs: Sequence[Aggregate], baseline: str | None) -> list[str]:
    out = ["## Aggregates across tasks", "",
           "rliable's estimators per algorithm, terminal mode and shift over the tasks of one score scale: IQM of all "
           "runs pooled and mean of the task means, each with a 95% stratified-bootstrap percentile interval (runs "
           "resampled within tasks); optimality gap `gamma - mean(min(score, gamma))` (gamma = 100 for normalized "
           "scores, 1 for MiniGrid returns; lower is better); "
           + ("`P(>0)`: probability of improvement over b = 0, averaged over tasks." if baseline is None else
              f"`P(>base)`: probability of improvement over {md(baseline)} b = 0, averaged over tasks.")
           + " These intervals are descriptive: they are rliable's percentile-bootstrap intervals, "
           "which are too narrow with few runs per task (one task: 73% coverage measured at 3 runs, 82% at 5, 90% "
           "at 10; tests/test_stats_calibration.py). Performance profiles: profiles.png.",
           "",
           "**Pooled verdicts.** `Δ` is the mean over tasks of each task's mean paired difference from "
           + ("b = 0" if baseline is None else f"{md(baseline)} b = 0")
           + " (the seeds both have; every task weighs the same), `pairs` the seed pairs of all tasks, `p` the "
           "two-sided sign-flip test of Δ = 0 that flips each pair independently (exact up to 16 pairs, else "
           f"50,000 seeded draws), `Holm p` that p adjusted by Holm's method over every judged row of this table, "
           f"so the chance of any false \"better\" or \"worse\" among the pooled verdicts is at most "
           f"{stats.ALPHA:.0%} (a family of its own, beside the cells' family below). A pooled verdict needs at "
           f"least {MIN_AGG_TASKS} tasks and {stats.MIN_PAIRS} pairs; it says whether the shift helps on "
           "average over these tasks, not on each.", ""]
    by_scale: dict[str, list[Aggregate]] = defaultdict(list)
    for a in aggs:
        by_scale[a.scale].append(a)
    for scale, grp in by_scale.items():
        d = _decimals([v for a in grp for v in a.mean])
        out += [f"### {md(scale)}", "",
                "| algorithm | preset | terminal mode | shift | tasks | runs per task | IQM [95% CI] | mean [95% CI] "
                f"| optimality gap | {'P(>0)' if baseline is None else 'P(>base)'} | Δ | pairs | p | Holm p "
                "| verdict |",
                "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for a in grp:
            shift = md(a.shift)
            shift = f"**{shift}**" if a.verdict == "better" else f"*{shift}*" if a.verdict == "worse" else shift
            out.append(f"| {md(a.algorithm)} | {md(a.preset)} | {md(a.terminal_mode)} | {shift} "
                       f"| {len(a.tasks)} | "
                       f"{' '.join(map(str, a.runs))} | {_fmt_ci(a.iqm, d)} | {_fmt_ci(a.mean, d)} | "
                       f"{_fmt_ci(a.gap, d)} | {_fmt_ci(a.p_improve, 2)} | "
                       f"{'—' if a.diff is None else f'{a.diff:+.{d}f}'} | {a.pairs or '—'} | "
                       f"{_fmt_p(a.p)} | {_fmt_p(a.p_holm)} | {md(a.verdict)} |")
        out.append("")
    return out


def verdict(grp: Sequence[Row], baseline: str | None = None) -> str:
    """One plain sentence per group: which rows are better or worse than the baseline after Holm."""
    base = next((r for r in grp if _is_base_row(r.key, baseline)), None)
    what = "b = 0" if baseline is None else f"{md(baseline)} (b = 0)"
    if base is None:
        return f"No {what} row in this group, so nothing is compared against the baseline."
    name = (lambda r: md(r.key.shift)) if baseline is None else (lambda r: f"{md(r.key.algorithm)} {md(r.key.shift)}")
    compared = [r for r in grp if r.paired is not None]
    unjudged = [name(r) for r in compared if r.p_holm is None]
    better = [name(r) for r in compared if r.verdict == "better"]
    worse = [name(r) for r in compared if r.verdict == "worse"]
    parts = []
    if unjudged:
        parts.append(f"Not judged (n < {stats.MIN_PAIRS} seed pairs): {', '.join(unjudged)}.")
    parts.append(f"Better than {what} (Holm p <= {stats.ALPHA}): {', '.join(better) or 'none'}.")
    parts.append(f"Worse: {', '.join(worse) or 'none'}.")
    if len(unjudged) < len(compared):
        parts.append(f"Other judged rows: no difference from {what} shown with these seeds.")
    return " ".join(parts)


def select_seeds(records: Sequence[RunRecord], sources: Sequence[str], seeds: Sequence[int] | None
                 ) -> tuple[list[RunRecord], list[str], int]:
    """The records of ``seeds`` (all when None) with their sources, and how many others were not read."""
    if seeds is None or not records:
        return list(records), list(sources), 0
    wanted = set(seeds)
    keep = [i for i, r in enumerate(records) if r.seed in wanted]
    if not keep:
        have = ", ".join(map(str, sorted({r.seed for r in records})))
        raise LeaderboardError(f"--seeds {','.join(map(str, seeds))}: no run record of those seeds (seeds: {have})")
    return [records[i] for i in keep], [sources[i] for i in keep], len(records) - len(keep)


def write_leaderboard(
    records: Sequence[RunRecord],
    out_dir: str | Path,
    *,
    title: str,
    command: str | None = None,
    summary: str | None = None,
    reps: int = BOOTSTRAP_REPS,
    plots: bool = True,
    baseline: str | None = None,
    metric: str = "eval",
    sources: Sequence[str] | None = None,
    other_seeds: int = 0,
) -> list[Row]:
    """Write ``leaderboard.md``, ``leaderboard.csv``, ``aggregates.csv`` and PNG figures under ``out_dir``.

    ``other_seeds``: how many records :func:`select_seeds` left out (the header says so)."""
    if not records:
        raise LeaderboardError("no run records found")
    rows, skipped = build_rows(records, reps=reps, baseline=baseline, metric=metric, sources=sources)
    if not rows:
        raise LeaderboardError(f"none of the {len(records)} run records is a completed run")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise LeaderboardError(f"{out_dir}: not a folder (--out names the folder to write the leaderboard in)")
    check_writable(out_dir, "leaderboard folder")  # a read-only or full disk: one line before any file is replaced
    aggs = build_aggregates(rows, reps=reps, baseline=baseline)
    commits = sorted({(r.code.commit or "unknown")[:12] + ("+dirty" if r.code.dirty else "")
                      for r in records if r.code})
    seeds = sorted({r.seed for r in records})
    cv = code_version()
    header = {
        "command": f"`{command or shlex.join(['offshift', *sys.argv[1:]])}`",
        "metric": METRIC_TEXT[metric],
        "made by offshift": (f"{cv.version} at commit {(cv.commit or 'unknown')[:12]}"
                             f"{' (dirty tree)' if cv.dirty else ''}"),
        "runs' code": ", ".join(commits) or "unknown",
        "runs' commands": "; ".join(sorted({f"`{r.command}`" for r in records if r.command})[:5]) or "unknown",
        "seeds": " ".join(map(str, seeds)),
        "date": now_iso(),
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
        "records": (f"{len(records)} read, {len(records) - len(skipped)} completed, {len(skipped)} left out "
                    "(failed/interrupted/running)"
                    + (f"; {other_seeds} of other seeds not read (--seeds)" if other_seeds else "")),
    }
    write_text_atomic(out_dir / "leaderboard.csv", rows_csv(rows))
    write_text_atomic(out_dir / "aggregates.csv", _csv(AGG_FIELDS, (a.as_csv() for a in aggs)))
    write_text_atomic(out_dir / "leaderboard.md", rows_markdown(rows, title=title, header=header, summary=summary,
                                                                     baseline=baseline, aggregates=aggs))
    if plots:
        colours = shift_colours([r.key.shift for r in rows])
        plot_intervals(rows, out_dir / "intervals.png", baseline=baseline, colours=colours)
        plot_aggregates(aggs, out_dir / "aggregates.png", baseline=baseline, colours=colours)
        plot_profiles(aggs, out_dir / "profiles.png", baseline=baseline, colours=colours)
        plot_curves(records, out_dir / "curves.png", baseline=baseline, metric=metric, colours=colours)
    return rows


# -- figures ----------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "axes.titlesize": 9, "axes.labelsize": 9, "legend.fontsize": 8})
    return plt


def _tex(s: str) -> str:
    """Plain text for matplotlib (no mathtext from a ``$`` in a name)."""
    return " ".join(str(s).split()).replace("$", r"\$")


def shift_colours(labels: Iterable[str]) -> dict[str, object]:
    """One colour per shift, the same in every panel: b = 0 black, negative shifts blues and
    positive shifts reds (darker for larger |b|), a set of different shifts (RRS) purple/green."""
    import matplotlib

    vals = {lab: shift_value(lab) for lab in set(labels)}
    neg = sorted({v for v in vals.values() if v is not None and v < 0}, key=abs)
    pos = sorted({v for v in vals.values() if v is not None and v > 0})
    def shade(cmap: str, i: int, n: int) -> object:
        return matplotlib.colormaps[cmap](0.45 + 0.5 * (i / (n - 1) if n > 1 else 0.5))
    by_value: dict[float, object] = {0.0: (0.0, 0.0, 0.0, 1.0)}
    by_value.update({v: shade("Blues", i, len(neg)) for i, v in enumerate(neg)})
    by_value.update({v: shade("Reds", i, len(pos)) for i, v in enumerate(pos)})
    others = ["#7b3294", "#1b7837", "#8c510a", "#5e3c99"]
    out: dict[str, object] = {}
    for i, lab in enumerate(sorted(lab for lab, v in vals.items() if v is None)):
        out[lab] = others[i % len(others)]
    for lab, v in vals.items():
        if v is not None:
            out[lab] = by_value[v]
    return out


_ALGO_PALETTE = ["#1b7837", "#8c510a", "#7b3294", "#888888", "#01665e", "#bf812d"]  # no blue or red: those are shifts


def line_colours(pairs: Iterable[tuple[str, str]], baseline: str | None,
                 shift_cols: Mapping[str, object]) -> dict[tuple[str, str], object]:
    """Colour of each (algorithm, shift) line: the shift's colour, except in an algorithm
    comparison where every algorithm has one shift -- then one colour per algorithm (the
    baseline black), since the shift does not tell the lines apart."""
    pairs = sorted(set(pairs))
    algos = sorted({a for a, _ in pairs}, key=lambda a: (a != baseline, a))
    if baseline is not None and len(algos) == len(pairs):
        col = {a: ("black" if a == baseline else _ALGO_PALETTE[(i - 1) % len(_ALGO_PALETTE)])
               for i, a in enumerate(algos)}
        return {(a, sh): col[a] for a, sh in pairs}
    return {(a, sh): shift_cols[sh] for a, sh in pairs}


def _shift_order(labels: Iterable[str]) -> list[str]:
    return sorted(set(labels), key=lambda s: (math.inf if shift_value(s) is None else shift_value(s), s))


_STYLES = ["-", "--", ":", "-."]
_MARKERS = ["o", "s", "^", "D", "v", "P"]


def plot_intervals(rows: Sequence[Row], path: Path, *, baseline: str | None = None,
                   colours: Mapping[str, object] | None = None) -> None:
    """Per-task panels, each on its own score axis: the shift on the x axis (numeric order),
    a line per algorithm and terminal mode with 95% t intervals, points coloured by shift,
    and the line's b = 0 mean as a dashed reference."""
    plt = _plt()
    colours = colours or shift_colours([r.key.shift for r in rows])
    tasks = sorted({r.key.task for r in rows})
    cols = min(2, len(tasks))
    nrows = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(6.2 * cols, 3.9 * nrows), squeeze=False)
    lines_all = sorted({(r.key.algorithm, r.key.preset, r.key.terminal_mode) for r in rows})
    style = {ln: (_MARKERS[i % len(_MARKERS)], _STYLES[(i // len(_MARKERS)) % len(_STYLES)])
             for i, ln in enumerate(lines_all)}
    greys = ["#222222", "#888888", "#1b7837", "#8c510a", "#5aae61", "#bf812d"]  # no blue or red: those are shifts
    algo_col = line_colours([(r.key.algorithm, r.key.shift) for r in rows], baseline, colours)
    legend_labels: set[str] = set()
    for ax, task in zip(axes.flat, tasks):
        trows = [r for r in rows if r.key.task == task]
        if baseline is None:
            cats = _shift_order(r.key.shift for r in trows)
            xof = lambda r, cats=cats: cats.index(r.key.shift)  # noqa: E731
            ticklabels = cats
        else:
            pairs = sorted({(r.key.algorithm, r.key.shift) for r in trows},
                           key=lambda p: (p[0] != baseline, p[0], _sort_key(RowKey("", "", "", "", p[1]))))
            xof = lambda r, pairs=pairs: pairs.index((r.key.algorithm, r.key.shift))  # noqa: E731
            ticklabels = [f"{a}\n{s}" for a, s in pairs]
        panel_lines = sorted({(r.key.algorithm, r.key.preset, r.key.terminal_mode) for r in trows})
        for i, ln in enumerate(panel_lines):
            lrows = sorted([r for r in trows if (r.key.algorithm, r.key.preset, r.key.terminal_mode) == ln], key=xof)
            xs = (np.array([xof(r) for r in lrows], dtype=float)
                  + (0.07 * (i - (len(panel_lines) - 1) / 2) if baseline is None else 0.0))
            m = np.array([r.mean[0] for r in lrows])
            lo = np.array([r.mean[1] if math.isfinite(r.mean[1]) else r.mean[0] for r in lrows])
            hi = np.array([r.mean[2] if math.isfinite(r.mean[2]) else r.mean[0] for r in lrows])
            marker, ls = style[ln]
            c = greys[lines_all.index(ln) % len(greys)] if baseline is None else algo_col[(ln[0], lrows[0].key.shift)]
            label = None if baseline is not None else _tex(f"{ln[0]} · {ln[2]}")
            ax.errorbar(xs, m, yerr=[m - lo, hi - m], color=c, ls=ls if baseline is None else "none", lw=1.2,
                        capsize=2, elinewidth=0.9, label=label, zorder=2)
            for x, r, mv in zip(xs, lrows, m):
                ax.scatter([x], [mv], marker=marker, s=36, color=colours[r.key.shift], edgecolor=c, zorder=3)
            base = next((r for r in lrows if _is_base_row(r.key, baseline)), None)
            if base is not None and baseline is None:
                ax.axhline(base.mean[0], color=c, ls=(0, (2, 3)), lw=0.8, zorder=1)
        if baseline is not None:
            base = next((r for r in trows if _is_base_row(r.key, baseline)), None)
            if base is not None:
                ax.axhline(base.mean[0], color="black", ls=(0, (2, 3)), lw=0.8, label=f"{_tex(baseline)} b = 0")
        ax.set_xticks(range(len(ticklabels)), [_tex(t) for t in ticklabels])
        if baseline is not None:  # "algorithm[overrides]\nshift" labels: slanted, or long names overlap
            plt.setp(ax.get_xticklabels(), rotation=25, ha="right", rotation_mode="anchor", fontsize=8)
        ax.set_xlabel("reward shift b" if baseline is None else "algorithm and shift")
        ax.set_ylabel(("normalized score" if trows[0].metric == "normalized" else "return") + " (mean, 95% t CI)")
        ax.set_title(_tex(task))
        ax.grid(axis="y", alpha=0.3)
        # a legend wherever a panel has a line no earlier legend named (one algorithm on some tasks only)
        labels = set(ax.get_legend_handles_labels()[1])
        if not labels <= legend_labels:
            ax.legend(loc="best", frameon=False, fontsize=8)
            legend_labels |= labels
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.suptitle("Final score per task and shift (dashed: the line's b = 0 mean)" if baseline is None else
                 f"Final score per task (dashed: {_tex(baseline)} b = 0)", fontsize=10)
    fig.tight_layout()
    _save_fig(fig, path)


def _agg_groups(aggs: Sequence[Aggregate]) -> dict[tuple[str, str, str, str], list[Aggregate]]:
    groups: dict[tuple[str, str, str, str], list[Aggregate]] = defaultdict(list)
    for a in aggs:
        groups[(a.scale, a.algorithm, a.preset, a.terminal_mode)].append(a)
    return groups


def plot_aggregates(aggs: Sequence[Aggregate], path: Path, *, baseline: str | None = None,
                    colours: Mapping[str, object] | None = None) -> None:
    """rliable-style interval plot: a row of panels per (scale, algorithm, preset, terminal mode)
    -- or per (scale, terminal mode) when algorithms are compared -- one panel per estimator."""
    plt = _plt()
    colours = colours or shift_colours([a.shift for a in aggs])
    lcol = line_colours([(a.algorithm, a.shift) for a in aggs], baseline, colours)
    if baseline is None:
        groups = _agg_groups(aggs)
        label = lambda a: _tex(a.shift)  # noqa: E731
    else:
        groups = defaultdict(list)
        for a in aggs:
            groups[(a.scale, "", a.preset, a.terminal_mode)].append(a)
        label = lambda a: _tex(f"{a.algorithm} {a.shift}")  # noqa: E731
    metrics = [("IQM", lambda a: a.iqm), ("mean", lambda a: a.mean),
               ("optimality gap (lower is better)", lambda a: a.gap),
               ("P(>0)" if baseline is None else f"P(>{baseline} b = 0)", lambda a: a.p_improve)]
    n = len(groups)
    ratios = [0.28 * len(g) + 1.3 for g in groups.values()]
    height = sum(ratios) + 0.5
    fig, axes = plt.subplots(n, 4, figsize=(13, height), squeeze=False, gridspec_kw={"height_ratios": ratios})
    for r, (gkey, grp) in enumerate(groups.items()):
        if baseline is None:
            grp = sorted(grp, key=lambda a: (math.inf if shift_value(a.shift) is None else shift_value(a.shift),
                                             a.shift))
        else:
            grp = sorted(grp, key=lambda a: (a.algorithm != baseline, a.algorithm, a.shift))
        y = np.arange(len(grp))[::-1]
        scale, algo, preset, mode = gkey
        ntasks = max(len(a.tasks) for a in grp)
        for c, (mname, get) in enumerate(metrics):
            ax = axes[r, c]
            drawn = 0
            for yi, a in zip(y, grp):
                t = get(a)
                if t is None:
                    continue
                drawn += 1
                ax.errorbar([t[0]], [yi], xerr=[[t[0] - t[1]], [t[2] - t[0]]], fmt="o",
                            color=lcol[(a.algorithm, a.shift)], capsize=3, ms=5)
            if c == 2 and not drawn:
                ax.text(0.5, 0.5, "not defined on this scale\n(no expert score)", ha="center", va="center",
                        transform=ax.transAxes, color="grey")
                ax.set_xticks([])
            if c == 3:
                ax.axvline(0.5, color="grey", ls=":", lw=0.8)
                ax.set_xlim(-0.03, 1.03)
            ax.set_yticks(y, [label(a) for a in grp] if c == 0 else [])
            ax.set_ylim(-0.7, len(grp) - 0.3)
            ax.grid(axis="x", alpha=0.3)
            ax.set_xlabel(mname, fontsize=8)
        head = " · ".join(x for x in (algo, mode) if x)
        axes[r, 0].set_title(_tex(f"{head} · {scale}, {ntasks} task{'s' if ntasks > 1 else ''}"), loc="left",
                             fontsize=9, fontweight="bold")
    fig.suptitle("Aggregates across tasks (95% stratified-bootstrap intervals)", fontsize=10)
    fig.tight_layout()
    _save_fig(fig, path)


def plot_profiles(aggs: Sequence[Aggregate], path: Path, *, baseline: str | None = None,
                  colours: Mapping[str, object] | None = None) -> None:
    """Performance profiles (fraction of runs with score > tau, averaged over tasks) with 95%
    stratified-bootstrap bands: a panel per (scale, algorithm, preset, terminal mode) with a line
    per shift, or with ``baseline`` a panel per (scale, preset, terminal mode) with a line per algorithm."""
    plt = _plt()
    colours = colours or shift_colours([a.shift for a in aggs])
    lcol = line_colours([(a.algorithm, a.shift) for a in aggs], baseline, colours)
    groups: dict[tuple[str, str, str, str], list[Aggregate]] = defaultdict(list)
    for a in aggs:
        groups[(a.scale, a.algorithm if baseline is None else "", a.preset, a.terminal_mode)].append(a)
    n = len(groups)
    cols = min(4, n)
    nrows = math.ceil(n / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(max(4.8, 3.6 * cols), 3.0 * nrows + 0.4), squeeze=False)
    for ax, (gkey, grp) in zip(axes.flat, groups.items()):
        allv = np.concatenate([s for a in grp for s in a.strata])
        lo_v, hi_v = float(allv.min()), float(allv.max())
        pad = 0.02 * (hi_v - lo_v) if hi_v > lo_v else max(1.0, 0.05 * abs(lo_v))  # all runs equal: a visible step
        taus = np.linspace(lo_v - pad, hi_v + pad, 101)
        ax.ticklabel_format(axis="x", useOffset=False)
        if baseline is None:
            grp = sorted(grp, key=lambda a: (math.inf if shift_value(a.shift) is None else shift_value(a.shift),
                                             a.shift))
        else:
            grp = sorted(grp, key=lambda a: (a.algorithm != baseline, a.algorithm, a.shift))
        for a in grp:
            prof, lo, hi = stats.performance_profile(list(a.strata), taus, reps=500)
            c = lcol[(a.algorithm, a.shift)]
            ax.plot(taus, prof, color=c, label=_tex(a.shift if baseline is None else f"{a.algorithm} {a.shift}"),
                    lw=1.4)
            ax.fill_between(taus, lo, hi, color=c, alpha=0.12, lw=0)
        scale, algo, preset, mode = gkey
        ntasks = max(len(a.tasks) for a in grp)
        ax.set_title(_tex(" · ".join(x for x in (algo, mode) if x) + f" · {ntasks} task{'s' if ntasks > 1 else ''}"))
        ax.set_xlabel(("return" if scale.endswith(" return") and scale != "MiniGrid return" else _tex(scale)) + " τ")
        ax.set_ylabel("fraction of runs > τ")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(title="shift" if baseline is None else None, frameon=False)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.suptitle("Performance profiles (95% stratified-bootstrap bands)", fontsize=10)
    fig.tight_layout()
    _save_fig(fig, path)


def _train_curve(rec: RunRecord, bins: int = 10) -> list[tuple[int, float]]:
    """Mean raw return of the training episodes ending in each tenth of the run's env steps."""
    total = max(1, int(rec.env_steps))
    out = []
    for b in range(bins):
        lo, hi = total * b / bins, total * (b + 1) / bins
        eps = [e.episode_return for e in rec.train_episodes if lo < e.step <= hi]
        if eps:
            out.append((int(hi), float(np.mean(eps))))
    return out


def plot_curves(records: Sequence[RunRecord], path: Path, baseline: str | None = None, *, metric: str = "eval",
                colours: Mapping[str, object] | None = None) -> None:
    """One panel per comparison group (as in the tables), a line per shift (the shift's colour),
    or per algorithm and shift when algorithms are compared against ``baseline`` (line style per
    algorithm). Bands: 95% Student-t intervals over seeds, as in the tables."""
    plt = _plt()
    by_group: dict[tuple[str, ...], dict[tuple[str, str], list[list[tuple[int, float]]]]] = defaultdict(
        lambda: defaultdict(list))
    online: dict[tuple[str, ...], bool] = {}
    scale_of: dict[tuple[str, ...], str] = {}
    variants = variant_fields(records)
    for rec in records:
        if rec.status != "completed":
            continue
        if metric == "train":
            pts = _train_curve(rec)
        else:
            pts = [(p.step, _score_of_point(p, rec)) for p in rec.curve]
        if not pts:
            continue
        k = row_key(rec, variants)
        g = compare_group(k, baseline)
        by_group[g][(k.algorithm, k.shift)].append(pts)
        online[g] = online.get(g, True) and rec.kind == "online"
        scale_of[g] = "normalized score" if (metric == "eval" and rec.references) else "raw return"
    if not by_group:
        return
    colours = colours or shift_colours([s for lines in by_group.values() for _, s in lines])
    algos = sorted({a for lines in by_group.values() for a, _ in lines})
    lcol = line_colours([al for lines in by_group.values() for al in lines], baseline, colours)
    per_algo = baseline is not None and len({al for lines in by_group.values() for al in lines}) == len(algos)
    n = len(by_group)
    cols = min(4, n)
    nrows = math.ceil(n / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.9 * cols, 3.1 * nrows), squeeze=False)  # height: below
    handles: dict[str, object] = {}
    for ax, (group, lines) in zip(axes.flat, sorted(by_group.items())):
        seen = [v for runs in lines.values() for pts in runs for _, v in pts]
        order = sorted(lines, key=lambda al: (al[0] != baseline, al[0], math.inf if shift_value(al[1]) is None
                                              else shift_value(al[1]), al[1]))
        for algo, shift in order:
            runs = lines[(algo, shift)]
            steps = sorted({s for pts in runs for s, _ in pts})
            m, lo, hi = [], [], []
            for s in steps:
                t = stats.t_interval(np.array([v for pts in runs for st, v in pts if st == s]))
                m.append(t[0])
                lo.append(t[1] if math.isfinite(t[1]) else t[0])
                hi.append(t[2] if math.isfinite(t[2]) else t[0])
            ls = _STYLES[algos.index(algo) % len(_STYLES)] if baseline is not None and not per_algo else "-"
            label = _tex(f"b = {shift}" if baseline is None else f"{algo} {shift}")
            ax.plot(steps, m, marker="o", ms=3, color=lcol[(algo, shift)], ls=ls, label=label, lw=1.3)
            ax.fill_between(steps, lo, hi, color=lcol[(algo, shift)], alpha=0.08, lw=0)
            handles.setdefault(label, ax.lines[-1])
        title = " · ".join(group[:-2]) + f"\npreset {group[-2]} · {group[-1]}"
        ax.set_title(_tex(title.split("\n")[0]) + "\n" + _tex(title.split("\n")[1]), fontsize=8)
        ax.set_xlabel("environment step" if online.get(group) else "update step")
        what = "training-episode return" if metric == "train" else scale_of[group]
        ax.set_ylabel(f"{what}\n(mean, 95% t CI over seeds)", fontsize=8)
        # The axis spans the runs' own scores: with 2-3 seeds a t interval is many times wider than
        # the data (t = 12.7 at n = 2) and would flatten every curve; beyond them it is cut off.
        lo_y, hi_y = min(seen), max(seen)
        pad = 0.05 * (hi_y - lo_y) or 0.05 * max(1.0, abs(hi_y))
        ax.set_ylim(lo_y - pad, hi_y + pad)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    # one legend for the figure: a line means the same shift (colour) in every panel
    # as many columns as fit the figure's width (about 0.07 in per character at 8 pt, plus the marker)
    width = fig.get_size_inches()[0]
    longest = max(len(str(k)) for k in handles)
    ncol = max(1, min(8, len(handles), int(width // (0.07 * longest + 0.6))))
    legend_in = 0.1 + 0.2 * math.ceil(len(handles) / ncol)  # the legend's rows, in inches
    height = 3.1 * nrows + 0.2 + legend_in
    fig.set_size_inches(width, height)
    fig.legend(list(handles.values()), list(handles), loc="upper center", ncol=ncol, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - legend_in / height))
    _save_fig(fig, path)


def _score_of_point(p: EvalPoint, rec: RunRecord) -> float:
    """A curve point's score, recomputed from its raw mean return like the tables'."""
    raw = float(p.mean_return)
    refs = rec.references
    if refs and refs.get("min_score") is not None and refs.get("max_score") is not None:
        lo, hi = float(refs["min_score"]), float(refs["max_score"])
        if hi != lo:
            return 100.0 * (raw - lo) / (hi - lo)
    return raw


def _save_fig(fig: object, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=100, format="png")  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]


# -- regression check -------------------------------------------------------------------
def read_reference(ref_dir: str | Path) -> tuple[dict[RowKey, dict[str, str]], str]:
    """The reference rows and the metric (``eval``/``train``) the reference leaderboard used."""
    path = Path(ref_dir)
    if path.is_dir():
        path = path / "leaderboard.csv"
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise LeaderboardError(f"{path}: no reference leaderboard (expected a leaderboard.csv)") from None
    reader = csv.DictReader(io.StringIO(text))
    missing = [f for f in ("task", "algorithm", "preset", "terminal_mode", "shift", "mean", "mean_lo", "mean_hi")
               if f not in (reader.fieldnames or [])]
    if missing:
        raise LeaderboardError(f"{path}: field '{missing[0]}' missing from the header")
    out = {}
    metrics = set()
    for n, line in enumerate(reader, start=2):
        for name in ("mean", "mean_lo", "mean_hi"):
            if name != "mean" and line[name] in ("", None):
                continue  # a one-seed row has no interval
            try:
                float(line[name])
            except (TypeError, ValueError):
                raise LeaderboardError(f"{path}: line {n}: {name} must be a number, got {line[name]!r}") from None
        metrics.add(line.get("score_from") or "eval")
        out[RowKey(line["task"], line["algorithm"], line["preset"], line["terminal_mode"], line["shift"])] = line
    if len(metrics) > 1 or not metrics <= set(METRICS):
        raise LeaderboardError(f"{path}: field score_from must be one of {METRICS} and the same on every line, "
                               f"got {sorted(metrics)}")
    return out, (metrics.pop() if metrics else "eval")


@dataclass(frozen=True)
class CheckResult:
    key: RowKey
    status: str  # ok | regressed | improved | differs | missing | new
    value: float | None
    lo: float | None
    hi: float | None
    detail: str = ""

    def line(self) -> str:
        k = self.key
        name = f"{k.task} {k.algorithm} preset={k.preset} mode={k.terminal_mode} shift={k.shift}"
        extra = f"; {self.detail}" if self.detail else ""
        if self.value is None:
            return f"{self.status.upper():9s} {name}{extra}"
        if self.lo is None or self.hi is None:
            return f"{self.status.upper():9s} {name}: mean {self.value:.6g} (no reference row){extra}"
        return (f"{self.status.upper():9s} {name}: mean {self.value:.6g}, reference interval "
                f"[{self.lo:.6g}, {self.hi:.6g}]{extra}")


@dataclass(frozen=True)
class CheckReport:
    results: list[CheckResult]
    problems: list[str]
    """Reasons the check cannot pass whatever the rows say (nothing to compare)."""
    metric: str = "eval"


def check(records: Sequence[RunRecord], ref_dir: str | Path, *, exact: bool = False,
          sources: Sequence[str] | None = None) -> CheckReport:
    """Compare each row's mean with the reference row's interval (and, with ``exact``, every
    seed's score with the reference's), scoring runs with the reference's metric."""
    ref, metric = read_reference(ref_dir)
    problems: list[str] = []
    if not records:
        return CheckReport([], ["no run records in RESULTS: nothing to compare"], metric)
    rows, skipped = build_rows(records, reps=200, metric=metric, sources=sources)
    if not rows:
        return CheckReport([], [f"all {len(records)} run records are failed or incomplete: nothing to compare"], metric)
    results = []
    seen = set()
    for row in rows:
        seen.add(row.key)
        line = ref.get(row.key)
        if line is None:
            results.append(CheckResult(row.key, "new", row.mean[0], None, None))
            continue
        mean = float(line["mean"])
        lo = float(line["mean_lo"]) if line["mean_lo"] not in ("", None) else mean
        hi = float(line["mean_hi"]) if line["mean_hi"] not in ("", None) else mean
        v = float(_r(row.mean[0]))  # at the CSV's precision: a row equal to its own reference is "ok"
        status = "regressed" if v < lo else ("improved" if v > hi else "ok")
        detail = ""
        if exact:
            ref_seeds = [int(s) for s in (line.get("seed_list") or "").split()]
            ref_scores = [float(s) for s in (line.get("scores") or "").split()]
            if not ref_scores or len(ref_scores) != len(ref_seeds):
                raise LeaderboardError(f"{ref_dir}: row {row.key} has no per-seed scores (needed for an exact check)")
            want = dict(zip(ref_seeds, ref_scores))
            got = dict(zip(row.seeds, (float(s) for s in row.scores)))
            if set(want) != set(got):
                detail = f"seeds {sorted(got)} vs reference seeds {sorted(want)}"
            else:
                diff = [s for s in sorted(want) if got[s] != want[s]]
                if diff:
                    s = diff[0]
                    detail = f"seed {s}: {got[s]!r} vs reference {want[s]!r} ({len(diff)} of {len(want)} seeds differ)"
            if detail and status == "ok":
                status = "differs"
        results.append(CheckResult(row.key, status, v, lo, hi, detail))
    for key in ref:
        if key not in seen:
            results.append(CheckResult(key, "missing", None, None, None))
    if exact and any(r.status == "differs" for r in results):
        hint = _kind_hint(ref_dir, records)
        results = [dataclasses.replace(r, detail=r.detail + hint) if r.status == "differs" else r for r in results]
    if not any(r.status not in ("new", "missing") for r in results):
        problems.append(f"none of the {len(rows)} rows of RESULTS matches one of the {len(ref)} reference rows "
                        "(task, algorithm, preset, terminal mode and shift must all agree)")
    return CheckReport(results, problems, metric)


def _kind_hint(ref_dir: str | Path, records: Sequence[RunRecord]) -> str:
    """Where the runs and the reference ran on different kinds of host (vendor, CPU family and
    SIMD dispatch level, :func:`offshift.records.host_kind`), say so: float32 kernels round
    differently on each, and training amplifies the difference, so exact agreement needs a host
    of the reference's kind."""
    def kinds(recs: Iterable[RunRecord]) -> list[str]:
        return sorted({host_kind(r.machine) for r in recs})

    path = Path(ref_dir)
    ref_results = (path if path.is_dir() else path.parent) / "results"
    try:
        ref_kinds = kinds(load_records([ref_results])) if ref_results.is_dir() else ["unrecorded"]
    except OffshiftError:
        ref_kinds = ["unrecorded"]
    mine = kinds(records)
    if ref_kinds == mine and "unrecorded" not in mine:
        return ""
    return (f"; host of the runs {' / '.join(mine)}, of the reference {' / '.join(ref_kinds)}: float32 runs agree "
            "exactly only between hosts of one kind (CPU vendor and family, torch.backends.cpu.get_cpu_capability())")


def load_with_sources(paths: Sequence[str | Path]) -> tuple[list[RunRecord], list[str]]:
    """Every ``*.json`` run record under the given files or folders (as :func:`offshift.records.load_records`),
    with the file each came from, for error messages."""
    files = record_files(paths)
    return [RunRecord.load(f) for f in files], [str(f) for f in files]
