"""evaluate: every episode counted once, raw returns, seeds recorded, references cited."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from offshift.data.transitions import DatasetMeta
from offshift.errors import ConfigError
from offshift.evaluate import (
    D4RL_REFERENCES,
    References,
    d4rl_references,
    episode_seeds,
    evaluate,
    reference_scores,
)


def cartpole_policy(obs: torch.Tensor) -> torch.Tensor:
    """Policy 0 balances (lean-and-velocity rule), policy 1 always pushes left: elementwise, so
    batched and single-env inference agree bit for bit."""
    a = (obs[..., 2] + 0.5 * obs[..., 3] > 0).long()
    a[1:] = 0
    return a


def pendulum_policy(obs: torch.Tensor) -> torch.Tensor:
    """Policy p: torque -(p+1)*3*theta_dot (p>=1 saturates: exercises clipping to [-2, 2])."""
    gains = torch.arange(1, obs.shape[0] + 1, dtype=obs.dtype).reshape(-1, 1, 1) * 3.0
    return -gains * obs[..., 2:3]


def single_env_returns(env_id, policy, num_policies, seeds, *, max_episode_steps=None, clip=None):
    """The plain reference loop: one env, one episode at a time, one policy at a time."""
    out = []
    for p in range(num_policies):
        rets, lens = [], []
        for s in seeds:
            env = gym.make(env_id, max_episode_steps=max_episode_steps)
            obs, _ = env.reset(seed=s)
            total, n = 0.0, 0
            while True:
                o = torch.as_tensor(np.asarray(obs, dtype=np.float32)).reshape(1, 1, -1).expand(num_policies, 1, -1)
                a = policy(o.clone())[p, 0].numpy()
                if clip is not None:
                    a = np.clip(a.astype(np.float32), *clip)
                obs, r, term, trunc, _ = env.step(a if clip is not None else int(a))
                total += r
                n += 1
                if term or trunc:
                    break
            rets.append(total)
            lens.append(n)
        out.append((rets, lens))
    return out


@pytest.mark.parametrize("max_envs", [1, 4, 64])
def test_cartpole_matches_single_env_loop(max_envs):
    res = evaluate(cartpole_policy, "CartPole-v1", num_policies=2, episodes=5, seed=3, max_envs=max_envs,
                   max_episode_steps=120)
    ref = single_env_returns("CartPole-v1", cartpole_policy, 2, res.seeds, max_episode_steps=120)
    for p in range(2):
        assert list(res.returns[p]) == ref[p][0]
        assert list(res.lengths[p]) == ref[p][1]
    assert res.seeds == episode_seeds(3, 5)
    assert res.returns[0] == (120.0,) * 5  # truncated by the TimeLimit, every episode
    assert max(res.lengths[1]) < 20  # always-left falls quickly (termination)
    assert res.normalized_scores == (None, None)


def test_pendulum_continuous_clipped_and_raw():
    res = evaluate(pendulum_policy, "Pendulum-v1", num_policies=3, episodes=4, seed=11, max_envs=5,
                   max_episode_steps=25)
    ref = single_env_returns("Pendulum-v1", pendulum_policy, 3, res.seeds, max_episode_steps=25, clip=(-2.0, 2.0))
    for p in range(3):
        assert list(res.returns[p]) == ref[p][0]
        assert res.lengths[p] == (25,) * 4
    assert all(r < 0 for row in res.returns for r in row)  # Pendulum's rewards are all negative


class CountingEnv(gym.Env):
    """Episode length = 1 + seed % 5, reward 1 per step; the last step's reward is 10 (so a
    missed or double-counted episode, or a counted autoreset step, changes the sums)."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.length = 1 + (seed % 5 if seed is not None else 100)  # an unseeded reset would be long
        self.t = 0
        return np.array([self.length, 0], np.float32), {}

    def step(self, action):
        self.t += 1
        done = self.t >= self.length
        return np.array([self.length, self.t], np.float32), 10.0 if done else 1.0, done, False, {}


