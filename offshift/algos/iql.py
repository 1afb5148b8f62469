"""IQL (Kostrikov, Nair & Levine, Offline RL with Implicit Q-Learning, ICLR 2022), vectorized over a member axis.

Defaults are the authors' release, ikostrikov/implicit_q_learning at 09d7002 (cited
``file:line`` per field below): ``configs/mujoco_config.py`` (the MuJoCo locomotion
configuration, README: ``--config=configs/mujoco_config.py``), ``learner.py``, ``critic.py``,
``actor.py``, ``policy.py``, ``value_net.py``, ``common.py`` and ``train_offline.py``.
One update, in the authors' order (learner.py:32-39, ``_update_jit``):

1. Value:  ``L_V = mean(|tau_e - 1(u < 0)| * u^2)``, ``u = min(Q1', Q2')(s, a) - V(s)``
           (critic.py:8-29: the expectile loss against the *target* critics).
2. Actor:  ``L_pi = -mean(min(exp(beta * (min(Q1', Q2')(s, a) - V(s))), 100) * log pi(a|s))``
           with the V just updated (actor.py:9-30, learner.py:34-35: ``new_value``) and the
           target critics; the actor's Adam step is scaled by a cosine schedule.
3. Critics: ``y = r + gamma*(1-d)*V(s')`` with the V just updated (critic.py:32-50,
           learner.py:37); ``L_Q = mean((Q1(s,a) - y)^2 + (Q2(s,a) - y)^2)``.
4. Polyak averaging of the critic targets (learner.py:17-22, 39). V has no target network.

The policy (policy.py:19-63 with learner.py:77-83): an MLP with ReLU after every hidden
layer, a mean head squashed by ``tanh`` *before* the Gaussian (``tanh_squash_distribution=False``:
``means = tanh(means)``, the distribution itself is an unsquashed ``N(mean, std)``), and a
state-independent log-std (``state_dependent_std=False``: one parameter per action dimension,
initialised to 0, clipped to [-5, 2]). ``act`` returns the mean (evaluation.py:16 samples with
``temperature=0.0``), or with ``explore`` a Gaussian sample clipped to the action bounds
(learner.py:124). Actions in [-k, k] use ``mean = k * tanh(.)`` (the release assumes k = 1).

Where CORL's PyTorch IQL (corl-team/CORL ``algorithms/offline/iql.py``, from gwthomas/IQL-PyTorch)
differs, offshift follows the release:

* order: CORL computes ``V(s')`` for the TD target and the advantage *before* the value step
  (iql.py:500-509: ``next_v`` and ``adv`` from the old V); the release uses the V just updated
  for both;
* critic loss: CORL averages the twins (iql.py:456, ``sum(...) / len(qs)``), the release sums
  them (critic.py:41) -- the same Adam direction up to eps, but twice the Adam moments;
* log-std clip: CORL [-20, 2] (iql.py:26-27), the release [-5, 2] (learner.py:80, policy.py:16);
* initialisation: CORL ``nn.Linear``'s default; the release orthogonal kernels with gain sqrt(2)
  in every layer, output layers included, and zero biases (common.py:16-17, 37; policy.py:39;
  value_net.py:14, 26; flax ``Dense`` biases default to zeros). ``network_init="torch"`` gives CORL's;
* schedule: CORL's ``CosineAnnealingLR`` (iql.py:422, 487) rises again after ``max_steps``; optax's
  ``cosine_decay_schedule`` stays at 0 (see ``actor_lr_decay_steps``). Identical within the budget;
* data: CORL normalises states by default (iql.py:57); the release does not (train_offline.py:55-76).

Reward normalisation is *not* applied. For hopper / walker2d / halfcheetah the release divides
every reward by the spread of the dataset's episode returns and multiplies by 1000
(train_offline.py:35-52, 72-74: ``r <- 1000 * r / (max_return - min_return)``). That is a reward
*scale* k computed from the dataset; offshift's shift sweeps are defined on the recorded rewards
(``r' = k*r + b``, relabelled once when the buffer is built), and rescaling inside the algorithm
would silently change what ``b`` means and break the ``--shift-via init`` equivalence. To run
with the release's scale, compute k from the dataset and pass ``--scale k``: the shift b is then
in the scaled units, recorded as such. Note that beta = 3 was tuned on normalised rewards:
on raw rewards with a larger return spread the advantages are larger and the exp clip bites
more often. (Likewise not modelled: the release's antmaze ``r - 1``, itself a shift, and its
clipping of dataset actions to +-(1 - 1e-5), dataset_utils.py:78-80, which only matters for a
tanh-squashed distribution.) Dropout is off in the MuJoCo configuration (mujoco_config.py:17)
and is not implemented; so the update draws no noise at all.

Member axis: ``M`` agents, member m trains on ``Batch.rewards[:, m]``. Actor, value and twin
critics carry the member axis (critics as ``2M`` members, Q1s first); every member starts from
the same weights (shared seeding).

Shift invariance (the ``--shift-via init`` test): ``init_offsets[m]`` is added to the output
bias of both critics *and* of V of member m. In absorbing terminal mode ``Q -> Q + c``,
``V -> V + c`` leaves ``u = Q' - V`` (value loss and advantage) and the TD errors
``Q - r - gamma*V(s')`` unchanged (with ``r -> r - (1-gamma)c``), so training on ``r + b`` from
the initial weights equals training on ``r`` from offsets ``-b/(1-gamma)``, policy included.
An offset on Q alone would not do: the advantage would be shifted by ``c`` and the exp weights
scaled by ``exp(beta*c)`` (clipped).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from offshift.algos import common as C
from offshift.algos.registry import Spaces
from offshift.buffer import Batch
from offshift.nets import VectorizedMLP, member_generators, soft_update

STREAM_VALUE = 5  # the value network's initialisation stream (common.py: actor 1, critics 2-3, VAE 4)
INIT_SCHEMES = ("orthogonal", "torch")
ORTHOGONAL_GAIN = math.sqrt(2.0)  # common.py:16: default_init(scale=jnp.sqrt(2))
SCHEDULES = ("cosine", "constant")


@dataclass(frozen=True, kw_only=True)
class Config:
    """IQL hyper-parameters (defaults: ikostrikov/implicit_q_learning, configs/mujoco_config.py)."""

    actor_hidden: tuple[int, ...] = (256, 256)
    """Policy hidden sizes (mujoco_config.py:11 hidden_dims=(256, 256); learner.py:77 NormalTanhPolicy(hidden_dims))."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Each twin critic's hidden sizes (mujoco_config.py:11; learner.py:96 DoubleCritic(hidden_dims))."""
    value_hidden: tuple[int, ...] = (256, 256)
    """Value network hidden sizes (mujoco_config.py:11; learner.py:101 ValueCritic(hidden_dims))."""
    network_init: str = "orthogonal"
    """``orthogonal``: every kernel orthogonal with gain sqrt(2), biases 0 (common.py:16-17, 37;
    policy.py:39; value_net.py:14, 26); ``torch``: nn.Linear's init (CORL). log-std starts at 0
    either way (policy.py:46-47)."""
    actor_lr: float = 3e-4
    """Policy Adam lr at the start of the schedule (mujoco_config.py:7 actor_lr=3e-4)."""
    critic_lr: float = 3e-4
    """Critic Adam lr (mujoco_config.py:9 critic_lr=3e-4; learner.py:99)."""
    value_lr: float = 3e-4
    """Value Adam lr (mujoco_config.py:8 value_lr=3e-4; learner.py:104)."""
    actor_lr_schedule: str = "cosine"
    """``cosine``: the actor's Adam step times ``0.5*(1+cos(pi*min(t, T)/T))`` at update t = 0, 1, ...
    (learner.py:63 opt_decay_schedule="cosine", 85-88: optax.scale_by_adam then
    scale_by_schedule(cosine_decay_schedule(-actor_lr, max_steps)), evaluated at the update count
    before it is incremented); ``constant``: plain Adam (learner.py:89-90)."""
    actor_lr_decay_steps: int = 1_000_000
    """T, the schedule's length: the run's budget in the release (train_offline.py:26 max_steps
    default int(1e6), passed at :91 to learner.py:86). After T updates the actor's lr is 0.
    The registry line declares it a budget field: the runner sets it to the run's --steps unless
    given, so the schedule spans the run as in the release."""
    batch_size: int = 256
    """Minibatch size the Trainer samples (train_offline.py:25 batch_size 256)."""
    gamma: float = 0.99
    """Discount (mujoco_config.py:13 discount=0.99)."""
    tau: float = 0.005
    """Polyak rate of the critic targets (mujoco_config.py:19 tau=0.005; learner.py:17-22)."""
    expectile: float = 0.7
    """Expectile of the value loss (mujoco_config.py:15 expectile=0.7, "the actual tau for
    expectiles"; critic.py:8-10). The release's Learner default, 0.8 (learner.py:59), is overridden."""
    beta: float = 3.0
    """Inverse temperature of the advantage weights exp(beta*A) (mujoco_config.py:16 temperature=3.0;
    actor.py:15). Named beta as in the paper and CORL: CQL's ``temperature`` is another quantity."""
    exp_adv_max: float = 100.0
    """Clip of the advantage weights (actor.py:16: jnp.minimum(exp_a, 100.0))."""
    log_std_min: float = -5.0
    """Policy log-std clip, lower (learner.py:80 log_std_min=-5.0; policy.py:49-51)."""
    log_std_max: float = 2.0
    """Policy log-std clip, upper (policy.py:16 LOG_STD_MAX = 2.0, used at :50)."""
    compile: bool = False
    """Run the loss helpers through torch.compile (same results as eager to float tolerance)."""

    def __post_init__(self) -> None:
        for name in ("actor_hidden", "critic_hidden", "value_hidden"):
            C.check_hidden(name, getattr(self, name))
        if self.network_init not in INIT_SCHEMES:
            raise C.ConfigError(f"network_init must be one of {', '.join(INIT_SCHEMES)}, got {self.network_init!r}")
        for name in ("actor_lr", "critic_lr", "value_lr", "exp_adv_max"):
            C.check_positive(name, getattr(self, name))
        C.check_positive("beta", self.beta, allow_zero=True)  # beta = 0: behaviour cloning
        if self.actor_lr_schedule not in SCHEDULES:
            raise C.ConfigError(
                f"actor_lr_schedule must be one of {', '.join(SCHEDULES)}, got {self.actor_lr_schedule!r}")
        C.check_int("actor_lr_decay_steps", self.actor_lr_decay_steps, minimum=1)
        C.check_int("batch_size", self.batch_size, minimum=1)
        C.check_unit("gamma", self.gamma)
        C.check_unit("tau", self.tau, closed=True)
        C.check_unit("expectile", self.expectile)
        for name in ("log_std_min", "log_std_max"):
            if not (isinstance(getattr(self, name), (int, float)) and math.isfinite(getattr(self, name))):
                raise C.ConfigError(f"{name} must be a finite number, got {getattr(self, name)!r}")
        if not self.log_std_min < self.log_std_max:
            raise C.ConfigError(f"log_std_min must be < log_std_max, got {self.log_std_min}, {self.log_std_max}")
        if not isinstance(self.compile, bool):
            raise C.ConfigError(f"compile must be a bool, got {self.compile!r}")


