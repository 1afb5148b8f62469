"""``offshift quickstart``: the README's first command -- does a shift of +8 help BCQ and CQL?

Trains BCQ and CQL at the ``small`` preset on a shipped 10k-transition Hopper dataset,
each with shifts b = 0 and b = +8 side by side (one process per algorithm and seed, the
same minibatches for both shifts: a paired comparison), evaluates the raw Hopper return,
and prints a table built from the run records. A couple of thousand updates: a few
minutes on two cores -- a smoke-scale look, not a result (see the leaderboards for those).

Re-running with the same settings reuses the finished runs under ``--out`` (each run
resumes from its final checkpoint), so the table comes back at once.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from offshift.errors import ConfigError

PREFERRED_DATASETS = ("hopper-medium-10k", "hopper-random-10k")
"""Shipped 10k-transition Hopper-v5 cards, most informative first: the quickstart uses the
first one that ``datasets/`` has (medium data, once its behaviour policy is shipped)."""


def default_dataset() -> str:
    from offshift.data.cards import find_card

    for name in PREFERRED_DATASETS:
        if find_card(name) is not None:
            return name
    return PREFERRED_DATASETS[-1]

DESCRIPTION = (
    "Shifted vs unshifted: BCQ and CQL (small preset) on a shipped 10k Hopper dataset with reward "
    "shifts b=0 and b=+8, a couple of thousand updates each; prints a table from the run records."
)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("quickstart",
                              help="BCQ and CQL, shift 0 vs +8, on a shipped Hopper dataset", description=DESCRIPTION)
    p.add_argument("--dataset", default=None,
                   help=f"dataset card, id or path (default: the first shipped of {', '.join(PREFERRED_DATASETS)})")
    p.add_argument("--algos", default="bcq,cql", help="comma-separated offline algorithms (default bcq,cql)")
    p.add_argument("--shifts", default="0,8", help="comma-separated shifts (default 0,8)")
    p.add_argument("--seeds", default="0", help="comma-separated seeds (default 0)")
    p.add_argument("--steps", type=int, default=2000, help="updates per run (default 2000)")
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--terminal-mode", default="plain")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: the small nets gain little from more)")
    p.add_argument("--out", default="runs/quickstart", metavar="DIR")
    p.add_argument("--no-progress", action="store_true")
    from offshift.commands._shared import accept_negative_lists

    accept_negative_lists(p)
    p.set_defaults(func=run)


def quickstart_overrides(algo: str, steps: int) -> dict[str, Any]:
    """An algorithm's warm-ups (its spec's ``warmups``: CQL's behaviour-cloning
    ``policy_eval_start``) are cut to a quarter of the run.

    The small preset's 2,000-update warm-up suits its 20k-50k-update runs; in a 2,000-update
    quickstart it would leave both shifts with the same behaviour-cloned actor, so the
    table could not show a shift's effect. The change is in every record's ``algo_config``.
    """
    from offshift.algos.registry import spec

    return {count: steps // 4 for count in spec(algo).warmups}


def quickstart(
    *,
    dataset: str | None = None,
    algos: tuple[str, ...] = ("bcq", "cql"),
    shifts: tuple[float, ...] = (0.0, 8.0),
    seeds: tuple[int, ...] = (0,),
    steps: int = 2000,
    eval_episodes: int = 5,
    terminal_mode: str = "plain",
    device: str = "cpu",
    out: str | Path = "runs/quickstart",
    progress: bool | None = None,
) -> list[Any]:
    """Train every (algorithm, seed) with all ``shifts`` as members; return all run records."""
    from offshift.algos.registry import spec
    from offshift.data.io import load
    from offshift.offline import OfflineRunConfig, train_offline
    from offshift.trainer import TrainerConfig

    for algo in algos:
        spec(algo, kind="offline")  # fail fast on a bad name, before any training
    dataset = dataset or default_dataset()
    data = load(dataset)
    records = []
    for algo in algos:
        overrides = quickstart_overrides(algo, steps)
        for seed in seeds:
            run = OfflineRunConfig(
                algo=algo,
                dataset=dataset,
                shifts=shifts,
                terminal_mode=terminal_mode,
                preset="small",
                overrides=overrides,
                trainer=TrainerConfig(
                    steps=steps,
                    seed=seed,
                    eval_every=max(1, steps // 2),
                    eval_episodes=eval_episodes,
                    checkpoint_every=max(1, steps // 4),
                    log_every=max(1, min(500, steps)),
                    device=device,
                ),
            )
            run_dir = Path(out) / f"{algo}-seed{seed}"
            records += train_offline(run, run_dir, resume=True, progress=progress, data=data,
                                     command="offshift quickstart")
    return records


def run(args: argparse.Namespace) -> int:
    from offshift.commands._shared import check_threads, format_table, parse_seeds, parse_shifts, set_threads

    check_threads(args.threads)
    set_threads(args.threads)
    algos = tuple(a.strip() for a in args.algos.split(",") if a.strip())
    if not algos:
        raise ConfigError("--algos: name at least one algorithm")
    records = quickstart(
        dataset=args.dataset,
        algos=algos,
        shifts=parse_shifts(args.shifts),
        seeds=parse_seeds("--seeds", args.seeds),
        steps=args.steps,
        eval_episodes=args.eval_episodes,
        terminal_mode=args.terminal_mode,
        device=args.device,
        out=args.out,
        progress=False if args.no_progress else None,
    )
    print(format_table(records))
    refs = records[0].references if records else None
    if refs is not None:
        lo, hi = refs["min_score"], refs["max_score"]
        print(f"score = 100*(return - {lo:g})/({hi:g} - {lo:g}); {refs['source']}")
    print(f"{args.steps} updates per run at the small preset: a smoke-scale look, not a result. Records: {args.out}/")
    return 0
