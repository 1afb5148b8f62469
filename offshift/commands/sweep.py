"""``offshift sweep SPEC.toml --results DIR``: expand, skip what is done, run the rest."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a spec of datasets/envs x algorithms x shifts x seeds, skipping finished runs",
        description="Expand a TOML sweep spec into runs keyed by a hash of their config, skip keys already "
        "completed in --results, batch offline shifts into one process per group, and run the rest on "
        "local processes or Ray. Re-running after a crash, a kill or an added seed does only the missing work.",
    )
    p.add_argument("spec", help="sweep spec (TOML)")
    p.add_argument("--results", required=True, help="results folder (run records, checkpoints, index)")
    p.add_argument("--workers", type=int, default=1, help="parallel jobs (default 1)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per job (default 1: the nets are small)")
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="where jobs run (default local)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local instance)")
    p.add_argument("--only", action="append", default=[], metavar="FIELD=V1,V2",
                   help="run only the runs whose FIELD is one of the values (repeatable; fields: env, dataset, "
                   "algo, label, terminal_mode, seed, shift, scale); the same keys as in the full sweep")
    p.add_argument("--max-runs", type=int, default=None, metavar="N",
                   help="refuse a spec that expands to more than N runs (default 5,000), before expanding it")
    p.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from offshift.errors import ConfigError
    from offshift.sweep import MAX_RUNS, parse_only, sweep

    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    if args.max_runs is not None and args.max_runs < 1:
        raise ConfigError(f"--max-runs must be >= 1, got {args.max_runs}")
    if args.address is not None and args.executor != "ray":
        raise ConfigError(f"--address names a Ray cluster; it needs --executor ray (got --executor {args.executor})")
    summary = sweep(args.spec, args.results, workers=args.workers, threads=args.threads, executor=args.executor,
                    address=args.address, command=args.command_line, dry_run=args.dry_run, only=parse_only(args.only),
                    max_runs=args.max_runs or MAX_RUNS)
    if args.dry_run:
        print(f"{summary['runs']} runs, {summary['skipped']} done, {summary['jobs']} jobs to run:")
        for line in summary["plan"]:
            print("  " + line)
        return 0
    print(f"sweep {summary['spec']}: {summary['runs']} runs, {summary['skipped']} already done; "
          f"{summary['jobs']} jobs: {summary['completed']} completed, {summary['failed']} failed, "
          f"{summary['busy'] + summary['elsewhere']} held or finished by another sweep")
    return 1 if summary["failed"] else 0
