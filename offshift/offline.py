"""Offline training: a dataset relabeled once into the shared Buffer, on the shared Trainer.

The offline counterpart of :mod:`offshift.online`: no collector, the buffer is filled once.
:func:`train_offline`

* loads the dataset (a card, Minari id or file: :func:`offshift.data.io.load`) and refuses
  data whose provenance already records a relabel unless asked
  (:func:`offshift.relabel.check_reshift`);
* checks it against the evaluation env (:func:`check_dataset_env`: continuous actions, the
  env's shapes, actions within its bounds) and against the algorithm's spec (action space;
  no warm-up that outlasts the budget, :func:`offshift.trainer.check_warmup`);
* stores one reward column per member, relabeled once: ``k*r + b_m`` (``shift_via="relabel"``),
  or ``k*r`` with the members' Q-values offset by ``-b_m/(1-gamma)`` (``shift_via="init"``,
  the exact equivalent of the shift under an absorbing relabel);
* builds M members, one per shift, that see the same minibatches (a paired comparison), and
  one run record template per member, keyed by config hashes;
* runs them on :class:`offshift.trainer.Trainer` (checkpoints, exact resume, evaluation of
  the raw, unshifted return) and returns the records.

:class:`OfflineRunConfig` is everything ``offshift train`` needs.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from offshift.algos.registry import Spaces, make_config
from offshift.algos.registry import spec as algorithm_spec
from offshift.buffer import Buffer, batch_memory_estimate, check_memory, memory_estimate, reward_columns
from offshift.errors import ConfigError, DatasetError
from offshift.evaluate import EvalSpec, make_env, reference_scores
from offshift.records import DatasetInfo, RunRecord, config_hash
from offshift.relabel import TERMINAL_MODES, check_reshift, check_shift_args, total_transform
from offshift.trainer import (
    BUFFER_SEED_STREAM,
    Trainer,
    TrainerConfig,
    check_warmup,
    derive_seed,
    extendable_key,
    resolve_device,
)

SHIFT_VIA = ("relabel", "init")


@dataclass(frozen=True, kw_only=True)
class OfflineRunConfig:
    """Everything ``offshift train`` needs: algorithm, data, the shift(s) and the Trainer's settings."""

    algo: str
    """Registry name of an offline algorithm (``bcq``, ``cql``)."""
    dataset: str
    """Dataset card name, Minari id or file path (see :func:`offshift.data.io.load`)."""
    trainer: TrainerConfig
    shifts: tuple[float, ...] = (0.0,)
    """One member per shift b, trained side by side on the same minibatches (paired)."""
    scale: float = 1.0
    """Reward scale k in k·r + b."""
    terminal_mode: str | tuple[str, ...] = "plain"
    """One mode for every member, or one per member (``shifts[m]`` trains in ``terminal_mode[m]``):
    plain and absorbing members on the same minibatches and initialisation."""
    gamma: float | None = None
    """Discount for the absorbing relabel and the init offset; None = the algorithm's own."""
    shift_via: str = "relabel"
    """``relabel``: rewards k·r+b in the buffer. ``init``: rewards k·r and Q offsets −b/(1−γ)."""
    preset: str = "paper"
    overrides: Mapping[str, Any] = field(default_factory=dict)
    """Algorithm Config fields set on top of the preset."""
    env_id: str | None = None
    """Evaluation env; None = the dataset's ``env_id``."""
    max_episode_steps: int | None = None
    """Evaluation episode limit; None = the env's registered limit."""

    @property
    def member_modes(self) -> tuple[str, ...]:
        """The terminal mode of each member, in the order of ``shifts``."""
        if isinstance(self.terminal_mode, str):
            return (self.terminal_mode,) * len(self.shifts)
        return tuple(self.terminal_mode)

    def __post_init__(self) -> None:
        object.__setattr__(self, "shifts", tuple(float(b) for b in self.shifts))
        if not self.shifts:
            raise ConfigError("shifts must name at least one shift")
        if not isinstance(self.terminal_mode, str):
            modes = tuple(self.terminal_mode)
            if len(modes) != len(self.shifts):
                raise ConfigError(f"terminal_mode names {len(modes)} modes for {len(self.shifts)} shifts; "
                                  "give one mode, or one per shift")
            # One distinct mode is the single-mode run (same keys as before per-member modes existed).
            object.__setattr__(self, "terminal_mode", modes[0] if len(set(modes)) == 1 else modes)
        for mode in self.member_modes:
            if mode not in TERMINAL_MODES:
                raise ConfigError(f"terminal_mode must be one of {', '.join(TERMINAL_MODES)}, got '{mode}'")
        if len(set(zip(self.shifts, self.member_modes, strict=True))) != len(self.shifts):
            if isinstance(self.terminal_mode, str):
                raise ConfigError(f"shifts {list(self.shifts)} name one shift twice; each shift trains once "
                                  "(one run key per shift)")
            pairs = [f"{m} {b:+g}" for b, m in zip(self.shifts, self.member_modes, strict=True)]
            raise ConfigError(f"shifts {pairs} name one (terminal mode, shift) twice; each trains once")
        for b in self.shifts:
            check_shift_args(b, self.scale, "plain", None)  # gamma is checked once the algorithm's is known
        if self.shift_via not in SHIFT_VIA:
            raise ConfigError(f"shift_via must be one of {', '.join(SHIFT_VIA)}, got '{self.shift_via}'")
        if self.shift_via == "init" and set(self.member_modes) != {"absorbing"}:
            raise ConfigError(
                "shift_via 'init' is the exact equivalent of a shift only with terminal_mode 'absorbing' "
                "(a plain shift also changes terminal targets); pass --terminal-mode absorbing"
            )
        if self.gamma is not None and not 0.0 < self.gamma < 1.0:
            raise ConfigError(f"gamma must be in (0, 1), got {self.gamma}")
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ConfigError(f"max_episode_steps must be >= 1, got {self.max_episode_steps}")


