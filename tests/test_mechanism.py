"""The paper's mechanism in seconds: a shift moves the critic's *initialisation* relative to its targets.

Problem: a contextual bandit (every transition terminal), state s ~ U(-1, 1), action a in
[-1, 1], reward ``-(a + 0.75)^2`` (best action -0.75). The data cover only a in [-1, -0.5];
the rest of the action space is never seen. Critics start near 0. With rewards shifted by
+8 the seen actions are pulled up to about +8 while unseen ones stay near their initial 0,
so the unseen actions look bad and the policy keeps to the data; with -8 the seen actions
are pulled down to about -8, the unseen ones look better, and the policy leaves the data.

Learners without a behaviour constraint show it: SAC-style CQL with ``min_q_weight=0``
(no conservative term) and BCQ with ``phi=1`` (the perturbation can reach the whole action
space). BCQ with the paper's ``phi=0.05`` is the control: its constraint keeps it on the data
whatever the shift. Seen in a sweep over 6 seeds each before these settings were fixed
(CQL w=0 2x32 at 600 updates: 6/6 seeds; BCQ phi=1 2x64 at 300 updates: 6/6 seeds). It is a
transient: trained much longer, the critics' extrapolation -- not their initialisation --
decides the unseen values, and the BCQ phi=1 negative-shift policy starts returning to the
data after ~600 updates in some seeds.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from offshift.algos import bcq, cql
from offshift.algos.registry import Spaces
from offshift.buffer import Buffer, reward_columns
from offshift.data.transitions import Transitions

SHIFTS = [8.0, -8.0]
COVERED_MAX = -0.5  # data actions lie in [-1, -0.5]
SPACES = Spaces(obs_shape=(1,), discrete=False, action_dim=1, action_low=(-1.0,), action_high=(1.0,))


def bandit_data(seed: int, n: int = 2000) -> Transitions:
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
    a = rng.uniform(-1, COVERED_MAX, size=(n, 1)).astype(np.float32)
    return Transitions.validated(
        observations=s, actions=a, rewards=(-((a[:, 0] + 0.75) ** 2)).astype(np.float32), next_observations=s,
        terminations=np.ones(n, dtype=bool), truncations=np.zeros(n, dtype=bool),
        episode_starts=np.arange(n, dtype=np.int64),
    )


def train(mod, cfg, seed: int, updates: int):
    data = bandit_data(seed)
    buf = Buffer.from_transitions(data, reward_columns(data, SHIFTS), seed=seed + 100)
    agent = mod.make(cfg, SPACES, members=len(SHIFTS), seed=seed)
    for _ in range(updates):
        agent.update(buf.sample(cfg.batch_size))
    return agent


def uncovered_fraction(agent) -> torch.Tensor:
    """Per member: fraction of 21 test states whose greedy action lies outside the data."""
    grid = torch.linspace(-1, 1, 21)[:, None]
    actions = agent.act(grid[None].expand(len(SHIFTS), 21, 1))[..., 0]  # [M, 21]
    return (actions > COVERED_MAX).float().mean(1)


def q_gap(agent) -> torch.Tensor:
    """Per member: mean Q1 over unseen actions (0, 1] minus the best Q1 over seen ones [-1, -0.5]."""
    s = torch.linspace(-1, 1, 11)
    a_seen, a_unseen = torch.linspace(-1, -0.5, 11), torch.linspace(0.05, 1, 11)
    m = len(SHIFTS)

    def q1(actions):
        ss, aa = torch.meshgrid(s, actions, indexing="ij")
        obs = ss.reshape(1, -1, 1).expand(m, -1, 1)
        return agent.q_values(obs, aa.reshape(1, -1, 1).expand(m, -1, 1))[0].view(m, len(s), len(actions))

    return q1(a_unseen).mean((1, 2)) - q1(a_seen).amax(2).mean(1)


@pytest.mark.parametrize("seed", [0, 1])
def test_cql_without_penalty_keeps_to_data_with_positive_shift_and_leaves_with_negative(seed):
    cfg = cql.Config(actor_hidden=(32, 32), critic_hidden=(32, 32), min_q_weight=0.0, policy_eval_start=0,
                     num_random=1, batch_size=100)
    agent = train(cql, cfg, seed, 600)
    gap = q_gap(agent)
    assert gap[0] < 0 < gap[1], gap  # +8: unseen actions valued below the data; -8: above
    frac = uncovered_fraction(agent)
    assert frac[0] == 0.0, frac  # +8: every greedy action inside the data
    assert frac[1] == 1.0, frac  # -8: every greedy action outside


@pytest.mark.parametrize("seed", [0, 1])
def test_unconstrained_bcq_same_mechanism(seed):
    cfg = bcq.Config(actor_hidden=(64, 64), critic_hidden=(64, 64), vae_hidden=(64, 64), phi=1.0,
                     num_eval_actions=10)
    agent = train(bcq, cfg, seed, 300)
    gap = q_gap(agent)
    assert gap[0] < 0 < gap[1], gap
    frac = uncovered_fraction(agent)
    assert frac[0] == 0.0, frac
    assert frac[1] == 1.0, frac


def test_bcq_constraint_keeps_both_shifts_on_the_data():
    # Control: the same critics' view of unseen actions, but phi=0.05 lets the actor move
    # at most 0.05 from a VAE sample, so neither shift leaves the data (up to that margin).
    cfg = bcq.Config(actor_hidden=(64, 64), critic_hidden=(64, 64), vae_hidden=(64, 64), num_eval_actions=10)
    agent = train(bcq, cfg, 0, 300)
    assert q_gap(agent)[1] > 0  # the -8 critic still prefers unseen actions ...
    grid = torch.linspace(-1, 1, 21)[:, None]
    actions = agent.act(grid[None].expand(len(SHIFTS), 21, 1))[..., 0]
    assert (actions <= COVERED_MAX + 0.1).all(), actions  # ... but the constrained policy cannot follow
