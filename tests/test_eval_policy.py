"""Evaluation scores the deterministic policy, never the exploration policy.

The agents below act differently with and without ``explore``; every recorded return must
be the deterministic policy's, replayed here with a plain one-env loop on the recorded
episode seeds.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from offshift.algos import td3
from offshift.algos.registry import Spaces
from offshift.buffer import Buffer
from offshift.evaluate import EvalSpec, agent_act_fn, evaluate
from offshift.records import RunRecord
from offshift.train import Trainer, TrainerConfig

ENV, STEPS = "Pendulum-v1", 25


def deterministic(obs: torch.Tensor) -> torch.Tensor:
    """A damping controller, ``-2*theta_dot`` (saturating at the torque bound)."""
    return -2.0 * obs[..., 2:3]


class TwoFacedAgent:
    """Acts with the damping controller; with ``explore`` it pushes full torque instead."""

    members = num_policies = 1

    def __init__(self) -> None:
        self.explore_calls = 0
        self.w = torch.zeros(1, requires_grad=True)

    def act(self, observations: torch.Tensor, *, explore: bool = False) -> torch.Tensor:
        if explore:
            self.explore_calls += 1
            return torch.full((*observations.shape[:-1], 1), 2.0)
        return deterministic(observations)

    def update(self, batch):
        return {"loss": torch.zeros(())}

    def state_dict(self):
        return {"w": self.w.detach().clone()}

    def load_state_dict(self, state):
        self.w.data.copy_(state["w"])


def replay(seeds, policy=deterministic):
    """One env, one episode at a time: the returns the deterministic policy earns."""
    out = []
    for s in seeds:
        env = gym.make(ENV, max_episode_steps=STEPS)
        obs, _ = env.reset(seed=int(s))
        total = 0.0
        while True:
            a = policy(torch.as_tensor(np.asarray(obs, dtype=np.float32)).reshape(1, 1, -1))[0, 0].numpy()
            obs, r, term, trunc, _ = env.step(np.clip(a.astype(np.float32), -2.0, 2.0))
            total += float(r)
            if term or trunc:
                break
        out.append(total)
    return out


def test_agent_act_fn_is_the_deterministic_policy():
    agent = TwoFacedAgent()
    result = evaluate(agent_act_fn(agent), ENV, episodes=3, seed=4, max_episode_steps=STEPS, max_envs=2)
    assert agent.explore_calls == 0
    assert np.allclose(result.returns[0], replay(result.seeds), rtol=0, atol=1e-9)
    # the two policies earn clearly different returns, so the check above can tell them apart
    pushing = replay(result.seeds, policy=lambda o: torch.full((1, 1, 1), 2.0))
    assert min(abs(a - b) for a, b in zip(result.returns[0], pushing)) > 1.0


def test_trainer_records_the_deterministic_policy(tmp_path):
    agent = TwoFacedAgent()
    buffer = Buffer(16, (3,), (1,))
    for i in range(16):
        buffer.add(np.zeros(3, np.float32), np.zeros(1, np.float32), np.zeros(1, np.float32), np.zeros(3, np.float32),
                   False)
    config = TrainerConfig(steps=2, batch_size=4, seed=3, eval_every=1, eval_episodes=2, checkpoint_every=0, log_every=1)
    template = RunRecord(run_key="k", group_key="g", algorithm="two-faced", kind="offline", env_id=ENV)
    trainer = Trainer(agent, buffer, config, eval_spec=EvalSpec(env=ENV, max_episode_steps=STEPS), records=[template],
                      out_dir=tmp_path, checkpoint_key="key", progress=False)
    (record,) = trainer.run()
    assert agent.explore_calls == 0
    assert len(record.curve) == 2
    want = replay(record.eval_seeds)
    for point in record.curve:
        assert np.allclose(point.returns, want, rtol=0, atol=1e-9)
    assert np.allclose(record.final.returns, want, rtol=0, atol=1e-9)


def test_td3_family_evaluates_without_exploration_noise():
    spaces = Spaces(obs_shape=(3,), discrete=False, action_dim=1, action_low=(-2.0,), action_high=(2.0,))
    for variant in ("td3", "rrs", "bootstrapped-td3"):
        agent = td3.make(td3.Config(variant=variant, hidden=(8, 8)), spaces, seed=1)
        obs = torch.randn(1, 5, 3, generator=torch.Generator().manual_seed(0))
        act = agent_act_fn(agent)
        first, state = act(obs), agent.noise_gen.get_state()
        assert torch.equal(act(obs), first), variant
        assert torch.equal(agent.noise_gen.get_state(), state), f"{variant}: evaluation drew exploration noise"
        assert not torch.allclose(agent.act(obs, explore=True), first), variant
