"""IQL against a reference written in the structure of the authors' release.

The reference below follows ikostrikov/implicit_q_learning (JAX/flax/optax): ``common.py``
(``MLP``, ``Model.apply_gradient``), ``policy.py`` (``NormalTanhPolicy`` with learner.py:77-83's
arguments: state-independent log-std, ``tanh`` on the mean, no squashed distribution),
``value_net.py`` (``ValueCritic``, ``Critic``, ``DoubleCritic``), ``critic.py`` (``loss``,
``update_v``, ``update_q``), ``actor.py`` (``update``) and ``learner.py`` (``target_update``,
``_update_jit``, the optimisers). flax's functional models become modules updated in place in
the same order (so ``new_value`` is the value module after its step). The optimisers are
written out as optax's transformations -- ``scale_by_adam`` with its own moments,
``scale_by_schedule`` counting from 0, ``cosine_decay_schedule`` clipping its count -- in plain
torch, not ``torch.optim``. It imports nothing from offshift's helpers; log-densities come
from ``torch.distributions``.

Each test builds an offshift agent (float64, M = 3 members with different reward shifts and
init offsets), copies member m's weights into reference m, feeds both the same minibatches
and compares every parameter and every Adam moment after 1 and after 10 updates (<= 1e-6).

Changes from the release, none of which changes the arithmetic:

* small widths (different for policy, critics and value, so that a swapped network shows),
  float64, the release's noise-free update (dropout is off in mujoco_config.py:17, so an
  update draws nothing; ``act(explore=True)`` is checked with offshift's draws);
* actions in [-2, 2]: the reference's mean is ``2 * tanh(.)`` and its samples are clipped to
  [-2, 2] (the release assumes [-1, 1], learner.py:124);
* hyper-parameters away from their defaults so that each one shows (gamma 0.9, tau 0.05,
  expectile 0.8, three different learning rates, a cosine schedule short enough to decay
  within the 10 updates, or to reach 0 and stay there), the target critics start different
  from the critics (as they are after any update) and scaled so that some advantages exceed
  log(100)/beta and the exp clip bites, and two of the three log-stds start outside their clip
  (narrowed to [-1, 0.5]: at the release's -5 the log-densities' gradients reach 1e6).
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.distributions import Independent, Normal

from offshift.algos import iql
from offshift.algos.registry import Spaces
from offshift.buffer import Batch
from reference_common import ATOL, Pairs, clone_generator, linear_from, minibatches

OBS, ACT, MAX_ACTION, M, B = 3, 3, 2.0, 3, 32
SPACES = Spaces(obs_shape=(OBS,), discrete=False, action_dim=ACT, action_low=(-MAX_ACTION,) * ACT,
                action_high=(MAX_ACTION,) * ACT)
CONFIG = dict(actor_hidden=(12, 10), critic_hidden=(16, 12), value_hidden=(14, 10), gamma=0.9, tau=0.05,
              expectile=0.8, beta=3.0, actor_lr=1e-3, critic_lr=3e-3, value_lr=2e-3, actor_lr_decay_steps=12,
              log_std_min=-1.0, log_std_max=0.5)
SHIFTS = (0.0, 3.0, -1.5)  # reward column m = r + SHIFTS[m]
INIT_OFFSETS = (0.5, -2.0, 1.0)
TARGET_GAIN = 3.0  # the target critics' last layer, scaled: advantages up to several units
LOG_STD0 = (-1.3, -0.2, 0.8)  # below the clip, inside, above


# -- the reference: ikostrikov/implicit_q_learning -----------------------------------------
class MLP(nn.Module):  # common.py:28-43
    def __init__(self, denses, activate_final=False):
        super().__init__()
        self.denses = nn.ModuleList(denses)
        self.activate_final = activate_final

    def forward(self, x):
        for i, dense in enumerate(self.denses):
            x = dense(x)
            if i + 1 < len(self.denses) or self.activate_final:
                x = F.relu(x)
        return x


class NormalTanhPolicy(nn.Module):  # policy.py:19-63, state_dependent_std=False, tanh_squash_distribution=False
    def __init__(self, denses, means, log_stds, log_std_min=-5.0, log_std_max=2.0):
        super().__init__()
        self.mlp = MLP(denses, activate_final=True)
        self.means = means
        self.log_stds = nn.Parameter(log_stds)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, observations, temperature=1.0):
        outputs = self.mlp(observations)
        means = self.means(outputs)
        log_stds = torch.clip(self.log_stds, self.log_std_min, self.log_std_max)
        means = torch.tanh(means) * MAX_ACTION  # the release: nn.tanh(means), actions in [-1, 1]
        scale = torch.exp(log_stds) * temperature  # temperature 0 (evaluation): a point mass, as in tfp
        return Independent(Normal(means, scale, validate_args=False), 1)  # MultivariateNormalDiag


class Critic(nn.Module):  # value_net.py:18-28
    def __init__(self, denses):
        super().__init__()
        self.mlp = MLP(denses)

    def forward(self, observations, actions):
        return self.mlp(torch.cat([observations, actions], -1)).squeeze(-1)


class DoubleCritic(nn.Module):  # value_net.py:31-42
    def __init__(self, critic1, critic2):
        super().__init__()
        self.critic1, self.critic2 = critic1, critic2

    def forward(self, observations, actions):
        return self.critic1(observations, actions), self.critic2(observations, actions)


class ValueCritic(nn.Module):  # value_net.py:9-15
    def __init__(self, denses):
        super().__init__()
        self.mlp = MLP(denses)

    def forward(self, observations):
        return self.mlp(observations).squeeze(-1)


# optax, written out (optax/_src/transform.py, alias.py, schedule.py)
class ScaleByAdam:
    def __init__(self, b1=0.9, b2=0.999, eps=1e-8):
        self.b1, self.b2, self.eps = b1, b2, eps

    def init(self, params):
        return {"count": 0, "mu": [torch.zeros_like(p) for p in params], "nu": [torch.zeros_like(p) for p in params]}

    def update(self, grads, state):
        mu = [self.b1 * m + (1 - self.b1) * g for m, g in zip(state["mu"], grads)]
        nu = [self.b2 * v + (1 - self.b2) * g * g for v, g in zip(state["nu"], grads)]
        count = state["count"] + 1
        mu_hat = [m / (1 - self.b1**count) for m in mu]
        nu_hat = [v / (1 - self.b2**count) for v in nu]
        updates = [m / (torch.sqrt(v) + self.eps) for m, v in zip(mu_hat, nu_hat)]
        return updates, {"count": count, "mu": mu, "nu": nu}


class ScaleBySchedule:
    def __init__(self, step_size_fn):
        self.step_size_fn = step_size_fn

    def init(self, params):
        return {"count": 0}

    def update(self, updates, state):
        step_size = self.step_size_fn(state["count"])
        return [step_size * u for u in updates], {"count": state["count"] + 1}


class Chain:
    def __init__(self, *transforms):
        self.transforms = transforms

    def init(self, params):
        return [t.init(params) for t in self.transforms]

    def update(self, updates, state):
        new_state = []
        for t, s in zip(self.transforms, state):
            updates, s = t.update(updates, s)
            new_state.append(s)
        return updates, new_state


def cosine_decay_schedule(init_value, decay_steps, alpha=0.0):
    def schedule(count):
        count = min(count, decay_steps)
        cosine_decay = 0.5 * (1 + math.cos(math.pi * count / decay_steps))
        return init_value * ((1 - alpha) * cosine_decay + alpha)

    return schedule


def adam(learning_rate):  # optax.adam = chain(scale_by_adam(), scale(-lr))
    return Chain(ScaleByAdam(), ScaleBySchedule(lambda count: -learning_rate))


class Model:  # common.py:46-91, updated in place
    def __init__(self, module, tx=None):
        self.module, self.tx = module, tx
        self.params = list(module.parameters())
        self.opt_state = tx.init(self.params) if tx is not None else None
        self.step = 1

    def __call__(self, *args, **kwargs):
        return self.module(*args, **kwargs)

    def apply_gradient(self, loss_fn):
        loss = loss_fn()
        grads = torch.autograd.grad(loss, self.params)
        updates, self.opt_state = self.tx.update(list(grads), self.opt_state)
        with torch.no_grad():
            for p, u in zip(self.params, updates):
                p.add_(u)
        self.step += 1
        return loss

    def adam_state(self, param):
        """(mu, nu, count) of ``param`` in this model's scale_by_adam."""
        i = next(i for i, p in enumerate(self.params) if p is param)
        s = self.opt_state[0]
        return s["mu"][i], s["nu"][i], s["count"]


