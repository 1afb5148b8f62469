"""Environment creation for the online algorithms: one place that turns an id into an env.

Supported ids
-------------
* gymnasium's own ids: classic control (``MountainCar-v0``, ``CartPole-v1``, ...) and
  MuJoCo (``Hopper-v5``, ``Walker2d-v5``, ``HalfCheetah-v5``, ``Humanoid-v5``), made with
  ``gymnasium.make`` and so with the spec's own ``TimeLimit`` (1000 steps for MuJoCo, 200
  for MountainCar). A time limit is a *truncation* (bootstraps), a fall is a *termination*.
* MiniGrid ids (``MiniGrid-*``, ``BabyAI-*``; needs ``pip install 'offshift[minigrid]'``),
  wrapped by :class:`MiniGridMLPObservation` so that an MLP can read them. MiniGrid
  enforces its own ``max_steps`` and reports it as a truncation: Empty-Random-6x6 144
  steps, MultiRoom-N2-S4 40, FourRooms 100.

The paper's discrete exploration tasks (Sun et al., appendix C.3) are MountainCar-v0,
``MiniGrid-Empty-Random-6x6-v0``, ``MiniGrid-MultiRoom-N2-S4-v0`` and FourRooms "with a
smaller maze of size 7 and 9". minigrid 3.x fixes ``FourRoomsEnv``'s size at 19 (no size
keyword: ``width``/``height`` are set inside its ``__init__``), so this module registers
``MiniGrid-FourRooms-7x7-v0`` and ``MiniGrid-FourRooms-9x9-v0`` -- the ids the authors'
release uses in its README -- as the same four-room generator on a 7x7 / 9x9 grid (outer
walls included, so each room is 2x2 / 3x3 cells), with FourRooms' own ``max_steps=100``.
They are registered lazily, the first time a MiniGrid id is made.

MLP observation encoding for MiniGrid
-------------------------------------
The agent's 7x7 egocentric partial view ``image[7, 7, 3]`` holds per cell
``(object index 0..10, colour index 0..5, door state 0..2)``. We divide the three channels
by their maxima (10, 5, 2), flatten in C order (row, column, channel) to 147 floats in
[0, 1], and append the absolute heading ``direction`` (0..3) one-hot: a float32 vector of
151 values (``minigrid_obs="scaled"``). The reward-shifting authors' release fed the raw
flattened ``image`` -- 147 integers up to 10, no heading (``Exploration-RND/dqn_rnd.py``:
``obs['image'].flatten()``): ``minigrid_obs="raw"``, :class:`MiniGridRawObservation`, which
the DQN/RND ``paper`` preset uses. The mission string is dropped: it is constant for these
tasks.
"""

from __future__ import annotations

from typing import Any, cast

import gymnasium as gym
import numpy as np

from offshift.algos.registry import Spaces
from offshift.errors import ConfigError

MINIGRID_PREFIXES = ("MiniGrid-", "BabyAI-")
MINIGRID_INSTALL_HINT = "pip install 'offshift[minigrid]'"
SMALL_FOUR_ROOMS = {"MiniGrid-FourRooms-7x7-v0": 7, "MiniGrid-FourRooms-9x9-v0": 9}
"""Four-room mazes at the paper's reduced sizes (id -> grid size, walls included)."""

# Channel maxima of MiniGrid's cell encoding (minigrid.core.constants): OBJECT_TO_IDX goes
# up to 'agent' = 10, COLOR_TO_IDX up to 'grey' = 5, STATE_TO_IDX up to 'locked' = 2.
_MINIGRID_CHANNEL_MAX = np.array([10.0, 5.0, 2.0], dtype=np.float32)

def is_minigrid(env_id: str) -> bool:
    return env_id.startswith(MINIGRID_PREFIXES)


def _image_space(env: gym.Env) -> gym.spaces.Box:
    """The ``image`` entry of a MiniGrid env's dict observation space."""
    return cast(gym.spaces.Box, cast(gym.spaces.Dict, env.observation_space)["image"])


