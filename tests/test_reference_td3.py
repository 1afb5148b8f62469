"""TD3, Ensemble TD3, RRS and Bootstrapped TD3 against references in the authors' structure.

* TD3, Ensemble TD3 and RRS: the reward-shifting authors' ``E&E-RRS/TD3_MultiQ.py``
  (holarissun/RewardShifting) -- sfujim/TD3's ``TD3.py`` with K critic pairs in
  ``nn.ModuleList``s, critic k trained on ``r + b_k`` (``rew_lst``), one actor driven by
  ``Q1[:, policy_upd_idx]`` -- and its driver ``TD3_train_multiQ.py`` (termination flag
  ``done_bool``, the per-episode switch rule). TD3 is K = 1 with ``rew_lst = [reward_shift]``;
  Ensemble TD3 is ``rew_lst = [0]*K`` with independently initialised pairs (Sun et al.,
  Exploiting Reward Shifting in Value-Based Deep RL, arXiv 2209.07288; NeurIPS 2022).
* Bootstrapped TD3 has no released code: the reference is K independent sfujim/TD3 heads,
  head k's critic and actor losses averaged over the rows whose mask k is 1.

Changes from the authors' code that leave the arithmetic alone: small widths, float64,
and noise from an explicit generator (a copy of offshift's ``noise_gen`` taken before the
update). Noise order relied on: one ``randn`` per update of the target actions' shape --
``[B, A]`` (the authors' ``randn_like(action)``), ``[K, B, A]`` for Bootstrapped TD3, head k
using row k -- and one ``randn([A])`` per ``explore`` call. The tests set torch's default
dtype to float64 (the TD3 agent has no dtype argument; its noise is drawn in the default
dtype), and restore it afterwards.

The authors' critic loss is ``F.mse_loss`` over ``[B, K]`` (the mean over pairs); offshift
sums the pairs' losses. The factor K is a constant Adam divides out up to its eps: the
reference keeps the authors' mean and gives its critic optimizer eps/K, which makes the two
steps identical; the critic's Adam moments are compared as K and K^2 times the reference's.
``act``/``explore`` cast observations to float32, so the acting tests run in float32.
"""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from offshift.algos import td3
from offshift.algos.registry import Spaces
from offshift.buffer import Batch
from reference_common import Pairs, clone_generator, linear_from, minibatches

OBS, ACT, MAX_ACTION, B, SEED = 3, 2, 1.5, 16, 5  # seed 5: every multi-critic variant's driver is not pair 0
ACTOR_GAIN = 8.0
SPACES = Spaces(obs_shape=(OBS,), discrete=False, action_dim=ACT, action_low=(-MAX_ACTION,) * ACT,
                action_high=(MAX_ACTION,) * ACT)
# Non-default values so each shows: policy_noise and noise_clip (the clip is active for
# |eps| > 4/3), policy delay 2, tau, gamma; lr and exploration noise stay the authors'.
CONFIG = dict(hidden=(16, 12), gamma=0.9, tau=0.05, policy_noise=0.3, noise_clip=0.4, policy_delay=2)
VARIANTS = {
    # name: (Config fields, the authors' rew_lst for it)
    "td3": ({"variant": "td3", "reward_shift": -0.7}, (-0.7,)),
    "ensemble-td3": ({"variant": "ensemble-td3", "num_critics": 3}, (0.0, 0.0, 0.0)),
    "rrs": ({"variant": "rrs"}, (-0.5, 0.0, 0.5)),  # the paper's default: K = 3, shifts in [-0.5, 0.5]
    "rrs-explicit": ({"variant": "rrs", "shifts": (1.0, -2.0)}, (1.0, -2.0)),
}


@pytest.fixture
def float64_default():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


# -- the reference: E&E-RRS/TD3_MultiQ.py --------------------------------------------------
class Actor(nn.Module):
    def __init__(self, l1, l2, l3, max_action):
        super().__init__()
        self.l1, self.l2, self.l3 = l1, l2, l3
        self.max_action = max_action

    def forward(self, state):
        a = F.relu(self.l1(state))
        a = F.relu(self.l2(a))
        return self.max_action * torch.tanh(self.l3(a))