def loss(diff, expectile=0.8):  # critic.py:8-10
    weight = torch.where(diff > 0, torch.tensor(expectile, dtype=diff.dtype),
                         torch.tensor(1 - expectile, dtype=diff.dtype))
    return weight * (diff**2)


def update_v(critic, value, batch, expectile):  # critic.py:13-29
    actions = batch["actions"]
    with torch.no_grad():
        q1, q2 = critic(batch["observations"], actions)
        q = torch.minimum(q1, q2)

    def value_loss_fn():
        v = value(batch["observations"])
        return loss(q - v, expectile).mean()

    return value.apply_gradient(value_loss_fn)


def update_q(critic, target_value, batch, discount):  # critic.py:32-50
    with torch.no_grad():
        next_v = target_value(batch["next_observations"])
        target_q = batch["rewards"] + discount * batch["masks"] * next_v

    def critic_loss_fn():
        q1, q2 = critic(batch["observations"], batch["actions"])
        return ((q1 - target_q) ** 2 + (q2 - target_q) ** 2).mean()

    return critic.apply_gradient(critic_loss_fn)


def update_actor(actor, critic, value, batch, temperature):  # actor.py:9-30
    with torch.no_grad():
        v = value(batch["observations"])
        q1, q2 = critic(batch["observations"], batch["actions"])
        q = torch.minimum(q1, q2)
        exp_a = torch.exp((q - v) * temperature)
        exp_a = torch.minimum(exp_a, torch.tensor(100.0, dtype=exp_a.dtype))

    def actor_loss_fn():
        dist = actor(batch["observations"])
        log_probs = dist.log_prob(batch["actions"])
        return -(exp_a * log_probs).mean()

    actor.apply_gradient(actor_loss_fn)
    return exp_a