class MiniGridMLPObservation(gym.ObservationWrapper):
    """MiniGrid dict observation -> float32 ``[7*7*3 + 4]`` (see the module docstring)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        image_space = _image_space(env)
        self._view_shape = tuple(image_space.shape)  # (view, view, 3)
        dim = int(np.prod(self._view_shape)) + 4
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(dim,), dtype=np.float32)

    def observation(self, observation: dict[str, Any]) -> np.ndarray:
        image = np.asarray(observation["image"], dtype=np.float32) / _MINIGRID_CHANNEL_MAX  # [7, 7, 3]
        heading = np.zeros(4, dtype=np.float32)
        heading[int(observation["direction"])] = 1.0
        return np.concatenate([image.reshape(-1), heading])  # [151]


class MiniGridRawObservation(gym.ObservationWrapper):
    """MiniGrid dict observation -> the raw flattened ``image`` as float32 ``[7*7*3]`` (the release's input)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        image_space = _image_space(env)
        dim = int(np.prod(image_space.shape))
        self.observation_space = gym.spaces.Box(0.0, 255.0, shape=(dim,), dtype=np.float32)

    def observation(self, observation: dict[str, Any]) -> np.ndarray:
        return np.asarray(observation["image"], dtype=np.float32).reshape(-1)  # [147]


MINIGRID_OBS_WRAPPERS = {"scaled": MiniGridMLPObservation, "raw": MiniGridRawObservation}


def _import_minigrid(env_id: str) -> None:
    try:
        import minigrid  # noqa: F401  (registers the MiniGrid-* ids with gymnasium)
    except ImportError as exc:
        raise ConfigError(f"environment '{env_id}' needs the minigrid package: {MINIGRID_INSTALL_HINT}") from exc
    _register_small_four_rooms()


def _small_four_rooms(**kwargs: Any) -> gym.Env:
    """Entry point for the reduced four-room mazes (minigrid imported only here); gymnasium passes
    the registered ``size`` as a keyword."""
    env: gym.Env = _small_four_rooms_class()(**kwargs)
    return env


_SMALL_FOUR_ROOMS_CLASS: type | None = None


def _small_four_rooms_class() -> type:
    global _SMALL_FOUR_ROOMS_CLASS
    if _SMALL_FOUR_ROOMS_CLASS is None:
        from minigrid.core.mission import MissionSpace
        from minigrid.envs import FourRoomsEnv
        from minigrid.minigrid_env import MiniGridEnv

        class SmallFourRoomsEnv(FourRoomsEnv):
            """``FourRoomsEnv`` with the grid size as a parameter (its generator is size-agnostic)."""

            def __init__(self, size: int = 9, agent_pos=None, goal_pos=None, max_steps: int = 100, **kwargs: Any):
                if size < 5:
                    raise ConfigError(f"four-room size must be >= 5, got {size}")
                self._agent_default_pos = agent_pos
                self._goal_default_pos = goal_pos
                self.size = size
                MiniGridEnv.__init__(
                    self,
                    mission_space=MissionSpace(mission_func=FourRoomsEnv._gen_mission),
                    width=size,
                    height=size,
                    max_steps=max_steps,
                    **kwargs,
                )

        _SMALL_FOUR_ROOMS_CLASS = SmallFourRoomsEnv
    return _SMALL_FOUR_ROOMS_CLASS


def _register_small_four_rooms() -> None:
    for env_id, size in SMALL_FOUR_ROOMS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=_small_four_rooms, kwargs={"size": size})


def make_env(
    env_id: str, *, env_kwargs: dict[str, Any] | None = None, render_mode: str | None = None,
    minigrid_obs: str = "scaled",
) -> gym.Env:
    """A single (non-vector) env for ``env_id``; MiniGrid ids get the MLP observation encoding
    ``minigrid_obs`` (``scaled`` or ``raw``, see the module docstring; ignored for other ids).

    ``env_kwargs`` go to ``gymnasium.make`` (e.g. ``{"healthy_reward": 0.0}`` for Humanoid's
    alive-bonus ablation). Raises :class:`ConfigError` with one line for an unknown id or a
    missing optional dependency.
    """
    if not isinstance(env_id, str) or not env_id:
        raise ConfigError(f"env id must be a non-empty string, got {env_id!r}")
    if minigrid_obs not in MINIGRID_OBS_WRAPPERS:
        raise ConfigError(f"minigrid_obs must be one of {', '.join(MINIGRID_OBS_WRAPPERS)}, got {minigrid_obs!r}")
    minigrid = is_minigrid(env_id)
    if minigrid:
        _import_minigrid(env_id)
    kwargs = dict(env_kwargs or {})
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.DependencyNotInstalled as exc:
        raise ConfigError(f"environment '{env_id}' needs a missing dependency: {_one_line(exc)}") from exc
    except gym.error.Error as exc:
        raise ConfigError(f"unknown environment id '{env_id}': {_one_line(exc)}") from exc
    except TypeError as exc:  # an env_kwargs key the env does not take
        raise ConfigError(f"environment '{env_id}' rejected env_kwargs {kwargs}: {_one_line(exc)}") from exc
    if minigrid:
        env = MINIGRID_OBS_WRAPPERS[minigrid_obs](env)
    return env


def env_spaces(env: gym.Env) -> Spaces:
    return Spaces.from_gym(env.observation_space, env.action_space)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())