PRESETS: dict[str, dict[str, Any]] = {
    # The reward-shifting paper ran no IQL: paper = the IQL authors' MuJoCo configuration.
    "paper": {},
    # Small: the same algorithm with 2x64 policy, critics and value (the paper's depth, 1/4 of its
    # width: about 1/14 of its FLOPs per update); every other hyper-parameter as in the paper.
    "small": {"actor_hidden": (64, 64), "critic_hidden": (64, 64), "value_hidden": (64, 64)},
}



def actor_lr_at(config: Config, update: int) -> float:
    """The actor's lr at update ``update`` (0-based): optax.cosine_decay_schedule(lr, T)(update)."""
    if config.actor_lr_schedule == "constant":
        return config.actor_lr
    t = min(update, config.actor_lr_decay_steps)  # optax: count clipped at decay_steps, no restart
    return config.actor_lr * 0.5 * (1.0 + math.cos(math.pi * t / config.actor_lr_decay_steps))


# -- networks -----------------------------------------------------------------------------
@torch.no_grad()
def orthogonal_init_(mlp: VectorizedMLP, *, seed: int, streams: Sequence[int], gain: float = ORTHOGONAL_GAIN) -> None:
    """Redraw ``mlp`` as the release initialises: flax ``Dense(kernel_init=orthogonal(gain))`` with zero
    biases (common.py:16-17, 37), in ``nn.Linear``'s ``[out, in]`` layout (the transpose of a
    Haar-orthogonal matrix is one). ``streams``: one per block of members (twin critics: Q1s, Q2s),
    the members of a block seeded alike, as :func:`~offshift.algos.common.make_mlp` seeds them."""
    per_block = mlp.members // len(streams)
    gens = [g for s in streams for g in member_generators(seed, per_block, shared=True, stream=s)]
    for layer in mlp.layers:
        for m, g in enumerate(gens):
            w = torch.empty(layer.out_features, layer.in_features)
            nn.init.orthogonal_(w, gain=gain, generator=g)
            layer.weight[m].copy_(w.T)
        layer.bias.zero_()