def target_update(critic, target_critic, tau):  # learner.py:17-22
    with torch.no_grad():
        for p, tp in zip(critic.params, target_critic.params):
            tp.copy_(p * tau + tp * (1 - tau))


class Learner:  # learner.py:48-137
    def __init__(self, actor, critic, value, target_critic, *, actor_lr, value_lr, critic_lr, discount, tau,
                 expectile, temperature, max_steps, opt_decay_schedule="cosine"):
        self.expectile, self.tau, self.discount, self.temperature = expectile, tau, discount, temperature
        if opt_decay_schedule == "cosine":
            schedule_fn = cosine_decay_schedule(-actor_lr, max_steps)
            optimiser = Chain(ScaleByAdam(), ScaleBySchedule(schedule_fn))
        else:
            optimiser = adam(actor_lr)
        self.actor = Model(actor, optimiser)
        self.critic = Model(critic, adam(critic_lr))
        self.value = Model(value, adam(value_lr))
        self.target_critic = Model(target_critic)

    def update(self, batch):  # _update_jit, learner.py:25-45
        update_v(self.target_critic, self.value, batch, self.expectile)
        exp_a = update_actor(self.actor, self.target_critic, self.value, batch, self.temperature)
        update_q(self.critic, self.value, batch, self.discount)
        target_update(self.critic, self.target_critic, self.tau)
        return exp_a

    @torch.no_grad()
    def sample_actions(self, observations, noise=None):  # learner.py:115-124, policy.py:66-83
        dist = self.actor(observations, temperature=0.0 if noise is None else 1.0)
        actions = dist.mean if noise is None else dist.mean + dist.stddev * noise
        return torch.clip(actions, -MAX_ACTION, MAX_ACTION)


# -- fixtures -----------------------------------------------------------------------------
def make_agent(**overrides):
    agent = iql.make(iql.Config(**{**CONFIG, **overrides}), SPACES, members=M, seed=3, dtype=torch.float64,
                     init_offsets=torch.tensor(INIT_OFFSETS, dtype=torch.float64))
    with torch.no_grad():
        agent.actor.log_std.copy_(torch.tensor(LOG_STD0, dtype=torch.float64).expand(M, 1, ACT))
        agent.critic_target.layers[-1].weight.mul_(TARGET_GAIN)
    return agent


