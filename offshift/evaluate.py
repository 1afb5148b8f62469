"""Score policies in the real environment: one function for every algorithm.

``evaluate`` runs ``episodes`` episodes of each of ``num_policies`` policies (a shift
sweep's M members, or one policy) in a gymnasium vector env with batched inference, and
returns every episode's **raw** environment return and length -- never a shifted reward,
never an intrinsic bonus: the env's own reward is summed, so nothing an algorithm does to
its training rewards can leak in.

Normalized score (D4RL's convention)::

    score = 100 * (R - ref_min) / (ref_max - ref_min)

with the references taken from the dataset's metadata when it has them, else D4RL's
published table for Hopper/Walker2d/HalfCheetah (:data:`D4RL_REFERENCES`), else none: the
score is then ``None``, never a guess.

Seeds: episode ``j`` of every policy is reset with ``episode_seeds(seed, episodes)[j]``
(derived from the run seed and the episode index, recorded in the result), so all
policies meet the same start states (a paired comparison), every evaluation of a run
uses the same episodes, and any one episode can be replayed alone with
``env.reset(seed=s)``.

Autoreset: gymnasium 1.x vector envs default to next-step autoreset -- the step after an
episode ends only resets that sub-env (reward 0, action ignored). We never let that
happen to an episode we count: a sub-env whose episode ended is reset at once through
``reset(seed=..., options={"reset_mask": ...})`` with the next episode's seed, or, when its
policy has no episodes left, marked idle, and everything an idle sub-env does afterwards
(its unseeded autoreset included) is ignored. Each episode is counted exactly once.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import torch

from offshift.errors import ConfigError

ActFn = Callable[[torch.Tensor], torch.Tensor]
"""``[P, B, *obs] float32 -> [P, B, *act]`` (float for Box actions, integer for Discrete)."""

EnvSource = str | Callable[[], Any]
"""A gymnasium id, or a zero-argument factory returning a ready env (wrappers applied)."""

# D4RL's reference returns (d4rl/infos.py, REF_MIN_SCORE / REF_MAX_SCORE, identical for
# every <env>-<dataset>-v0/v1/v2 entry): min = a random policy, max = an expert (SAC).
# Measured by D4RL on the gym MuJoCo v2/v3 tasks; the v4/v5 tasks share their reward
# functions, which is why D4RL-style benchmarks apply them there, but the source string
# says so.
D4RL_REFERENCES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
    "halfcheetah": (-280.178953, 12135.0),
}
_D4RL_ENV_NAMES = {"Hopper": "hopper", "Walker2d": "walker2d", "HalfCheetah": "halfcheetah"}

EVAL_SEED_STREAM = 0x5EED_E7A1  # separates evaluation seeds from every other use of the run seed


@dataclass(frozen=True, kw_only=True)
class References:
    """Reference returns for the normalized score and where they come from."""

    min_score: float
    """Return that scores 0 (a random policy)."""
    max_score: float
    """Return that scores 100 (an expert policy)."""
    source: str

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_score) and math.isfinite(self.max_score)) or self.max_score == self.min_score:
            raise ConfigError(f"reference scores must be finite and differ, got {self.min_score}, {self.max_score}")

    def normalize(self, ret: float) -> float:
        return 100.0 * (float(ret) - self.min_score) / (self.max_score - self.min_score)

    def to_dict(self) -> dict[str, Any]:
        return {"min_score": self.min_score, "max_score": self.max_score, "source": self.source}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> References:
        return cls(min_score=float(d["min_score"]), max_score=float(d["max_score"]), source=str(d["source"]))


def d4rl_references(env_id: str | None) -> References | None:
    """D4RL's published references for ``Hopper-v*``, ``Walker2d-v*``, ``HalfCheetah-v*``."""
    if not env_id:
        return None
    name = env_id.split("/")[-1].split("-v")[0]
    key = _D4RL_ENV_NAMES.get(name)
    if key is None:
        return None
    lo, hi = D4RL_REFERENCES[key]
    return References(
        min_score=lo,
        max_score=hi,
        source=f"D4RL published table (d4rl/infos.py REF_MIN_SCORE/REF_MAX_SCORE '{key}'; "
        f"measured on gym MuJoCo v2, applied to {env_id})",
    )


