"""DQN with an optional reward shift, and DQN + RND (Random Network Distillation).

DQN (Mnih et al., 2015) as the reward-shifting authors ran it (Sun et al., "Exploiting
Reward Shifting in Value-Based Deep RL", arXiv 2209.07288, NeurIPS 2022, appendix C, and
their release holarissun/RewardShifting ``Exploration-RND/``)::

    y = r_b + gamma * (1 - terminated) * max_a' Q'(s', a'),     L = huber(Q(s, a) - y)

``r_b = r + b_m`` is reward column m of the batch, written once at insert by the
collector (``--shifts=-0.5`` is the paper's "DQN -0.5"). The member axis holds M Q-networks
(one per entry of ``shifts``, initialised identically so that the shift is the only
difference); online collection drives M = 1.

The ``paper`` preset is the release (``dqn_rnd.py`` / ``RND.py`` / ``main.py`` and the
README's commands); every field's docstring cites its line. Where the release differs
from the paper's text or from the RND authors, the preset follows the release, because it
produced the paper's numbers:

* Q-network ``in -> 64 -> out`` (``dqn_rnd.py`` ``QNet``: ``fc1``, ``fc2``; the paper's
  "3-layer ... 64 hidden units" counts input, hidden and output layers), Adam 1e-3, batch
  64, Huber loss, Polyak target rate 0.05 after every env step, epsilon
  ``0.05 + 0.85 exp(-t/200)`` with ``t`` counting the step being taken, gamma 0.98.
* RND nets ``in -> 512 -> 512 -> 512`` (``RND.py`` ``NN``: three ``nn.Linear``, linear
  output; the paper's softmax is commented out there), Adam 1e-4.
* The bonus is computed **once, when the transition is inserted**, on the **current**
  state s, by the predictor as it is before that step's update, clipped to [-1, 1]
  (``dqn_rnd.py`` ``run_episode``: ``reward_i = rnd.get_reward(state)...clamp(-1.0, 1.0)``)
  and stored in the reward: ``r + bonus - mn``.
* The predictor's loss is the squared error **summed** over the batch and the outputs, and
  its optimizer **never zeroes its gradients** (``RND.update``: ``Ri.sum().backward();
  optimizer.step()`` with no ``zero_grad``), so the gradient it steps on is the sum of all
  gradients so far. That keeps the predictor from fitting the target for a long time, and
  the clipped bonus near +1: the premise of "RND -1.0" (the shift cancels the bonus's +1).
  ``rnd_optimizer="corrected"`` clears the gradients before every step (everything else
  unchanged): the named variant that shows what the accumulation does.
* MiniGrid observations are the raw flattened ``image`` (integers up to 10, no heading):
  ``minigrid_obs="raw"``; ``"scaled"`` is offshift's encoding (offshift.envs).

The earlier offshift behaviour stays reachable through fields: ``rnd_bonus_timing="sample"``
(recompute the bonus for every minibatch row from the current predictor, the usual
off-policy RND), ``rnd_input="next"`` (Burda et al. score s'), ``rnd_optimizer="corrected"``,
``minigrid_obs="scaled"``, ``hidden=(64, 64)``.

Differences from the release that remain, each small: the release samples its minibatch
without replacement and with fewer than 64 rows while the buffer is small (offshift: 64
rows with replacement from the first step); the release treats time limits as terminals
(old gym ``done``; ``--timeouts-as-terminals`` reproduces that, the default bootstraps);
its FourRooms episodes stop after ``--max_game_len 99`` steps (offshift: MiniGrid's 100).
Metrics: the release reports training-episode returns; run records carry those
(``train_episodes``) next to the greedy evaluation, and ``offshift leaderboard --metric``
chooses.

Shared pieces (:mod:`offshift.algos.common`): networks from ``common.make_mlp`` (the Q-network's
members seeded alike, streams 0, 2 and 3 of the run seed as before the shared helpers),
forwards through ``common.mlp_forward``, optimizers ``common.adam``, the batch through
``common.batch_tensors``, exploration noise from ``generator`` (``STREAM_UPDATE``), state dicts
through ``common.agent_state``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from offshift.algos import common as C
from offshift.algos.registry import Spaces
from offshift.buffer import Batch
from offshift.nets import VectorizedMLP, soft_update

LOSSES = ("huber", "mse")
EPS_SCHEDULES = ("exponential", "linear")
RND_INPUTS = ("current", "next")
RND_BONUS_TIMINGS = ("insert", "sample")
RND_OPTIMIZERS = ("release", "corrected")
MINIGRID_OBS = ("raw", "scaled")

# Initialisation streams (kept from before the shared helpers: a seed's initial weights are
# those of the runs already recorded).
STREAM_Q = 0
STREAM_RND_TARGET = 2
STREAM_RND_PREDICTOR = 3


@dataclass(frozen=True, kw_only=True)
class Config:
    """DQN / DQN+RND. Defaults: the authors' release, Exploration-RND/ (module docstring)."""

    rnd: bool = False
    """Add the RND intrinsic bonus to the task reward (set by the algorithm's registry name, 'rnd')."""
    hidden: tuple[int, ...] = (64,)
    """Q-network hidden widths (dqn_rnd.py QNet: fc1 in->64, fc2 64->out; DQN_RND.__init__: QNet(obs, n, 64))."""
    lr: float = 1e-3
    """Adam learning rate of the Q-network (dqn_rnd.py DQN_RND.__init__: Adam(lr=0.001); paper C: 0.001)."""
    gamma: float = 0.98
    """Discount (Exploration-RND/README.md commands: --gamma 0.98)."""
    batch_size: int = 64
    """Minibatch size (dqn_rnd.py DQN_RND.__init__: self.batch_size = 64)."""
    buffer_size: int = 1_000_000
    """Replay capacity (Exploration-RND/README.md commands: --buffer_size 1000000)."""
    start_steps: int = 0
    """Uniform random actions and no updates for this many env steps (dqn_rnd.py run_episode:
    update_model() from the first step)."""
    train_frequency: int = 1
    """Env steps per update (dqn_rnd.py run_episode: one update_model() per env step)."""
    tau: float = 0.05
    """Target Polyak rate per target update (dqn_rnd.py run_episode: target = 0.05*param +
    0.95*target every step; 1.0 = hard copy)."""
    target_update_period: int = 1
    """Updates between target updates (release: 1)."""
    loss: str = "huber"
    """TD loss: huber (dqn_rnd.py update_model: F.smooth_l1_loss) or mse (CleanRL)."""
    eps_start: float = 0.9
    """Initial epsilon (dqn_rnd.py DQN_RND.__init__: epsi_high = 0.9)."""
    eps_end: float = 0.05
    """Final epsilon (dqn_rnd.py DQN_RND.__init__: epsi_low = 0.05)."""
    eps_decay: float = 200.0
    """Exponential: time constant in env steps (dqn_rnd.py DQN_RND.__init__: decay = 200);
    linear: steps to reach eps_end."""
    eps_schedule: str = "exponential"
    """exponential: end + (start-end) exp(-t/decay), t = 1 at the first step (dqn_rnd.py
    run_episode); linear: CleanRL's linear_schedule."""
    shifts: tuple[float, ...] = (0.0,)
    """Reward shift b_m of each member (paper: DQN -0.5, RND -1.0, RND -1.5); online collection
    drives one member, more are a sweep trained side by side on the same minibatches."""
    rnd_hidden: tuple[int, ...] = (512, 512)
    """RND target/predictor hidden widths (RND.py NN: fc1 in->512, fc2 512->512; dqn_rnd.py: RND(obs, 512, 512))."""
    rnd_out: int = 512
    """RND output width (RND.py NN: fc3 512->512, linear output)."""
    rnd_lr: float = 1e-4
    """Adam learning rate of the RND predictor (RND.py RND.__init__: Adam(lr=0.0001); paper C: 0.0001)."""
    rnd_softmax: bool = False
    """Softmax on both RND outputs (paper C's text; RND.py NN.forward has it commented out)."""
    rnd_bonus_clip: float = 1.0
    """Upper clip of the bonus (dqn_rnd.py run_episode: clamp(-1.0, 1.0) of a non-negative error)."""
    rnd_input: str = "current"
    """State the bonus scores: current (dqn_rnd.py: get_reward(state) and get_reward(S0)) or next (Burda et al.)."""
    rnd_bonus_timing: str = "insert"
    """insert: computed once when the transition is stored, kept in its reward (dqn_rnd.py run_episode);
    sample: recomputed for every minibatch row from the current predictor."""
    rnd_optimizer: str = "release"
    """release: the predictor's gradients are never zeroed, so they accumulate over the run (RND.py RND.update:
    backward(); step(), no zero_grad); corrected: zeroed before every step."""
    minigrid_obs: str = "raw"
    """MiniGrid observation: raw flattened image (dqn_rnd.py: obs['image'].flatten()) or scaled (offshift.envs)."""
    compile: bool = False
    """Run the Q-learning step -- TD target, loss, its gradient by ``torch.func.grad``, the Adam
    step and the target update -- as ``torch.compile`` graphs (:meth:`DQN.update_in_graph`); the
    RND predictor's step stays eager. The same algorithm and state as eager, equal to float
    tolerance; the first updates compile (seconds). Not in the authors' code: a speed option, off
    by default."""

    def __post_init__(self) -> None:
        C.check_hidden("hidden", self.hidden)
        C.check_hidden("rnd_hidden", self.rnd_hidden)
        for name in ("lr", "rnd_lr", "eps_decay", "rnd_bonus_clip"):
            C.check_positive(name, getattr(self, name))
        for name in ("batch_size", "buffer_size", "train_frequency", "target_update_period", "rnd_out"):
            C.check_int(name, getattr(self, name), minimum=1)
        C.check_int("start_steps", self.start_steps, minimum=0)
        C.check_unit("gamma", self.gamma)
        C.check_positive("tau", self.tau)
        C.check_unit("tau", self.tau, closed=True)
        C.check_unit("eps_start", self.eps_start, closed=True)
        C.check_unit("eps_end", self.eps_end, closed=True)
        for name, choices in (("loss", LOSSES), ("eps_schedule", EPS_SCHEDULES), ("rnd_input", RND_INPUTS),
                              ("rnd_bonus_timing", RND_BONUS_TIMINGS), ("rnd_optimizer", RND_OPTIMIZERS),
                              ("minigrid_obs", MINIGRID_OBS)):
            if getattr(self, name) not in choices:
                raise C.ConfigError(f"{name} must be one of {', '.join(choices)}, got '{getattr(self, name)}'")
        if not isinstance(self.shifts, (tuple, list)) or not self.shifts or not all(
            isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b) for b in self.shifts
        ):
            raise C.ConfigError(f"shifts must be a non-empty tuple of finite numbers, got {self.shifts!r}")
        object.__setattr__(self, "shifts", tuple(float(b) for b in self.shifts))
        if not isinstance(self.compile, bool):
            raise C.ConfigError(f"compile must be a bool, got {self.compile!r}")

    @property
    def reward_shifts(self) -> tuple[float, ...]:
        """b_m of each reward column (the same as ``shifts``; the TD3 family fills in defaults)."""
        return self.shifts

    def epsilon(self, step: int) -> float:
        """Exploration rate at global env step ``step`` (0 = the run's first step)."""
        if self.eps_schedule == "exponential":
            # dqn_rnd.py run_episode increments self.steps before computing eps: t = step + 1
            return self.eps_end + (self.eps_start - self.eps_end) * math.exp(-float(step + 1) / self.eps_decay)
        frac = float(step) / self.eps_decay
        return self.eps_end if frac >= 1.0 else self.eps_start + frac * (self.eps_end - self.eps_start)


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # The paper's scale already runs in minutes; only the replay capacity is reduced.
    "small": {"buffer_size": 100_000},
    # CleanRL dqn.py (classic control) schedule on the paper's 64-64 network: lr 2.5e-4,
    # batch 128, buffer 10k, gamma 0.99, train every 10 steps, hard target copy every 500
    # env steps (= 50 updates), learning starts at 10k, epsilon 1 -> 0.05 linearly over
    # 250k steps (exploration_fraction 0.5 of 500k), MSE loss.
    "cleanrl": {
        "lr": 2.5e-4,
        "batch_size": 128,
        "buffer_size": 10_000,
        "gamma": 0.99,
        "train_frequency": 10,
        "tau": 1.0,
        "target_update_period": 50,
        "start_steps": 10_000,
        "eps_start": 1.0,
        "eps_end": 0.05,
        "eps_decay": 250_000.0,
        "eps_schedule": "linear",
        "loss": "mse",
    },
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
) -> DQN:
    """Build a DQN(+RND) agent with one member per entry of ``config.shifts``."""
    name = "rnd" if config.rnd else "dqn"
    members = C.resolve_members(name, members, len(config.reward_shifts))
    C.check_make_args(name, spaces, members, init_offsets, discrete=True)
    return DQN(config, spaces, members=members, seed=seed, device=torch.device(device), init_offsets=init_offsets,
               dtype=C.resolve_dtype(dtype))