class GaussianActor(nn.Module):
    """``obs [M, B, O] -> (mean [M, B, A], log_std [M, 1, A])``: ``mean = k*tanh(f(s))``, a
    state-independent log-std clipped to ``[log_std_min, log_std_max]`` (policy.py:19-63)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], members: int, *, seed: int,
                 max_action: float, init: str, log_std_min: float, log_std_max: float) -> None:
        super().__init__()
        self.net = C.make_mlp(obs_dim, hidden, act_dim, members, seed=seed, stream=C.STREAM_ACTOR)
        if init == "orthogonal":
            orthogonal_init_(self.net, seed=seed, streams=[C.STREAM_ACTOR])
        self.log_std = nn.Parameter(torch.zeros(members, 1, act_dim))  # policy.py:46-47: zeros
        self.max_action = float(max_action)
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.max_action * torch.tanh(C.mlp_forward(self.net, obs))  # policy.py:53-54
        return mean, self.log_std.clamp(self.log_std_min, self.log_std_max)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``log N(actions; mean(obs), diag(std^2))`` summed over A: ``[M, B]`` (MultivariateNormalDiag)."""
        mean, log_std = self(obs)
        z = (actions - mean) * torch.exp(-log_std)
        return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)


# -- pure loss helpers --------------------------------------------------------------------
def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """``w * diff^2`` with ``w = expectile`` where ``diff > 0``, else ``1 - expectile`` (critic.py:8-10)."""
    weight = torch.where(diff > 0, diff.new_tensor(expectile), diff.new_tensor(1.0 - expectile))  # in diff's dtype
    return weight * diff.pow(2)


