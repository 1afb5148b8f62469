"""DQN and DQN+RND against a reference written in the structure of the authors' release.

The reference below follows holarissun/RewardShifting ``Exploration-RND/dqn_rnd.py``
(``QNet``, ``DQN_RND.update_model``, the Polyak line of ``run_episode``) and ``RND.py``
(``NN``, ``RND.get_reward``, ``RND.update``) line by line, with plain ``nn.Linear`` layers
and no offshift helper. It is given offshift's initial weights (copied layer by layer), the
same minibatches and the same insert-time states, in float64, and the two must agree on
every parameter after 1 and after 10 updates.

What it pins: one hidden layer of 64 (``QNet``), three RND layers, Huber loss, the TD target
with ``(1 - done)``, ``max`` over next actions on the *target* network, Polyak 0.05 after
every update, the RND bonus taken at insert on the current state and clipped to [-1, 1],
the predictor's summed loss and its never-zeroed gradients (``rnd_optimizer="release"``),
and -- for the named variants -- zeroed gradients and the sample-time bonus on s'.
"""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from offshift.algos import dqn
from offshift.algos.registry import Spaces, make_config
from offshift.buffer import Batch

OBS, ACTS, B = 6, 3, 16
SPACES = Spaces(obs_shape=(OBS,), discrete=True, action_dim=ACTS)
GAMMA = 0.98


class QNet(nn.Module):  # dqn_rnd.py QNet
    def __init__(self, in_dim, out_dim, n_hid):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, n_hid)
        self.fc2 = nn.Linear(n_hid, out_dim)

    def forward(self, x):
        return self.fc2(F.relu(self.fc1(x)))


class NN(nn.Module):  # RND.py NN (softmax commented out there)
    def __init__(self, in_dim, out_dim, n_hid):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, n_hid)
        self.fc2 = nn.Linear(n_hid, n_hid)
        self.fc3 = nn.Linear(n_hid, out_dim)

    def forward(self, x):
        return self.fc3(F.relu(self.fc2(F.relu(self.fc1(x)))))


def copy_into(ref: nn.Module, vectorized) -> None:
    """offshift's member 0 ``[in, out]`` weights into the reference's ``nn.Linear`` s."""
    linears = [m for m in ref.modules() if isinstance(m, nn.Linear)]
    assert len(linears) == len(vectorized.layers)
    with torch.no_grad():
        for lin, layer in zip(linears, vectorized.layers):
            lin.weight.copy_(layer.weight[0].T)
            lin.bias.copy_(layer.bias[0, 0])


def assert_same(ref: nn.Module, vectorized, what: str) -> None:
    linears = [m for m in ref.modules() if isinstance(m, nn.Linear)]
    for i, (lin, layer) in enumerate(zip(linears, vectorized.layers)):
        torch.testing.assert_close(layer.weight[0].T, lin.weight, rtol=0, atol=1e-6, msg=f"{what} layer {i} weight")
        torch.testing.assert_close(layer.bias[0, 0], lin.bias, rtol=0, atol=1e-6, msg=f"{what} layer {i} bias")


class ReleaseDQNRND:
    """dqn_rnd.py DQN_RND / RND.py RND, reduced to what one update and one insert do."""

    def __init__(self, agent, *, rnd: bool, corrected: bool, sample_bonus_on_next: bool, on_next: bool = False):
        self.model = QNet(OBS, ACTS, 64).double()
        copy_into(self.model, agent.q)
        self.target_model = copy.deepcopy(self.model)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=0.001)
        self.rnd = rnd
        self.corrected, self.sample_bonus_on_next = corrected, sample_bonus_on_next
        self.on_next = on_next or sample_bonus_on_next  # the variant: RND scores and learns s', not s
        if rnd:
            self.rnd_target = NN(OBS, 8, 32).double()
            self.rnd_model = NN(OBS, 8, 32).double()
            copy_into(self.rnd_target, agent.rnd_target)
            copy_into(self.rnd_model, agent.rnd_predictor)
            self.rnd_optimizer = torch.optim.Adam(self.rnd_model.parameters(), lr=0.0001)

    def get_reward(self, x):  # RND.get_reward: summed squared error
        y_true = self.rnd_target(x).detach()
        y_pred = self.rnd_model(x)
        return torch.pow(y_pred - y_true, 2).sum()

    def insert_bonus(self, state):  # run_episode: reward_i = get_reward(state).clamp(-1, 1)
        return self.get_reward(state.unsqueeze(0)).detach().clamp(-1.0, 1.0).item()

    def update_model(self, S0, A0, R1, S1, D1):
        self.optimizer.zero_grad()
        K = S0.shape[0]
        if self.rnd:
            if self.corrected:
                self.rnd_optimizer.zero_grad()
            if self.sample_bonus_on_next:  # the variant: the bonus of s' from the current predictor
                with torch.no_grad():
                    err = torch.pow(self.rnd_model(S1) - self.rnd_target(S1), 2).sum(-1)
                R1 = R1 + err.clamp(0.0, 1.0)
            Ri = self.get_reward(S1 if self.on_next else S0)
            Ri.sum().backward()  # RND.update: no zero_grad in the release
            self.rnd_optimizer.step()
        target_q = R1.squeeze() + GAMMA * self.target_model(S1).max(dim=1)[0].detach() * (1 - D1)
        policy_q = self.model(S0).gather(1, A0.view(K, -1))
        L = F.smooth_l1_loss(policy_q.squeeze(), target_q.squeeze())
        L.backward()
        self.optimizer.step()
        # run_episode, after update_model: target = (1 - 0.95) * param + 0.95 * target
        for target_param, param in zip(self.target_model.parameters(), self.model.parameters()):
            target_param.data.copy_((1 - 0.95) * param.data + 0.95 * target_param.data)


