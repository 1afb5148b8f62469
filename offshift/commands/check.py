"""``offshift check RESULTS --against DIR``: fail (exit 1) when a row's score regressed."""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check",
        help="regression test: compare run records against a committed leaderboard's intervals",
        description="Aggregate RESULTS like `offshift leaderboard` and compare each row's mean with the "
        "reference row's 95%% interval. Exit 1 naming every regressed row (mean below the interval), "
        "0 otherwise.",
    )
    p.add_argument("results", nargs="+", help="run record files or folders")
    p.add_argument("--against", required=True, help="reference leaderboard folder (or its leaderboard.csv)")
    p.add_argument("--two-sided", action="store_true", help="also fail when a mean lies above the interval")
    p.add_argument("--require-all", action="store_true", help="also fail when a reference row has no runs")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from offshift.leaderboard import check
    from offshift.records import load_records

    results = check(load_records(args.results), args.against)
    failing = {"regressed"} | ({"improved"} if args.two_sided else set()) | ({"missing"} if args.require_all else set())
    bad = [r for r in results if r.status in failing]
    for r in results:
        print(r.line(), file=sys.stderr if r in bad else sys.stdout)
    counts = {s: sum(r.status == s for r in results) for s in ("ok", "regressed", "improved", "missing", "new")}
    print(", ".join(f"{n} {s}" for s, n in counts.items()))
    return 1 if bad else 0