def reference_scores(env_id: str | None, meta: Any = None) -> References | None:
    """Dataset metadata first (``meta.ref_min_score``/``ref_max_score``), then D4RL's table, else None."""
    if meta is not None and meta.ref_min_score is not None and meta.ref_max_score is not None:
        where = meta.dataset_id or meta.source or "dataset"
        src = meta.ref_source or f"dataset metadata of {where}"
        return References(min_score=float(meta.ref_min_score), max_score=float(meta.ref_max_score), source=src)
    return d4rl_references(env_id)


def episode_seeds(seed: int, episodes: int) -> tuple[int, ...]:
    """Reset seed of episode ``j`` = f(run seed, j): fixed, recorded, independent of batching."""
    return tuple(
        int(np.random.SeedSequence([EVAL_SEED_STREAM, int(seed), j]).generate_state(1, dtype=np.uint32)[0])
        for j in range(episodes)
    )


def make_env(env: EnvSource, *, env_kwargs: Mapping[str, Any] | None = None,
             max_episode_steps: int | None = None) -> Any:
    """One env from an id (:func:`offshift.envs.make_env`: MiniGrid ids get their MLP encoding,
    unknown ids a :class:`ConfigError`) or from a zero-argument factory."""
    import gymnasium as gym

    if callable(env):
        if env_kwargs:
            raise ConfigError("env_kwargs apply to a gymnasium id, not to an env factory")
        made = env()
        if max_episode_steps is not None:
            made = gym.wrappers.TimeLimit(made, max_episode_steps=max_episode_steps)
        return made
    from offshift.envs import make_env as make_by_id

    kwargs = dict(env_kwargs or {})
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps  # replaces the spec's TimeLimit
    return make_by_id(env, env_kwargs=kwargs)


def env_name(env: EnvSource, made: Any = None) -> str:
    if isinstance(env, str):
        return env
    spec = getattr(made, "spec", None)
    return spec.id if spec is not None and spec.id else getattr(env, "__name__", repr(env))


class EnvPool:
    """Envs kept from one :func:`evaluate` call to the next (a Trainer's periodic evaluations).

    Making a MuJoCo env compiles its model, which costs as much as tens of steps, so an
    evaluation of short episodes spent most of its time making envs. A pool makes each slot's
    env once and hands the same env to every later call. That changes no episode: every episode
    starts with ``env.reset(seed=...)``, which sets all that an env made from a gymnasium id
    carries (its RNG, the simulator state, TimeLimit's step count), so a kept env plays the same
    episode as a new one (tested against fresh envs, mid-episode leftovers included). Only envs
    made from an id are kept; a factory may return wrappers with state of their own (a running
    observation normalisation), so it is called anew on every evaluation. The kept envs hold
    their memory until :meth:`close` (about 1.3 MB per Hopper-v5 env: 60 for 12 policies of 5
    episodes).
    """

    def __init__(self) -> None:
        self._envs: dict[tuple[str, str, int | None], list[Any]] = {}

    def take(self, env_id: str, n: int, *, env_kwargs: Mapping[str, Any] | None,
             max_episode_steps: int | None) -> list[Any]:
        """``n`` envs of ``env_id`` (made now where the pool holds fewer)."""
        key = (env_id, repr(sorted((env_kwargs or {}).items())), max_episode_steps)
        kept = self._envs.setdefault(key, [])
        while len(kept) < n:
            kept.append(make_env(env_id, env_kwargs=env_kwargs, max_episode_steps=max_episode_steps))
        return kept[:n]

    def close(self) -> None:
        """Close every kept env; the pool can be used again afterwards (it makes new ones)."""
        envs = [e for kept in self._envs.values() for e in kept]
        self._envs.clear()
        _close_all(envs)


def _close_all(envs: list[Any]) -> None:
    for e in envs:
        try:
            e.close()
        except Exception:  # noqa: BLE001 - one env failing to close must not leave the others open
            pass


