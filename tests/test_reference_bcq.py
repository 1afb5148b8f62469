"""BCQ against a reference written in the authors' structure (sfujim/BCQ continuous_BCQ/BCQ.py).

The reference below is that file's ``Actor``, ``Critic``, ``VAE`` and ``BCQ.train`` /
``select_action`` with three changes, none of which changes the arithmetic:

* hidden widths are small and float64 is used throughout;
* noise comes from an explicit generator (a copy of offshift's, taken before the update)
  instead of the global one;
* ``M`` agents with one shared VAE: the VAE step runs once, then each agent's critic,
  actor and target steps run on its own reward column, all with the same latent draws
  (offshift's common random numbers).

Noise order relied on (it is the authors' order within one ``train`` iteration):
``eps [B, L]`` for the encoder's reparameterisation, then the latents of
``vae.decode(next_state)`` for the ``B*10`` repeated next states ``[B*10, L]`` (row-major,
state-major like ``repeat_interleave``), then the latents of ``vae.decode(state)`` for the
actor ``[B, L]``; decoded latents are clipped to [-0.5, 0.5]. ``select_action`` draws
``[B, 100, L]`` at once from ``act_generator`` and state ``b`` uses row ``b``.

Hyper-parameters the authors hard-code (10 sampled actions, 100 evaluation candidates,
KL weight 0.5, log-std clamp [-4, 15], latent clip 0.5, latent size 2*A, Adam lr 1e-3)
are hard-coded here too and left at offshift's defaults; the others are set to
non-default values so that each one shows (gamma, tau, lambda, phi, members, shifts,
init offsets, terminations).
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from offshift.algos import bcq
from offshift.algos.registry import Spaces
from offshift.buffer import Batch
from reference_common import Pairs, clone_generator, linear_from, minibatches

OBS, ACT, MAX_ACTION, M, B = 3, 2, 2.0, 2, 16
SPACES = Spaces(obs_shape=(OBS,), discrete=False, action_dim=ACT, action_low=(-MAX_ACTION,) * ACT,
                action_high=(MAX_ACTION,) * ACT)
CONFIG = dict(actor_hidden=(12, 10), critic_hidden=(16, 12), vae_hidden=(14, 14), gamma=0.9, tau=0.05, lmbda=0.6,
              phi=0.2)
SHIFTS = (0.0, -1.0)  # reward column m = r + SHIFTS[m]
INIT_OFFSETS = (0.5, -2.0)
DECODER_GAIN = 20.0


# -- the reference: sfujim/BCQ continuous_BCQ/BCQ.py ---------------------------------------
class Actor(nn.Module):
    def __init__(self, l1, l2, l3, max_action, phi):
        super().__init__()
        self.l1, self.l2, self.l3 = l1, l2, l3
        self.max_action = max_action
        self.phi = phi

    def forward(self, state, action):
        a = F.relu(self.l1(torch.cat([state, action], 1)))
        a = F.relu(self.l2(a))
        a = self.phi * self.max_action * torch.tanh(self.l3(a))
        return (a + action).clamp(-self.max_action, self.max_action)


class Critic(nn.Module):
    def __init__(self, l1, l2, l3, l4, l5, l6):
        super().__init__()
        self.l1, self.l2, self.l3, self.l4, self.l5, self.l6 = l1, l2, l3, l4, l5, l6

    def forward(self, state, action):
        q1 = F.relu(self.l1(torch.cat([state, action], 1)))
        q1 = F.relu(self.l2(q1))
        q1 = self.l3(q1)

        q2 = F.relu(self.l4(torch.cat([state, action], 1)))
        q2 = F.relu(self.l5(q2))
        q2 = self.l6(q2)
        return q1, q2

    def q1(self, state, action):
        q1 = F.relu(self.l1(torch.cat([state, action], 1)))
        q1 = F.relu(self.l2(q1))
        return self.l3(q1)


class VAE(nn.Module):
    def __init__(self, e1, e2, mean, log_std, d1, d2, d3, latent_dim, max_action):
        super().__init__()
        self.e1, self.e2, self.mean, self.log_std = e1, e2, mean, log_std
        self.d1, self.d2, self.d3 = d1, d2, d3
        self.latent_dim = latent_dim
        self.max_action = max_action

    def forward(self, state, action, g):
        z = F.relu(self.e1(torch.cat([state, action], 1)))
        z = F.relu(self.e2(z))
        mean = self.mean(z)
        log_std = self.log_std(z).clamp(-4, 15)
        std = torch.exp(log_std)
        z = mean + std * torch.randn(std.shape, generator=g, dtype=std.dtype)
        u = self.decode(state, z)
        return u, mean, std

    def decode(self, state, z=None, g=None):
        if z is None:
            z = torch.randn((state.shape[0], self.latent_dim), generator=g, dtype=state.dtype).clamp(-0.5, 0.5)
        a = F.relu(self.d1(torch.cat([state, z], 1)))
        a = F.relu(self.d2(a))
        return self.max_action * torch.tanh(self.d3(a))


class RefAgent:
    """One member's actor and critics, their targets and optimizers (BCQ.__init__)."""

    def __init__(self, actor, critic):
        self.actor = actor
        self.actor_target = copy.deepcopy(self.actor)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=1e-3)
        self.critic = critic
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=1e-3)