def check_dataset_env(data: Any, env: Any, *, algo: str, where: str, atol: float = 1e-4) -> None:
    """The dataset's spaces must be the env's: continuous actions, same shapes, actions within bounds."""
    from gymnasium import spaces as gs

    if np.issubdtype(data.actions.dtype, np.integer) or data.actions.ndim == 1:
        raise ConfigError(
            f"{where}: dataset has discrete actions (dtype {data.actions.dtype}, shape {data.actions.shape[1:]}); "
            f"{algo} needs continuous (Box) actions"
        )
    if isinstance(env.action_space, gs.Discrete) or not isinstance(env.action_space, gs.Box):
        name = env.spec.id if env.spec else env
        raise ConfigError(f"{where}: env {name} has action space {env.action_space}; {algo} needs a Box")
    env_obs, env_act = tuple(env.observation_space.shape), tuple(env.action_space.shape)
    if tuple(data.observations.shape[1:]) != env_obs:
        raise ConfigError(
            f"{where}: observations have shape {tuple(data.observations.shape[1:])}, the env's are {env_obs}"
        )
    if tuple(data.actions.shape[1:]) != env_act:
        raise ConfigError(f"{where}: actions have shape {tuple(data.actions.shape[1:])}, the env's are {env_act}")
    if len(data):
        lo, hi = data.actions.min(axis=0), data.actions.max(axis=0)
        if np.any(lo < env.action_space.low - atol) or np.any(hi > env.action_space.high + atol):
            raise ConfigError(
                f"{where}: actions range over [{lo.min():.4g}, {hi.max():.4g}], outside the env's bounds "
                f"[{env.action_space.low.min():.4g}, {env.action_space.high.max():.4g}]: wrong env for this dataset?"
            )


