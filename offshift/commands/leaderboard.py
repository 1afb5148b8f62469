"""``offshift leaderboard RESULTS... --out DIR``: tables and plots from run records only."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "leaderboard",
        help="aggregate run records into Markdown/CSV tables with paired verdicts, aggregates and PNG plots",
        description="Read run records (JSON files, searched recursively under each RESULTS folder) and write "
        "leaderboard.md, leaderboard.csv, aggregates.csv, intervals.png, aggregates.png, profiles.png and "
        "curves.png under --out. Verdicts: exact sign-flip test of per-seed differences against the baseline, "
        "Holm-adjusted over the leaderboard's cells, from 5 seed pairs.",
    )
    p.add_argument("results", nargs="+", help="run record files or folders holding them")
    p.add_argument("--out", required=True, help="output folder, e.g. leaderboards/NAME/")
    p.add_argument("--title", default=None, help="heading of the Markdown table (default: the folder name)")
    p.add_argument("--summary", default=None, help="a paragraph placed under the header (e.g. the verdict)")
    p.add_argument("--reps", type=int, default=10_000, help="bootstrap replicates of the aggregates (default 10000)")
    p.add_argument("--baseline", metavar="ALGO", default=None,
                   help="compare algorithms: every row against ALGO at b = 0 on the same task "
                        "(e.g. td3 for the online continuous comparison); default: each shift against b = 0")
    p.add_argument("--metric", choices=("eval", "train"), default="eval",
                   help="how a run is scored: eval (default) = its final greedy evaluation (normalized where the run "
                        "has reference scores); train = the mean raw return of its training episodes that ended in "
                        "the last 10%% of the run's environment steps (online runs; the reward-shifting authors' "
                        "discrete metric)")
    p.add_argument("--seeds", default=None, metavar="LIST",
                   help="read only the records of these seeds (e.g. 0-4 or 0,1,2): a board where every cell has the "
                        "same seeds while a seed-major sweep is still landing the next one")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from offshift.commands._shared import parse_seeds
    from offshift.leaderboard import load_with_sources, select_seeds, write_leaderboard

    seeds = None if args.seeds is None else parse_seeds("--seeds", args.seeds)
    records, sources, other_seeds = select_seeds(*load_with_sources(args.results), seeds)
    out = Path(args.out)
    rows = write_leaderboard(
        records,
        out,
        title=args.title or out.name or "leaderboard",
        command=args.command_line,
        summary=args.summary,
        reps=args.reps,
        plots=not args.no_plots,
        baseline=args.baseline,
        metric=args.metric,
        sources=sources,
        other_seeds=other_seeds,
    )
    print(f"wrote {out / 'leaderboard.md'} and {out / 'leaderboard.csv'}: {len(rows)} rows from {len(records)} records")
    return 0
