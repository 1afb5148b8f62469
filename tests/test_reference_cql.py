"""CQL(H) against a reference written in the structure of the authors' code.

The reference below follows aviralkumar2907/CQL ``d4rl/rlkit/torch/sac/cql.py`` (CQLTrainer,
``train_from_torch``, ``_get_policy_actions``, ``_get_tensor_values``), ``networks.py``
(FlattenMlp) and ``sac/policies.py`` + ``distributions.py`` (TanhGaussianPolicy, TanhNormal):
its own ``nn.Linear`` layers, separate qf1/qf2/target_qf1/target_qf2 and optimizers, log_alpha
and log_alpha_prime, states repeated ``num_random`` times through the policy and the critics,
plain loops. It imports nothing from offshift. Each test builds an offshift agent (float64),
copies its initial weights into one reference per member, and compares every parameter after
1 and after 10 updates (<= 1e-6).

Same noise. rlkit draws its noise from the global RNG inside the networks; offshift draws all
of an update's noise up front from ``agent.generator``. Before each update the test copies the
generator's state and draws, in offshift's order and shapes (float64):

1. ``eps_obs  [B, 1+K, A]`` standard normal: ``[:, 0]`` is the reparameterised sample of
   ``self.policy(obs)`` (cql.py:160), ``[:, 1:]`` flattened to ``[B*K, A]`` the samples of
   ``_get_policy_actions(obs, K)`` (cql.py:235), whose repeated rows are ``b*K + k``;
2. ``eps_next [B, 1+K, A]``: ``[:, 0]`` for ``self.policy(next_obs)`` (cql.py:200), ``[:, 1:]``
   for ``_get_policy_actions(next_obs, K)`` (cql.py:236);
3. ``random [B*K, A]`` uniform on [-1, 1]: ``random_actions_tensor`` (cql.py:234).

rlkit's extra ``self.policy(obs)`` sample at cql.py:203 (``new_curr_actions``) feeds no loss
and is left out.

Known, documented differences that the reference reproduces on purpose:

* rlkit counts updates from 1 (cql.py:150, 184: BC while ``_current_epoch < policy_eval_start``),
  offshift from 0 (BC while ``num_updates < policy_eval_start``): the reference gets
  ``policy_eval_start + 1``, so both clone for the same updates.
* rlkit steps qf1 and qf2 before ``policy_loss.backward()`` (cql.py:288-300); current torch
  refuses that (the policy loss's graph holds the critics' weights, modified in place), and
  the torch rlkit was written for read the *stepped* weights through shared storage. Here the
  policy's gradient is taken before the critics step, at the update's starting weights, as
  offshift does; every optimizer still steps in rlkit's order.
* rlkit's TanhNormal uses ``log(1 - tanh(z)^2 + 1e-6)`` (distributions.py:43-45); offshift
  computes ``log(1 - tanh(z)^2)`` exactly, in a stable form. The reference keeps rlkit's
  formula with the guard as a parameter, set to 0 here (in float64 the plain formula is
  accurate at these magnitudes); the parameters then agree to ~1e-15. With rlkit's 1e-6
  the cases below still agree to 3e-7 after 10 updates (measured), but a bound that loose
  would hide small planted bugs.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from torch import nn
from torch.distributions import Normal

from offshift.algos import cql

from offline_utils import SPACES, buffer_for, random_transitions

LOG_SIG_MAX, LOG_SIG_MIN = 2, -5  # rlkit sac/policies.py:10-11
MEAN_MIN, MEAN_MAX = -9.0, 9.0  # policies.py:12-13
TANH_EPS = 0.0  # rlkit: 1e-6 (distributions.py:14); see the module docstring


# -- rlkit's networks (networks.py: Mlp / FlattenMlp; sac/policies.py: TanhGaussianPolicy) -----
class FlattenMlp(nn.Module):
    def __init__(self, hidden_sizes, output_size, input_size):
        super().__init__()
        self.fcs = nn.ModuleList()
        in_size = input_size
        for next_size in hidden_sizes:
            self.fcs.append(nn.Linear(in_size, next_size))
            in_size = next_size
        self.last_fc = nn.Linear(in_size, output_size)

    def forward(self, *inputs):
        h = torch.cat(inputs, dim=1)
        for fc in self.fcs:
            h = torch.relu(fc(h))
        return self.last_fc(h)


def atanh(x):  # policies.py:15-18
    one_plus_x = (1 + x).clamp(min=1e-6)
    one_minus_x = (1 - x).clamp(min=1e-6)
    return 0.5 * torch.log(one_plus_x / one_minus_x)


class TanhNormal:  # distributions.py:6-77, rsample with the standard-normal draw passed in
    def __init__(self, normal_mean, normal_std, epsilon=TANH_EPS):
        self.normal_mean, self.normal_std = normal_mean, normal_std
        self.normal = Normal(normal_mean, normal_std)
        self.epsilon = epsilon

    def log_prob(self, value, pre_tanh_value):
        return self.normal.log_prob(pre_tanh_value) - torch.log(1 - value * value + self.epsilon)

    def rsample(self, noise):
        z = self.normal_mean + self.normal_std * noise
        return torch.tanh(z), z


class TanhGaussianPolicy(nn.Module):
    def __init__(self, hidden_sizes, obs_dim, action_dim):
        super().__init__()
        self.fcs = nn.ModuleList()
        in_size = obs_dim
        for next_size in hidden_sizes:
            self.fcs.append(nn.Linear(in_size, next_size))
            in_size = next_size
        self.last_fc = nn.Linear(in_size, action_dim)
        self.last_fc_log_std = nn.Linear(in_size, action_dim)

    def log_prob(self, obs, actions):  # policies.py:75-92
        raw_actions = atanh(actions)
        h = obs
        for fc in self.fcs:
            h = torch.relu(fc(h))
        mean = torch.clamp(self.last_fc(h), MEAN_MIN, MEAN_MAX)
        log_std = torch.clamp(self.last_fc_log_std(h), LOG_SIG_MIN, LOG_SIG_MAX)
        tanh_normal = TanhNormal(mean, torch.exp(log_std))
        return tanh_normal.log_prob(value=actions, pre_tanh_value=raw_actions).sum(-1)

    def forward(self, obs, noise):  # policies.py:94-149 with reparameterize=True, return_log_prob=True
        h = obs
        for fc in self.fcs:
            h = torch.relu(fc(h))
        mean = self.last_fc(h)
        log_std = torch.clamp(self.last_fc_log_std(h), LOG_SIG_MIN, LOG_SIG_MAX)
        std = torch.exp(log_std)
        tanh_normal = TanhNormal(mean, std)
        action, pre_tanh_value = tanh_normal.rsample(noise)
        log_prob = tanh_normal.log_prob(action, pre_tanh_value=pre_tanh_value).sum(dim=1, keepdim=True)
        return action, mean, log_std, log_prob


def soft_update_from_to(source, target, tau):  # pytorch_util.py:5-9
    for target_param, param in zip(target.parameters(), source.parameters()):
        target_param.data.copy_(target_param.data * (1.0 - tau) + param.data * tau)


# -- rlkit's CQLTrainer (cql.py), one update per call -------------------------------------------
class CQLTrainer:
    def __init__(self, policy, qf1, qf2, target_qf1, target_qf2, *, discount, policy_lr, qf_lr, soft_target_tau,
                 target_entropy, policy_eval_start, temp, min_q_weight, deterministic_backup, num_random,
                 with_lagrange, lagrange_thresh, log_alpha, log_alpha_prime):
        self.policy, self.qf1, self.qf2, self.target_qf1, self.target_qf2 = policy, qf1, qf2, target_qf1, target_qf2
        self.soft_target_tau = soft_target_tau
        self.target_entropy = target_entropy
        self.log_alpha = torch.tensor([log_alpha], dtype=torch.float64, requires_grad=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=policy_lr)
        self.with_lagrange = with_lagrange
        self.target_action_gap = lagrange_thresh
        self.log_alpha_prime = torch.tensor([log_alpha_prime], dtype=torch.float64, requires_grad=True)
        self.alpha_prime_optimizer = torch.optim.Adam([self.log_alpha_prime], lr=qf_lr)
        self.qf_criterion = nn.MSELoss()
        self.policy_optimizer = torch.optim.Adam(self.policy.parameters(), lr=policy_lr)
        self.qf1_optimizer = torch.optim.Adam(self.qf1.parameters(), lr=qf_lr)
        self.qf2_optimizer = torch.optim.Adam(self.qf2.parameters(), lr=qf_lr)
        self.discount = discount
        self.policy_eval_start = policy_eval_start
        self._current_epoch = 0
        self.temp, self.min_q_weight = temp, min_q_weight
        self.deterministic_backup = deterministic_backup
        self.num_random = num_random

    def _get_tensor_values(self, obs, actions, network):
        num_repeat = actions.shape[0] // obs.shape[0]
        obs_temp = obs.unsqueeze(1).repeat(1, num_repeat, 1).view(obs.shape[0] * num_repeat, obs.shape[1])
        return network(obs_temp, actions).view(obs.shape[0], num_repeat, 1)

    def _get_policy_actions(self, obs, num_actions, network, noise):
        obs_temp = obs.unsqueeze(1).repeat(1, num_actions, 1).view(obs.shape[0] * num_actions, obs.shape[1])
        new_obs_actions, _, _, new_obs_log_pi = network(obs_temp, noise)
        return new_obs_actions, new_obs_log_pi.view(obs.shape[0], num_actions, 1)

    def train_from_torch(self, batch, noise):
        self._current_epoch += 1
        rewards, terminals = batch["rewards"], batch["terminals"]
        obs, actions, next_obs = batch["observations"], batch["actions"], batch["next_observations"]

        # Policy and Alpha Loss
        new_obs_actions, policy_mean, policy_log_std, log_pi = self.policy(obs, noise["policy"])
        alpha_loss = -(self.log_alpha * (log_pi + self.target_entropy).detach()).mean()
        self.alpha_optimizer.zero_grad()
        alpha_loss.backward()
        self.alpha_optimizer.step()
        alpha = self.log_alpha.exp()

        q_new_actions = torch.min(self.qf1(obs, new_obs_actions), self.qf2(obs, new_obs_actions))
        policy_loss = (alpha * log_pi - q_new_actions).mean()
        if self._current_epoch < self.policy_eval_start:
            policy_log_prob = self.policy.log_prob(obs, actions)
            policy_loss = (alpha * log_pi - policy_log_prob).mean()

        # QF Loss
        q1_pred = self.qf1(obs, actions)
        q2_pred = self.qf2(obs, actions)
        new_next_actions, _, _, new_log_pi = self.policy(next_obs, noise["next"])
        target_q_values = torch.min(
            self.target_qf1(next_obs, new_next_actions), self.target_qf2(next_obs, new_next_actions)
        )
        if not self.deterministic_backup:
            target_q_values = target_q_values - alpha * new_log_pi
        q_target = (rewards + (1.0 - terminals) * self.discount * target_q_values).detach()
        qf1_loss = self.qf_criterion(q1_pred, q_target)
        qf2_loss = self.qf_criterion(q2_pred, q_target)

        # add CQL
        random_actions_tensor = noise["random"]
        curr_actions_tensor, curr_log_pis = self._get_policy_actions(obs, self.num_random, self.policy, noise["curr"])
        new_curr_actions_tensor, new_log_pis = self._get_policy_actions(
            next_obs, self.num_random, self.policy, noise["next_curr"]
        )
        q1_rand = self._get_tensor_values(obs, random_actions_tensor, network=self.qf1)
        q2_rand = self._get_tensor_values(obs, random_actions_tensor, network=self.qf2)
        q1_curr_actions = self._get_tensor_values(obs, curr_actions_tensor, network=self.qf1)
        q2_curr_actions = self._get_tensor_values(obs, curr_actions_tensor, network=self.qf2)
        q1_next_actions = self._get_tensor_values(obs, new_curr_actions_tensor, network=self.qf1)
        q2_next_actions = self._get_tensor_values(obs, new_curr_actions_tensor, network=self.qf2)

        random_density = np.log(0.5 ** curr_actions_tensor.shape[-1])  # min_q_version 3
        cat_q1 = torch.cat(
            [q1_rand - random_density, q1_next_actions - new_log_pis.detach(), q1_curr_actions - curr_log_pis.detach()], 1
        )
        cat_q2 = torch.cat(
            [q2_rand - random_density, q2_next_actions - new_log_pis.detach(), q2_curr_actions - curr_log_pis.detach()], 1
        )
        min_qf1_loss = torch.logsumexp(cat_q1 / self.temp, dim=1).mean() * self.min_q_weight * self.temp
        min_qf2_loss = torch.logsumexp(cat_q2 / self.temp, dim=1).mean() * self.min_q_weight * self.temp
        min_qf1_loss = min_qf1_loss - q1_pred.mean() * self.min_q_weight
        min_qf2_loss = min_qf2_loss - q2_pred.mean() * self.min_q_weight

        if self.with_lagrange:
            alpha_prime = torch.clamp(self.log_alpha_prime.exp(), min=0.0, max=1000000.0)
            min_qf1_loss = alpha_prime * (min_qf1_loss - self.target_action_gap)
            min_qf2_loss = alpha_prime * (min_qf2_loss - self.target_action_gap)
            self.alpha_prime_optimizer.zero_grad()
            alpha_prime_loss = (-min_qf1_loss - min_qf2_loss) * 0.5
            alpha_prime_loss.backward(retain_graph=True)
            self.alpha_prime_optimizer.step()

        qf1_loss = qf1_loss + min_qf1_loss
        qf2_loss = qf2_loss + min_qf2_loss

        # Update networks (rlkit's order of steps; the policy gradient is taken before the
        # critics step -- see the module docstring)
        self.qf1_optimizer.zero_grad()
        qf1_loss.backward(retain_graph=True)
        self.qf2_optimizer.zero_grad()
        qf2_loss.backward(retain_graph=True)
        policy_grads = torch.autograd.grad(policy_loss, list(self.policy.parameters()))
        self.qf1_optimizer.step()
        self.qf2_optimizer.step()
        self.policy_optimizer.zero_grad()
        for p, g in zip(self.policy.parameters(), policy_grads):
            p.grad = g
        self.policy_optimizer.step()

        # Soft Updates
        soft_update_from_to(self.qf1, self.target_qf1, self.soft_target_tau)
        soft_update_from_to(self.qf2, self.target_qf2, self.soft_target_tau)


# -- weights in and out of offshift's vectorized layout -------------------------------------
def _copy_in(fcs_and_last, layers, member):
    """offshift layer i of ``member`` ([in, out] weight, [1, out] bias) -> nn.Linear i."""
    with torch.no_grad():
        for lin, layer in zip(fcs_and_last, layers):
            lin.weight.copy_(layer.weight[member].T)
            lin.bias.copy_(layer.bias[member, 0])


def reference_from(agent, m, cfg, *, policy_eval_start, log_alpha, log_alpha_prime):
    """A CQLTrainer whose networks hold member m's current weights."""
    o, a = SPACES.obs_dim, SPACES.action_dim
    M = agent.members
    policy = TanhGaussianPolicy(list(cfg.actor_hidden), o, a).double()
    layers = agent.actor.net.layers
    _copy_in(policy.fcs, layers[:-1], m)
    with torch.no_grad():
        w, b = layers[-1].weight[m], layers[-1].bias[m, 0]  # [h, 2A]: mean columns, then log-std columns
        policy.last_fc.weight.copy_(w[:, :a].T)
        policy.last_fc.bias.copy_(b[:a])
        policy.last_fc_log_std.weight.copy_(w[:, a:].T)
        policy.last_fc_log_std.bias.copy_(b[a:])
    qfs = []
    for net, twin in ((agent.critic, 0), (agent.critic, 1), (agent.critic_target, 0), (agent.critic_target, 1)):
        qf = FlattenMlp(list(cfg.critic_hidden), 1, o + a).double()
        _copy_in([*qf.fcs, qf.last_fc], net.layers, twin * M + m)
        qfs.append(qf)
    return CQLTrainer(
        policy, *qfs, discount=cfg.gamma, policy_lr=cfg.actor_lr, qf_lr=cfg.critic_lr, soft_target_tau=cfg.tau,
        target_entropy=-float(a), policy_eval_start=policy_eval_start + 1, temp=cfg.temperature,
        min_q_weight=cfg.min_q_weight, deterministic_backup=cfg.deterministic_backup, num_random=cfg.num_random,
        with_lagrange=cfg.with_lagrange, lagrange_thresh=cfg.lagrange_thresh, log_alpha=log_alpha,
        log_alpha_prime=log_alpha_prime,
    )