class Reference:
    """M agents sharing one VAE, built from (a copy of) offshift's initial weights."""

    def __init__(self, agent, *, discount, tau, lmbda, phi):
        lat = agent.latent_dim
        enc, dec = agent.encoder.layers, agent.decoder.layers
        self.vae = VAE(linear_from(enc[0], 0), linear_from(enc[1], 0), linear_from(enc[2], 0, slice(0, lat)),
                       linear_from(enc[2], 0, slice(lat, 2 * lat)), linear_from(dec[0], 0), linear_from(dec[1], 0),
                       linear_from(dec[2], 0), lat, MAX_ACTION)
        self.vae_optimizer = torch.optim.Adam(self.vae.parameters())
        a, c = agent.actor.layers, agent.critic.layers
        self.agents = [
            RefAgent(Actor(*(linear_from(layer, m) for layer in a), MAX_ACTION, phi),
                     Critic(*(linear_from(layer, m) for layer in c), *(linear_from(layer, M + m) for layer in c)))
            for m in range(M)
        ]
        self.discount, self.tau, self.lmbda = discount, tau, lmbda

    def train(self, state, action, next_state, rewards, not_done, g):
        """One iteration of BCQ.train for every member; ``rewards [B, M]``, ``not_done [B, 1]``."""
        batch_size = state.shape[0]
        # Variational Auto-Encoder Training
        recon, mean, std = self.vae(state, action, g)
        recon_loss = F.mse_loss(recon, action)
        KL_loss = -0.5 * (1 + torch.log(std.pow(2)) - mean.pow(2) - std.pow(2)).mean()
        vae_loss = recon_loss + 0.5 * KL_loss
        self.vae_optimizer.zero_grad()
        vae_loss.backward()
        self.vae_optimizer.step()

        # The latents of vae.decode(next_state) and vae.decode(state), in the authors' order,
        # drawn once and shared by the members.
        next_state = torch.repeat_interleave(next_state, 10, 0)
        z_next = torch.randn((next_state.shape[0], self.vae.latent_dim), generator=g, dtype=state.dtype).clamp(-0.5, 0.5)
        z_state = torch.randn((batch_size, self.vae.latent_dim), generator=g, dtype=state.dtype).clamp(-0.5, 0.5)

        for m, agent in enumerate(self.agents):
            reward = rewards[:, m:m + 1]
            # Critic Training
            with torch.no_grad():
                target_Q1, target_Q2 = agent.critic_target(
                    next_state, agent.actor_target(next_state, self.vae.decode(next_state, z_next)))
                # Soft Clipped Double Q-learning
                target_Q = self.lmbda * torch.min(target_Q1, target_Q2) + (1. - self.lmbda) * torch.max(target_Q1, target_Q2)
                # Take max over each action sampled from the VAE
                target_Q = target_Q.reshape(batch_size, -1).max(1)[0].reshape(-1, 1)
                target_Q = reward + not_done * self.discount * target_Q

            current_Q1, current_Q2 = agent.critic(state, action)
            critic_loss = F.mse_loss(current_Q1, target_Q) + F.mse_loss(current_Q2, target_Q)
            agent.critic_optimizer.zero_grad()
            critic_loss.backward()
            agent.critic_optimizer.step()

            # Pertubation Model / Action Training
            with torch.no_grad():  # the authors' graph into the VAE is zeroed before its next use
                sampled_actions = self.vae.decode(state, z_state)
            perturbed_actions = agent.actor(state, sampled_actions)
            actor_loss = -agent.critic.q1(state, perturbed_actions).mean()
            agent.actor_optimizer.zero_grad()
            actor_loss.backward()
            agent.actor_optimizer.step()

            # Update Target Networks
            for param, target_param in zip(agent.critic.parameters(), agent.critic_target.parameters()):
                target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)
            for param, target_param in zip(agent.actor.parameters(), agent.actor_target.parameters()):
                target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)

    @torch.no_grad()
    def select_action(self, m, state, z):
        """BCQ.select_action for member m and one state; ``z [100, L]`` are its clipped latents."""
        agent = self.agents[m]
        state = state.reshape(1, -1).repeat(100, 1)
        action = agent.actor(state, self.vae.decode(state, z))
        q1 = agent.critic.q1(state, action)
        ind = q1.argmax(0)
        return action[ind].flatten()


