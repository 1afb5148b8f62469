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

* ``td3`` -- K = 1, b = ``shifts`` (one value, default 0). ``shifts=(-5,)`` reproduces the
  paper's motivating example (Humanoid with/without its +5 alive bonus, see :data:`HUMANOID_NOTE`).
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
aim needs a latency-bound setting (a GPU at batch 256), not measured here. ``compile=True``
runs the whole update as compiled graphs (:meth:`TD3.update_in_graph`): TD3 1.25-1.4x and RRS
K=3 1.15-1.3x its eager rate on one CPU thread (``bench_online.py --compile``).

Evaluation (``act`` without ``explore``): the actor's deterministic action; for
Bootstrapped TD3, among the K heads' actions the one with the highest mean Q1 over the K
critics (a value vote, the continuous analogue of Bootstrapped DQN's majority vote).

Shared pieces (:mod:`offshift.algos.common`): the 2K critics are ``common.make_twin_critic``'s
layout (Q1s first) drawn as an ensemble (each network its own weights, streams 0 and 1 of the
run seed as before the shared helpers), the critic inputs are ``common.twin_q``'s, the actor
loss reads Q1 through ``common.mlp_forward`` with detached weights, the optimizers are
``common.adam``, the noise comes from ``generator`` (``STREAM_UPDATE``: smoothing and
exploration noise) and the switch draws from ``switch_generator`` (``STREAM_SWITCH``).
"""

from __future__ import annotations

import copy
from dataclasses import InitVar, dataclass
from typing import Any

import numpy as np
import torch

from offshift.algos import common as C
from offshift.algos.registry import Spaces
from offshift.buffer import Batch
from offshift.nets import VectorizedMLP, soft_update

VARIANTS = ("td3", "ensemble-td3", "bootstrapped-td3", "rrs")
MULTI = ("ensemble-td3", "bootstrapped-td3", "rrs")

# Initialisation streams of the actors and of the 2K critics: the TD3 family's own (each network
# drawn independently: an ensemble), kept from before the shared helpers so that its initial
# weights for a seed are those of the runs already recorded.
STREAM_ACTOR = 0
STREAM_CRITIC = 1

HUMANOID_NOTE = """\
The paper's motivating example (Sun et al., section 3, Figure 1): TD3 on Humanoid with
its default alive bonus (+5 per healthy step) against TD3 with the bonus removed, both
scored on the unmodified task. Two ways to run the ablation:
  offshift online --algo td3 --env Humanoid-v5 --shifts=-5                # r - 5 on every step
  offshift online --algo td3 --env Humanoid-v5 --env-kwarg healthy_reward=0
The first subtracts 5 from every reward, including the terminal (unhealthy) step that got
no bonus; the second removes the bonus inside the env. Evaluation always uses the default
Humanoid-v5 reward."""


@dataclass(frozen=True, kw_only=True)
class Config:
    """TD3 family. Defaults: sfujim/TD3 ``main.py`` / ``TD3.py`` (the authors' release)."""

    variant: str = "td3"
    """One of td3, ensemble-td3, bootstrapped-td3, rrs (set by the algorithm's registry name)."""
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
    shifts: tuple[float, ...] | None = None
    """The shift b_k of each critic pair's reward column (r + b_k, written once at insert).
    td3: one value (default 0; -5 removes Humanoid's alive bonus); rrs: one per pair (default:
    K values evenly spaced in [-shift_range, shift_range]); ensemble-td3 and bootstrapped-td3
    train every pair on the raw reward (no shifts)."""
    num_critics: int | None = None
    """K: twin-critic pairs (ensemble, rrs) or heads (bootstrapped). Default len(shifts) or 3."""
    shift_range: float = 0.5
    """rrs only: half-width of the evenly spaced shifts (paper: 0.5 default, 1.0 ablation)."""
    switch_every: int = 1000
    """Redraw the driving pair / acting head at an episode end once this many env steps passed
    (ensemble-td3, bootstrapped-td3, rrs; the paper: "after each episode with length of 1000 timesteps")."""
    mask_prob: float = 0.5
    """bootstrapped-td3 only: Bernoulli probability of each bootstrap mask entry (Osband et al. 2016: p = 0.5)."""
    compile: bool = False
    """Run the whole update -- critics, actor, Adam steps and targets, gradients by
    ``torch.func.grad`` -- as ``torch.compile`` graphs (:meth:`TD3.update_in_graph`; one with and
    one without the delayed actor step). The same algorithm and state as eager, equal to float
    tolerance; the first updates compile (tens of seconds). Not in the authors' code: a speed
    option, off by default."""
    reward_shift: InitVar[float | None] = None
    """The older spelling of ``shifts=(b,)`` for td3 (not stored: configs and records carry ``shifts``)."""

    def __post_init__(self, reward_shift: float | None) -> None:
        defaults = type(self).__dataclass_fields__
        if self.variant not in VARIANTS:
            raise C.ConfigError(f"variant must be one of {', '.join(VARIANTS)}, got '{self.variant}'")
        C.check_hidden("hidden", self.hidden)
        for name in ("actor_lr", "critic_lr"):
            C.check_positive(name, getattr(self, name))
        for name in ("batch_size", "policy_delay", "train_frequency", "buffer_size", "switch_every"):
            C.check_int(name, getattr(self, name), minimum=1)
        C.check_int("start_steps", self.start_steps, minimum=0)
        C.check_unit("gamma", self.gamma)
        C.check_unit("tau", self.tau, closed=True)
        for name in ("policy_noise", "noise_clip", "exploration_noise", "shift_range"):
            C.check_positive(name, getattr(self, name), allow_zero=True)
        C.check_positive("mask_prob", self.mask_prob)
        C.check_unit("mask_prob", self.mask_prob, closed=True)
        if not isinstance(self.compile, bool):
            raise C.ConfigError(f"compile must be a bool, got {self.compile!r}")
        if reward_shift is not None:
            if self.shifts is not None:
                raise C.ConfigError("give shifts (reward_shift is its older spelling), not both")
            object.__setattr__(self, "shifts", (reward_shift,))
        if self.num_critics is not None:
            C.check_int("num_critics (K)", self.num_critics, minimum=1)
            if self.variant == "td3" and self.num_critics != 1:
                raise C.ConfigError(f"variant td3 has one critic pair; num_critics must be 1, got {self.num_critics}")
        if self.shifts is not None:
            if not isinstance(self.shifts, (tuple, list)) or not self.shifts or not all(
                isinstance(b, (int, float)) and not isinstance(b, bool) and np.isfinite(b) for b in self.shifts
            ):
                raise C.ConfigError(f"shifts must be a non-empty tuple of finite numbers, got {self.shifts!r}")
            object.__setattr__(self, "shifts", tuple(float(b) for b in self.shifts))
            if self.variant in ("ensemble-td3", "bootstrapped-td3"):
                raise C.ConfigError(
                    f"shifts applies to td3 (one) and rrs (one per critic pair); {self.variant} trains every "
                    "critic on the raw reward"
                )
            if self.variant == "td3" and len(self.shifts) != 1:
                raise C.ConfigError(
                    f"variant td3 trains one critic pair: shifts must hold one value, got {len(self.shifts)} "
                    "(rrs trains one pair per shift; for a shift sweep run one process per shift)"
                )
            if self.num_critics is not None and len(self.shifts) != self.num_critics:
                raise C.ConfigError(
                    f"shifts has {len(self.shifts)} values but num_critics (K) is {self.num_critics}; "
                    "give one shift per critic pair"
                )
            if self.variant == "rrs" and self.shift_range != defaults["shift_range"].default:
                raise C.ConfigError("give shifts or shift_range, not both (shifts would win silently)")
        # A field that only one variant reads, set for another, would be silently ignored.
        only = {"shift_range": ("rrs",), "switch_every": MULTI, "mask_prob": ("bootstrapped-td3",)}
        for name, variants in only.items():
            if self.variant not in variants and getattr(self, name) != defaults[name].default:
                raise C.ConfigError(f"{name} applies to {', '.join(variants)}; variant {self.variant} does not use it")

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
        """b_k of each reward column (``shifts`` with the variant's default filled in)."""
        if self.shifts is not None:
            return self.shifts
        if self.variant == "rrs" and self.K > 1:
            return tuple(float(b) for b in np.linspace(-self.shift_range, self.shift_range, self.K))
        return (0.0,) * self.K


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # Two-core scale: same networks and rates, 1k random steps, 100k buffer.
    "small": {"start_steps": 1_000, "buffer_size": 100_000},
}


def make(
    config: Config,
    spaces: Spaces,
    *,
    members: int | None = None,
    seed: int = 0,
    device: str | torch.device = "cpu",
    init_offsets: torch.Tensor | None = None,
    dtype: torch.dtype | None = None,
) -> TD3:
    """Build a TD3-family agent; ``members`` (None: the config's K) must equal ``config.K``."""
    members = C.resolve_members(config.variant, members, config.K)
    # TD3 squashes onto [low, high] (TD3.py scales by max_action; offshift by each bound): any finite Box
    C.check_make_args(config.variant, spaces, members, init_offsets, symmetric=False)
    return TD3(config, spaces, seed=seed, device=torch.device(device), init_offsets=init_offsets,
               dtype=C.resolve_dtype(dtype))


class TD3:
    """State of a TD3-family agent: actor(s), 2K critics, targets, optimizers, generators."""

    def __init__(
        self, config: Config, spaces: Spaces, *, seed: int, device: torch.device,
        init_offsets: torch.Tensor | None, dtype: torch.dtype,
    ) -> None:
        cfg = self.config = config
        self.device, self.dtype = device, dtype
        K = self.K = cfg.K
        self.members = K
        self.num_policies = 1
        self.bootstrapped = cfg.variant == "bootstrapped-td3"
        self.num_masks = K if self.bootstrapped else 0
        self.reward_shifts = cfg.reward_shifts
        self.heads = K if self.bootstrapped else 1  # number of actors
        self.obs_dim, self.act_dim = o, a = spaces.obs_dim, spaces.action_dim

        assert spaces.action_low is not None and spaces.action_high is not None
        like: dict[str, Any] = dict(dtype=dtype, device=device)
        self.action_low = torch.tensor(spaces.action_low, **like)  # [act]
        self.action_high = torch.tensor(spaces.action_high, **like)  # [act]
        self.action_scale = (self.action_high - self.action_low) / 2  # half range, as TD3's main.py scales noise

        self.actor = C.make_mlp(o, cfg.hidden, a, self.heads, seed=seed, stream=STREAM_ACTOR, shared=False)
        self.critic = C.make_twin_critic(o + a, cfg.hidden, K, seed=seed, ensemble_stream=STREAM_CRITIC)
        for net in (self.actor, self.critic):
            net.to(**like)
        C.add_init_offsets(self.critic, init_offsets)  # both twins of pair k
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer = C.adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_optimizer = C.adam(self.critic.parameters(), cfg.critic_lr)

        self.generator = C.seeded_generator(seed, C.STREAM_UPDATE, device)  # smoothing and exploration noise
        self.switch_generator = C.seeded_generator(seed, C.STREAM_SWITCH, device)
        self.num_updates = 0
        self.last_switch = 0
        self.driver = self._draw()
        self.last_actor_loss = torch.zeros((), **like)
        self._in_graph = C.compile_whole(self.update_in_graph) if cfg.compile else None

    # The names of the agent's pieces before the shared contract (read by the reference tests).
    noise_gen = property(lambda self: self.generator)
    draw_gen = property(lambda self: self.switch_generator)
    actor_opt = property(lambda self: self.actor_optimizer)
    critic_opt = property(lambda self: self.critic_optimizer)

    # -- pieces -------------------------------------------------------------------------
    def _draw(self) -> int:
        return int(torch.randint(0, self.K, (1,), generator=self.switch_generator, device=self.device).item())

    def _squash(self, raw: torch.Tensor) -> torch.Tensor:
        """tanh output mapped onto [low, high] (TD3.py: (max - min) * (tanh + 1) / 2 + min)."""
        return self.action_low + (self.action_high - self.action_low) * (torch.tanh(raw) + 1) / 2

    def _pi(self, actor: VectorizedMLP, obs: torch.Tensor) -> torch.Tensor:
        """``[B, obs] -> [heads, B, act]``."""
        return self._squash(C.mlp_forward(actor, obs[None].expand(self.heads, -1, -1)))

    @torch.no_grad()
    def td_target(
        self, rewards: torch.Tensor, next_obs: torch.Tensor, not_done: torch.Tensor, eps: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``y[k, i] = r_k[i] + gamma (1 - d[i]) min_j Q'_{j,k}(s'_i, a'_{k,i})`` -> ``[K, B]``.

        ``rewards [K, B]``: column k already ``r + b_k``; ``a'`` is the target actor's action
        with clipped smoothing noise (head k's for Bootstrapped TD3, the one actor's otherwise).
        ``eps``: the standard normal draws of that noise, ``[heads, B, act]`` (None: drawn here).
        """
        cfg, K = self.config, self.K
        next_a = self._pi(self.actor_target, next_obs)  # [heads, B, act]
        if cfg.policy_noise > 0:
            if eps is None:
                eps = C.randn(next_a.shape, self.generator, next_a)
            noise = (eps * cfg.policy_noise * self.action_scale).clamp(
                -cfg.noise_clip * self.action_scale, cfg.noise_clip * self.action_scale
            )
            next_a = torch.max(torch.min(next_a + noise, self.action_high), self.action_low)
        q_next = C.twin_q(self.critic_target, next_obs[None], next_a.expand(K, -1, -1))  # [2, K, B]
        q_next = torch.min(q_next[0], q_next[1])  # [K, B] clipped double Q per pair
        assert rewards.shape == q_next.shape, (rewards.shape, q_next.shape)
        return rewards + cfg.gamma * not_done * q_next

    def _masked_mean(self, x: torch.Tensor, masks: torch.Tensor | None) -> torch.Tensor:
        """Mean over the batch axis (last) of ``x [..., K, B]``, per-head masked if bootstrapped."""
        if masks is None:
            return x.mean(-1)
        m = masks.T  # [K, B]
        return (x * m).sum(-1) / m.sum(-1).clamp(min=1.0)

    # -- Agent protocol -----------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg, K = self.config, self.K
        obs, actions, rewards, next_obs, not_done = C.batch_tensors(batch, self.dtype, self.device, K)
        masks = None
        if self.bootstrapped:
            assert batch.masks is not None and batch.masks.shape[1] == K, \
                "bootstrapped-td3 needs a buffer with K mask columns"
            masks = batch.masks.to(self.device, self.dtype)  # [B, K]
        self.num_updates += 1
        actor_step = self.num_updates % cfg.policy_delay == 0
        if self._in_graph is not None:
            eps = None  # the smoothing noise, drawn where td_target would draw it
            if cfg.policy_noise > 0:
                eps = C.randn((self.heads, obs.shape[0], self.act_dim), self.generator, obs)
            # the actor's Adam only on its steps: its state is made at its first step, as eager
            actor_adam = C.adam_tensors(self.actor_optimizer) if actor_step else None
            adams = (C.adam_tensors(self.critic_optimizer), actor_adam)
            driver = torch.tensor([self.driver], device=self.device)  # a tensor: one graph for every pair
            per_pair, q1_mean, target_mean, actor_loss = self._in_graph(
                adams, obs, actions, rewards, next_obs, not_done, masks, eps, driver)
            if actor_loss is not None:
                self.last_actor_loss = actor_loss
        else:
            # Critic: every pair k regresses onto its own target y_k (both twins).
            y = self.td_target(rewards, next_obs, not_done)  # [K, B]
            per_pair, q = self._critic_loss(self.critic, obs, actions, y, masks)
            self.critic_optimizer.zero_grad(set_to_none=True)
            per_pair.sum().backward()
            self.critic_optimizer.step()

            # Delayed actor and target updates.
            if actor_step:
                actor_loss = self._actor_loss(self.actor, obs, masks, slice(self.driver, self.driver + 1))
                self.actor_optimizer.zero_grad(set_to_none=True)
                actor_loss.backward()
                self.actor_optimizer.step()
                self._soft_update_targets()
                self.last_actor_loss = actor_loss.detach()
            per_pair, q1_mean, target_mean = per_pair.detach(), q[0].detach().mean(-1), y.mean(-1)

        return {
            "critic_loss": per_pair,  # [K]
            "actor_loss": self.last_actor_loss,
            "q_mean": q1_mean,  # [K] mean Q1 per pair
            "target_mean": target_mean,  # [K]
        }

    def _critic_loss(
        self, critic: VectorizedMLP, obs: torch.Tensor, actions: torch.Tensor, y: torch.Tensor,
        masks: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(per_pair [K], q [2, K, B])``: each pair's mse(Q1_k, y_k) + mse(Q2_k, y_k), at ``critic``."""
        q = C.twin_q(critic, obs[None], actions[None].expand(self.K, -1, -1))  # [2, K, B]
        td_err = (q - y.unsqueeze(0)).pow(2)  # [2, K, B]
        return self._masked_mean(td_err, masks).sum(0), q  # [K] = mse(Q1_k) + mse(Q2_k)

    def _actor_loss(
        self, actor: VectorizedMLP, obs: torch.Tensor, masks: torch.Tensor | None, driver: slice | torch.Tensor,
    ) -> torch.Tensor:
        """The actor loss at ``actor``: -mean Q1 of the driving pair (``driver``: its member index,
        a slice or a one-element tensor); Bootstrapped: each head's own Q1, masked, summed."""
        a = self._pi(actor, obs)  # [heads, B, act]
        x = torch.cat([obs[None].expand(self.heads, -1, -1), a], dim=-1)  # [heads, B, o+a]
        if self.bootstrapped:
            # [K, B]: head k's own Q1
            q_pi = C.mlp_forward(self.critic, x, detach_params=True, members=slice(0, self.K)).squeeze(-1)
            return -self._masked_mean(q_pi, masks).sum()
        # Q1 of the driving pair
        return -C.mlp_forward(self.critic, x, detach_params=True, members=driver).mean()

    def _soft_update_targets(self) -> None:
        soft_update(self.critic_target, self.critic, self.config.tau)
        soft_update(self.actor_target, self.actor, self.config.tau)

    @torch.no_grad()
    def update_in_graph(
        self, adams: tuple[C.AdamTensors, C.AdamTensors | None], obs: torch.Tensor, actions: torch.Tensor,
        rewards: torch.Tensor, next_obs: torch.Tensor, not_done: torch.Tensor, masks: torch.Tensor | None,
        eps: torch.Tensor | None, driver: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The update as one function of tensors, which ``compile=True`` compiles whole: the
        losses of the eager path (:meth:`_critic_loss`, :meth:`_actor_loss`), their gradients by
        ``torch.func.grad`` with respect to the parameter tensors ``adams`` holds (critic; actor
        on the delayed steps, else None), each step by :func:`C.adam_step_`, then the targets.
        ``eps``: the smoothing noise's normal draws; ``driver [1]``: the driving pair. Returns
        ``(per_pair [K], mean Q1 [K], mean target [K], actor loss or None)``. Eager, it computes
        what the eager path computes (tests/test_reference_td3.py)."""
        critic_adam, actor_adam = adams
        y = self.td_target(rewards, next_obs, not_done, eps)  # [K, B]

        def critic_loss(ps: list[torch.Tensor]) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
            per_pair, q = self._critic_loss(self.critic.at(ps), obs, actions, y, masks)
            return per_pair.sum(), (per_pair, q)

        grads, (per_pair, q) = torch.func.grad(critic_loss, has_aux=True)(critic_adam.params)
        C.adam_step_(critic_adam, grads)
        actor_loss = None
        if actor_adam is not None:
            def loss(ps: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
                out = self._actor_loss(self.actor.at(ps), obs, masks, driver)
                return out, out

            grads, actor_loss = torch.func.grad(loss, has_aux=True)(actor_adam.params)
            C.adam_step_(actor_adam, grads)
            self._soft_update_targets()
        return per_pair, q[0].mean(-1), y.mean(-1), actor_loss

    @torch.no_grad()
    def act(self, observations: torch.Tensor, *, explore: bool = False) -> torch.Tensor:
        """``[1, B, obs] -> [1, B, act]``: the deterministic policy (value vote for bootstrapped)."""
        assert observations.dim() == 3 and observations.shape[0] == 1, observations.shape
        obs = observations[0].to(self.device, self.dtype)  # [B, o]
        if not self.bootstrapped:
            a = self._pi(self.actor, obs)[0]  # [B, act]
        else:
            K, B = self.K, obs.shape[0]
            cand = self._pi(self.actor, obs)  # [K, B, act] one proposal per head
            x = torch.cat([obs[None].expand(K, -1, -1), cand], dim=-1).reshape(1, K * B, -1)  # [1, K*B, o+a]
            q = C.mlp_forward(self.critic, x.expand(K, -1, -1), members=slice(0, K))  # [K critics, K*B, 1]
            score = q.mean(0).view(K, B)  # [K proposals, B] mean Q1 over critics
            best = score.argmax(0)  # [B]
            a = cand[best, torch.arange(B, device=self.device)]  # [B, act]
        if explore:
            a = self._add_exploration_noise(a)
        return a.unsqueeze(0)

    def _add_exploration_noise(self, a: torch.Tensor) -> torch.Tensor:
        eps = C.randn(a.shape, self.generator, a)
        noisy = a + eps * self.config.exploration_noise * self.action_scale
        return torch.max(torch.min(noisy, self.action_high), self.action_low)

    @torch.no_grad()
    def explore(self, observation: torch.Tensor, *, step: int) -> torch.Tensor:
        """Acting head's (or the actor's) action plus N(0, (expl_noise * half range)^2), clipped."""
        obs = observation.to(self.device, self.dtype).reshape(1, 1, -1)  # [1, 1, o]
        h = self.driver if self.bootstrapped else 0
        a = self._squash(C.mlp_forward(self.actor, obs, members=slice(h, h + 1)))[0, 0]  # [act]
        return self._add_exploration_noise(a)

    def insert_bonus(self, observation: torch.Tensor, next_observation: torch.Tensor) -> float:
        """No intrinsic reward: the collector stores the relabeled task reward as it is."""
        return 0.0

    def end_episode(self, *, step: int) -> None:
        """Switch rule: redraw the driving pair / acting head once ``switch_every`` steps passed."""
        if self.config.variant in MULTI and step - self.last_switch >= self.config.switch_every:
            self.driver = self._draw()
            self.last_switch = int(step)

    # -- checkpointing ------------------------------------------------------------------
    def _modules(self) -> dict[str, torch.nn.Module]:
        return {"actor": self.actor, "critic": self.critic, "actor_target": self.actor_target,
                "critic_target": self.critic_target}

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_optimizer, "critic": self.critic_optimizer}

    def _generators(self) -> dict[str, torch.Generator]:
        return {"generator": self.generator, "switch_generator": self.switch_generator}

    def state_dict(self) -> dict[str, Any]:
        state = C.agent_state(self, self.config.variant)
        state.update(driver=self.driver, last_switch=self.last_switch, last_actor_loss=self.last_actor_loss.clone())
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        C.load_agent_state(self, self.config.variant, state)
        self.driver = int(state["driver"])
        self.last_switch = int(state["last_switch"])
        self.last_actor_loss = state["last_actor_loss"].to(self.device)