def offshift_params(agent, m):
    """Member m's parameters in the reference's names and layouts."""
    M, a = agent.members, SPACES.action_dim
    out = {}
    layers = agent.actor.net.layers
    for i, layer in enumerate(layers[:-1]):
        out[f"policy.fcs.{i}.weight"], out[f"policy.fcs.{i}.bias"] = layer.weight[m].T, layer.bias[m, 0]
    w, b = layers[-1].weight[m], layers[-1].bias[m, 0]
    out["policy.last_fc.weight"], out["policy.last_fc.bias"] = w[:, :a].T, b[:a]
    out["policy.last_fc_log_std.weight"], out["policy.last_fc_log_std.bias"] = w[:, a:].T, b[a:]
    for name, net, twin in (("qf1", agent.critic, 0), ("qf2", agent.critic, 1),
                            ("target_qf1", agent.critic_target, 0), ("target_qf2", agent.critic_target, 1)):
        n = len(net.layers)
        for i, layer in enumerate(net.layers):
            key = f"{name}.fcs.{i}" if i < n - 1 else f"{name}.last_fc"
            out[f"{key}.weight"], out[f"{key}.bias"] = layer.weight[twin * M + m].T, layer.bias[twin * M + m, 0]
    out["log_alpha"] = agent.log_alpha[m : m + 1]
    out["log_alpha_prime"] = agent.log_alpha_prime[m : m + 1]
    return {k: v.detach() for k, v in out.items()}


