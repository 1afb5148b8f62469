"""``offshift train``: train BCQ or CQL offline on a (shifted) dataset, one record per shift.

    offshift train --algo cql --dataset hopper-medium-10k --shifts=0,8 --preset small \\
        --steps 20000 --seed 0 --out runs/cql-hopper

Several shifts train side by side in one process (one vectorized model, the same
minibatches), each writing its own run record under ``OUT/records/``.
"""

from __future__ import annotations

import argparse
from typing import Any

from offshift.commands._shared import (
    accept_negative_lists,
    add_shifts_flag,
    add_threads_flag,
    algo_overrides,
    canonical_command,
    check_threads,
    format_table,
    set_threads,
    shifts_arg,
)
from offshift.errors import ConfigError

DESCRIPTION = (
    "Train an offline agent (BCQ, CQL) on a dataset with reward shift r' = k*r + b, evaluate it "
    "in the real environment (raw returns) and write one run record per shift under OUT/records/."
)


def register(subparsers: Any) -> None:
    from offshift.algos.registry import names

    p = subparsers.add_parser("train", help="train BCQ/CQL offline on (shifted) data", description=DESCRIPTION)
    p.add_argument("--algo", required=True, help=f"offline algorithm: {', '.join(names('offline'))}")
    p.add_argument("--dataset", required=True, metavar="ID_OR_PATH",
                   help="dataset card name, Minari id, or .hdf5/.npz path")
    add_shifts_flag(p, "reward shifts b, comma-separated, one member per shift trained side by side "
                       "(default 0), e.g. --shifts=0,1,8,20,50,-8")
    p.add_argument("--scale", default="1", metavar="K", help="reward scale k in k*r + b (default 1)")
    p.add_argument("--terminal-mode", default="plain", help="plain (the paper's shift) or absorbing (policy-invariant)")
    p.add_argument("--gamma", default=None,
                   help="discount for the absorbing relabel / init offset (default: the algorithm's)")
    p.add_argument("--shift-via", default="relabel", help="relabel (rewards k*r+b) or init (Q offset -b/(1-gamma))")
    p.add_argument("--preset", default="paper", help="paper (the authors' settings) or small (minutes on two cores)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an algorithm Config field (repeatable)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    add_threads_flag(p)
    p.add_argument("--steps", type=int, required=True, help="gradient updates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=None,
                   help="the algorithm config's batch_size (default: the algorithm's, BCQ 100, CQL 256)")
    p.add_argument("--eval-every", type=int, default=5000,
                   help="evaluate every N steps (and at the end); 0 = only at the end")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=5000, help="0 = only at the end")
    p.add_argument("--log-every", type=int, default=1000)
    p.add_argument("--env", default=None, help="evaluation env id (default: the dataset's)")
    p.add_argument("--max-episode-steps", type=int, default=None, help="evaluation episode limit (default: the env's)")
    p.add_argument(
        "--allow-reshift",
        action="store_true",
        help="shift data whose provenance already records a relabel (the shifts compose; the record says the total)",
    )
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT's latest checkpoint (same settings; a larger --steps extends a "
                        "finished run)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, metavar="DIR")
    accept_negative_lists(p)
    p.set_defaults(func=run)


def _float(name: str, text: str | None) -> float | None:
    return None if text is None else _number(name, text)


def _number(name: str, text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ConfigError(f"{name}: '{text}' is not a number") from None


def build_run(args: argparse.Namespace) -> Any:
    from offshift.algos.registry import check_overrides, make_config, spec
    from offshift.offline import OfflineRunConfig
    from offshift.trainer import TrainerConfig, resolve_device

    algo = spec(args.algo, kind="offline")  # unknown algorithm -> ConfigError
    shifts = shifts_arg(args) or (0.0,)
    resolve_device(args.device)  # --device cuda without CUDA -> ConfigError before any loading
    check_threads(args.threads)
    overrides = algo_overrides(args, {"batch_size": "--batch-size"})  # one batch size: the algorithm config's
    check_overrides(algo, overrides, "--set")
    gamma = _float("--gamma", args.gamma)
    make_config(algo, args.preset, {**overrides, **({} if gamma is None else {"gamma": gamma})})  # fail before loading
    trainer = TrainerConfig(
        steps=args.steps,
        seed=args.seed,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        checkpoint_every=args.checkpoint_every,
        log_every=args.log_every,
        device=args.device,
    )
    return OfflineRunConfig(
        algo=args.algo,
        dataset=args.dataset,
        trainer=trainer,
        shifts=shifts,
        scale=_number("--scale", args.scale),  # default "1": never None
        terminal_mode=args.terminal_mode,
        gamma=gamma,
        shift_via=args.shift_via,
        preset=args.preset,
        overrides=overrides,
        env_id=args.env,
        max_episode_steps=args.max_episode_steps,
    )


def run(args: argparse.Namespace) -> int:
    from offshift.offline import train_offline

    run_config = build_run(args)
    set_threads(args.threads)
    command = canonical_command(args, "train")
    records = train_offline(
        run_config,
        args.out,
        resume=args.resume,
        progress=False if args.no_progress else None,
        command=command,
        allow_reshift=args.allow_reshift,
    )
    print(format_table(records))
    print(f"records: {args.out}/records/")
    refs = records[0].references
    if refs is None:
        print("normalized score: n/a (no reference scores for this env or dataset)")
    else:
        print(f"normalized score references: {refs['source']}")
    return 0
