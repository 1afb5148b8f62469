"""``offshift online``: train TD3 / Ensemble TD3 / Bootstrapped TD3 / RRS / DQN / RND online.

    offshift online --algo rrs --env Hopper-v5 --steps 1000000 --seed 0 --out runs/rrs-hopper
    offshift online --algo rrs --env Hopper-v5 --num-critics 7 --shift-range 1.0 ...
    offshift online --algo td3 --env Humanoid-v5 --reward-shift -5 ...     # no alive bonus
    offshift online --algo dqn --env MountainCar-v0 --shift -0.5 --steps 100000 ...
    offshift online --algo rnd --env MiniGrid-FourRooms-7x7-v0 --shift -1.5 ...

``--steps`` counts environment steps. Training runs on the shared Trainer (checkpoints,
``--resume``, progress bar, CSV logs); evaluation scores the raw task return of the
deterministic policy in the default env (no shift, no intrinsic bonus, no ``--env-kwarg``);
one run record is written under ``OUT/records/``.
"""

from __future__ import annotations

import argparse
from typing import Any

from offshift.commands._shared import accept_negative_lists, canonical_command, format_table, parse_key_values
from offshift.errors import ConfigError

DESCRIPTION = (
    "Train an online agent (td3, ensemble-td3, bootstrapped-td3, rrs on MuJoCo; dqn, rnd on "
    "MountainCar/MiniGrid) with its reward shift(s), evaluate the raw task return and write a run record."
)
ALGOS = ("td3", "ensemble-td3", "bootstrapped-td3", "rrs", "dqn", "rnd")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("online", help="train TD3/RRS/DQN/RND online", description=DESCRIPTION)
    p.add_argument("--algo", required=True, choices=ALGOS)
    p.add_argument("--env", required=True, metavar="ID", help="gymnasium or MiniGrid id, e.g. Hopper-v5, MiniGrid-FourRooms-7x7-v0")
    p.add_argument("--steps", type=int, required=True, help="environment steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="paper", help="paper (the authors' settings), small, or cleanrl (dqn/rnd)")
    p.add_argument("--shifts", default=None, metavar="LIST", help="rrs: the K shifts b_k, e.g. --shifts=-0.5,0,0.5")
    p.add_argument("--num-critics", type=int, default=None, metavar="K", help="ensemble/bootstrapped/rrs: pairs or heads (default 3)")
    p.add_argument("--shift-range", type=float, default=None, metavar="R", help="rrs: evenly spaced shifts in [-R, R] (default 0.5)")
    p.add_argument("--switch-every", type=int, default=None, help="rrs/ensemble/bootstrapped: env steps between redraws (default 1000)")
    p.add_argument("--reward-shift", type=float, default=None, metavar="B", help="td3: train on r + B (Humanoid: -5 removes the alive bonus)")
    p.add_argument("--shift", type=float, default=None, metavar="B", help="dqn/rnd: train on r + B (paper: DQN -0.5, RND -1.0/-1.5)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override an algorithm Config field (repeatable)")
    p.add_argument("--env-kwarg", action="append", default=[], metavar="KEY=VALUE", help="training-env keyword (repeatable), e.g. healthy_reward=0")
    p.add_argument("--buffer-size", type=int, default=None, help="replay capacity (default: the algorithm's)")
    p.add_argument("--timeouts-as-terminals", action="store_true",
                   help="store a time-limit truncation as a terminal (old gym's done, as the authors' release did); "
                        "default: truncations bootstrap")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--eval-every", type=int, default=5000, help="env steps between evaluations (0 = only at the end)")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=5000, help="env steps between checkpoints (0 = only at the end)")
    p.add_argument("--keep-checkpoints", type=int, default=2, help="most recent checkpoints kept (default 2)")
    p.add_argument("--log-every", type=int, default=1000, help="env steps between log rows")
    p.add_argument("--resume", action="store_true", help="continue from OUT's latest checkpoint (same settings; a larger --steps extends a finished run)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, metavar="DIR")
    accept_negative_lists(p)
    p.set_defaults(func=run)


def algo_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The shift flags mapped onto the algorithm's Config fields, with errors naming the flag."""
    from offshift.train import parse_shifts

    algo = args.algo
    out = parse_key_values(args.set, "--set")
    if args.reward_shift is not None:
        if algo != "td3":
            raise ConfigError(f"--reward-shift applies to td3 (got --algo {algo}; rrs takes --shifts, dqn/rnd --shift)")
        out["reward_shift"] = args.reward_shift
    if args.shift is not None:
        if algo not in ("dqn", "rnd"):
            hint = "--reward-shift" if algo == "td3" else "--shifts"
            raise ConfigError(f"--shift applies to dqn and rnd (for --algo {algo} use {hint})")
        out["shift"] = args.shift
    if args.shifts is not None:
        if algo != "rrs":
            raise ConfigError(
                f"--shifts applies to rrs (--algo {algo}: "
                + ("td3 takes --reward-shift" if algo == "td3" else "dqn/rnd take one --shift; run one process per shift"
                   if algo in ("dqn", "rnd") else "every critic trains on the raw reward")
                + ")"
            )
        out["shifts"] = parse_shifts(args.shifts)
    if args.shift_range is not None:
        # only rrs spaces its shifts over [-R, R]; ensemble/bootstrapped critics train on the raw reward
        if algo != "rrs":
            raise ConfigError(f"--shift-range applies to rrs (--algo {algo} trains every critic on its one reward)")
        if args.shifts is not None:
            raise ConfigError("give --shifts LIST or --shift-range R, not both (--shifts would win silently)")
    for flag, name in (("num_critics", "num_critics"), ("shift_range", "shift_range"), ("switch_every", "switch_every")):
        value = getattr(args, flag)
        if value is not None:
            if algo in ("td3", "dqn", "rnd"):
                raise ConfigError(f"--{flag.replace('_', '-')} applies to ensemble-td3, bootstrapped-td3 and rrs")
            out[name] = value
    return out


def build_run(args: argparse.Namespace) -> Any:
    from offshift.online import OnlineRunConfig
    from offshift.train import resolve_device

    resolve_device(args.device)
    return OnlineRunConfig(
        algo=args.algo,
        env_id=args.env,
        steps=args.steps,
        seed=args.seed,
        preset=args.preset,
        overrides=algo_overrides(args),
        env_kwargs=parse_key_values(args.env_kwarg, "--env-kwarg", "KEY"),
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        checkpoint_every=args.checkpoint_every,
        log_every=args.log_every,
        keep_checkpoints=args.keep_checkpoints,
        device=args.device,
        buffer_size=args.buffer_size,
        timeouts_as_terminals=args.timeouts_as_terminals,
    )


def run(args: argparse.Namespace) -> int:
    from offshift.online import train_online

    run_config = build_run(args)
    records = train_online(
        run_config,
        args.out,
        resume=args.resume,
        progress=False if args.no_progress else None,
        command=canonical_command(args, "online"),
    )
    print(format_table(records))
    print(f"records: {args.out}/records/")
    return 0