@dataclass(frozen=True, kw_only=True)
class EvalResult:
    """Per-policy, per-episode raw returns; ``returns[p][j]`` is policy p on the episode seeded ``seeds[j]``."""

    env_id: str
    returns: tuple[tuple[float, ...], ...]  # [P][E] raw environment returns
    lengths: tuple[tuple[int, ...], ...]  # [P][E]
    seeds: tuple[int, ...]  # [E]
    references: References | None = None
    wall_time_s: float = 0.0
    env_steps: int = 0
    """Env steps taken (the episodes' steps: idle slots are not stepped)."""

    @property
    def num_policies(self) -> int:
        return len(self.returns)

    @property
    def mean_returns(self) -> tuple[float, ...]:
        return tuple(float(np.mean(r)) for r in self.returns)

    @property
    def std_returns(self) -> tuple[float, ...]:
        return tuple(float(np.std(r)) for r in self.returns)

    @property
    def normalized_scores(self) -> tuple[float | None, ...]:
        """``100·(mean R − ref_min)/(ref_max − ref_min)`` per policy; None without references."""
        if self.references is None:
            return tuple(None for _ in self.returns)
        return tuple(self.references.normalize(m) for m in self.mean_returns)


@dataclass(frozen=True, kw_only=True)
class EvalSpec:
    """What the Trainer needs to call :func:`evaluate` every N steps."""

    env: EnvSource
    episodes: int = 10
    seed: int = 0
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    max_episode_steps: int | None = None
    references: References | None = None
    max_envs: int = 64

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError(f"eval episodes must be >= 1, got {self.episodes}")
        if self.max_envs < 1:
            raise ConfigError(f"max_envs must be >= 1, got {self.max_envs}")

    def run(self, act_fn: ActFn, *, num_policies: int, device: str | torch.device = "cpu",
            pool: EnvPool | None = None) -> EvalResult:
        return evaluate(
            act_fn,
            self.env,
            num_policies=num_policies,
            episodes=self.episodes,
            seed=self.seed,
            env_kwargs=self.env_kwargs,
            max_episode_steps=self.max_episode_steps,
            references=self.references,
            max_envs=self.max_envs,
            device=device,
            pool=pool,
        )


