"""Leaderboards from run records only: tables with honest intervals, plots, regression checks.

A row is one (task, algorithm, preset, terminal mode, shift) cell; its runs are the seeds.
The score of a run is its final normalized score (``100*(R - ref_min)/(ref_max - ref_min)``)
when the record has references, else its final raw return (the ``metric`` column says
which). For every row: mean and IQM with 95% stratified-bootstrap percentile intervals,
and the probability that the row's shift improves on b = 0 in the same (task, algorithm,
preset, terminal mode) group, with its interval (:mod:`offshift.stats`).

With ``baseline=ALGO`` (``offshift leaderboard --baseline td3``) algorithms are compared
instead: the tables group by (task, preset, terminal mode), and ``P(>base)`` is the
probability that a run of the row beats a run of ALGO at b = 0 on the same task -- the
question of the online comparisons (does RRS beat TD3 and the ensembles?).

``check`` is the regression test: a row whose mean falls below the reference row's lower
interval bound has regressed (exit 1).
"""

from __future__ import annotations

import csv
import io
import math
import platform
import shlex
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from offshift import stats
from offshift.atomic import atomic_path, write_text_atomic
from offshift.errors import OffshiftError
from offshift.records import RunRecord, code_version, now_iso

CSV_FIELDS = (
    "task",
    "algorithm",
    "preset",
    "terminal_mode",
    "shift",
    "metric",
    "seeds",
    "seed_list",
    "mean",
    "mean_lo",
    "mean_hi",
    "iqm",
    "iqm_lo",
    "iqm_hi",
    "p_improve",
    "p_improve_lo",
    "p_improve_hi",
    "raw_return_mean",
    "steps",
    "compared_with",
)
BOOTSTRAP_REPS = 10_000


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


def task_name(rec: RunRecord) -> str:
    if rec.dataset is not None and rec.dataset.dataset_id:
        return rec.dataset.dataset_id
    return rec.env_id


def row_key(rec: RunRecord) -> RowKey:
    return RowKey(task_name(rec), rec.algorithm, rec.preset or "-", rec.terminal_mode, shift_label(rec))


def run_score(rec: RunRecord) -> tuple[float, str] | None:
    """(score, metric) of a completed run, None for runs that did not complete."""
    if rec.status != "completed" or rec.final is None:
        return None
    if rec.final.normalized_score is not None:
        return float(rec.final.normalized_score), "normalized"
    return float(rec.final.mean_return), "raw_return"


@dataclass(frozen=True)
class Row:
    key: RowKey
    metric: str
    seeds: tuple[int, ...]
    scores: np.ndarray
    raw_returns: np.ndarray
    steps: int
    mean: tuple[float, float, float]
    iqm: tuple[float, float, float]
    p_improve: tuple[float, float, float] | None
    compared_with: str = "b=0"
    """What ``p_improve`` compares against: ``b=0`` of the same algorithm, or ``ALGO b=0``."""

    def as_csv(self) -> dict[str, object]:
        k = self.key
        p = self.p_improve
        return {
            "task": k.task,
            "algorithm": k.algorithm,
            "preset": k.preset,
            "terminal_mode": k.terminal_mode,
            "shift": k.shift,
            "metric": self.metric,
            "seeds": len(self.seeds),
            "seed_list": " ".join(map(str, self.seeds)),
            "mean": _r(self.mean[0]),
            "mean_lo": _r(self.mean[1]),
            "mean_hi": _r(self.mean[2]),
            "iqm": _r(self.iqm[0]),
            "iqm_lo": _r(self.iqm[1]),
            "iqm_hi": _r(self.iqm[2]),
            "p_improve": "" if p is None else _r(p[0], 3),
            "p_improve_lo": "" if p is None else _r(p[1], 3),
            "p_improve_hi": "" if p is None else _r(p[2], 3),
            "raw_return_mean": _r(float(self.raw_returns.mean())),
            "steps": self.steps,
            "compared_with": self.compared_with,
        }


def _r(x: float, nd: int = 2) -> float:
    return round(float(x), nd)