class Critic(nn.Module):
    def __init__(self, l1, l2, l3, l4, l5, l6):
        super().__init__()
        self.n_rew = len(l1)
        self.l1, self.l2, self.l3 = nn.ModuleList(l1), nn.ModuleList(l2), nn.ModuleList(l3)
        self.l4, self.l5, self.l6 = nn.ModuleList(l4), nn.ModuleList(l5), nn.ModuleList(l6)

    def forward(self, state, action):
        sa = torch.cat([state, action], 1)
        for i in range(self.n_rew):
            tmp = F.relu(self.l1[i](sa))
            tmp = F.relu(self.l2[i](tmp))
            if i == 0:
                q1 = self.l3[i](tmp)
            else:
                q1 = torch.cat([q1, self.l3[i](tmp)], 1)
            tmp2 = F.relu(self.l4[i](sa))
            tmp2 = F.relu(self.l5[i](tmp2))
            if i == 0:
                q2 = self.l6[i](tmp2)
            else:
                q2 = torch.cat([q2, self.l6[i](tmp2)], 1)
        return q1, q2

    def Q1(self, state, action):
        sa = torch.cat([state, action], 1)
        for i in range(self.n_rew):
            tmp = F.relu(self.l1[i](sa))
            tmp = F.relu(self.l2[i](tmp))
            if i == 0:
                q1 = self.l3[i](tmp)
            else:
                q1 = torch.cat([q1, self.l3[i](tmp)], 1)
        return q1


def actor_from(vmlp, h):
    return Actor(*(linear_from(layer, h) for layer in vmlp.layers), MAX_ACTION)


def critic_from(vmlp, pairs, K):
    """Critic over pairs ``pairs`` of offshift's 2K-member critic (member j*K + k is twin j of pair k)."""
    layers = vmlp.layers
    q1 = [[linear_from(layers[i], k) for k in pairs] for i in range(3)]
    q2 = [[linear_from(layers[i], K + k) for k in pairs] for i in range(3)]
    return Critic(*q1, *q2)


class TD3_MultiQ:
    def __init__(self, agent, rew_lst, *, discount, tau, policy_noise, noise_clip, policy_freq):
        K = len(rew_lst)
        self.rew_lst = torch.as_tensor(rew_lst, dtype=torch.get_default_dtype())
        self.actor = actor_from(agent.actor, 0)
        self.actor_target = copy.deepcopy(self.actor)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.critic = critic_from(agent.critic, range(K), K)
        self.critic_target = copy.deepcopy(self.critic)
        # The authors' loss is 1/K of offshift's; Adam's step with eps/K on it is the same step
        # (K m / (K sqrt(v) + eps) = m / (sqrt(v) + eps/K)), so the comparison is exact.
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=3e-4, eps=1e-8 / K)
        self.max_action = MAX_ACTION
        self.discount, self.tau = discount, tau
        self.policy_noise, self.noise_clip, self.policy_freq = policy_noise, noise_clip, policy_freq
        self.total_it = 0

    def select_action(self, state):
        return self.actor(state.reshape(1, -1)).flatten()

    def train(self, state, action, next_state, reward, not_done, g, policy_upd_idx, update_policy=True):
        self.total_it += 1
        with torch.no_grad():
            noise = (torch.randn(action.shape, generator=g) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
            next_action = (self.actor_target(next_state) + noise).clamp(-self.max_action, self.max_action)
            target_Q1s, target_Q2s = self.critic_target(next_state, next_action)
            target_Qs = torch.min(target_Q1s, target_Q2s)
            target_Qs = reward + not_done * self.discount * target_Qs + self.rew_lst

        current_Q1s, current_Q2s = self.critic(state, action)
        critic_loss = F.mse_loss(current_Q1s, target_Qs) + F.mse_loss(current_Q2s, target_Qs)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()

        if self.total_it % self.policy_freq == 0:
            if update_policy:
                actor_loss = -self.critic.Q1(state, self.actor(state))[:, policy_upd_idx].mean()
                self.actor_optimizer.zero_grad()
                actor_loss.backward()
                self.actor_optimizer.step()
            for param, target_param in zip(self.critic.parameters(), self.critic_target.parameters()):
                target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)
            if update_policy:
                for param, target_param in zip(self.actor.parameters(), self.actor_target.parameters()):
                    target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)