def reference_for(agent, m):
    """A Learner whose networks hold member m's current weights."""
    cfg = agent.config
    a = agent.actor.net.layers
    actor = NormalTanhPolicy([linear_from(layer, m) for layer in a[:-1]], linear_from(a[-1], m),
                             agent.actor.log_std.detach()[m, 0].clone(), cfg.log_std_min, cfg.log_std_max)

    def double(net):
        return DoubleCritic(Critic([linear_from(layer, m) for layer in net.layers]),
                            Critic([linear_from(layer, M + m) for layer in net.layers]))

    value = ValueCritic([linear_from(layer, m) for layer in agent.value.layers])
    return Learner(actor, double(agent.critic), value, double(agent.critic_target), actor_lr=cfg.actor_lr,
                   value_lr=cfg.value_lr, critic_lr=cfg.critic_lr, discount=cfg.gamma, tau=cfg.tau,
                   expectile=cfg.expectile, temperature=cfg.beta, max_steps=cfg.actor_lr_decay_steps,
                   opt_decay_schedule=cfg.actor_lr_schedule)


def mirror(agent, refs):
    """Every reference parameter next to the slice of offshift's it mirrors, and its optimiser."""
    p = Pairs()
    owners = []  # (pair index, reference Model)
    for m, ref in enumerate(refs):
        def add_linear(name, layer, member, lin, model):
            p.add_linear(name, layer, member, lin)
            owners.extend([(len(p.items) - 2, model), (len(p.items) - 1, model)])

        pol = ref.actor.module
        for i, (layer, lin) in enumerate(zip(agent.actor.net.layers, [*pol.mlp.denses, pol.means])):
            add_linear(f"m{m}.actor.{i}", layer, m, lin, ref.actor)
        p.items.append((f"m{m}.actor.log_std", agent.actor.log_std, lambda t, m=m: t[m, 0], pol.log_stds))
        owners.append((len(p.items) - 1, ref.actor))
        for ours, model, tag in ((agent.critic, ref.critic, "critic"),
                                 (agent.critic_target, ref.target_critic, "target")):
            for twin, sub in enumerate((model.module.critic1, model.module.critic2)):
                for i, (layer, lin) in enumerate(zip(ours.layers, sub.mlp.denses)):
                    add_linear(f"m{m}.{tag}{twin + 1}.{i}", layer, twin * M + m, lin, model)
        for i, (layer, lin) in enumerate(zip(agent.value.layers, ref.value.module.mlp.denses)):
            add_linear(f"m{m}.value.{i}", layer, m, lin, ref.value)
    return p, owners


def assert_adam_close(agent, pairs, owners, when):
    """offshift's torch Adam moments and step counts == the reference's scale_by_adam state."""
    opts = {id(p): opt for opt in (agent.actor_optimizer, agent.critic_optimizer, agent.value_optimizer)
            for group in opt.param_groups for p in group["params"]}
    checked = 0
    for idx, model in owners:
        name, ours, view, ref_param = pairs.items[idx]
        if model.tx is None:  # the target critics have no optimiser
            assert id(ours) not in opts, name
            continue
        state = opts[id(ours)].state[ours]
        mu, nu, count = model.adam_state(ref_param)
        assert float(state["step"]) == count, f"{when}: {name} Adam step {state['step']} != {count}"
        for key, theirs in (("exp_avg", mu), ("exp_avg_sq", nu)):
            diff = (view(state[key]) - theirs).abs().max().item()
            assert diff <= ATOL, f"{when}: {name} Adam {key} differs from the reference by {diff:.3g}"
        checked += 1
    assert checked == sum(model.tx is not None for _, model in owners)


def to_batch(mb):
    rewards = mb["rewards"][:, None] + torch.tensor(SHIFTS, dtype=torch.float64)  # [B, M]
    return Batch(observations=mb["obs"], actions=mb["actions"], rewards=rewards, next_observations=mb["next_obs"],
                 terminations=mb["terminations"])


def ref_batch(mb, m):
    return {"observations": mb["obs"], "actions": mb["actions"], "rewards": mb["rewards"] + SHIFTS[m],
            "masks": 1.0 - mb["terminations"], "next_observations": mb["next_obs"]}