def make_pair(name: str, **kw):
    tiny = dict(rnd_hidden=(32, 32), rnd_out=8) if name == "rnd" else {}
    agent = dqn.make(make_config(name, **{**tiny, **kw}), SPACES, seed=3)
    for net in (agent.q, agent.q_target, agent.rnd_target, agent.rnd_predictor):
        if net is not None:
            net.double()  # parameters converted in place: the optimizers keep them
    ref = ReleaseDQNRND(
        agent, rnd=name == "rnd", corrected=kw.get("rnd_optimizer") == "corrected",
        sample_bonus_on_next=kw.get("rnd_bonus_timing") == "sample", on_next=kw.get("rnd_input") == "next",
    )
    return agent, ref


def minibatch(step: int, g: torch.Generator, agent, ref, *, shift: float):
    """A minibatch whose rewards hold the shift and, for the release's RND, the insert-time bonus."""
    obs = torch.randn(B, OBS, generator=g, dtype=torch.float64) * 3
    next_obs = torch.randn(B, OBS, generator=g, dtype=torch.float64) * 3
    actions = torch.randint(0, ACTS, (B,), generator=g)
    rewards = 3 * torch.randn(B, generator=g, dtype=torch.float64) + shift  # TD errors past Huber's knee
    terms = (torch.rand(B, generator=g) < 0.3).double()
    if ref.rnd and not ref.sample_bonus_on_next:
        # the bonus of each row as the collector would have stored it (same predictor for all
        # rows here: the point is that offshift and the release compute the same number)
        ours = torch.tensor([agent.insert_bonus(o, o2) for o, o2 in zip(obs, next_obs)], dtype=torch.float64)
        theirs = torch.tensor([ref.insert_bonus(o2 if ref.on_next else o) for o, o2 in zip(obs, next_obs)],
                              dtype=torch.float64)
        torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-6)
        rewards = rewards + theirs
    return obs, actions, rewards, next_obs, terms


@pytest.mark.parametrize(
    "name,kw",
    [
        ("dqn", dict(shift=-0.5)),
        ("rnd", dict(shift=-1.0)),  # the release: insert-time bonus on s, accumulated gradients
        ("rnd", dict(shift=-1.5, rnd_optimizer="corrected")),
        ("rnd", dict(rnd_bonus_timing="sample", rnd_input="next", rnd_optimizer="corrected")),
        ("rnd", dict(rnd_input="next")),  # insert-time bonus on s'
    ],
    ids=["dqn-0.5", "rnd-release", "rnd-corrected", "rnd-sample-next", "rnd-insert-next"],
)
def test_updates_match_the_release_structure(name, kw):
    against_release(name, kw, in_graph=False)


@pytest.mark.parametrize(
    "name,kw",
    [
        ("dqn", dict(shift=-0.5)),
        ("rnd", dict(shift=-1.0)),
        ("rnd", dict(rnd_bonus_timing="sample", rnd_input="next", rnd_optimizer="corrected")),
    ],
    ids=["dqn-0.5", "rnd-release", "rnd-sample-next"],
)
def test_whole_update_path_matches_the_release_structure(name, kw):
    # the Q-learning step compile=True compiles (update_in_graph: the gradient by torch.func, Adam
    # as tensor ops), run eagerly here against the same reference
    against_release(name, kw, in_graph=True)


def against_release(name, kw, *, in_graph):
    agent, ref = make_pair(name, **kw)
    if in_graph:
        agent._in_graph = agent.update_in_graph
    g = torch.Generator().manual_seed(11)
    shift = kw.get("shift", 0.0)
    for step in range(10):
        obs, actions, rewards, next_obs, terms = minibatch(step, g, agent, ref, shift=shift)
        agent.update(Batch(obs, actions, rewards[:, None], next_obs, terms))
        ref.update_model(obs, actions, rewards, next_obs, terms)
        if step in (0, 9):
            assert_same(ref.model, agent.q, f"Q after {step + 1} updates")
            assert_same(ref.target_model, agent.q_target, f"target Q after {step + 1} updates")
            if ref.rnd:
                assert_same(ref.rnd_model, agent.rnd_predictor, f"RND predictor after {step + 1} updates")
                assert_same(ref.rnd_target, agent.rnd_target, "RND target")


def test_epsilon_greedy_follows_the_release_schedule():
    """run_episode: steps += 1, then eps = low + (high - low) exp(-steps / decay)."""
    import math

    c = make_config("dqn")
    for t in (0, 1, 57, 199, 1000):
        steps = t + 1
        assert c.epsilon(t) == pytest.approx(0.05 + (0.9 - 0.05) * math.exp(-1.0 * steps / 200))