class BootstrappedTD3:
    """K sfujim/TD3 heads; head k's losses are means over the rows with mask k = 1."""

    def __init__(self, agent, *, discount, tau, policy_noise, noise_clip, policy_freq):
        K = agent.K
        self.heads = []
        for k in range(K):
            h = TD3_MultiQ.__new__(TD3_MultiQ)
            h.actor = actor_from(agent.actor, k)
            h.actor_target = copy.deepcopy(h.actor)
            h.actor_optimizer = torch.optim.Adam(h.actor.parameters(), lr=3e-4)
            h.critic = critic_from(agent.critic, [k], K)
            h.critic_target = copy.deepcopy(h.critic)
            h.critic_optimizer = torch.optim.Adam(h.critic.parameters(), lr=3e-4)
            self.heads.append(h)
        self.discount, self.tau = discount, tau
        self.policy_noise, self.noise_clip, self.policy_freq = policy_noise, noise_clip, policy_freq
        self.total_it = 0

    def train(self, state, action, next_state, reward, not_done, masks, g):
        self.total_it += 1
        eps = torch.randn((len(self.heads), *action.shape), generator=g)  # head k uses eps[k]
        for k, h in enumerate(self.heads):
            rows = masks[:, k] > 0
            s, a, s2, r, nd = state[rows], action[rows], next_state[rows], reward[rows], not_done[rows]
            with torch.no_grad():
                noise = (eps[k][rows] * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
                next_action = (h.actor_target(s2) + noise).clamp(-MAX_ACTION, MAX_ACTION)
                target_Q1, target_Q2 = h.critic_target(s2, next_action)
                target_Q = r + nd * self.discount * torch.min(target_Q1, target_Q2)
            current_Q1, current_Q2 = h.critic(s, a)
            critic_loss = F.mse_loss(current_Q1, target_Q) + F.mse_loss(current_Q2, target_Q)
            h.critic_optimizer.zero_grad()
            critic_loss.backward()
            h.critic_optimizer.step()
            if self.total_it % self.policy_freq == 0:
                actor_loss = -h.critic.Q1(s, h.actor(s)).mean()
                h.actor_optimizer.zero_grad()
                actor_loss.backward()
                h.actor_optimizer.step()
                for param, target_param in zip(h.critic.parameters(), h.critic_target.parameters()):
                    target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)
                for param, target_param in zip(h.actor.parameters(), h.actor_target.parameters()):
                    target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)

    @torch.no_grad()
    def select_action(self, state):
        """Each head proposes its action; the one with the highest mean Q1 over the K critics acts."""
        state = state.reshape(1, -1)
        proposals = [h.actor(state) for h in self.heads]
        scores = [torch.stack([c.critic.Q1(state, a)[0, 0] for c in self.heads]).mean() for a in proposals]
        return proposals[int(torch.stack(scores).argmax())].flatten()


# -- fixtures -----------------------------------------------------------------------------
def make_agent(fields, **extra):
    """The agent, its actors' output layers scaled up so that ``pi'(s') + noise`` often leaves
    the action bounds (the clip of the target action is then exercised)."""
    agent = td3.make(td3.Config(**CONFIG, **fields, **extra), SPACES, seed=SEED)
    with torch.no_grad():
        for actor in (agent.actor, agent.actor_target):
            actor.layers[-1].weight.mul_(ACTOR_GAIN)
            actor.layers[-1].bias.mul_(ACTOR_GAIN)
    return agent


