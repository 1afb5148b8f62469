"""TD3 and its multi-critic relatives: Ensemble TD3, Bootstrapped TD3, Random Reward Shift.

TD3 (Fujimoto et al., 2018; reference code sfujim/TD3, ``TD3.py`` and ``main.py``): twin
critics, clipped double-Q target with target-policy smoothing, delayed actor and target
updates::

    a'  = clip(pi'(s') + clip(eps, -c, c), low, high),   eps ~ N(0, sigma^2)
    y   = r + gamma * (1 - terminated) * min(Q1'(s', a'), Q2'(s', a'))
    L_Q = mean (Q1(s, a) - y)^2 + mean (Q2(s, a) - y)^2
    every d-th step:  L_pi = -mean Q1(s, pi(s)),  then Polyak averaging of all targets.

All four variants are the same update over ``K`` twin-critic pairs held in one
:class:`~offshift.nets.VectorizedMLP` with member axis ``2K`` (one ``baddbmm`` per layer,
no Python loop over members). Member ``j*K + k`` is twin ``j`` (0: Q1, 1: Q2) of pair ``k``.
Pair ``k`` is trained on reward column ``k`` of the batch, which the collector already
relabeled as ``r + b_k`` (the shift is applied once, at insert):

* ``td3`` -- K = 1, b = (reward_shift,). ``reward_shift`` reproduces the paper's
  motivating example (Humanoid with/without its +5 alive bonus, see :data:`HUMANOID_NOTE`).
* ``ensemble-td3`` -- K pairs, all b_k = 0, independently initialised; one pair, drawn
  uniformly, drives the actor.
* ``rrs`` -- Random Reward Shift (Sun et al., Algorithm 1): K pairs with b_k evenly
  spaced in [-range, +range] (default K=3, range 0.5: b = -0.5, 0, +0.5); one pair, drawn
  uniformly, drives the actor.
* ``bootstrapped-td3`` -- K actor-critic heads (Osband et al., 2016, extended to actor-
  critic as the paper's baseline): head k's pair trains on the rows whose bootstrap mask
  k is 1 (masks Bernoulli(p) drawn at insert), head k's actor maximises its own Q1; one
  head, drawn uniformly, acts in the environment.

Switch rule (RRS, Ensemble and Bootstrapped): the driving pair / acting head is drawn at
construction and redrawn at the end of an episode once at least ``switch_every`` env
steps have passed since the last draw (the paper: "one of the K Q-networks is sampled
uniformly after each episode with length of 1000 timesteps").

Cost: an RRS update does K times the critic work of a TD3 update (the actor part is the
same). Where the update is compute-bound (one CPU thread) that shows: RRS K=3 measured
~2x a TD3 update on a shared 2-core machine (benchmarks/bench_online.py); the <= 1.3x
aim needs a latency-bound setting (a GPU at batch 256), not measured here.

Evaluation (``act`` without ``explore``): the actor's deterministic action; for
Bootstrapped TD3, among the K heads' actions the one with the highest mean Q1 over the K
critics (a value vote, the continuous analogue of Bootstrapped DQN's majority vote).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from offshift.algos.registry import Spaces
from offshift.buffer import Batch
from offshift.errors import ConfigError
from offshift.nets import VectorizedMLP, expand_members, member_generators, soft_update

VARIANTS = ("td3", "ensemble-td3", "bootstrapped-td3", "rrs")
MULTI = ("ensemble-td3", "bootstrapped-td3", "rrs")

HUMANOID_NOTE = """\
The paper's motivating example (Sun et al., section 3, Figure 1): TD3 on Humanoid with
its default alive bonus (+5 per healthy step) against TD3 with the bonus removed, both
scored on the unmodified task. Two ways to run the ablation:
  offshift online --algo td3 --env Humanoid-v5 --reward-shift -5        # r - 5 on every step
  offshift online --algo td3 --env Humanoid-v5 --env-kwarg healthy_reward=0
