"""``offshift online``: train TD3 / Ensemble TD3 / Bootstrapped TD3 / RRS / DQN / RND online.

    offshift online --algo rrs --env Hopper-v5 --steps 1000000 --seed 0 --out runs/rrs-hopper
    offshift online --algo rrs --env Hopper-v5 --num-critics 7 --shift-range 1.0 ...
    offshift online --algo td3 --env Humanoid-v5 --shifts=-5 ...            # no alive bonus
    offshift online --algo dqn --env MountainCar-v0 --shifts=-0.5 --steps 100000 ...
    offshift online --algo rnd --env MiniGrid-FourRooms-7x7-v0 --shifts=-1.5 ...

``--shifts`` is the algorithm config's ``shifts``, one member per shift: one value for td3, dqn
and rnd (online collection drives one policy), one per critic pair for rrs; ensemble-td3 and
bootstrapped-td3 train every critic on the raw reward. The older ``--shift B`` and
``--reward-shift B`` are hidden spellings of ``--shifts B``. Each flag below sets the Config
field of its name; the algorithm's Config refuses a field it does not use.

``--steps`` counts environment steps. Training runs on the shared Trainer (checkpoints,
``--resume``, progress bar, CSV logs); evaluation scores the raw task return of the
deterministic policy in the default env (no shift, no intrinsic bonus, no ``--env-kwarg``);
one run record is written under ``OUT/records/``. ``--record-replay`` also records every raw
transition under ``OUT/replay/`` (:mod:`offshift.data.replay_log`), what replay cards are read from.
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
    parse_key_values,
    set_threads,
    shifts_arg,
)

DESCRIPTION = (
    "Train an online agent (td3, ensemble-td3, bootstrapped-td3, rrs on MuJoCo; dqn, rnd on "
    "MountainCar/MiniGrid) with its reward shift(s), evaluate the raw task return and write a run record."
)

# Flags that set a field of the algorithm's Config (the field's name is the flag's).
CONFIG_FLAGS = {
    "shifts": "--shifts",
    "batch_size": "--batch-size",
    "num_critics": "--num-critics",
    "shift_range": "--shift-range",
    "switch_every": "--switch-every",
}


def register(subparsers: Any) -> None:
    from offshift.algos.registry import names

    p = subparsers.add_parser("online", help="train TD3/RRS/DQN/RND online", description=DESCRIPTION)
    p.add_argument("--algo", required=True, choices=names("online"))
    p.add_argument("--env", required=True, metavar="ID",
                   help="gymnasium or MiniGrid id, e.g. Hopper-v5, MiniGrid-FourRooms-7x7-v0")
    p.add_argument("--steps", type=int, required=True, help="environment steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="paper", help="paper (the authors' settings), small, or cleanrl (dqn/rnd)")
    add_shifts_flag(p, "reward shifts b, comma-separated, one member per shift: one for td3/dqn/rnd "
                       "(paper: DQN -0.5, RND -1.0/-1.5; Humanoid -5 removes the alive bonus), one per critic "
                       "pair for rrs (e.g. --shifts=-0.5,0,0.5)", aliases=("--shift", "--reward-shift"))
    p.add_argument("--batch-size", type=int, default=None,
                   help="the algorithm config's batch_size (default: the algorithm's)")
    p.add_argument("--num-critics", type=int, default=None, metavar="K",
                   help="ensemble/bootstrapped/rrs: pairs or heads (default 3)")
    p.add_argument("--shift-range", type=float, default=None, metavar="R",
                   help="rrs: evenly spaced shifts in [-R, R] (default 0.5)")
    p.add_argument("--switch-every", type=int, default=None,
                   help="rrs/ensemble/bootstrapped: env steps between redraws (default 1000)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an algorithm Config field (repeatable)")
    p.add_argument("--env-kwarg", action="append", default=[], metavar="KEY=VALUE",
                   help="training-env keyword (repeatable), e.g. healthy_reward=0")
    p.add_argument("--buffer-size", type=int, default=None, help="replay capacity (default: the algorithm's)")
    p.add_argument("--timeouts-as-terminals", action="store_true",
                   help="store a time-limit truncation as a terminal (old gym's done, as the authors' release did); "
                        "default: truncations bootstrap")
    p.add_argument("--record-replay", action="store_true",
                   help="record every raw transition (and each episode's reset seed) under OUT/replay/, flushed at "
                        "each checkpoint: the source of replay (medium-replay) datasets; changes no result")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    add_threads_flag(p)
    p.add_argument("--eval-every", type=int, default=5000, help="env steps between evaluations (0 = only at the end)")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=5000,
                   help="env steps between checkpoints (0 = only at the end)")
    p.add_argument("--keep-checkpoints", type=int, default=2, help="most recent checkpoints kept (default 2)")
    p.add_argument("--log-every", type=int, default=1000, help="env steps between log rows")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT's latest checkpoint (same settings; a larger --steps extends a "
                        "finished run)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, metavar="DIR")
    accept_negative_lists(p)
    p.set_defaults(func=run)


def overrides(args: argparse.Namespace) -> dict[str, Any]:
    """``--set`` and the Config flags as the algorithm's Config fields (the Config checks what applies)."""
    from offshift.algos.registry import check_overrides

    parsed = argparse.Namespace(**{**vars(args), "shifts": shifts_arg(args)})
    out = algo_overrides(parsed, CONFIG_FLAGS)
    check_overrides(args.algo, out, "--set")
    return out


def build_run(args: argparse.Namespace) -> Any:
    from offshift.online import OnlineRunConfig
    from offshift.trainer import resolve_device

    resolve_device(args.device)
    check_threads(args.threads)
    return OnlineRunConfig(
        algo=args.algo,
        env_id=args.env,
        steps=args.steps,
        seed=args.seed,
        preset=args.preset,
        overrides=overrides(args),
        env_kwargs=parse_key_values(args.env_kwarg, "--env-kwarg", "KEY"),
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        checkpoint_every=args.checkpoint_every,
        log_every=args.log_every,
        keep_checkpoints=args.keep_checkpoints,
        device=args.device,
        buffer_size=args.buffer_size,
        timeouts_as_terminals=args.timeouts_as_terminals,
        record_replay=args.record_replay,
    )


def run(args: argparse.Namespace) -> int:
    from offshift.online import train_online

    run_config = build_run(args)
    set_threads(args.threads)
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