def _is_baseline(label: str) -> bool:
    return label in ("0", "0 (init)")


def compare_group(key: RowKey, baseline: str | None = None) -> tuple[str, ...]:
    """The rows a row is compared with: its (task, algorithm, preset, mode) group, or with a
    baseline algorithm every algorithm on the same (task, preset, mode)."""
    return key.group if baseline is None else (key.task, key.preset, key.terminal_mode)


def _is_base_row(key: RowKey, baseline: str | None) -> bool:
    return _is_baseline(key.shift) and (baseline is None or key.algorithm == baseline)


def build_rows(records: Sequence[RunRecord], *, reps: int = BOOTSTRAP_REPS,
               baseline: str | None = None) -> tuple[list[Row], list[RunRecord]]:
    """Aggregate completed records into rows; also return the records left out (not completed).

    ``baseline``: an algorithm whose b = 0 row every row of the same task is compared with.
    """
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise LeaderboardError(f"--reps (bootstrap replicates) must be an integer >= 1, got {reps!r}")
    cells: dict[RowKey, list[RunRecord]] = defaultdict(list)
    skipped: list[RunRecord] = []
    for rec in records:
        if run_score(rec) is None:
            skipped.append(rec)
        else:
            cells[row_key(rec)].append(rec)
    rows: list[Row] = []
    scores_of: dict[RowKey, np.ndarray] = {}
    for key, recs in cells.items():
        recs = sorted(recs, key=lambda r: r.seed)
        metrics = {run_score(r)[1] for r in recs}  # type: ignore[index]
        if len(metrics) > 1:
            raise LeaderboardError(f"row {key}: some runs have normalized scores and some only raw returns")
        seen = [r.seed for r in recs]
        if len(set(seen)) != len(seen):
            dup = sorted({s for s in seen if seen.count(s) > 1})
            raise LeaderboardError(f"row {key}: seed(s) {dup} appear in more than one run record")
        scores_of[key] = np.array([run_score(r)[0] for r in recs])  # type: ignore[index]
    for key, recs in sorted(cells.items(), key=lambda kv: _sort_key(kv[0])):
        recs = sorted(recs, key=lambda r: r.seed)
        scores = scores_of[key]
        base_key = next((k for k in scores_of if compare_group(k, baseline) == compare_group(key, baseline)
                         and _is_base_row(k, baseline)), None)
        p_imp = None
        if base_key is not None and base_key != key:
            p_imp = stats.probability_of_improvement_ci([scores], [scores_of[base_key]], reps=min(reps, 2000))
        rows.append(
            Row(
                key=key,
                metric=run_score(recs[0])[1],  # type: ignore[index]
                seeds=tuple(r.seed for r in recs),
                scores=scores,
                raw_returns=np.array([r.final.mean_return for r in recs]),  # type: ignore[union-attr]
                steps=max(r.steps_done for r in recs),
                mean=stats.stratified_bootstrap([scores], stats.STATISTICS["mean"], reps=reps),
                iqm=stats.stratified_bootstrap([scores], stats.STATISTICS["iqm"], reps=reps),
                p_improve=p_imp,
                compared_with="b=0" if baseline is None else f"{baseline} b=0",
            )
        )
    if baseline is not None and not any(_is_base_row(r.key, baseline) for r in rows):
        have = ", ".join(sorted({r.key.algorithm for r in rows}))
        raise LeaderboardError(f"--baseline {baseline}: no completed b = 0 run of that algorithm (algorithms: {have})")
    return rows, skipped


def _sort_key(k: RowKey) -> tuple:
    try:
        num = float(k.shift.split(",")[-1].split(" ")[0])
    except ValueError:
        num = math.inf
    return (k.task, k.algorithm, k.preset, k.terminal_mode, num, k.shift)