The first subtracts 5 from every reward, including the terminal (unhealthy) step that got
no bonus; the second removes the bonus inside the env. Evaluation always uses the default
Humanoid-v5 reward."""


@dataclass(frozen=True, kw_only=True)
class Config:
    """TD3 family. Defaults: sfujim/TD3 ``main.py`` / ``TD3.py`` (the authors' release)."""

    variant: str = "td3"
    """One of td3, ensemble-td3, bootstrapped-td3, rrs."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of actor and critics (TD3.py: Linear(., 256), Linear(256, 256))."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor (TD3.py: Adam(actor.parameters(), lr=3e-4))."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics (TD3.py: Adam(critic.parameters(), lr=3e-4))."""
    batch_size: int = 256
    """Minibatch size (main.py: --batch_size 256)."""
    gamma: float = 0.99
    """Discount (main.py: --discount 0.99)."""
    tau: float = 0.005
    """Polyak rate of the targets (main.py: --tau 0.005)."""
    policy_noise: float = 0.2
    """Std of target-policy smoothing noise, in half action ranges (main.py: --policy_noise 0.2)."""
    noise_clip: float = 0.5
    """Clip of the smoothing noise, in half action ranges (main.py: --noise_clip 0.5)."""
    policy_delay: int = 2
    """Critic updates per actor/target update (main.py: --policy_freq 2)."""
    exploration_noise: float = 0.1
    """Std of Gaussian exploration noise, in half action ranges (main.py: --expl_noise 0.1)."""
    start_steps: int = 25_000
    """Uniform random actions and no updates for this many env steps (main.py: --start_timesteps 25e3, type=int)."""
    train_frequency: int = 1
    """Env steps per update (main.py: policy.train once per env step after start_timesteps)."""
    buffer_size: int = 1_000_000
    """Replay capacity (sfujim/TD3 utils.ReplayBuffer: max_size=int(1e6))."""
    reward_shift: float = 0.0
    """td3 only: train on r + reward_shift (e.g. -5 removes Humanoid's alive bonus)."""
    num_critics: int | None = None
    """K: twin-critic pairs (ensemble, rrs) or heads (bootstrapped). Default len(shifts) or 3."""
    shifts: tuple[float, ...] | None = None
    """rrs only: the K shifts b_k. Default: K values evenly spaced in [-shift_range, shift_range]."""
    shift_range: float = 0.5
    """rrs only: half-width of the evenly spaced shifts (paper: 0.5 default, 1.0 ablation)."""
    switch_every: int = 1000
    """Redraw the driving pair / acting head at an episode end once this many env steps passed."""
    mask_prob: float = 0.5
    """bootstrapped-td3 only: Bernoulli probability of each bootstrap mask entry."""

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ConfigError(f"variant must be one of {', '.join(VARIANTS)}, got '{self.variant}'")
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise ConfigError(f"hidden must be a non-empty tuple of positive widths, got {self.hidden}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        for name in ("actor_lr", "critic_lr"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("batch_size", "policy_delay", "train_frequency", "buffer_size", "switch_every"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.start_steps < 0:
            raise ConfigError(f"start_steps must be >= 0, got {self.start_steps}")
        if not 0.0 <= self.gamma < 1.0:
            raise ConfigError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ConfigError(f"tau must be in (0, 1], got {self.tau}")
        for name in ("policy_noise", "noise_clip", "exploration_noise", "shift_range"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.mask_prob <= 1.0:
            raise ConfigError(f"mask_prob must be in (0, 1], got {self.mask_prob}")
        if not np.isfinite(self.reward_shift):
            raise ConfigError(f"reward_shift must be finite, got {self.reward_shift}")
        if self.reward_shift != 0.0 and self.variant != "td3":
            raise ConfigError(f"reward_shift applies to variant td3 only (use shifts for rrs), got variant '{self.variant}'")
        if self.shifts is not None:
            object.__setattr__(self, "shifts", tuple(float(b) for b in self.shifts))
            if self.variant != "rrs":
                raise ConfigError(
                    f"shifts applies to variant rrs only (ensemble-td3 and bootstrapped-td3 train every "
                    f"critic on the raw reward; td3 takes reward_shift), got variant '{self.variant}'"
                )
            if len(self.shifts) < 1 or not all(np.isfinite(self.shifts)):
                raise ConfigError(f"shifts must be a non-empty tuple of finite numbers, got {self.shifts}")
        if self.num_critics is not None:
            if int(self.num_critics) < 1:
                raise ConfigError(f"num_critics (K) must be >= 1, got {self.num_critics}")
            if self.variant == "td3" and self.num_critics != 1:
                raise ConfigError(f"variant td3 has one critic pair; num_critics must be 1, got {self.num_critics}")
            if self.shifts is not None and len(self.shifts) != self.num_critics:
                raise ConfigError(
                    f"shifts has {len(self.shifts)} values but num_critics (K) is {self.num_critics}; "
                    "give one shift per critic pair"
                )

    @property
    def K(self) -> int:
        """Number of twin-critic pairs (heads for bootstrapped-td3)."""
        if self.variant == "td3":
            return 1
        if self.num_critics is not None:
            return int(self.num_critics)
        return len(self.shifts) if self.shifts is not None else 3

    @property
    def reward_shifts(self) -> tuple[float, ...]:
        """b_k of each reward column, applied once when a transition enters the buffer."""
        if self.variant == "td3":
            return (float(self.reward_shift),)
        if self.variant == "rrs":
            if self.shifts is not None:
                return self.shifts
            if self.K == 1:
                return (0.0,)
            return tuple(float(b) for b in np.linspace(-self.shift_range, self.shift_range, self.K))
        return (0.0,) * self.K


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # Two-core scale: same networks and rates, 1k random steps, 100k buffer.
    "small": {"start_steps": 1_000, "buffer_size": 100_000},
}

# Algorithm name -> Config fields that name implies (used by registry.make_config).
NAME_DEFAULTS: dict[str, dict[str, Any]] = {name: {"variant": name} for name in VARIANTS}


def make(
    config: Config,
    spaces: Spaces,
    *,
    members: int | None = None,
    seed: int = 0,
    device: str | torch.device = "cpu",
    init_offsets: torch.Tensor | None = None,
) -> "TD3Agent":
    """Build a TD3-family agent. ``members`` (if given) must equal ``config.K``."""
    if spaces.discrete:
        raise ConfigError(
            f"algorithm '{config.variant}' needs a continuous (Box) action space, got {spaces.action_dim} discrete actions"
        )
    if members is not None and members != config.K:
        raise ConfigError(f"'{config.variant}' trains {config.K} reward column(s) (K); members={members} disagrees")
    return TD3Agent(config, spaces, seed=seed, device=device, init_offsets=init_offsets)


def _member_forward(mlp: VectorizedMLP, x: torch.Tensor, members: slice) -> torch.Tensor:
    """Forward a contiguous slice of members with *detached* weights (grads reach ``x`` only).

    Used for the actor loss: the critic is a fixed function there, so no gradient is
    accumulated in (or computed for) the 2K critic members that are not needed.
    """
    n = len(mlp.layers)
    for i, layer in enumerate(mlp.layers):
        x = torch.baddbmm(layer.bias[members].detach(), x, layer.weight[members].detach())
        if i < n - 1:
            x = mlp.activation(x)
    return x


class TD3Agent:
    """State of a TD3-family agent: actor(s), 2K critics, targets, optimizers, generators."""

    def __init__(
        self,
        config: Config,
        spaces: Spaces,
        *,
        seed: int,
        device: str | torch.device,
        init_offsets: torch.Tensor | None,
    ) -> None:
        self.config = config
        self.device = torch.device(device)
        K = config.K
        self.K = K
        self.members = K
        self.num_policies = 1
        self.bootstrapped = config.variant == "bootstrapped-td3"
        self.num_masks = K if self.bootstrapped else 0
        self.reward_shifts = config.reward_shifts
        self.heads = K if self.bootstrapped else 1  # number of actors
        self.obs_dim, self.act_dim = spaces.obs_dim, spaces.action_dim

        assert spaces.action_low is not None and spaces.action_high is not None
        f32 = dict(dtype=torch.float32, device=self.device)
        self.action_low = torch.tensor(spaces.action_low, **f32)  # [act]
        self.action_high = torch.tensor(spaces.action_high, **f32)  # [act]
        self.action_scale = (self.action_high - self.action_low) / 2  # half range, as TD3's main.py scales noise

        self.actor = VectorizedMLP(
            self.obs_dim, config.hidden, self.act_dim, self.heads, member_generators(seed, self.heads, shared=False, stream=0)
        ).to(self.device)
        self.critic = VectorizedMLP(
            self.obs_dim + self.act_dim, config.hidden, 1, 2 * K, member_generators(seed, 2 * K, shared=False, stream=1)
        ).to(self.device)
        if init_offsets is not None:
            off = torch.as_tensor(init_offsets, dtype=torch.float32, device=self.device).reshape(-1)
            if off.numel() == 1:
                off = off.expand(K)
            if off.numel() != K:
                raise ConfigError(f"init_offsets has {off.numel()} values, expected {K} (one per critic pair)")
            self.critic.add_output_bias(torch.cat([off, off]))  # both twins of pair k
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_target = copy.deepcopy(self.critic)
        for p in (*self.actor_target.parameters(), *self.critic_target.parameters()):
            p.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)

        self.noise_gen = torch.Generator(device=self.device)
        self.noise_gen.manual_seed(int(seed) * 1_000_003 + 101)
        self.draw_gen = torch.Generator(device=self.device)
        self.draw_gen.manual_seed(int(seed) * 1_000_003 + 102)
        self.total_it = 0
        self.last_switch = 0
        self.driver = self._draw()
        self.last_actor_loss = torch.zeros((), **f32)

    # -- pieces -------------------------------------------------------------------------
    def _draw(self) -> int:
        return int(torch.randint(0, self.K, (1,), generator=self.draw_gen, device=self.device).item())

    def _squash(self, raw: torch.Tensor) -> torch.Tensor:
        """tanh output mapped onto [low, high] (TD3.py: (max - min) * (tanh + 1) / 2 + min)."""
        return self.action_low + (self.action_high - self.action_low) * (torch.tanh(raw) + 1) / 2

    def _pi(self, actor: VectorizedMLP, obs: torch.Tensor) -> torch.Tensor:
        """``[B, obs] -> [heads, B, act]``."""
        return self._squash(actor(expand_members(obs, self.heads)))

    def _critic_input(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``obs [B, o]``, ``act [B, a]`` or ``[heads, B, a]`` -> ``[2K, B, o+a]`` (member j*K+k)."""
        K = self.K
        if act.dim() == 2:
            return expand_members(torch.cat([obs, act], dim=-1), 2 * K)
        x = torch.cat([expand_members(obs, act.shape[0]), act], dim=-1)  # [heads, B, o+a]
        if act.shape[0] == 1:
            return x.expand(2 * K, *x.shape[1:])
        assert act.shape[0] == K, (act.shape, K)
        return x.unsqueeze(0).expand(2, *x.shape).reshape(2 * K, *x.shape[1:])  # head k feeds both twins of pair k

    @torch.no_grad()
    def td_target(self, batch: Batch) -> torch.Tensor:
        """``y[k, i] = r_k[i] + gamma (1 - d[i]) min_j Q'_{j,k}(s'_i, a'_{k,i})`` -> ``[K, B]``.

        ``r_k`` is reward column k (already ``r + b_k``); ``a'`` is the target actor's action
        with clipped smoothing noise (head k's for Bootstrapped TD3, the one actor's otherwise).
        """
        cfg, K = self.config, self.K
        next_a = self._pi(self.actor_target, batch.next_observations)  # [heads, B, act]
        if cfg.policy_noise > 0:
            eps = torch.randn(next_a.shape, generator=self.noise_gen, device=self.device)
            noise = (eps * cfg.policy_noise * self.action_scale).clamp(
                -cfg.noise_clip * self.action_scale, cfg.noise_clip * self.action_scale
            )
            next_a = torch.max(torch.min(next_a + noise, self.action_high), self.action_low)
        q_next = self.critic_target(self._critic_input(batch.next_observations, next_a)).squeeze(-1)  # [2K, B]
        q_next = torch.min(q_next[:K], q_next[K:])  # [K, B] clipped double Q per pair
        rewards = batch.rewards.T  # [K, B]
        assert rewards.shape == q_next.shape, (rewards.shape, q_next.shape)
        return rewards + cfg.gamma * (1.0 - batch.terminations) * q_next

    def _masked_mean(self, x: torch.Tensor, masks: torch.Tensor | None) -> torch.Tensor:
        """Mean over the batch axis (last) of ``x [..., K, B]``, per-head masked if bootstrapped."""
        if masks is None:
            return x.mean(-1)
        m = masks.T  # [K, B]
        return (x * m).sum(-1) / m.sum(-1).clamp(min=1.0)

    # -- Agent protocol -----------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg, K = self.config, self.K
        self.total_it += 1
        masks = batch.masks if self.bootstrapped else None
        if self.bootstrapped:
            assert masks is not None and masks.shape[1] == K, "bootstrapped-td3 needs a buffer with K mask columns"

        # Critic: every pair k regresses onto its own target y_k (both twins).
        y = self.td_target(batch)  # [K, B]
        q = self.critic(self._critic_input(batch.observations, batch.actions)).squeeze(-1).view(2, K, -1)  # [2, K, B]
        td_err = (q - y.unsqueeze(0)).pow(2)  # [2, K, B]
        per_pair = self._masked_mean(td_err, masks).sum(0)  # [K] = mse(Q1_k) + mse(Q2_k)
        critic_loss = per_pair.sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # Delayed actor and target updates.
        if self.total_it % cfg.policy_delay == 0:
            a = self._pi(self.actor, batch.observations)  # [heads, B, act]
            x = torch.cat([expand_members(batch.observations, self.heads), a], dim=-1)  # [heads, B, o+a]
            if self.bootstrapped:
                q_pi = _member_forward(self.critic, x, slice(0, K)).squeeze(-1)  # [K, B] head k's own Q1
                actor_loss = -self._masked_mean(q_pi, masks).sum()
            else:
                k = self.driver
                actor_loss = -_member_forward(self.critic, x, slice(k, k + 1)).mean()  # Q1 of the driving pair
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            soft_update(self.critic_target, self.critic, cfg.tau)
            soft_update(self.actor_target, self.actor, cfg.tau)
            self.last_actor_loss = actor_loss.detach()

        return {
            "critic_loss": critic_loss.detach() / K,
            "actor_loss": self.last_actor_loss,
            "q": q[0].detach().mean(-1),  # [K] mean Q1 per pair
            "target": y.mean(-1),  # [K]
        }

    @torch.no_grad()
    def act(self, observations: torch.Tensor, *, explore: bool = False) -> torch.Tensor:
        """``[1, B, obs] -> [1, B, act]``: the deterministic policy (value vote for bootstrapped)."""
        assert observations.dim() == 3 and observations.shape[0] == 1, observations.shape
        obs = observations[0].to(self.device, torch.float32)  # [B, o]
        if not self.bootstrapped:
            a = self._pi(self.actor, obs)[0]  # [B, act]
        else:
            cand = self._pi(self.actor, obs)  # [K, B, act] one proposal per head
            B = obs.shape[0]
            x = torch.cat([expand_members(obs, self.K), cand], dim=-1).reshape(1, self.K * B, -1)  # [1, K*B, o+a]
            q = _member_forward(self.critic, x.expand(self.K, -1, -1), slice(0, self.K))  # [K critics, K*B, 1]
            score = q.mean(0).view(self.K, B)  # [K proposals, B] mean Q1 over critics
            best = score.argmax(0)  # [B]
            a = cand[best, torch.arange(B, device=self.device)]  # [B, act]
        if explore:
            a = self._add_exploration_noise(a)
        return a.unsqueeze(0)

    def _add_exploration_noise(self, a: torch.Tensor) -> torch.Tensor:
        eps = torch.randn(a.shape, generator=self.noise_gen, device=self.device)
        return torch.max(torch.min(a + eps * self.config.exploration_noise * self.action_scale, self.action_high), self.action_low)

    @torch.no_grad()
    def explore(self, observation: torch.Tensor, *, step: int) -> torch.Tensor:
        """Acting head's (or the actor's) action plus N(0, (expl_noise * half range)^2), clipped."""
        obs = observation.to(self.device, torch.float32).reshape(1, 1, -1)  # [1, 1, o]
        h = self.driver if self.bootstrapped else 0
        a = self._squash(_member_forward(self.actor, obs, slice(h, h + 1)))[0, 0]  # [act]
        return self._add_exploration_noise(a)

    def end_episode(self, *, step: int) -> None:
        """Switch rule: redraw the driving pair / acting head once ``switch_every`` steps passed."""
        if self.config.variant in MULTI and step - self.last_switch >= self.config.switch_every:
            self.driver = self._draw()
            self.last_switch = int(step)

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "noise_gen": self.noise_gen.get_state(),
            "draw_gen": self.draw_gen.get_state(),
            "total_it": self.total_it,
            "driver": self.driver,
            "last_switch": self.last_switch,
            "last_actor_loss": self.last_actor_loss.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.noise_gen.set_state(state["noise_gen"])
        self.draw_gen.set_state(state["draw_gen"])
        self.total_it = int(state["total_it"])
        self.driver = int(state["driver"])
        self.last_switch = int(state["last_switch"])
        self.last_actor_loss = state["last_actor_loss"].to(self.device)