@pytest.mark.parametrize("max_envs", [1, 2, 3, 7, 100])
def test_every_episode_counted_once_under_autoreset(max_envs):
    P, E = 2, 9
    res = evaluate(lambda o: torch.zeros(o.shape[:2], dtype=torch.long), CountingEnv, num_policies=P,
                   episodes=E, seed=5, max_envs=max_envs)
    expect_len = [1 + s % 5 for s in res.seeds]
    for p in range(P):
        assert list(res.lengths[p]) == expect_len
        assert list(res.returns[p]) == [float(n - 1) + 10.0 for n in expect_len]


def test_act_fn_shape_is_checked():
    with pytest.raises(ValueError, match="expected"):
        evaluate(lambda o: torch.zeros(o.shape[0], dtype=torch.long), "CartPole-v1", num_policies=1, episodes=1)


class _DictObsEnv(gym.Env):
    """Observations are a Dict: no array for evaluate to batch."""

    observation_space = spaces.Dict({"x": spaces.Box(-1.0, 1.0, (2,), np.float32)})
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return {"x": np.zeros(2, np.float32)}, {}

    def step(self, action):
        return {"x": np.zeros(2, np.float32)}, 0.0, True, False, {}


def test_non_array_observations_are_a_config_error():
    # was a TypeError (tuple(None) of the Dict space's shape), with the vector env left open
    with pytest.raises(ConfigError, match="array observations"):
        evaluate(lambda o: torch.zeros(1, 1, dtype=torch.long), _DictObsEnv, episodes=1)


def test_unknown_env_is_a_config_error():
    with pytest.raises(ConfigError, match="NoSuchEnv"):
        evaluate(cartpole_policy, "NoSuchEnv-v0", episodes=1)


def test_seeds_depend_on_run_seed_and_index_only():
    a, b = episode_seeds(0, 5), episode_seeds(0, 8)
    assert b[:5] == a and len(set(b)) == 8
    assert episode_seeds(1, 5) != a


def test_references_priority_and_formula():
    assert d4rl_references("Pendulum-v1") is None
    hop = d4rl_references("Hopper-v5")
    assert (hop.min_score, hop.max_score) == D4RL_REFERENCES["hopper"] == (-20.272305, 3234.3)
    assert "D4RL" in hop.source and "Hopper-v5" in hop.source
    assert d4rl_references("Walker2d-v4").max_score == 4592.3
    assert d4rl_references("HalfCheetah-v5").min_score == -280.178953
    meta = DatasetMeta(dataset_id="mine/hopper-v0", ref_min_score=0.0, ref_max_score=200.0)
    ref = reference_scores("Hopper-v5", meta)
    assert (ref.min_score, ref.max_score) == (0.0, 200.0) and "mine/hopper-v0" in ref.source
    assert reference_scores("Hopper-v5", DatasetMeta()) == hop
    assert reference_scores("CartPole-v1", DatasetMeta()) is None
    r = References(min_score=-20.0, max_score=180.0, source="x")
    assert r.normalize(80.0) == pytest.approx(50.0)
    with pytest.raises(ConfigError):
        References(min_score=1.0, max_score=1.0, source="x")


def test_normalized_score_uses_mean_raw_return():
    ref = References(min_score=0.0, max_score=1000.0, source="test")
    res = evaluate(cartpole_policy, "CartPole-v1", num_policies=2, episodes=3, seed=0, references=ref,
                   max_episode_steps=50)
    assert res.normalized_scores[0] == pytest.approx(100 * 50.0 / 1000.0)
    assert res.normalized_scores[1] == pytest.approx(100 * np.mean(res.returns[1]) / 1000.0)


def _noisy_policy(seed: int):
    """Pendulum torques from the observation plus noise drawn per call for every slot, as BCQ's
    candidate sampling draws it ([W, ...], shared by the policies)."""
    g = torch.Generator().manual_seed(seed)

    def act(obs: torch.Tensor) -> torch.Tensor:
        noise = torch.randn(obs.shape[1], 1, generator=g)  # [W, 1]
        return (obs[..., :1] + noise[None]).clamp(-2, 2)

    return act