def reference_kwargs():
    return dict(discount=CONFIG["gamma"], tau=CONFIG["tau"], policy_noise=CONFIG["policy_noise"] * MAX_ACTION,
                noise_clip=CONFIG["noise_clip"] * MAX_ACTION, policy_freq=CONFIG["policy_delay"])


def mirror(agent, heads):
    """``heads``: per actor (1, or K for Bootstrapped), the reference object and its pairs."""
    p = Pairs()
    K = agent.K
    for h, (ref, pairs) in enumerate(heads):
        for ours, theirs, tag in ((agent.actor, ref.actor, "actor"), (agent.actor_target, ref.actor_target, "actor_target")):
            for i, r in enumerate((theirs.l1, theirs.l2, theirs.l3)):
                p.add_linear(f"h{h}.{tag}.l{i + 1}", ours.layers[i], h, r)
        for ours, theirs, tag in ((agent.critic, ref.critic, "critic"), (agent.critic_target, ref.critic_target, "critic_target")):
            for j, k in enumerate(pairs):
                for i, name in enumerate(("l1", "l2", "l3")):
                    p.add_linear(f"pair{k}.{tag}.{name}", ours.layers[i], k, getattr(theirs, name)[j])
                for i, name in enumerate(("l4", "l5", "l6")):
                    p.add_linear(f"pair{k}.{tag}.{name}", ours.layers[i], K + k, getattr(theirs, name)[j])
    return p


def batches(n, K, shifts=None, *, masks=False):
    """offshift's Batches (reward column k = r + b_k, as the collector stores it) and the raw data."""
    g = torch.Generator().manual_seed(23)
    out = []
    for mb in minibatches(n, batch=B, obs_dim=OBS, act_dim=ACT, max_action=MAX_ACTION, seed=17):
        mb = {k: v.to(torch.get_default_dtype()) for k, v in mb.items()}  # float32 for the acting tests
        cols = mb["rewards"][:, None] + torch.tensor(shifts if shifts is not None else (0.0,) * K)
        m = None
        if masks:
            m = (torch.rand(B, K, generator=g) < 0.5).to(cols.dtype)
            m[0], m[1] = 1.0, 0.0  # every head sees rows and misses rows
        out.append((Batch(observations=mb["obs"], actions=mb["actions"], rewards=cols, next_observations=mb["next_obs"],
                          terminations=mb["terminations"], masks=m), mb))
    return out


def check(agent, pairs, refs, when, *, critic_grad_scale=1.0):
    pairs.assert_params_close(when)
    pairs.assert_adam_close(agent.critic_opt, [r.critic_optimizer for r in refs], when, grad_scale=critic_grad_scale)
    pairs.assert_adam_close(agent.actor_opt, [r.actor_optimizer for r in refs], when)


# -- updates ------------------------------------------------------------------------------
@pytest.mark.usefixtures("float64_default")
@pytest.mark.parametrize("name", list(VARIANTS))
def test_update_matches_td3_multiq_after_1_and_10_updates(name):
    against_td3_multiq(name, in_graph=False)


@pytest.mark.usefixtures("float64_default")
@pytest.mark.parametrize("name", list(VARIANTS))
def test_whole_update_path_matches_td3_multiq_after_1_and_10_updates(name):
    # the path compile=True compiles (update_in_graph: gradients by torch.func, Adam as tensor
    # ops), run eagerly here in float64 against the same reference, Adam state included
    against_td3_multiq(name, in_graph=True)