class DQN:
    """Q-networks for M shifts (one vectorized model), target, optimizer, optional RND."""

    def __init__(
        self, config: Config, spaces: Spaces, *, members: int, seed: int, device: torch.device,
        init_offsets: torch.Tensor | None, dtype: torch.dtype,
    ) -> None:
        cfg = self.config = config
        self.name = "rnd" if cfg.rnd else "dqn"
        self.device = device
        self.reward_shifts = cfg.reward_shifts
        self.members = self.num_policies = M = members
        self.num_masks = 0
        self.num_actions = spaces.action_dim
        obs_dim = spaces.obs_dim

        # Members start identical (shared seeding): in a sweep the shift is the only difference.
        self.q = C.make_mlp(obs_dim, cfg.hidden, self.num_actions, M, seed=seed, stream=STREAM_Q).to(device, dtype)
        if init_offsets is not None:
            self.q.add_output_bias(torch.as_tensor(init_offsets, dtype=torch.float64).to(dtype))
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.q_optimizer = C.adam(self.q.parameters(), cfg.lr)

        self.rnd_target: VectorizedMLP | None = None
        self.rnd_predictor: VectorizedMLP | None = None
        if cfg.rnd:
            # the fixed random network
            self.rnd_target = C.make_mlp(obs_dim, cfg.rnd_hidden, cfg.rnd_out, 1, seed=seed,
                                         stream=STREAM_RND_TARGET).to(device, dtype).requires_grad_(False)
            self.rnd_predictor = C.make_mlp(obs_dim, cfg.rnd_hidden, cfg.rnd_out, 1, seed=seed,
                                            stream=STREAM_RND_PREDICTOR).to(device, dtype)
            self.predictor_optimizer = C.adam(self.rnd_predictor.parameters(), cfg.rnd_lr)

        self.generator = C.seeded_generator(seed, C.STREAM_UPDATE, device)  # epsilon-greedy exploration
        self.num_updates = 0
        self.epsilon = cfg.epsilon(0)
        self._in_graph = C.compile_whole(self.update_in_graph) if cfg.compile else None

    @property
    def dtype(self) -> torch.dtype:
        """The networks' dtype (read from them: a caller may convert them after ``make``)."""
        return self.q.layers[0].weight.dtype

    # -- pieces -------------------------------------------------------------------------
    def rnd_error(self, states: torch.Tensor) -> torch.Tensor:
        """``|| f^(s) - f(s) ||^2`` per row: ``[B, obs] -> [B]`` (differentiable in the predictor)."""
        assert self.rnd_target is not None and self.rnd_predictor is not None
        x = states.unsqueeze(0)  # [1, B, obs]
        with torch.no_grad():
            target = C.mlp_forward(self.rnd_target, x)  # [1, B, out]
        pred = C.mlp_forward(self.rnd_predictor, x)  # [1, B, out]
        if self.config.rnd_softmax:
            target, pred = F.softmax(target, dim=-1), F.softmax(pred, dim=-1)
        return (pred - target).pow(2).sum(-1)[0]  # [B]

    def bonus(self, states: torch.Tensor) -> torch.Tensor:
        """Intrinsic bonus ``clip(error, 0, rnd_bonus_clip)`` from the current predictor: ``[B]``."""
        with torch.no_grad():
            return self.rnd_error(states).clamp(0.0, self.config.rnd_bonus_clip)

    def _rnd_input(self, observations: torch.Tensor, next_observations: torch.Tensor) -> torch.Tensor:
        """The states RND scores and learns: s (the release) or s' (``rnd_input="next"``)."""
        return next_observations if self.config.rnd_input == "next" else observations

    @torch.no_grad()
    def insert_bonus(self, observation: torch.Tensor, next_observation: torch.Tensor) -> float:
        """The bonus stored with a transition at insert (``rnd_bonus_timing="insert"``), else 0.

        dqn_rnd.py run_episode: ``rnd.get_reward(state).clamp(-1.0, 1.0)`` on the current
        state, by the predictor as it is before this step's update.
        """
        if not (self.config.rnd and self.config.rnd_bonus_timing == "insert"):
            return 0.0
        state = self._rnd_input(observation, next_observation)
        return float(self.bonus(state.reshape(1, -1).to(self.device, self.dtype))[0])

    @torch.no_grad()
    def td_target(
        self, rewards: torch.Tensor, next_obs: torch.Tensor, not_done: torch.Tensor, bonus: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``y[m, i] = r_m[i] (+ bonus[i]) + gamma (1 - d[i]) max_a Q'_m(s'_i, a)`` -> ``[M, B]``."""
        M = self.members
        q_next = C.mlp_forward(self.q_target, next_obs[None].expand(M, -1, -1)).max(-1).values  # [M, B]
        assert rewards.shape == q_next.shape, (rewards.shape, q_next.shape)
        if bonus is not None:
            rewards = rewards + bonus.unsqueeze(0)
        return rewards + self.config.gamma * not_done * q_next

    # -- Agent protocol -----------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg, M = self.config, self.members
        obs, actions, rewards, next_obs, not_done = C.batch_tensors(
            batch, self.dtype, self.device, M, action_dtype=torch.long)
        metrics: dict[str, torch.Tensor] = {}
        bonus = rnd_loss = None
        if cfg.rnd:
            err = self.rnd_error(self._rnd_input(obs, next_obs))  # [B], before this update
            batch_bonus = err.detach().clamp(0.0, cfg.rnd_bonus_clip)
            metrics["bonus"] = batch_bonus.mean()  # what the predictor would pay these rows now
            if cfg.rnd_bonus_timing == "sample":
                bonus = batch_bonus  # else the bonus is already in the stored rewards
            rnd_loss = err.sum()  # RND.py get_reward: pow(2).sum() over rows and outputs

        self.num_updates += 1
        target_step = self.num_updates % cfg.target_update_period == 0
        if self._in_graph is not None:
            per_member, q_mean, target_mean = self._in_graph(
                C.adam_tensors(self.q_optimizer), obs, actions, rewards, next_obs, not_done, bonus, target_step)
        else:
            y = self.td_target(rewards, next_obs, not_done, bonus)  # [M, B]
            per_member, q = self._q_loss(self.q, obs, actions, y)
            self.q_optimizer.zero_grad(set_to_none=True)
            per_member.sum().backward()
            self.q_optimizer.step()
            if target_step:
                soft_update(self.q_target, self.q, cfg.tau)
            per_member, q_mean, target_mean = per_member.detach(), q.detach().mean(-1), y.mean(-1)

        if rnd_loss is not None:
            if cfg.rnd_optimizer == "corrected":
                self.predictor_optimizer.zero_grad(set_to_none=True)
            # release: no zero_grad, so .grad holds the sum of every step's gradient (RND.py RND.update)
            rnd_loss.backward()
            self.predictor_optimizer.step()
            metrics["rnd_loss"] = rnd_loss.detach() / obs.shape[0]  # per row

        metrics.update({"critic_loss": per_member, "q_mean": q_mean, "target_mean": target_mean})
        return metrics

    def _q_loss(
        self, q_net: VectorizedMLP, obs: torch.Tensor, actions: torch.Tensor, y: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(per_member [M], q [M, B])``: the TD loss of Q(s, a) against ``y``, at ``q_net``."""
        M = self.members
        index = actions.reshape(1, -1, 1).expand(M, -1, 1)  # [M, B, 1]
        q = C.mlp_forward(q_net, obs[None].expand(M, -1, -1)).gather(-1, index).squeeze(-1)  # [M, B]
        if self.config.loss == "huber":
            return F.smooth_l1_loss(q, y, reduction="none").mean(-1), q  # [M]
        return (q - y).pow(2).mean(-1), q  # [M]

    @torch.no_grad()
    def update_in_graph(
        self, adam: C.AdamTensors, obs: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor,
        next_obs: torch.Tensor, not_done: torch.Tensor, bonus: torch.Tensor | None, target_step: bool,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The Q-learning step as one function of tensors, which ``compile=True`` compiles whole:
        the eager path's TD target and loss (:meth:`_q_loss`), its gradient by ``torch.func.grad``
        with respect to the Q-network's tensors in ``adam``, the step by :func:`C.adam_step_`, and
        on target steps the Polyak update. Returns ``(per_member [M], mean Q [M], mean target
        [M])``. Eager, it computes what the eager path computes (tests/test_reference_dqn.py)."""
        y = self.td_target(rewards, next_obs, not_done, bonus)  # [M, B]

        def loss(ps: list[torch.Tensor]) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
            per_member, q = self._q_loss(self.q.at(ps), obs, actions, y)
            return per_member.sum(), (per_member, q)

        grads, (per_member, q) = torch.func.grad(loss, has_aux=True)(adam.params)
        C.adam_step_(adam, grads)
        if target_step:
            soft_update(self.q_target, self.q, self.config.tau)
        return per_member, q.mean(-1), y.mean(-1)

    @torch.no_grad()
    def act(self, observations: torch.Tensor, *, explore: bool = False) -> torch.Tensor:
        """``[M, B, obs] -> [M, B]`` int64 greedy actions (epsilon-greedy at the last explore step)."""
        assert observations.dim() == 3 and observations.shape[0] == self.members, observations.shape
        greedy = C.mlp_forward(self.q, observations.to(self.device, self.dtype)).argmax(-1)  # [M, B]
        if not explore:
            return greedy
        u = torch.rand(greedy.shape, generator=self.generator, device=self.device)
        rand = torch.randint(0, self.num_actions, greedy.shape, generator=self.generator, device=self.device)
        return torch.where(u < self.epsilon, rand, greedy)

    @torch.no_grad()
    def explore(self, observation: torch.Tensor, *, step: int) -> torch.Tensor:
        """Epsilon-greedy action (scalar int64) of member 0 at global env step ``step``."""
        self.epsilon = self.config.epsilon(step)
        obs = observation.reshape(1, 1, -1).expand(self.members, 1, -1)  # [M, 1, obs]
        return self.act(obs, explore=True)[0, 0]

    def end_episode(self, *, step: int) -> None:
        return None

    # -- checkpointing ------------------------------------------------------------------
    def _modules(self) -> dict[str, torch.nn.Module]:
        mods: dict[str, torch.nn.Module] = {"q": self.q, "q_target": self.q_target}
        if self.rnd_target is not None and self.rnd_predictor is not None:
            mods.update(rnd_target=self.rnd_target, rnd_predictor=self.rnd_predictor)
        return mods

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        opts: dict[str, torch.optim.Optimizer] = {"q": self.q_optimizer}
        if self.config.rnd:
            opts["predictor"] = self.predictor_optimizer
        return opts

    def _generators(self) -> dict[str, torch.Generator]:
        return {"generator": self.generator}

    def state_dict(self) -> dict[str, Any]:
        state = C.agent_state(self, self.name)
        state["epsilon"] = self.epsilon
        if self.rnd_predictor is not None:
            # the accumulated gradients are part of the release optimizer's state
            state["rnd_grads"] = [None if p.grad is None else p.grad.detach().clone()
                                  for p in self.rnd_predictor.parameters()]
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        C.load_agent_state(self, self.name, state)
        self.epsilon = float(state["epsilon"])
        if self.rnd_predictor is not None:
            for p, g in zip(self.rnd_predictor.parameters(), state.get("rnd_grads") or []):
                p.grad = None if g is None else g.to(p.device, p.dtype).clone()