def test_a_policys_episodes_do_not_depend_on_how_many_policies_run_beside_it():
    alone = evaluate(_noisy_policy(0), "Pendulum-v1", num_policies=1, episodes=10, seed=3, max_envs=64,
                     max_episode_steps=20)
    crowded = evaluate(_noisy_policy(0), "Pendulum-v1", num_policies=12, episodes=10, seed=3, max_envs=64,
                       max_episode_steps=20)  # 12 x 10 slots: more than 64 in all
    assert crowded.returns[0] == alone.returns[0] and crowded.lengths[0] == alone.lengths[0]


def test_envs_built_before_a_failure_are_closed():
    made, closed = [], []

    class Env(gym.Env):
        observation_space = spaces.Box(-1, 1, (2,))
        action_space = spaces.Box(-1, 1, (1,))

        def close(self):
            closed.append(self)
            if len(closed) == 1:
                raise RuntimeError("close failed")  # one env failing to close leaves no other open

    def factory():
        if len(made) == 3:
            raise RuntimeError("no fourth env")
        made.append(Env())
        return made[-1]

    with pytest.raises(RuntimeError, match="no fourth env"):
        evaluate(lambda o: torch.zeros(*o.shape[:2], 1), factory, num_policies=1, episodes=5)
    assert len(made) == 3 and set(map(id, closed)) == set(map(id, made))


def _linear_policy(obs: torch.Tensor) -> torch.Tensor:
    """A fixed deterministic map of each observation to Hopper's 3 torques, different per policy."""
    g = torch.Generator().manual_seed(0)
    w = torch.randn(obs.shape[0], obs.shape[-1], 3, generator=g, dtype=obs.dtype)
    return 0.2 * torch.tanh(torch.bmm(obs, w))


@pytest.mark.parametrize(
    ("env_id", "policy", "limits"),
    [
        ("Hopper-v5", _linear_policy, (40, 15)),
        ("MountainCar-v0", lambda o: (o[..., 1] > 0).long() * 2, (60, 30)),
        ("MiniGrid-Empty-Random-6x6-v0", lambda o: (o.sum(-1) * 7).long() % 3, (30, 12)),
    ],
)
def test_kept_envs_play_the_same_episodes_as_new_ones(env_id, policy, limits):
    from offshift.evaluate import EnvPool

    pool = EnvPool()
    kw = dict(num_policies=2, episodes=3)
    try:
        first = evaluate(policy, env_id, seed=3, max_episode_steps=limits[0], pool=pool, **kw)
        kept = pool.take(env_id, 6, env_kwargs=None, max_episode_steps=limits[0])
        for e in kept:  # leave every kept env mid-episode, its TimeLimit count part-used
            e.reset(seed=123)
            for _ in range(5):
                e.step(e.action_space.sample())
        again = evaluate(policy, env_id, seed=3, max_episode_steps=limits[0], pool=pool, **kw)
        other = evaluate(policy, env_id, seed=4, max_episode_steps=limits[1], pool=pool, **kw)
        assert pool.take(env_id, 6, env_kwargs=None, max_episode_steps=limits[0]) == kept  # the same envs
    finally:
        pool.close()
    fresh = evaluate(policy, env_id, seed=3, max_episode_steps=limits[0], **kw)
    fresh_other = evaluate(policy, env_id, seed=4, max_episode_steps=limits[1], **kw)
    for got in (first, again):
        assert got.returns == fresh.returns and got.lengths == fresh.lengths
    assert other.returns == fresh_other.returns and other.lengths == fresh_other.lengths
    assert max(max(x) for x in other.lengths) <= limits[1] < max(max(x) for x in fresh.lengths)


def test_a_pool_makes_factory_envs_anew_and_close_empties_it():
    from offshift.evaluate import EnvPool

    made: list[gym.Env] = []

    def factory():
        made.append(gym.make("Pendulum-v1", max_episode_steps=5))
        return made[-1]

    pool = EnvPool()
    for _ in range(2):
        evaluate(lambda o: torch.zeros(*o.shape[:2], 1), factory, episodes=2, pool=pool)
    assert len(made) == 4  # a factory's env may carry state of its own: never kept
    evaluate(lambda o: torch.zeros(*o.shape[:2], 1), "Pendulum-v1", episodes=2, max_episode_steps=5, pool=pool)
    assert len(pool.take("Pendulum-v1", 2, env_kwargs=None, max_episode_steps=5)) == 2
    pool.close()
    assert pool._envs == {}