# -- fixtures -----------------------------------------------------------------------------
def make_agent(seed=3):
    agent = bcq.make(bcq.Config(**CONFIG), SPACES, members=M, seed=seed, dtype=torch.float64,
                     init_offsets=torch.tensor(INIT_OFFSETS, dtype=torch.float64))
    with torch.no_grad():
        # push one encoder log-std below its clamp, and scale the decoder's output layer so
        # that decoded actions come near the bounds and the perturbation's clip is exercised
        agent.encoder.layers[-1].bias[0, 0, agent.latent_dim] -= 6.0
        agent.decoder.layers[-1].weight.mul_(DECODER_GAIN)
        agent.decoder.layers[-1].bias.mul_(DECODER_GAIN)
    return agent


def mirror(agent, ref):
    """Every parameter of the reference next to the slice of offshift's it mirrors."""
    p = Pairs()
    lat = agent.latent_dim
    enc, dec = agent.encoder.layers, agent.decoder.layers
    v = ref.vae
    for name, layer, r, cols in (("e1", enc[0], v.e1, slice(None)), ("e2", enc[1], v.e2, slice(None)),
                                 ("mean", enc[2], v.mean, slice(0, lat)), ("log_std", enc[2], v.log_std, slice(lat, None)),
                                 ("d1", dec[0], v.d1, slice(None)), ("d2", dec[1], v.d2, slice(None)),
                                 ("d3", dec[2], v.d3, slice(None))):
        p.add_linear(f"vae.{name}", layer, 0, r, cols)
    for m, ra in enumerate(ref.agents):
        for ours, theirs, tag in ((agent.actor, ra.actor, "actor"), (agent.actor_target, ra.actor_target, "actor_target")):
            for i, r in enumerate((theirs.l1, theirs.l2, theirs.l3)):
                p.add_linear(f"m{m}.{tag}.l{i + 1}", ours.layers[i], m, r)
        for ours, theirs, tag in ((agent.critic, ra.critic, "critic"), (agent.critic_target, ra.critic_target, "critic_target")):
            for i, r in enumerate((theirs.l1, theirs.l2, theirs.l3)):
                p.add_linear(f"m{m}.{tag}.l{i + 1}", ours.layers[i], m, r)
            for i, r in enumerate((theirs.l4, theirs.l5, theirs.l6)):
                p.add_linear(f"m{m}.{tag}.l{i + 4}", ours.layers[i], M + m, r)
    return p


def to_batch(mb):
    rewards = mb["rewards"][:, None] + torch.tensor(SHIFTS, dtype=torch.float64)  # [B, M]
    return Batch(observations=mb["obs"], actions=mb["actions"], rewards=rewards, next_observations=mb["next_obs"],
                 terminations=mb["terminations"])