def evaluate(
    act_fn: ActFn,
    env: EnvSource,
    *,
    num_policies: int = 1,
    episodes: int = 10,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    max_episode_steps: int | None = None,
    references: References | None = None,
    max_envs: int = 64,
    device: str | torch.device = "cpu",
    pool: EnvPool | None = None,
) -> EvalResult:
    """Run ``episodes`` episodes of each of ``num_policies`` policies; return raw returns and lengths.

    ``act_fn`` maps observations ``[P, W, *obs]`` (float32 on ``device``) to actions
    ``[P, W, *act]``, where ``W = min(episodes, max_envs)`` envs run per policy. W does not
    depend on P, so a policy's episodes (and the act noise it draws per slot) are the same
    however many policies are evaluated beside it. It is called under ``torch.no_grad()``. Box
    actions are clipped to the action space's bounds; Discrete actions are cast to int64.
    With a ``pool`` the envs of a gymnasium id are taken from it and left in it (see
    :class:`EnvPool`: the same episodes, without making the envs again).
    """
    from gymnasium.spaces import Box, Discrete

    if num_policies < 1 or episodes < 1 or max_envs < 1:
        raise ConfigError(f"num_policies, episodes and max_envs must be >= 1, got {num_policies}, "
                          f"{episodes}, {max_envs}")
    P, E = int(num_policies), int(episodes)
    W = min(E, max_envs)
    n = P * W
    seeds = episode_seeds(seed, E)
    device = torch.device(device)
    t0 = time.perf_counter()

    # One env per slot, stepped in a plain loop: only the slots whose episode is still running
    # (a vector env would step the idle ones too, and pay its autoreset and info bookkeeping).
    pooled = pool if isinstance(env, str) else None  # a factory's envs are never kept
    envs: list[Any] = []
    try:
        if pooled is not None:
            envs = pooled.take(cast(str, env), n, env_kwargs=env_kwargs, max_episode_steps=max_episode_steps)
        else:
            for _ in range(n):
                envs.append(make_env(env, env_kwargs=env_kwargs, max_episode_steps=max_episode_steps))
        first = envs[0]
        name = env_name(env, first)
        act_space, obs_space = first.action_space, first.observation_space
        if obs_space.shape is None or not isinstance(obs_space, (Box, Discrete)):  # Dict, Tuple, Text, ...
            raise ConfigError(f"evaluate supports array observations (Box, Discrete), got {obs_space}")
        obs_shape = tuple(obs_space.shape)
        if isinstance(act_space, Box):
            act_shape, low, high = tuple(act_space.shape), act_space.low, act_space.high
        elif isinstance(act_space, Discrete):
            act_shape, low, high = (), None, None
        else:
            raise ConfigError(f"evaluate supports Box and Discrete action spaces, got {act_space}")

        # slot (p, w) runs policy p; episode[p, w] is the episode index it is running, -1 when idle.
        episode = np.tile(np.arange(W), (P, 1))  # [P, W]
        next_episode = np.full(P, W)  # [P]
        ret = np.zeros((P, W), dtype=np.float64)
        length = np.zeros((P, W), dtype=np.int64)
        returns = np.full((P, E), np.nan, dtype=np.float64)
        lengths = np.zeros((P, E), dtype=np.int64)
        env_steps = 0
        obs = np.zeros((n, *obs_shape), dtype=np.float32)
        for i, first_episode in enumerate(episode.reshape(-1).tolist()):
            obs[i] = np.asarray(envs[i].reset(seed=seeds[first_episode])[0], dtype=np.float32)
        active = np.ones(n, dtype=np.bool_)
        while active.any():
            obs_t = torch.as_tensor(obs, device=device).reshape(P, W, *obs_shape)
            with torch.no_grad():
                act_t = act_fn(obs_t)
            if tuple(act_t.shape) != (P, W, *act_shape):
                raise ValueError(f"act_fn returned shape {tuple(act_t.shape)}, expected {(P, W, *act_shape)}")
            actions = act_t.detach().cpu().numpy().reshape(n, *act_shape)
            if low is not None:
                actions = np.clip(actions.astype(act_space.dtype), low, high)
            else:
                actions = actions.astype(np.int64)
            for i in map(int, np.flatnonzero(active)):
                o, reward, terminated, truncated, _ = envs[i].step(actions[i])
                env_steps += 1
                p, w = divmod(i, W)
                ret[p, w] += float(reward)
                length[p, w] += 1
                if not (terminated or truncated):
                    obs[i] = np.asarray(o, dtype=np.float32)
                    continue
                j = int(episode[p, w])
                returns[p, j], lengths[p, j] = ret[p, w], length[p, w]
                ret[p, w], length[p, w] = 0.0, 0
                if next_episode[p] < E:
                    episode[p, w] = next_episode[p]
                    next_episode[p] += 1
                    obs[i] = np.asarray(envs[i].reset(seed=seeds[episode[p, w]])[0], dtype=np.float32)
                else:
                    episode[p, w] = -1  # idle: no longer stepped
                    active[i] = False
    finally:
        if pooled is None:
            _close_all(envs)
    assert not np.isnan(returns).any() and (lengths > 0).all()
    return EvalResult(
        env_id=name,
        returns=tuple(tuple(float(x) for x in row) for row in returns),
        lengths=tuple(tuple(int(x) for x in row) for row in lengths),
        seeds=seeds,
        references=references,
        wall_time_s=time.perf_counter() - t0,
        env_steps=env_steps,
    )


def agent_act_fn(agent: Any) -> ActFn:
    """The deterministic policy of an :class:`~offshift.algos.base.Agent` as an ``ActFn``."""

    def act(obs: torch.Tensor) -> torch.Tensor:
        return agent.act(obs, explore=False)

    return act