# -- writing ----------------------------------------------------------------------------
def rows_csv(rows: Iterable[Row]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow(row.as_csv())
    return buf.getvalue()


def _decimals(values: Iterable[float]) -> int:
    """Decimals that keep about three significant digits of a table's largest value (1 to 3).

    Normalized scores (tens) get one decimal; MiniGrid's returns in [0, 1] get two or three,
    where one would print 0.96 and 0.99 both as 1.0.
    """
    finite = [abs(v) for v in values if math.isfinite(v) and v != 0]
    if not finite:
        return 1
    return min(3, max(1, 2 - math.floor(math.log10(max(finite)))))


def _fmt_ci(t: tuple[float, float, float], decimals: int = 1) -> str:
    return f"{t[0]:.{decimals}f} [{t[1]:.{decimals}f}, {t[2]:.{decimals}f}]"


def rows_markdown(rows: Sequence[Row], *, title: str, header: Mapping[str, str], summary: str | None = None,
                  baseline: str | None = None) -> str:
    out = [f"# {title}", ""]
    for k, v in header.items():
        out.append(f"- **{k}**: {v}")
    out.append("")
    if summary:
        out += [summary, ""]
    out += [
        "Score: final normalized score `100*(R - ref_min)/(ref_max - ref_min)` of the raw environment "
        "return (or the raw return where the metric says so), one value per seed. Intervals are 95% "
        "stratified-bootstrap percentile intervals; "
        + ("`P(>0)` is the probability that a run with this shift beats a run with b = 0 in the same group "
           "(0.5 = no difference)." if baseline is None else
           f"`P(>base)` is the probability that a run of this row beats a run of {baseline} with b = 0 on the "
           "same task (0.5 = no difference)."),
        "",
    ]
    groups: dict[tuple[str, ...], list[Row]] = defaultdict(list)
    for row in rows:
        groups[compare_group(row.key, baseline)].append(row)
    p_head = "P(>0)" if baseline is None else "P(>base)"
    for group, grp in groups.items():
        if baseline is None:
            task, algo, preset, mode = group
            out += [f"## {task} · {algo} · preset {preset} · terminal mode {mode}", "",
                    f"| shift | seeds | mean | IQM | {p_head} | raw return | metric |", "|---|---|---|---|---|---|---|"]
        else:
            task, preset, mode = group
            out += [f"## {task} · preset {preset} · terminal mode {mode}", "",
                    f"| algorithm | shift | seeds | mean | IQM | {p_head} | raw return | metric |",
                    "|---|---|---|---|---|---|---|---|"]
        best = max(grp, key=lambda r: r.iqm[0])
        d = _decimals([v for r in grp for v in (*r.mean, *r.iqm)])
        dr = _decimals([float(r.raw_returns.mean()) for r in grp])
        for row in grp:
            p = "—" if row.p_improve is None else _fmt_ci(row.p_improve, 2)
            cells = [row.key.shift] if baseline is None else [row.key.algorithm, row.key.shift]
            if row is best and len(grp) > 1:
                cells = [f"**{c}**" for c in cells]
            out.append(
                f"| {' | '.join(cells)} | {len(row.seeds)} | {_fmt_ci(row.mean, d)} | {_fmt_ci(row.iqm, d)} | {p} | "
                f"{row.raw_returns.mean():.{dr}f} | {row.metric} |"
            )
        out.append("")
        out.append(verdict(grp, baseline))
        out.append("")
    return "\n".join(out)


MIN_SEEDS_TO_JUDGE = 2
"""A row is called better or worse than its baseline only when both have at least this many seeds."""


def verdict(grp: Sequence[Row], baseline: str | None = None) -> str:
    """One plain sentence per group: which rows beat the baseline with intervals that exclude 0.5."""
    base = next((r for r in grp if _is_base_row(r.key, baseline)), None)
    what = "b = 0" if baseline is None else f"{baseline} (b = 0)"
    if base is None:
        return f"No {what} row in this group, so nothing is compared against the baseline."
    name = (lambda r: r.key.shift) if baseline is None else (lambda r: f"{r.key.algorithm} {r.key.shift}")
    # One seed on either side gives a bootstrap interval of a single point: no evidence either way.
    compared = [r for r in grp if r.p_improve is not None]
    enough = {id(r): min(len(r.seeds), len(base.seeds)) >= MIN_SEEDS_TO_JUDGE for r in compared}
    judged = [r for r in compared if enough[id(r)]]
    unjudged = [name(r) for r in compared if not enough[id(r)]]
    better = [name(r) for r in judged if r.p_improve[1] > 0.5]
    worse = [name(r) for r in judged if r.p_improve[2] < 0.5]
    p_head = "P(>0)" if baseline is None else "P(>base)"
    parts = []
    if unjudged:
        parts.append(f"Not judged (fewer than {MIN_SEEDS_TO_JUDGE} seeds here or in the baseline): {', '.join(unjudged)}.")
    parts.append(f"Better than {what} ({p_head} interval above 0.5): {', '.join(better) or 'none'}.")
    parts.append(f"Worse (interval below 0.5): {', '.join(worse) or 'none'}.")
    parts.append(f"Others are not distinguishable from {what} with these seeds.")
    return " ".join(parts)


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
) -> list[Row]:
    """Write ``leaderboard.md``, ``leaderboard.csv`` and PNG plots under ``out_dir``."""
    if not records:
        raise LeaderboardError("no run records found")
    rows, skipped = build_rows(records, reps=reps, baseline=baseline)
    if not rows:
        raise LeaderboardError(f"none of the {len(records)} run records is a completed run")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise LeaderboardError(f"{out_dir}: not a folder (--out names the folder to write the leaderboard in)")
    out_dir.mkdir(parents=True, exist_ok=True)
    commits = sorted({(r.code.commit or "unknown")[:12] + ("+dirty" if r.code.dirty else "") for r in records if r.code})
    seeds = sorted({r.seed for r in records})
    cv = code_version()
    header = {
        "command": f"`{command or shlex.join(['offshift', *sys.argv[1:]])}`",
        "made by offshift": f"{cv.version} at commit {(cv.commit or 'unknown')[:12]}{' (dirty tree)' if cv.dirty else ''}",
        "runs' code": ", ".join(commits) or "unknown",
        "runs' commands": "; ".join(sorted({f"`{r.command}`" for r in records if r.command})[:5]) or "unknown",
        "seeds": " ".join(map(str, seeds)),
        "date": now_iso(),
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
        "records": f"{len(records)} read, {len(records) - len(skipped)} completed, {len(skipped)} left out (failed/interrupted/running)",
    }
    write_text_atomic(out_dir / "leaderboard.csv", rows_csv(rows))
    write_text_atomic(out_dir / "leaderboard.md", rows_markdown(rows, title=title, header=header, summary=summary,
                                                                     baseline=baseline))
    if plots:
        plot_intervals(rows, out_dir / "intervals.png")
        plot_curves(records, out_dir / "curves.png", baseline=baseline)
    return rows


