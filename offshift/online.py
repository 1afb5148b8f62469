"""Online training: a collector feeding the shared Buffer, on the shared Trainer.

The :class:`Collector` is the only difference between offline and online training
(:class:`offshift.trainer.Trainer` calls ``collect(agent, buffer, steps)`` before its
updates). It

* acts with ``agent.explore(obs, step=t)`` -- or uniformly at random while
  ``t < random_steps`` (TD3's ``start_timesteps``), from its own numpy generator;
* stores ``(s, a, [k*r + b_m]_m, s', terminated)``: one reward column per agent member,
  relabeled once here with the agent's ``reward_shifts`` by
  :func:`offshift.relabel.shifted_rewards`, the function the offline relabel uses, plus
  Bernoulli(``mask_prob``) bootstrap masks when the agent asks for them (``num_masks``);
* handles terminations and truncations as gymnasium defines them. The env is a single,
  non-vector env (no autoreset), so ``s'`` of an episode's last step is the true final
  observation. Only ``terminated`` is stored as a terminal: a time-limit truncation is an
  ordinary transition whose TD target bootstraps through ``s'``. ``timeouts_as_terminals``
  stores a truncation as a terminal too -- what code on old gym's single ``done`` did, the
  reward-shifting authors' release included -- so a reproduction can say which it used;
* adds the agent's insert-time bonus to every reward column (``agent.insert_bonus(s, s')``:
  RND as the release computes it, at insert, unshifted and unscaled, after the ``k*r + b``
  relabel; 0 for the other agents);
* reports each finished episode's raw task return (no shift, no intrinsic bonus) and
  calls ``agent.end_episode(step=t)``, where the agent's switch rule lives.

Episode ``e`` is reset with a seed derived from ``(run seed, e)``, so a run is a pure
function of its seed. Resume is exact: the checkpoint holds the counters, the generator
state and the actions of the unfinished episode; loading resets that episode with its
seed and replays the actions (the supported envs are deterministic given seed and
actions), then checks that the replay reached the saved observation.

With a recorder (``offshift online --record-replay``: a
:class:`offshift.data.replay_log.ReplayLogWriter` under ``RUN/replay/``) the collector also
appends every raw transition -- ``(s, a, r, s', terminated, truncated)``, the env's reward
before any shift or bonus -- and each episode's reset seed; :meth:`Collector.state_dict`,
which the Trainer calls at every checkpoint, flushes it, so a checkpoint at env step N has a
recorded prefix of N steps, and :meth:`Collector.load_state_dict` cuts the recording back to
the checkpoint's step count. Replay datasets are read from it (:mod:`offshift.collect.replay`).

:func:`build` wires algorithm + env + collector + buffer; :func:`train_online` runs it on
the Trainer (checkpoints, resume, evaluation of the raw task return, run records).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from offshift.algos.base import OnlineAgent
from offshift.algos.registry import Spaces, make_config
from offshift.algos.registry import spec as algorithm_spec
from offshift.buffer import Buffer, check_memory, memory_estimate
from offshift.data.replay_log import ReplayLogWriter
from offshift.envs import env_spaces, make_env
from offshift.errors import CheckpointError, ConfigError, DatasetError
from offshift.relabel import check_shift_args, shifted_rewards
from offshift.trainer import (
    BUFFER_SEED_STREAM,
    EpisodeStats,
    Trainer,
    TrainerConfig,
    check_warmup,
    derive_seed,
    extendable_key,
    resolve_device,
)

_RESET_STREAM = 1
_ACTION_STREAM = 2


class Collector:
    """Steps one env with one agent's exploratory policy and fills a :class:`Buffer`."""

    def __init__(
        self,
        env_id: str,
        *,
        seed: int,
        random_steps: int = 0,
        env_kwargs: Mapping[str, Any] | None = None,
        scale: float = 1.0,
        terminal_mode: str = "plain",
        gamma: float | None = None,
        mask_prob: float = 0.5,
        env: gym.Env | None = None,
        timeouts_as_terminals: bool = False,
        minigrid_obs: str = "scaled",
    ) -> None:
        if random_steps < 0:
            raise ConfigError(f"random_steps must be >= 0, got {random_steps}")
        if not 0.0 < mask_prob <= 1.0:
            raise ConfigError(f"mask_prob must be in (0, 1], got {mask_prob}")
        check_shift_args(0.0, scale, terminal_mode, gamma)
        self.env_id = env_id
        self.minigrid_obs = minigrid_obs
        if env is None:
            env = make_env(env_id, env_kwargs=dict(env_kwargs or {}), minigrid_obs=minigrid_obs)
        self.env = env
        self.timeouts_as_terminals = bool(timeouts_as_terminals)
        self.spaces: Spaces = env_spaces(self.env)
        self.seed = int(seed)
        self.random_steps = int(random_steps)
        self.scale, self.terminal_mode, self.gamma = float(scale), terminal_mode, gamma
        self.mask_prob = float(mask_prob)
        self.rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, _ACTION_STREAM])))
        self.steps = 0
        self.episodes = 0
        self._obs: np.ndarray | None = None
        self._ep_return = 0.0
        self._ep_actions: list[np.ndarray] = []
        self.recorder: ReplayLogWriter | None = None
        """Where raw transitions are recorded (``--record-replay``); None records nothing."""
        self._reward_rows: dict[tuple[Any, ...], np.ndarray] = {}  # reward_row's recent results

    # -- helpers ------------------------------------------------------------------------
    def episode_seed(self, episode: int) -> int:
        """Reset seed of episode ``episode``: a pure function of (run seed, episode index)."""
        return int(np.random.SeedSequence([self.seed, _RESET_STREAM, int(episode)]).generate_state(1)[0])

    def make_buffer(self, agent: OnlineAgent, capacity: int, *, device: str | torch.device = "cpu",
                    seed: int | None = None) -> Buffer:
        """A buffer shaped for this env and ``agent`` (reward columns, masks, action dtype)."""
        act_shape: tuple[int, ...] = () if self.spaces.discrete else (self.spaces.action_dim,)
        check_memory(
            memory_estimate(capacity, self.spaces.obs_shape, act_shape, num_rewards=agent.members,
                            num_masks=agent.num_masks),
            f"the replay buffer ({capacity:,} rows of '{self.env_id}')", device=device,
        )
        return Buffer(
            capacity,
            self.spaces.obs_shape,
            act_shape,
            num_rewards=agent.members,
            discrete_actions=self.spaces.discrete,
            num_masks=agent.num_masks,
            device=device,
            seed=self.seed if seed is None else seed,
        )

    def reward_row(self, reward: float, terminated: bool, shifts: Sequence[float]) -> np.ndarray:
        """``[k*r + b_m]_m`` as float32 (read-only), by the offline relabel's own function.

        Most envs repeat a few reward values (MountainCar's -1, MiniGrid's 0), so the rows of
        the last 256 distinct arguments are kept: a repeat costs a dict lookup instead of one
        relabel per shift (~10 us each). The key holds the reward's sign, so -0.0 and 0.0,
        which compare equal, keep rows of their own."""
        key = (reward, math.copysign(1.0, reward), terminated, tuple(shifts), self.scale, self.terminal_mode,
               self.gamma)
        row = self._reward_rows.get(key)
        if row is None:
            r = np.array([reward], dtype=np.float64)
            d = np.array([terminated])
            cols = [
                shifted_rewards(r, d, shift=b, scale=self.scale, terminal_mode=self.terminal_mode, gamma=self.gamma)[0]
                for b in shifts
            ]
            row = np.asarray(cols, dtype=np.float32)
            row.setflags(write=False)
            if len(self._reward_rows) >= 256:
                self._reward_rows.clear()
            self._reward_rows[key] = row
        return row

    def _random_action(self) -> np.ndarray:
        if self.spaces.discrete:
            return np.asarray(self.rng.integers(self.spaces.action_dim), dtype=np.int64)
        low = np.asarray(self.spaces.action_low, dtype=np.float64)
        high = np.asarray(self.spaces.action_high, dtype=np.float64)
        return self.rng.uniform(low, high).astype(np.float32)

    def _env_action(self, action: np.ndarray) -> Any:
        return int(action) if self.spaces.discrete else action

    def _check_finite(self, what: str, value: Any) -> None:
        if not np.all(np.isfinite(value)):
            shown = value if np.ndim(value) == 0 else "an array with NaN/inf"
            raise DatasetError(
                f"env '{self.env_id}' returned a non-finite {what} ({shown}) at env step {self.steps} "
                f"(episode {self.episodes}); check the env and its reward/observation wrappers"
            )

    def _reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=self.episode_seed(self.episodes))
        obs = np.asarray(obs, dtype=np.float32)
        self._check_finite("observation", obs)
        self._ep_return, self._ep_actions = 0.0, []
        return obs

    def check_agent(self, agent: OnlineAgent, buffer: Buffer) -> None:
        if agent.num_policies != 1:
            raise ConfigError(
                f"online collection drives one policy, the agent has {agent.num_policies} "
                "(a sweep over shifts: run one process per shift)"
            )
        if len(agent.reward_shifts) != agent.members or buffer.rewards.shape[1] != agent.members:
            raise ConfigError(
                f"buffer has {buffer.rewards.shape[1]} reward column(s), agent has {agent.members} member(s) "
                f"and {len(agent.reward_shifts)} shift(s); they must agree"
            )
        if agent.num_masks and (buffer.masks is None or buffer.masks.shape[1] != agent.num_masks):
            raise ConfigError(f"the agent needs {agent.num_masks} bootstrap-mask column(s) in the buffer")

    # -- the Trainer's collector protocol -----------------------------------------------
    def collect(self, agent: OnlineAgent, buffer: Buffer, steps: int) -> list[EpisodeStats]:
        """Take ``steps`` env steps, store every transition, return the episodes that finished."""
        self.check_agent(agent, buffer)
        finished: list[EpisodeStats] = []
        shifts = tuple(agent.reward_shifts)
        for _ in range(int(steps)):
            if self._obs is None:
                obs = self._reset()
                if self.recorder is not None:
                    self.recorder.start_episode(self.episodes, self.episode_seed(self.episodes))
            else:
                obs = self._obs
            if self.steps < self.random_steps:
                action = self._random_action()
            else:
                action = agent.explore(torch.from_numpy(obs), step=self.steps).cpu().numpy()
                action = action.astype(np.int64 if self.spaces.discrete else np.float32)
            next_obs, reward, terminated, truncated, _ = self.env.step(self._env_action(action))
            next_obs = np.asarray(next_obs, dtype=np.float32)
            self._check_finite("reward", reward)
            self._check_finite("observation", next_obs)
            mask = None
            if buffer.masks is not None:
                mask = (self.rng.random(buffer.masks.shape[1]) < self.mask_prob).astype(np.float32)
            # Only a termination stops bootstrapping; next_obs is the true final observation
            # (single env, no autoreset), so a truncated transition bootstraps correctly --
            # unless the run asks for old gym's behaviour (a time limit is a terminal).
            terminal = bool(terminated) or (bool(truncated) and self.timeouts_as_terminals)
            rewards = self.reward_row(float(reward), terminal, shifts)
            rewards = rewards + np.float32(agent.insert_bonus(torch.from_numpy(obs), torch.from_numpy(next_obs)))
            buffer.add(obs, action, rewards, next_obs, terminal, mask)
            if self.recorder is not None:  # raw: the env's reward and its own terminated/truncated
                self.recorder.add(obs, action, float(reward), next_obs, bool(terminated), bool(truncated))
            self.steps += 1
            self._ep_return += float(reward)
            self._ep_actions.append(action)
            if terminated or truncated:
                finished.append(EpisodeStats(episode_return=self._ep_return, length=len(self._ep_actions)))
                self.episodes += 1
                self._obs = None
                self._ep_actions = []
                agent.end_episode(step=self.steps)
            else:
                self._obs = next_obs
        return finished

    def state_dict(self) -> dict[str, Any]:
        """Counters, generator state, and the unfinished episode (its actions and observation).

        The Trainer calls this at each checkpoint, before writing it; a recorder is flushed here,
        so the recording on disk is never behind a checkpoint (ahead of one only if its write
        then failed: resuming cuts the recording back)."""
        if self.recorder is not None:
            if self.recorder.steps != self.steps:
                raise CheckpointError(f"{self.recorder.log.folder}: the recording holds {self.recorder.steps} "
                                      f"env steps, the collector took {self.steps}")
            self.recorder.flush()
        partial = self._obs is not None
        return {
            "steps": self.steps,
            "episodes": self.episodes,
            "rng": self.rng.bit_generator.state,
            "episode_return": self._ep_return if partial else 0.0,
            "episode_actions": torch.from_numpy(np.stack(self._ep_actions)) if partial else None,
            "observation": torch.from_numpy(self._obs.copy()) if partial else None,  # type: ignore[union-attr]
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.steps = int(state["steps"])
        self.episodes = int(state["episodes"])
        self.rng.bit_generator.state = state["rng"]
        if self.recorder is not None:
            self._cut_recording()
        self._obs = None
        self._ep_return, self._ep_actions = 0.0, []
        actions = state.get("episode_actions")
        if actions is None:
            return
        # Rebuild the unfinished episode: reset with its seed, replay its actions.
        obs = self._reset()
        ret = 0.0
        for a in actions.numpy():
            obs, reward, terminated, truncated, _ = self.env.step(self._env_action(a))
            ret += float(reward)
            if terminated or truncated:
                raise CheckpointError(
                    f"collector checkpoint: replaying the unfinished episode of '{self.env_id}' ended it early"
                )
        obs = np.asarray(obs, dtype=np.float32)
        saved = state["observation"].numpy()
        if not np.array_equal(obs, saved) or ret != float(state["episode_return"]):
            raise CheckpointError(
                f"collector checkpoint: '{self.env_id}' is not deterministic under replay "
                "(the unfinished episode did not reach the saved observation); cannot resume it exactly"
            )
        self._obs, self._ep_return = obs, ret
        self._ep_actions = [np.asarray(a) for a in actions.numpy()]

    def _cut_recording(self) -> None:
        assert self.recorder is not None
        try:
            log = self.recorder.cut(self.steps)
        except DatasetError as exc:
            raise CheckpointError(f"{exc}; resume without --record-replay, or start a fresh run to record") from None
        if log.episodes != self.episodes:
            raise CheckpointError(f"{log.folder}: the recording's first {self.steps} env steps finish {log.episodes} "
                                  f"episodes, the checkpoint's collector {self.episodes}")

    def close(self) -> None:
        self.env.close()


# -- wiring -----------------------------------------------------------------------------
@dataclass
class OnlineSetup:
    """Everything one online run needs, built from (algorithm, env, seed, options)."""

    algo: str
    env_id: str
    seed: int
    config: Any
    agent: OnlineAgent
    collector: Collector
    buffer: Buffer


def build(
    algo: str,
    env_id: str,
    *,
    seed: int = 0,
    preset: str = "paper",
    device: str | torch.device = "cpu",
    env_kwargs: Mapping[str, Any] | None = None,
    buffer_size: int | None = None,
    buffer_seed: int | None = None,
    env: gym.Env | None = None,
    overrides: Mapping[str, Any] | None = None,
    timeouts_as_terminals: bool = False,
) -> OnlineSetup:
    """Config (name defaults, preset, overrides), env, agent, collector and buffer for a run."""
    spec = algorithm_spec(algo, kind="online")
    config = make_config(spec, preset, overrides)
    collector = Collector(
        env_id,
        seed=seed,
        random_steps=config.start_steps,
        env_kwargs=env_kwargs,
        env=env,
        timeouts_as_terminals=timeouts_as_terminals,
        **{name: getattr(config, name) for name in spec.collector_fields},  # declared by the spec
    )
    spec.check_spaces(collector.spaces, env_id)
    agent = spec.load().make(config, collector.spaces, seed=seed, device=device)
    capacity = int(buffer_size if buffer_size is not None else config.buffer_size)
    buffer = collector.make_buffer(agent, capacity, device=device, seed=buffer_seed)
    collector.check_agent(agent, buffer)
    return OnlineSetup(algo, env_id, int(seed), config, agent, collector, buffer)


@dataclass(frozen=True, kw_only=True)
class OnlineRunConfig:
    """Everything ``offshift online`` needs. Step counts are environment steps."""

    algo: str
    """td3, ensemble-td3, bootstrapped-td3, rrs, dqn or rnd."""
    env_id: str
    steps: int
    """Environment steps (a multiple of the algorithm's train_frequency)."""
    seed: int = 0
    preset: str = "paper"
    overrides: Mapping[str, Any] = field(default_factory=dict)
    """Algorithm Config fields set on top of the preset (shifts, batch_size, ...)."""
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """Keyword arguments of the *training* env; evaluation always uses the default env."""
    eval_every: int = 5000
    eval_episodes: int = 10
    checkpoint_every: int = 5000
    log_every: int = 1000
    keep_checkpoints: int = 2
    """Most recent checkpoints kept (more to pick a behaviour policy from a training run)."""
    device: str = "cpu"
    buffer_size: int | None = None
    """Replay capacity; None = the algorithm's."""
    timeouts_as_terminals: bool = False
    """Store a time-limit truncation as a terminal (old gym's ``done``, the release's behaviour)."""
    record_replay: bool = False
    """Record every raw transition under ``OUT/replay/`` (:mod:`offshift.data.replay_log`), the
    source of replay datasets; changes no number of the run, so it is not part of its keys."""

    def __post_init__(self) -> None:
        if not isinstance(self.steps, int) or self.steps < 1:
            raise ConfigError(f"steps must be an integer >= 1, got {self.steps!r}")
        # Checked here, in env steps: trainer_config() divides by train_frequency and clamps to
        # >= 1, which would turn a negative rate into "every step" and a bad seed into a traceback.
        for name, minimum in (("seed", 0), ("eval_every", 0), ("checkpoint_every", 0), ("log_every", 1),
                              ("eval_episodes", 1), ("keep_checkpoints", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
                raise ConfigError(f"{name} must be an integer >= {minimum}, got {value!r}")
        if self.buffer_size is not None and self.buffer_size < 1:
            raise ConfigError(f"buffer_size must be >= 1, got {self.buffer_size}")


def trainer_config(run: OnlineRunConfig, algo_config: Any) -> TrainerConfig:
    """The Trainer's settings for an online run: one trainer step = ``train_frequency`` env steps."""
    f = int(algo_config.train_frequency)
    if run.steps % f:
        raise ConfigError(f"steps ({run.steps}) must be a multiple of the algorithm's train_frequency ({f})")
    # TD3's start_timesteps / DQN's learning_starts: a budget inside it trains nothing
    check_warmup(f"{run.algo}.start_steps", int(algo_config.start_steps), run.steps, unit="env steps")

    def to_trainer(n: int) -> int:
        return 0 if n == 0 else max(1, n // f)

    return TrainerConfig(
        steps=run.steps // f,
        seed=run.seed,
        eval_every=to_trainer(run.eval_every),
        eval_episodes=run.eval_episodes,
        checkpoint_every=to_trainer(run.checkpoint_every),
        log_every=max(1, run.log_every // f),
        keep_checkpoints=run.keep_checkpoints,
        device=run.device,
        env_steps_per_step=f,
        update_after=math.ceil(int(algo_config.start_steps) / f),  # sfujim/TD3: train once t >= start_timesteps
        updates_per_step=1,
    )


def record_shift(algo: str, shifts: Sequence[float]) -> float | None:
    """The run record's single ``shift``: the one member's (td3, dqn, rnd), None for an agent whose
    members are one ensemble of critics (the spec's ``ensemble``: rrs, ensemble-td3, bootstrapped-td3)."""
    if algorithm_spec(algo).ensemble or len(shifts) != 1:
        return None
    return float(shifts[0])


def train_online(
    run: OnlineRunConfig,
    out_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    progress: bool | None = None,
    command: str | None = None,
    on_step: Callable[[int], None] | None = None,
    env: gym.Env | None = None,
) -> list[Any]:
    """Build the run, train it on the shared Trainer and return its :class:`RunRecord` (one policy)."""
    from offshift.evaluate import EvalSpec, reference_scores
    from offshift.records import RunRecord, config_hash

    device = resolve_device(run.device)
    setup = build(
        run.algo,
        run.env_id,
        seed=run.seed,
        preset=run.preset,
        device=device,
        env_kwargs=run.env_kwargs,
        buffer_size=run.buffer_size,
        buffer_seed=derive_seed(run.seed, BUFFER_SEED_STREAM),
        env=env,
        overrides=run.overrides,
        timeouts_as_terminals=run.timeouts_as_terminals,
    )
    tcfg = trainer_config(run, setup.config)
    batch_size = int(setup.config.batch_size)
    algo_dict = dataclasses.asdict(setup.config)
    shifts = tuple(float(b) for b in setup.agent.reward_shifts)
    base = {
        "kind": "online",
        "algorithm": run.algo,
        "algo_config": algo_dict,
        "trainer": {k: v for k, v in tcfg.numbers_dict(batch_size=batch_size).items() if k != "device"},
        "env_id": run.env_id,
        "env_kwargs": dict(run.env_kwargs),
        "buffer_size": run.buffer_size,
    }
    if run.timeouts_as_terminals:  # only when set: the keys of runs made before the option stay
        base["timeouts_as_terminals"] = True
    key = config_hash({**base, "device": str(device)})
    resume_key = extendable_key({**base, "device": str(device)})
    record = RunRecord(
        run_key=config_hash(base),
        group_key=key,
        algorithm=run.algo,
        kind="online",
        env_id=run.env_id,
        preset=run.preset,
        algo_config=algo_dict,
        shift=record_shift(run.algo, shifts),
        shifts=shifts,
        gamma=float(setup.config.gamma),
        seed=run.seed,
        policy_index=0,
        num_policies=1,
        members=setup.agent.members,
        command=command,
        extra={
            "env_kwargs": dict(run.env_kwargs),
            "overrides": dict(run.overrides),
            "env_steps": run.steps,
            "start_steps": int(setup.config.start_steps),
            "train_frequency": int(setup.config.train_frequency),
            "timeouts_as_terminals": run.timeouts_as_terminals,
            **({"record_replay": True} if run.record_replay else {}),  # only when set: older records stay
        },
    )
    replay_dir = os.path.join(out_dir, "replay")
    if run.record_replay:
        setup.collector.recorder = ReplayLogWriter(
            replay_dir, env_id=run.env_id, env_kwargs=run.env_kwargs, seed=run.seed, algorithm=run.algo,
            buffer_size=setup.buffer.capacity, env_steps_per_step=tcfg.env_steps_per_step,
        )
    elif resume and os.path.isdir(replay_dir):
        import sys

        print(f"offshift: {replay_dir} holds a replay recording; without --record-replay it stops at the "
              "checkpoint this run resumes from", file=sys.stderr)
    encoding = setup.collector.minigrid_obs
    eval_env: Any = (
        run.env_id if encoding == "scaled" else functools.partial(make_env, run.env_id, minigrid_obs=encoding)
    )
    trainer = Trainer(
        setup.agent,
        setup.buffer,
        tcfg,
        eval_spec=EvalSpec(env=eval_env, references=reference_scores(run.env_id)),
        records=[record],
        out_dir=out_dir,
        checkpoint_key=resume_key,
        collector=setup.collector,
        progress=progress,
        on_step=on_step,
        batch_size=batch_size,
    )
    try:
        return trainer.run(resume=resume)
    finally:
        setup.collector.close()
