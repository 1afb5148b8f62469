"""Env creation: ids, MiniGrid MLP encoding, reduced four-room mazes, bad input."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from offshift.envs import (
    MINIGRID_INSTALL_HINT,
    MiniGridMLPObservation,
    env_spaces,
    make_env,
)
from offshift.errors import ConfigError


def test_gymnasium_ids_keep_their_time_limits():
    env = make_env("MountainCar-v0")
    assert env.spec.max_episode_steps == 200
    s = env_spaces(env)
    assert s.discrete and s.action_dim == 3 and s.obs_shape == (2,)
    env = make_env("Hopper-v5")
    assert env.spec.max_episode_steps == 1000
    s = env_spaces(env)
    assert not s.discrete and s.action_dim == 3 and s.action_high == (1.0, 1.0, 1.0)


def test_minigrid_encoding_is_normalized_view_plus_heading():
    env = make_env("MiniGrid-Empty-Random-6x6-v0")
    assert isinstance(env, MiniGridMLPObservation)
    assert env.observation_space.shape == (7 * 7 * 3 + 4,)
    obs, _ = env.reset(seed=3)
    raw = env.unwrapped.gen_obs()  # the dict observation of the same state
    image = raw["image"].astype(np.float32)
    expected = np.concatenate([(image / np.array([10.0, 5.0, 2.0], dtype=np.float32)).reshape(-1),
                               np.eye(4)[raw["direction"]]])
    np.testing.assert_allclose(obs, expected.astype(np.float32), rtol=0, atol=0)
    assert obs.dtype == np.float32 and obs.min() >= 0.0 and obs.max() <= 1.0
    assert obs[-4:].sum() == 1.0 and obs[-4:].argmax() == env.unwrapped.agent_dir
    # a turn changes the heading one-hot
    obs2, *_ = env.step(0)  # turn left
    assert obs2[-4:].argmax() == (env.unwrapped.agent_dir)
    assert obs2[-4:].argmax() != obs[-4:].argmax()


def test_minigrid_ids_use_their_own_step_limits():
    env = make_env("MiniGrid-MultiRoom-N2-S4-v0")
    assert env.unwrapped.max_steps == 40
    env.reset(seed=0)
    for t in range(40):
        _, _, terminated, truncated, _ = env.step(0)  # turning forever never reaches the goal
        if t < 39:
            assert not terminated and not truncated
    assert truncated and not terminated


@pytest.mark.parametrize("env_id,size", [("MiniGrid-FourRooms-7x7-v0", 7), ("MiniGrid-FourRooms-9x9-v0", 9)])
def test_reduced_four_rooms(env_id, size):
    env = make_env(env_id)
    obs, _ = env.reset(seed=1)
    u = env.unwrapped
    assert (u.width, u.height) == (size, size) and u.max_steps == 100
    assert obs.shape == (151,)
    # the four-room layout: walls through the middle row and column, one gap per wall segment
    from minigrid.core.world_object import Wall

    mid = size // 2
    column = [isinstance(u.grid.get(mid, y), Wall) for y in range(size)]
    assert sum(not w for w in column) == 2  # one door in each half of the middle column
    row = [isinstance(u.grid.get(x, mid), Wall) for x in range(size)]
    assert sum(not w for w in row) == 2


def test_unknown_id_is_one_line_config_error():
    with pytest.raises(ConfigError, match="unknown environment id 'NoSuchEnv-v0'") as exc:
        make_env("NoSuchEnv-v0")
    assert "\n" not in str(exc.value)
    with pytest.raises(ConfigError, match="unknown environment id"):
        make_env("Hopper-v99")


def test_missing_minigrid_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "minigrid", None)  # import minigrid -> ImportError
    with pytest.raises(ConfigError) as exc:
        make_env("MiniGrid-Empty-Random-6x6-v0")
    assert MINIGRID_INSTALL_HINT in str(exc.value) and "\n" not in str(exc.value)


def test_bad_env_kwargs():
    with pytest.raises(ConfigError, match="env_kwargs"):
        make_env("Hopper-v5", env_kwargs={"no_such_option": 1})