def value_terms(value: VectorizedMLP, obs: torch.Tensor, q_target: torch.Tensor, *, expectile: float
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-member expectile loss ``[M]`` of ``V(obs [B,O])`` against ``q_target [M,B]``, and V ``[M,B]``."""
    m = q_target.shape[0]
    v = C.mlp_forward(value, obs[None].expand(m, -1, -1)).squeeze(-1)  # [M, B]
    return expectile_loss(q_target - v, expectile).mean(-1), v


def actor_terms(actor: GaussianActor, obs: torch.Tensor, actions: torch.Tensor, adv: torch.Tensor, *,
                beta: float, exp_adv_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-member ``-mean(min(exp(beta*adv), max) * log pi(a|s))`` ``[M]`` and the weights ``[M,B]``.

    ``adv [M,B]`` carries no gradient (actor.py: computed outside ``actor_loss_fn``)."""
    m = adv.shape[0]
    weights = torch.exp(adv * beta).clamp(max=exp_adv_max)  # [M, B]
    log_prob = actor.log_prob(obs[None].expand(m, -1, -1), actions[None].expand(m, -1, -1))  # [M, B]
    return -(weights * log_prob).mean(-1), weights


def critic_terms(critic: VectorizedMLP, obs: torch.Tensor, actions: torch.Tensor, target: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-member ``mean((Q1-y)^2 + (Q2-y)^2)`` ``[M]`` (critic.py:41) and both Qs ``[2, M, B]``."""
    m = target.shape[0]
    q = C.twin_q(critic, obs[None], actions.expand(m, -1, -1))  # [2, M, B]
    return (q - target[None]).pow(2).mean(-1).sum(0), q


# -- the agent ----------------------------------------------------------------------------
class IQL:
    """M independent IQL agents in one vectorized model (see the module docstring)."""

    def __init__(
        self, config: Config, spaces: Spaces, *, members: int, seed: int, device: torch.device,
        init_offsets: torch.Tensor | None, dtype: torch.dtype,
    ) -> None:
        cfg = self.config = config
        self.members = self.num_policies = members
        self.device, self.dtype = device, dtype
        self.obs_dim, self.act_dim = spaces.obs_dim, spaces.action_dim
        self.max_action = spaces.max_action
        o, a, init = self.obs_dim, self.act_dim, cfg.network_init

        self.actor = GaussianActor(o, a, cfg.actor_hidden, members, seed=seed, max_action=self.max_action, init=init,
                                   log_std_min=cfg.log_std_min, log_std_max=cfg.log_std_max)
        self.critic = C.make_twin_critic(o + a, cfg.critic_hidden, members, seed=seed)  # Q1s, then Q2s
        self.value = C.make_mlp(o, cfg.value_hidden, 1, members, seed=seed, stream=STREAM_VALUE)
        if init == "orthogonal":
            orthogonal_init_(self.critic, seed=seed, streams=[C.STREAM_CRITIC_1, C.STREAM_CRITIC_2])
            orthogonal_init_(self.value, seed=seed, streams=[STREAM_VALUE])
        for net in (self.actor, self.critic, self.value):
            net.to(device=device, dtype=dtype)
        # Q and V both carry the offset (see the module docstring); in the agent's dtype.
        C.add_init_offsets(self.critic, init_offsets)
        if init_offsets is not None:
            self.value.add_output_bias(torch.as_tensor(init_offsets, dtype=torch.float64).to(dtype))
        # learner.py:106-107: the target is created from the critic's key, i.e. as a copy
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)

        self.value_optimizer = C.adam(self.value.parameters(), cfg.value_lr)
        self.actor_optimizer = C.adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_optimizer = C.adam(self.critic.parameters(), cfg.critic_lr)

        # The update draws no noise (no dropout); the generator keeps the state layout of the others.
        self.generator = C.seeded_generator(seed, C.STREAM_UPDATE, device)
        self.act_generator = C.seeded_generator(seed, C.STREAM_ACT, device)
        self.num_updates = 0

        self._value_terms = C.maybe_compile(value_terms, cfg.compile)
        self._actor_terms = C.maybe_compile(actor_terms, cfg.compile)
        self._critic_terms = C.maybe_compile(critic_terms, cfg.compile)

    # -- training -----------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg, m = self.config, self.members
        obs, actions, rewards, next_obs, not_done = C.batch_tensors(batch, self.dtype, self.device, m)
        b = obs.shape[0]
        with torch.no_grad():  # the target critics at the data, used by steps 1 and 2 (critic.py:16-17, actor.py:13-14)
            q_t = C.twin_q(self.critic_target, obs[None], actions.expand(m, -1, -1)).min(0).values  # [M, B]

        # 1. Value: expectile regression on the target critics
        value_loss, v = self._value_terms(self.value, obs, q_t, expectile=cfg.expectile)
        self.value_optimizer.zero_grad(set_to_none=True)
        value_loss.sum().backward()  # members are independent: the sum's gradient is each member's own
        self.value_optimizer.step()

        # 2. Actor: advantage-weighted regression with the V just updated (learner.py:34-35)
        with torch.no_grad():
            rows = torch.cat([obs, next_obs], 0)[None].expand(m, -1, -1)  # [M, 2B, O]: V(s) and V(s') in one forward
            v_obs, v_next = C.mlp_forward(self.value, rows).squeeze(-1).split(b, dim=-1)  # [M, B] each
            adv = q_t - v_obs
        lr = actor_lr_at(cfg, self.num_updates)
        for group in self.actor_optimizer.param_groups:
            group["lr"] = lr
        actor_loss, weights = self._actor_terms(self.actor, obs, actions, adv, beta=cfg.beta,
                                                exp_adv_max=cfg.exp_adv_max)
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.sum().backward()
        self.actor_optimizer.step()

        # 3. Critics: TD to r + gamma*(1-d)*V(s'), the V just updated (learner.py:37)
        with torch.no_grad():
            target = rewards + not_done * cfg.gamma * v_next  # [M, B]
        critic_loss, q = self._critic_terms(self.critic, obs, actions, target)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.sum().backward()
        self.critic_optimizer.step()

        # 4. Targets
        soft_update(self.critic_target, self.critic, cfg.tau)
        self.num_updates += 1

        return {
            "critic_loss": critic_loss.detach(),
            "value_loss": value_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "q_mean": q.detach().mean((0, 2)),
            "v_mean": v.detach().mean(-1),
            "target_mean": target.mean(-1),
            "adv_mean": adv.mean(-1),
            "weight_mean": weights.detach().mean(-1),
            "weight_clipped": (weights.detach() >= cfg.exp_adv_max).to(self.dtype).mean(-1),
            "actor_lr": torch.full((m,), lr, device=self.device, dtype=self.dtype),
        }

    # -- acting -------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, observations: torch.Tensor, *, explore: bool = False) -> torch.Tensor:
        """``[M, B, *obs] -> [M, B, A]``: the policy's mean ``k*tanh(f(s))`` (evaluation.py:16,
        temperature 0), or with ``explore`` a Gaussian sample clipped to the bounds (learner.py:124)."""
        m, b = observations.shape[0], observations.shape[1]
        assert m == self.members, (observations.shape, self.members)
        obs = observations.to(self.device, self.dtype).reshape(m, b, -1)
        mean, log_std = self.actor(obs)
        if not explore:
            return mean
        eps = C.randn((b, self.act_dim), self.act_generator, obs)
        return (mean + log_std.exp() * eps).clamp(-self.max_action, self.max_action)

    @torch.no_grad()
    def q_values(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``[2, M, B]``: both critics of every member at ``obs [M|1, B, O]``, ``actions [M, B, A]``."""
        obs = observations.to(self.device, self.dtype)
        return C.twin_q(self.critic, obs.reshape(obs.shape[0], obs.shape[1], -1), actions.to(self.device, self.dtype))

    @torch.no_grad()
    def v_values(self, observations: torch.Tensor) -> torch.Tensor:
        """``[M, B]``: every member's V at ``obs [M|1, B, O]``."""
        obs = observations.to(self.device, self.dtype)
        obs = obs.reshape(obs.shape[0], obs.shape[1], -1).expand(self.members, -1, -1)
        return C.mlp_forward(self.value, obs).squeeze(-1)

    # -- checkpointing ------------------------------------------------------------------
    def _modules(self) -> dict[str, torch.nn.Module]:
        return {"actor": self.actor, "critic": self.critic, "critic_target": self.critic_target, "value": self.value}

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"value": self.value_optimizer, "actor": self.actor_optimizer, "critic": self.critic_optimizer}

    def state_dict(self) -> dict[str, Any]:
        return C.agent_state(self, "iql")  # the actor's lr is a function of num_updates: no schedule state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        C.load_agent_state(self, "iql", state)


def make(
    config: Config, spaces: Spaces, *, members: int | None = None, seed: int = 0, device: str | torch.device = "cpu",
    init_offsets: torch.Tensor | None = None, dtype: torch.dtype | None = None,
) -> IQL:
    """Build ``members`` (None: 1) IQL agents; ``init_offsets [M]`` is added to the output bias of
    every critic and of V; ``dtype`` None is torch's default dtype."""
    members = 1 if members is None else members
    C.check_make_args("iql", spaces, members, init_offsets)
    return IQL(config, spaces, members=members, seed=seed, device=torch.device(device),
               init_offsets=init_offsets, dtype=torch.get_default_dtype() if dtype is None else dtype)