def reference_params(ref):
    out = {}
    for name in ("policy", "qf1", "qf2", "target_qf1", "target_qf2"):
        for k, v in getattr(ref, name).named_parameters():
            out[f"{name}.{k}"] = v.detach()
    out["log_alpha"], out["log_alpha_prime"] = ref.log_alpha.detach(), ref.log_alpha_prime.detach()
    return out


def draw_noise(generator_state, b, k, a):
    """The update's noise, drawn as offshift draws it (see the module docstring for the order)."""
    g = torch.Generator()
    g.set_state(generator_state)
    eps_obs = torch.randn((b, 1 + k, a), generator=g, dtype=torch.float64)
    eps_next = torch.randn((b, 1 + k, a), generator=g, dtype=torch.float64)
    random = torch.empty(b * k, a, dtype=torch.float64).uniform_(-1, 1, generator=g)
    return {
        "policy": eps_obs[:, 0], "curr": eps_obs[:, 1:].reshape(b * k, a),
        "next": eps_next[:, 0], "next_curr": eps_next[:, 1:].reshape(b * k, a),
        "random": random,
    }


# (preset, policy_eval_start, deterministic_backup, temperature, log_alpha0, log_alpha_prime0)
CASES = {
    # fixed weight (the original authors' command), BC for all 10 updates
    "fixed-bc": ("cql-authors", 20, True, 0.7, -1.2, 0.0),
    # fixed weight, BC for 3 updates then the critic-driven policy; entropy in the backup
    "fixed-switch": ("cql-authors", 3, False, 1.3, 0.4, 0.0),
    # Lagrange (the reward-shifting authors' run), BC phase
    "lagrange-bc": ("paper", 20, False, 0.7, -0.5, -0.8),
    # Lagrange, switch inside the 10 updates
    "lagrange-switch": ("paper", 3, True, 0.7, -1.2, 0.9),
    # Lagrange from update 0 with alpha' above its clamp (exp(14.5) > 1e6): the clamp bites
    "lagrange-clamped": ("paper", 0, False, 0.7, 0.3, 14.5),
    # Lagrange, switch, learning rates x300 and x30 (below): alpha moves enough in one step that
    # weighing log pi by the alpha from before its step (not rlkit's stepped one) shows
    "lagrange-fast": ("paper", 3, True, 0.7, -1.2, 0.9),
}
# config fields a case sets beyond the presets' (alpha's and alpha''s lrs follow the actor's and critic's)
OVERRIDES: dict[str, dict[str, float]] = {"lagrange-fast": {"actor_lr": 3e-2, "critic_lr": 1e-2}}


