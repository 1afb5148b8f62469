"""``offshift check RESULTS --against DIR``: fail (exit 1) on a regression or on nothing to compare."""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check",
        help="regression test: compare run records against a committed leaderboard",
        description="Aggregate RESULTS like `offshift leaderboard`, scoring runs with the reference leaderboard's "
        "metric (eval or train), and compare each row's mean with the reference row's 95%% interval. Exit 1 when "
        "a row regressed (mean below the interval), when a reference row has no runs (unless --allow-missing), "
        "when RESULTS holds no run record, only failed runs, or no row in common with the reference; with "
        "--exact, also when any seed's score differs from the reference's; 0 otherwise.",
    )
    p.add_argument("results", nargs="+", help="run record files or folders")
    p.add_argument("--against", required=True, help="reference leaderboard folder (or its leaderboard.csv)")
    p.add_argument("--exact", action="store_true",
                   help="also fail when a seed's score is not exactly the reference's (a deterministic CPU reference, "
                   "made on a host of the same kind: runs agree exactly only on the same CPU vendor and family under "
                   "the same SIMD dispatch level, which each record names in machine.cpu_vendor, cpu_family and "
                   "cpu_capability)")
    p.add_argument("--two-sided", action="store_true", help="also fail when a mean lies above the interval")
    p.add_argument("--allow-missing", action="store_true", help="pass although some reference rows have no runs")
    # the default now; kept for old scripts
    p.add_argument("--require-all", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from offshift.leaderboard import check, load_with_sources

    records, sources = load_with_sources(args.results)
    report = check(records, args.against, exact=args.exact, sources=sources)
    failing = {"regressed", "differs"} | ({"improved"} if args.two_sided else set()) | (
        set() if args.allow_missing else {"missing"})
    bad = [r for r in report.results if r.status in failing]
    for r in report.results:
        print(r.line(), file=sys.stderr if r in bad else sys.stdout)
    for problem in report.problems:
        print(f"FAILED    {problem}", file=sys.stderr)
    counts = {s: sum(r.status == s for r in report.results)
              for s in ("ok", "regressed", "improved", "differs", "missing", "new")}
    print(", ".join(f"{n} {s}" for s, n in counts.items()) + f" (metric: {report.metric})")
    return 1 if bad or report.problems else 0