def train_both(agent, refs, n, *, check=(), pairs=None, owners=None):
    clipped = []
    for i, mb in enumerate(minibatches(n, batch=B, obs_dim=OBS, act_dim=ACT, max_action=MAX_ACTION, seed=11)):
        metrics = agent.update(to_batch(mb))
        exp_a = [ref.update(ref_batch(mb, m)) for m, ref in enumerate(refs)]
        if i + 1 in check:
            when = f"after {i + 1} update(s)"
            pairs.assert_params_close(when)
            assert_adam_close(agent, pairs, owners, when)
        want_lr = -refs[0].actor.tx.transforms[1].step_size_fn(i)  # the schedule's value at count i
        assert metrics["actor_lr"][0].item() == pytest.approx(want_lr, rel=1e-12, abs=1e-15), (i, want_lr)
        for m in range(M):
            torch.testing.assert_close(metrics["weight_mean"][m], exp_a[m].mean(), rtol=0, atol=1e-9)
        clipped.append(torch.stack([(e >= 100.0).double().mean() for e in exp_a]))
    return torch.stack(clipped)  # [n, M]: the fraction of clipped weights per update and member


def new_pair(**overrides):
    agent = make_agent(**overrides)
    refs = [reference_for(agent, m) for m in range(M)]
    pairs, owners = mirror(agent, refs)
    return agent, refs, pairs, owners


SCHEDULES = {
    "cosine": {},  # T = 12: the lr decays to 0.15 of its start within the 10 updates
    "cosine-reaches-zero": {"actor_lr_decay_steps": 6},  # lr 0 from update 6 on (optax does not restart)
    "constant": {"actor_lr_schedule": "constant"},
}


# -- tests --------------------------------------------------------------------------------
def test_initial_weights_are_mirrored():
    agent, refs, pairs, owners = new_pair()
    pairs.assert_params_close("before any update", atol=0.0)
    assert len(pairs.items) == M * (2 * 3 + 1 + 2 * 2 * 3 * 2 + 2 * 3)  # actor 3 layers + log-std, 4 critics, V


@pytest.mark.parametrize("schedule", sorted(SCHEDULES))
def test_update_matches_the_release_structured_reference_after_1_and_10_updates(schedule):
    agent, refs, pairs, owners = new_pair(**SCHEDULES[schedule])
    before = make_agent(**SCHEDULES[schedule])
    clipped = train_both(agent, refs, 10, check=(1, 10), pairs=pairs, owners=owners)
    # the exp clip bit, but not everywhere: some weights were clipped and some were not, in every member
    assert ((clipped > 0) & (clipped < 1)).any(0).all(), clipped
    # the parameters did move, so the comparison is not of two untouched copies
    for ours, fresh in ((agent.actor.net, before.actor.net), (agent.critic, before.critic),
                        (agent.critic_target, before.critic_target), (agent.value, before.value)):
        moved = [(a - b).abs().max().item() for a, b in zip(ours.parameters(), fresh.parameters())]
        assert min(moved) > 1e-4, moved
    # the clipped log-stds got no gradient; the free one moved
    ls = agent.actor.log_std.detach()[:, 0]
    assert torch.equal(ls[:, 0], torch.full((M,), LOG_STD0[0], dtype=torch.float64))
    assert torch.equal(ls[:, 2], torch.full((M,), LOG_STD0[2], dtype=torch.float64))
    assert (ls[:, 1] - LOG_STD0[1]).abs().min() > 1e-4
    # different shifts gave different members
    assert (agent.critic.layers[-1].bias[0] - agent.critic.layers[-1].bias[1]).abs().max() > 1e-3


def test_update_draws_no_noise():
    agent, refs, pairs, owners = new_pair()
    state = agent.generator.get_state().clone()
    train_both(agent, refs, 2)
    assert torch.equal(agent.generator.get_state(), state)


def test_act_matches_the_reference():
    agent, refs, pairs, owners = new_pair()
    train_both(agent, refs, 3)
    obs = torch.randn(M, 5, OBS, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 3
    g = clone_generator(agent.act_generator)
    greedy, sampled = agent.act(obs), agent.act(obs, explore=True)
    noise = torch.randn((obs.shape[1], ACT), generator=g, dtype=torch.float64)  # offshift's draw, shared by members
    for m, ref in enumerate(refs):
        torch.testing.assert_close(greedy[m], ref.sample_actions(obs[m]), rtol=0, atol=1e-12)
        torch.testing.assert_close(sampled[m], ref.sample_actions(obs[m], noise), rtol=0, atol=1e-12)
    assert sampled.abs().max() == MAX_ACTION  # the large log-std sends some samples past the bounds: clipped