def against_td3_multiq(name, *, in_graph):
    fields, rew_lst = VARIANTS[name]
    agent = make_agent(fields)
    if in_graph:
        agent._in_graph = agent.update_in_graph
    K = agent.K
    assert agent.critic.layers[0].weight.dtype == torch.float64
    assert tuple(agent.reward_shifts) == pytest.approx(rew_lst)
    assert K == 1 or agent.driver != 0, "pick a seed whose driving pair is not pair 0"
    ref = TD3_MultiQ(agent, rew_lst, **reference_kwargs())
    pairs = mirror(agent, [(ref, range(K))])
    pairs.assert_params_close("before any update", atol=0.0)
    for i, (batch, mb) in enumerate(batches(10, K, agent.reward_shifts)):
        g = clone_generator(agent.noise_gen)
        agent.update(batch)
        ref.train(mb["obs"], mb["actions"], mb["next_obs"], mb["rewards"][:, None], (1 - mb["terminations"])[:, None],
                  g, policy_upd_idx=agent.driver)
        if i == 0:
            check(agent, pairs, [ref], "after 1 update", critic_grad_scale=K)
            # policy delay 2: no actor step yet, the targets are still the initial networks
            assert not agent.actor_opt.state and ref.total_it == 1
        if i == 1:
            assert agent.actor_opt.state, "the actor must step on the second update (policy delay 2)"
    check(agent, pairs, [ref], "after 10 updates", critic_grad_scale=K)


@pytest.mark.usefixtures("float64_default")
@pytest.mark.parametrize("in_graph", [False, True], ids=["eager", "whole-update-path"])
def test_bootstrapped_update_matches_masked_heads_after_1_and_10_updates(in_graph):
    agent = make_agent({"variant": "bootstrapped-td3", "num_critics": 3})
    if in_graph:
        agent._in_graph = agent.update_in_graph
    K = agent.K
    ref = BootstrappedTD3(agent, **reference_kwargs())
    pairs = mirror(agent, [(h, [k]) for k, h in enumerate(ref.heads)])
    pairs.assert_params_close("before any update", atol=0.0)
    for i, (batch, mb) in enumerate(batches(10, K, masks=True)):
        g = clone_generator(agent.noise_gen)
        agent.update(batch)
        ref.train(mb["obs"], mb["actions"], mb["next_obs"], mb["rewards"][:, None], (1 - mb["terminations"])[:, None],
                  batch.masks, g)
        if i == 0:
            check(agent, pairs, ref.heads, "after 1 update")
    check(agent, pairs, ref.heads, "after 10 updates")


# -- acting -------------------------------------------------------------------------------
def trained(fields, n=4):
    agent = make_agent(fields)
    for batch, _ in batches(n, agent.K, agent.reward_shifts, masks=agent.bootstrapped):
        agent.update(batch)
    return agent


@pytest.mark.parametrize("name", ["td3", "rrs", "bootstrapped-td3"])
def test_act_is_the_deterministic_policy_and_explore_adds_the_authors_noise(name):
    fields = VARIANTS[name][0] if name in VARIANTS else {"variant": name, "num_critics": 3}
    agent = trained(fields)
    if agent.bootstrapped:
        ref = BootstrappedTD3(agent, **reference_kwargs())
        behaviour = ref.heads[agent.driver].actor
    else:
        ref = TD3_MultiQ(agent, VARIANTS[name][1], **reference_kwargs())
        behaviour = ref.actor
    obs = torch.randn(1, 6, OBS, generator=torch.Generator().manual_seed(2))
    ours = agent.act(obs)
    assert ours.shape == (1, 6, ACT)
    for b in range(6):
        want = ref.select_action(obs[0, b])
        assert torch.allclose(ours[0, b], want, atol=1e-6, rtol=0), (b, ours[0, b], want)
    assert torch.equal(agent.act(obs, explore=False), ours), "the deterministic policy must not draw noise"

    # TD3_train_multiQ.py: (select_action(s) + N(0, max_action * 0.1)).clip(-max_action, max_action),
    # where select_action is the acting head's actor for Bootstrapped TD3.
    for b in range(3):
        g = clone_generator(agent.noise_gen)
        a = agent.explore(obs[0, b], step=100 + b)
        with torch.no_grad():
            want = (behaviour(obs[0, b].reshape(1, -1)).flatten()
                    + torch.randn(ACT, generator=g) * MAX_ACTION * 0.1).clamp(-MAX_ACTION, MAX_ACTION)
        assert torch.allclose(a, want, atol=1e-6, rtol=0), (a, want)
        assert not torch.allclose(a, agent.act(obs[:, b:b + 1])[0, 0])