@pytest.mark.parametrize("in_graph", [False, True], ids=["eager", "in-graph"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_update_matches_the_rlkit_structured_reference(case, in_graph):
    # in-graph: the path compile=True compiles (update_in_graph: the policy's gradient by
    # torch.func.vjp, the temperatures' in closed form, Adam as tensor ops), run eagerly here
    preset, pes, det, temp, log_alpha0, log_alpha_prime0 = CASES[case]
    cfg = cql.Config(**{
        **cql.PRESETS[preset], "actor_hidden": (16, 16, 16), "critic_hidden": (16, 16, 16), "batch_size": 16,
        "num_random": 4, "policy_eval_start": pes, "deterministic_backup": det, "temperature": temp,
        **OVERRIDES.get(case, {}),
    })
    assert cfg.automatic_entropy_tuning and cfg.network_init == "rlkit"
    shifts = [0.0, 8.0]  # two members: each has its own reference, both see the same batches and noise
    agent = cql.make(cfg, SPACES, members=len(shifts), seed=3, dtype=torch.float64)
    if in_graph:
        agent._in_graph = agent.update_in_graph
    with torch.no_grad():
        agent.log_alpha.fill_(log_alpha0)
        agent.log_alpha_prime.fill_(log_alpha_prime0)
        for layer in (*agent.actor.net.layers, *agent.critic.layers):
            layer.weight.mul_(4.0)  # rlkit's small last layers give near-constant Q and pi: spread them
        agent.critic_target.load_state_dict(agent.critic.state_dict())
    refs = [reference_from(agent, m, cfg, policy_eval_start=pes, log_alpha=log_alpha0,
                           log_alpha_prime=log_alpha_prime0) for m in range(len(shifts))]
    buf = buffer_for(random_transitions(300, term_prob=0.1), shifts, seed=5)
    saw_bc = set()
    for step in range(10):
        batch = buf.sample(cfg.batch_size)
        noise = draw_noise(agent.generator.get_state(), cfg.batch_size, cfg.num_random, SPACES.action_dim)
        metrics = agent.update(batch)
        saw_bc.add(bool(metrics["bc"][0].item()))
        for m, ref in enumerate(refs):
            ref.train_from_torch({
                "observations": batch.observations.double(), "actions": batch.actions.double(),
                "next_observations": batch.next_observations.double(),
                "rewards": batch.rewards[:, m : m + 1].double(), "terminals": batch.terminations.double()[:, None],
            }, noise)
        if step in (0, 9):
            for m, ref in enumerate(refs):
                ours, theirs = offshift_params(agent, m), reference_params(ref)
                assert ours.keys() == theirs.keys()
                for k in ours:
                    torch.testing.assert_close(ours[k], theirs[k], rtol=0, atol=1e-6, msg=f"{case} {step + 1} m={m} {k}")
    assert saw_bc == ({True} if pes >= 10 else {False} if pes == 0 else {True, False})
    # the multipliers moved (or, clamped, held) and the log-densities were exercised
    assert (agent.log_alpha != log_alpha0).all()
    if cfg.with_lagrange:
        moved = agent.log_alpha_prime != log_alpha_prime0
        assert (~moved).all() if log_alpha_prime0 > math.log(1e6) else moved.all()
    assert metrics["log_pi"].abs().min() > 0.1


def test_reference_noise_is_offshifts():
    """The reference's draws reproduce the generator's stream: the next draw after them matches."""
    agent = cql.make(cql.Config(actor_hidden=(8,), critic_hidden=(8,), num_random=3, batch_size=4,
                                policy_eval_start=0), SPACES, members=1, seed=0, dtype=torch.float64)
    state = agent.generator.get_state()
    draw_noise(state, 4, 3, SPACES.action_dim)
    buf = buffer_for(random_transitions(50), [0.0])
    agent.update(buf.sample(4))
    g = torch.Generator()
    g.set_state(state)
    torch.randn((4, 4, 2), generator=g, dtype=torch.float64)
    torch.randn((4, 4, 2), generator=g, dtype=torch.float64)
    torch.rand((4, 3, 2), generator=g, dtype=torch.float64)
    assert torch.equal(g.get_state(), agent.generator.get_state())  # offshift drew exactly these, nothing else