def train_both(agent, ref, n, *, check=(), pairs=None):
    for i, mb in enumerate(minibatches(n, batch=B, obs_dim=OBS, act_dim=ACT, max_action=MAX_ACTION, seed=11)):
        batch = to_batch(mb)
        g = clone_generator(agent.generator)
        agent.update(batch)
        ref.train(mb["obs"], mb["actions"], mb["next_obs"], batch.rewards, (1.0 - mb["terminations"])[:, None], g)
        if i + 1 in check:
            when = f"after {i + 1} update(s)"
            pairs.assert_params_close(when)
            pairs.assert_adam_close(agent.vae_optimizer, [ref.vae_optimizer], when)
            pairs.assert_adam_close(agent.critic_optimizer, [a.critic_optimizer for a in ref.agents], when)
            pairs.assert_adam_close(agent.actor_optimizer, [a.actor_optimizer for a in ref.agents], when)


def new_pair():
    agent = make_agent()
    ref = Reference(agent, discount=CONFIG["gamma"], tau=CONFIG["tau"], lmbda=CONFIG["lmbda"], phi=CONFIG["phi"])
    return agent, ref, mirror(agent, ref)


# -- tests --------------------------------------------------------------------------------
def test_initial_weights_and_targets_are_mirrored():
    agent, ref, pairs = new_pair()
    pairs.assert_params_close("before any update", atol=0.0)
    # the init offsets reach both critics of each member, and the targets start as copies
    for m, b in enumerate(INIT_OFFSETS):
        assert agent.critic_target.layers[-1].bias[m, 0, 0] == agent.critic.layers[-1].bias[m, 0, 0]
        assert agent.critic_target.layers[-1].bias[M + m, 0, 0] == agent.critic.layers[-1].bias[M + m, 0, 0]
    fresh = bcq.make(bcq.Config(**CONFIG), SPACES, members=M, seed=3, dtype=torch.float64)
    shift = agent.critic.layers[-1].bias.detach() - fresh.critic.layers[-1].bias.detach()
    assert torch.allclose(shift.reshape(-1), torch.tensor(INIT_OFFSETS * 2, dtype=torch.float64))


def test_update_matches_reference_after_1_and_10_updates():
    agent, ref, pairs = new_pair()
    train_both(agent, ref, 10, check=(1, 10), pairs=pairs)
    # the parameters did move, so the comparison is not of two untouched copies
    fresh = make_agent()
    moved = [(a - b).abs().max().item() for a, b in zip(agent.actor_target.parameters(), fresh.actor_target.parameters())]
    assert min(moved) > 1e-4


def test_whole_update_path_matches_reference_after_1_and_10_updates():
    # the path compile=True compiles (update_in_graph: gradients by torch.func, Adam as tensor
    # ops), run eagerly here in float64 against the same reference, Adam state included
    agent, ref, pairs = new_pair()
    agent._in_graph = agent.update_in_graph
    train_both(agent, ref, 10, check=(1, 10), pairs=pairs)


def test_select_action_matches_reference():
    agent, ref, pairs = new_pair()
    train_both(agent, ref, 3)
    obs = torch.randn(M, 5, OBS, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    g = clone_generator(agent.act_generator)
    ours = agent.act(obs)
    lat, n = agent.latent_dim, agent.config.num_eval_actions
    assert n == 100
    z = torch.randn((obs.shape[1], n, lat), generator=g, dtype=torch.float64).clamp(-0.5, 0.5)
    for m in range(M):
        for b in range(obs.shape[1]):
            want = ref.select_action(m, obs[m, b], z[b])
            assert torch.allclose(ours[m, b], want, atol=1e-9, rtol=0), (m, b, ours[m, b], want)
    # act() draws from its own generator: the training noise is untouched
    agent.act(obs, explore=True)
    assert torch.equal(agent.generator.get_state(), make_agent_after(3).generator.get_state())


def make_agent_after(n):
    agent = make_agent()
    for mb in minibatches(n, batch=B, obs_dim=OBS, act_dim=ACT, max_action=MAX_ACTION, seed=11):
        agent.update(to_batch(mb))
    return agent