# -- the driver loop: termination flags and the switch rule -------------------------------
class Steps(gym.Env):
    """Episodes end by termination at step 6 (even episodes) or by the 10-step time limit (odd)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (OBS,), dtype=np.float32)
    action_space = gym.spaces.Box(-MAX_ACTION, MAX_ACTION, (ACT,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.episode = getattr(self, "episode", -1) + 1
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        terminated = self.episode % 2 == 0 and self.t == 6
        return self.observation_space.sample(), 1.0, terminated, False, {}


MAX_LEN = 10


def authors_loop(episode_lengths, ended_by_termination, switch_frequency, draws):
    """TD3_train_multiQ.py's bookkeeping: ``done_bool`` per step and the steps where the critic switches."""
    done_bools, switches, t, value_timestep = [], [], 0, 0
    for length, term in zip(episode_lengths, ended_by_termination):
        for episode_timesteps in range(1, length + 1):
            t += 1
            done = episode_timesteps == length  # the env's done: termination or the time limit
            done_bools.append(float(done) if episode_timesteps < MAX_LEN else 0.0)
            if done:
                value_timestep += episode_timesteps
                if value_timestep >= switch_frequency:
                    switches.append((t, next(draws)))
                    value_timestep = 0
    return done_bools, switches


@pytest.mark.parametrize("variant", ["rrs", "ensemble-td3", "bootstrapped-td3"])
def test_collector_stores_the_authors_done_flag_and_switches_after_episodes(variant):
    from offshift.online import Collector

    env = gym.wrappers.TimeLimit(Steps(), max_episode_steps=MAX_LEN)
    agent = td3.make(td3.Config(variant=variant, hidden=(8, 8), switch_every=15, start_steps=1000), SPACES, seed=SEED)
    collector = Collector("Steps-v0", seed=0, random_steps=1000, env=env)
    buffer = collector.make_buffer(agent, 200)
    draws = clone_generator(agent.draw_gen)
    seen = []
    original = agent.end_episode

    def spy(*, step):
        original(step=step)
        seen.append((step, agent.driver, agent.last_switch))

    agent.end_episode = spy
    collector.collect(agent, buffer, 64)  # 8 episodes: 6 steps (terminated), 10 (time limit), ...
    lengths, terms = [6, 10] * 4, [True, False] * 4
    done_bools, switches = authors_loop(
        lengths, terms, 15, (int(torch.randint(0, agent.K, (1,), generator=draws).item()) for _ in range(100)))
    assert len(buffer) == len(done_bools) == 64
    assert buffer.terminations[:64].tolist() == done_bools
    ends = np.cumsum(lengths).tolist()
    assert [s for s, _, _ in seen] == ends, "end_episode is called once per episode, at its last step"
    assert [(s, d) for s, d, last in seen if last == s] == switches
    assert len(switches) >= 3


def test_switch_rule_draws_only_at_episode_ends_after_switch_every_steps():
    agent = td3.make(td3.Config(variant="rrs", hidden=(8, 8), switch_every=1000), SPACES, seed=SEED)
    draws = clone_generator(agent.draw_gen)
    driver, value_timestep, last = agent.driver, 0, 0
    for end in (400, 999, 1000, 1999, 2001, 2500, 3001, 3002, 5000):
        value_timestep += end - last
        last = end
        before = agent.driver
        obs = torch.zeros(OBS)
        for _ in range(3):  # acting never switches the critic
            agent.explore(obs, step=end)
        assert agent.driver == before
        agent.end_episode(step=end)
        if value_timestep >= 1000:
            driver = int(torch.randint(0, agent.K, (1,), generator=draws).item())
            value_timestep = 0
        assert agent.driver == driver, end