def plot_intervals(rows: Sequence[Row], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{r.key.task} {r.key.algorithm} {r.key.terminal_mode} {r.key.shift}" for r in rows]
    fig, ax = plt.subplots(figsize=(8, 0.32 * len(rows) + 1.2))
    y = np.arange(len(rows))[::-1]
    iqm = np.array([r.iqm[0] for r in rows])
    lo = np.array([r.iqm[1] for r in rows])
    hi = np.array([r.iqm[2] for r in rows])
    ax.errorbar(iqm, y, xerr=[iqm - lo, hi - iqm], fmt="o", capsize=3)
    ax.set_yticks(y, labels, fontsize=7)
    ax.set_xlabel(f"IQM of final {rows[0].metric} score (95% bootstrap CI)")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    _save_fig(fig, path)


def plot_curves(records: Sequence[RunRecord], path: Path, baseline: str | None = None) -> None:
    """One panel per comparison group (as in the tables), one line per shift, or per
    algorithm and shift when algorithms are compared against ``baseline``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_group: dict[tuple[str, ...], dict[str, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))  # group -> line -> runs
    for rec in records:
        if rec.curve:
            k = row_key(rec)
            line = f"b={k.shift}" if baseline is None else f"{k.algorithm} b={k.shift}"
            by_group[compare_group(k, baseline)][line].append(rec)
    if not by_group:
        return
    n = len(by_group)
    cols = min(3, n)
    rows_n = math.ceil(n / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.2 * cols, 3.2 * rows_n), squeeze=False)
    for ax, (group, lines) in zip(axes.flat, sorted(by_group.items())):
        for label, recs in sorted(lines.items()):
            steps = sorted({p.step for r in recs for p in r.curve})
            vals = []
            for s in steps:
                pts = [_score_of_point(p) for r in recs for p in r.curve if p.step == s]
                vals.append((np.mean(pts), np.std(pts) / max(1, math.sqrt(len(pts)))))
            m = np.array([v[0] for v in vals])
            se = np.array([v[1] for v in vals])
            ax.plot(steps, m, marker="o", markersize=3, label=label)
            ax.fill_between(steps, m - se, m + se, alpha=0.2)
        ax.set_title(" · ".join(group[:-2]) + f"\npreset {group[-2]} · {group[-1]}", fontsize=8)
        online = all(r.kind == "online" for recs in lines.values() for r in recs)
        ax.set_xlabel("environment step" if online else "update step", fontsize=8)
        ax.set_ylabel("score (mean ± s.e. over seeds)", fontsize=8)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    _save_fig(fig, path)


def _score_of_point(p: object) -> float:
    ns = getattr(p, "normalized_score")
    return float(ns) if ns is not None else float(getattr(p, "mean_return"))


def _save_fig(fig: object, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=110, format="png")  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]


# -- regression check -------------------------------------------------------------------
def read_reference(ref_dir: str | Path) -> dict[RowKey, dict[str, str]]:
    path = Path(ref_dir)
    if path.is_dir():
        path = path / "leaderboard.csv"
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise LeaderboardError(f"{path}: no reference leaderboard (expected a leaderboard.csv)") from None
    reader = csv.DictReader(io.StringIO(text))
    missing = [f for f in ("task", "algorithm", "preset", "terminal_mode", "shift", "mean", "mean_lo", "mean_hi") if f not in (reader.fieldnames or [])]
    if missing:
        raise LeaderboardError(f"{path}: field '{missing[0]}' missing from the header")
    out = {}
    for n, line in enumerate(reader, start=2):
        for name in ("mean_lo", "mean_hi"):
            try:
                float(line[name])
            except (TypeError, ValueError):
                raise LeaderboardError(f"{path}: line {n}: {name} must be a number, got {line[name]!r}") from None
        out[RowKey(line["task"], line["algorithm"], line["preset"], line["terminal_mode"], line["shift"])] = line
    return out


@dataclass(frozen=True)
class CheckResult:
    key: RowKey
    status: str  # ok | regressed | improved | missing | new
    value: float | None
    lo: float | None
    hi: float | None

    def line(self) -> str:
        k = self.key
        name = f"{k.task} {k.algorithm} preset={k.preset} mode={k.terminal_mode} shift={k.shift}"
        if self.value is None:
            return f"{self.status.upper():9s} {name}"
        if self.lo is None or self.hi is None:
            return f"{self.status.upper():9s} {name}: mean {self.value:.2f} (no reference row)"
        return f"{self.status.upper():9s} {name}: mean {self.value:.2f}, reference interval [{self.lo:.2f}, {self.hi:.2f}]"


def check(records: Sequence[RunRecord], ref_dir: str | Path) -> list[CheckResult]:
    """Compare each row's mean against the reference row's mean interval."""
    ref = read_reference(ref_dir)
    rows, _ = build_rows(records, reps=1000)
    results = []
    seen = set()
    for row in rows:
        seen.add(row.key)
        line = ref.get(row.key)
        if line is None:
            results.append(CheckResult(row.key, "new", row.mean[0], None, None))
            continue
        lo, hi = float(line["mean_lo"]), float(line["mean_hi"])
        v = _r(row.mean[0])  # at the CSV's precision: a row equal to its own reference is "ok"
        status = "regressed" if v < lo else ("improved" if v > hi else "ok")
        results.append(CheckResult(row.key, status, v, lo, hi))
    for key in ref:
        if key not in seen:
            results.append(CheckResult(key, "missing", None, None, None))
    return results