def train_offline(
    run: OfflineRunConfig,
    out_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    progress: bool | None = None,
    data: Any = None,
    spec: Any = None,
    command: str | None = None,
    on_step: Callable[[int], None] | None = None,
    allow_reshift: bool = False,
) -> list[RunRecord]:
    """Load → relabel into the buffer → train M members → one record per member (see the module doc).

    ``data`` (a :class:`Transitions`) skips loading ``run.dataset``; ``spec`` (an
    :class:`~offshift.algos.registry.AlgorithmSpec`) replaces the registry's spec of ``run.algo``
    (tests, plug-ins). Data whose provenance already records a relabel is not shifted again
    (b != 0 or k != 1) unless ``allow_reshift``.
    """
    spec = algorithm_spec(spec if spec is not None else run.algo, kind="offline")
    overrides = dict(run.overrides)
    if run.gamma is not None:  # the run's discount is the algorithm's
        if "gamma" in overrides and float(overrides["gamma"]) != run.gamma:
            raise ConfigError(f"gamma={run.gamma} disagrees with gamma={overrides['gamma']} in the overrides")
        overrides["gamma"] = run.gamma
    algo_config = make_config(spec, run.preset, overrides, steps=run.trainer.steps)
    gamma, batch_size = float(algo_config.gamma), int(algo_config.batch_size)
    device = resolve_device(run.trainer.device)
    if data is None:
        from offshift.data.io import load

        data = load(run.dataset)
    where = data.meta.source or run.dataset
    shifting = run.scale != 1.0 or any(b != 0.0 for b in run.shifts)
    check_reshift(data.meta, shifting=shifting, allow=allow_reshift, where=where)
    if len(data) == 0:
        raise DatasetError(f"{where}: dataset has no transitions; nothing to train on")
    env_id = run.env_id or data.meta.env_id
    if not env_id:
        raise ConfigError(f"{where}: dataset names no environment; pass --env")
    env = make_env(env_id, max_episode_steps=run.max_episode_steps)
    try:
        check_dataset_env(data, env, algo=run.algo, where=where)
        spaces = Spaces.from_gym(env.observation_space, env.action_space)
    finally:
        env.close()
    spec.check_spaces(spaces, env_id)
    for name in spec.warmups:
        check_warmup(f"{run.algo}.{name}", getattr(algo_config, name), run.trainer.steps)

    M = len(run.shifts)
    trainer_cfg = run.trainer
    obs_shape, act_shape = tuple(data.observations.shape[1:]), tuple(data.actions.shape[1:])
    check_memory(memory_estimate(len(data), obs_shape, act_shape, num_rewards=M),
                 f"{where}: the buffer ({len(data):,} rows)", device=device)
    check_memory(batch_memory_estimate(batch_size, obs_shape, act_shape, members=M),
                 f"batch_size {batch_size:,}", device=device)
    if run.shift_via == "relabel":
        rewards = reward_columns(data, run.shifts, scale=run.scale, terminal_mode=run.member_modes, gamma=gamma)
        init_offsets = None
    else:  # absorbing mode: training on k·r+b from β ≡ training on k·r from β − b/(1−γ)
        rewards = reward_columns(data, [0.0] * M, scale=run.scale, terminal_mode=run.member_modes, gamma=gamma)
        init_offsets = torch.tensor([-b / (1.0 - gamma) for b in run.shifts], dtype=torch.float64)
    buffer = Buffer.from_transitions(
        data, rewards, device=device, seed=derive_seed(trainer_cfg.seed, BUFFER_SEED_STREAM)
    )
    agent = spec.load().make(algo_config, spaces, members=M, seed=trainer_cfg.seed, device=device,
                             init_offsets=init_offsets)
    if agent.num_policies != M or agent.members != M:
        raise ConfigError(
            f"{run.algo}: agent has {agent.members} members / {agent.num_policies} policies, expected {M}"
        )

    checksum = data.checksum()
    algo_dict = dataclasses.asdict(algo_config)
    base = {
        "kind": "offline",
        "algorithm": run.algo,
        "algo_config": algo_dict,
        "trainer": trainer_cfg.numbers_dict(batch_size=batch_size),
        "dataset_checksum": checksum,
        "env_id": env_id,
        "max_episode_steps": run.max_episode_steps,
        "scale": run.scale,
        "terminal_mode": run.terminal_mode if isinstance(run.terminal_mode, str) else list(run.terminal_mode),
        "gamma": gamma,
        "shift_via": run.shift_via,
    }
    base["trainer"].pop("device")
    group_key = config_hash({**base, "shifts": list(run.shifts), "device": str(device)})
    resume_key = extendable_key({**base, "shifts": list(run.shifts), "device": str(device)})
    dataset_info = DatasetInfo(
        dataset_id=data.meta.dataset_id,
        source=data.meta.source or run.dataset,
        checksum=checksum,
        env_id=data.meta.env_id,
        transitions=len(data),
        episodes=data.num_episodes,
    )
    templates = [
        RunRecord(
            run_key=config_hash({**base, "terminal_mode": mode, "shift": b}),  # a member's key is its single run's
            group_key=group_key,
            algorithm=run.algo,
            kind="offline",
            env_id=env_id,
            preset=run.preset,
            algo_config=algo_dict,
            dataset=dataset_info,
            shift=b,
            shifts=run.shifts,
            scale=run.scale,
            reward_transform=total_transform(data.meta, shift=b, scale=run.scale),
            terminal_mode=mode,
            gamma=gamma,
            shift_via=run.shift_via,
            seed=trainer_cfg.seed,
            policy_index=m,
            num_policies=M,
            members=M,
            command=command,
            extra={"max_episode_steps": run.max_episode_steps, "overrides": dict(run.overrides)},
        )
        for m, (b, mode) in enumerate(zip(run.shifts, run.member_modes, strict=True))
    ]
    eval_spec = EvalSpec(env=env_id, max_episode_steps=run.max_episode_steps,
                         references=reference_scores(env_id, data.meta))
    trainer = Trainer(
        agent,
        buffer,
        trainer_cfg,
        eval_spec=eval_spec,
        records=templates,
        out_dir=out_dir,
        checkpoint_key=resume_key,
        progress=progress,
        on_step=on_step,
        batch_size=batch_size,
    )
    return trainer.run(resume=resume)
