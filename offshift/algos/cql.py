"""CQL(H) on SAC (Kumar, Zhou, Tucker & Levine 2020), vectorized over a member axis.

Sources, cited ``file:line`` in the Config and the presets:

* ``A-README``: aviralkumar2907/CQL ``README.md``, the original authors' MuJoCo command
  (lines 41-43: ``--policy_lr=1e-4 --lagrange_thresh=-1.0 --min_q_weight=5.0 --min_q_version=3``);
* ``A-launch``: aviralkumar2907/CQL ``d4rl/examples/cql_mujoco_new.py``, their launcher;
* ``A-cql``: aviralkumar2907/CQL ``d4rl/rlkit/torch/sac/cql.py``, their trainer;
* ``A-nets``, ``A-pol``, ``A-ptu``: aviralkumar2907/CQL ``d4rl/rlkit/torch/networks.py``,
  ``sac/policies.py``, ``pytorch_util.py`` (network initialisation);
* ``RS-README``: the reward-shifting authors' release (Sun et al., Exploiting Reward Shifting
  in Value-Based Deep RL (arXiv 2209.07288; NeurIPS 2022)), holarissun/RewardShifting
  ``Offline-CQL/README.md`` (line 37: ``--conservative_factor=50.0 --policy_lr=1e-4
  --lagrange_thresh=5.0 --min_q_weight=5.0 --min_q_version=3``);
* ``RS-launch``: the release's ``Offline-CQL/examples/cql_mujoco_new.py``.

``Config()`` holds the original authors' settings (A-README's command on A-launch's
defaults, rlkit's initialisation); the presets say whose settings they are:

* ``paper``: what the reward-shifting authors ran (RS-README:37 on RS-launch): the Lagrange
  version with threshold 5 (``--lagrange_thresh=5.0`` is >= 0, so RS-launch:149
  ``with_lagrange=True`` stands; RS-launch:182-183 turn it off only for a negative value),
  ``min_q_weight`` 5, ``policy_lr`` 1e-4; every other field as A-launch (RS-launch's
  ``trainer_kwargs``, lines 131-156, and flag defaults, lines 159-169, are A-launch's).
  Not modelled: (a) ``--conservative_factor`` (RS-launch:170, 181) is handed to
  ``CQLTrainer``, but the release has no ``rlkit/torch/sac/cql.py``, and the original
  trainer (A-cql:14-50) takes no such argument and no ``**kwargs``: run on it, the released
  launcher stops with a TypeError. What the factor does is therefore not in the release;
  the name suggests the paper's conservative (positive) shift, which here is ``--shifts``,
  but that is a guess; (b) RS-launch loads only the first ``replay_buffer_size`` = 100,000
  transitions of the dataset (lines 17-23, 81, 117), a property of the data, not of the
  algorithm.
* ``cql-authors``: ``Config()``, the original authors' MuJoCo command (Lagrange off, w = 5).
* ``small``: ``paper`` with every network 64 wide at the paper's depth (3 hidden layers) and
  the behaviour-cloning warm-up as a fraction of the run's budget (``policy_eval_fraction``).

One update, in the authors' order:

1. alpha:  ``L = -log_alpha * (log pi(a~|s) + target_entropy)`` (automatic entropy tuning).
2. policy: ``L = alpha*log pi(a~|s) - min(Q1, Q2)(s, a~)``; for the first ``policy_eval_start``
           updates behaviour cloning instead: ``L = alpha*log pi(a~|s) - log pi(a|s)``.
3. critics: ``y = r + gamma*(1-d)*min(Q1', Q2')(s', a'~)`` (deterministic backup: no entropy
           term) and, for each critic i,
           ``L_i = (Q_i(s,a) - y)^2 + w * (T*logsumexp_j((Q_i(s, a_j) - log p(a_j))/T) - Q_i(s, a))``
           over ``num_random`` actions of each of: uniform, pi(.|s) and pi(.|s'), each
           importance-weighted by its density (min_q_version 3).
           Lagrange version: the regulariser becomes ``alpha'*(w*gap - tau)`` and
           ``log alpha'`` ascends ``-(alpha'*(w*gap_1 - tau) + alpha'*(w*gap_2 - tau))/2``.
4. Polyak averaging of the critic targets.

All losses are evaluated at the parameters the update started from (as in rlkit, where
every loss is built before any network steps), except that the policy loss uses the alpha
of step 1, as rlkit does. (rlkit calls ``policy_loss.backward()`` after the critics' steps,
A-cql:288-300; with the torch it was written for the backward read the stepped critic
weights through shared storage, current torch refuses it. Here every gradient is taken at
the update's starting parameters.)

Speed without changing the algorithm: the policy is run once per state and its K samples
are drawn from that one Gaussian (rlkit repeats the state K times through the network);
both critics of every member score all ``1 + 3*num_random`` actions per state in one
batched forward (on CPU cut into a few cache-sized slices of the states), and the critic
loss's gradient is written out and back-propagated slice by slice while the slice is in
cache (``critic_terms``; checked against autograd in the tests); the policy's dQ/da is taken
through detached critic weights. ``compile=True`` runs the whole update, optimizer steps and
target update included, as one ``torch.compile`` graph (``CQL.update_in_graph``): the same
results to float tolerance, not bit for bit, so it is off by default.

Shift invariance (the ``--shift-via init`` test): in absorbing terminal mode ``Q -> Q + c``
changes neither the TD errors, nor the logsumexp gap ``logsumexp(Q + c) - (Q + c)``, nor
dQ/da; alpha sees only log pi. So the whole update -- the Lagrange multiplier and the
entropy temperature included -- is invariant to a constant offset of the critics. (A reward
*scale* k is not: the gap, the entropy trade-off and the threshold tau scale differently.)
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from offshift.algos import common as C
from offshift.algos.registry import Spaces
from offshift.buffer import Batch
from offshift.nets import INIT_SCHEMES, VectorizedMLP, soft_update


@dataclass(frozen=True, kw_only=True)
class Config:
    """CQL(H) hyper-parameters; defaults: the original authors (A-README:41-43 on A-launch)."""

    actor_hidden: tuple[int, ...] = (256, 256, 256)
    """Policy hidden sizes (A-launch:55-59: TanhGaussianPolicy hidden_sizes=[M, M, M]; A-launch:116: M=256)."""
    critic_hidden: tuple[int, ...] = (256, 256, 256)
    """Each twin critic's hidden sizes (A-launch:35-54: FlattenMlp hidden_sizes=[M, M, M]; A-launch:116: M=256)."""
    network_init: str = "rlkit"
    """``rlkit``: A-nets:27-64 with A-ptu:17-26 (hidden W ~ U(+-1/sqrt(out)), b = 0.1; last layer
    U(+-3e-3)) and A-pol:45-63 (mean and log-std heads U(+-1e-3)); ``torch``: nn.Linear's init."""
    actor_lr: float = 1e-4
    """Policy Adam lr (A-README:42 --policy_lr=1e-4; A-launch:134, 166)."""
    critic_lr: float = 3e-4
    """Critic Adam lr (A-launch:135: qf_lr=3E-4)."""
    alpha_lr: float | None = None
    """Entropy-temperature Adam lr; None = actor_lr (A-cql:67-70: alpha_optimizer lr=policy_lr)."""
    alpha_prime_lr: float | None = None
    """Lagrange-multiplier Adam lr; None = critic_lr (A-cql:76-79: alpha_prime_optimizer lr=qf_lr)."""
    batch_size: int = 256
    """Minibatch size the Trainer samples (A-launch:129: batch_size=256)."""
    gamma: float = 0.99
    """Discount (A-launch:132: discount=0.99)."""
    tau: float = 5e-3
    """Polyak rate of the critic targets (A-launch:133: soft_target_tau=5e-3)."""
    min_q_weight: float = 5.0
    """Weight w of the CQL regulariser (A-README:43 --min_q_weight=5.0; A-launch:165, 175)."""
    num_random: int = 10
    """Actions per state from each of uniform, pi(.|s), pi(.|s') (A-launch:153: num_random=10)."""
    temperature: float = 1.0
    """Logsumexp temperature T (A-launch:144: temp=1.0)."""
    with_lagrange: bool = False
    """Lagrange version (A-README:42 --lagrange_thresh=-1.0, which A-launch:180-181 turns into with_lagrange=False)."""
    lagrange_thresh: float = 5.0
    """Threshold tau of the Lagrange version (A-launch:168: --lagrange_thresh default 5.0); used only with_lagrange."""
    policy_eval_start: int = 40_000
    """Behaviour-cloning warm-up updates of the policy (A-launch:164, 178: --policy_eval_start default 40000)."""
    policy_eval_fraction: float | None = None
    """The warm-up as a fraction of the run's budget: ``offshift train`` sets policy_eval_start =
    round(fraction * steps); an explicit policy_eval_start (--set) replaces it. None: a fixed count."""
    automatic_entropy_tuning: bool = True
    """Learn alpha towards target_entropy (A-launch:137: use_automatic_entropy_tuning=True); else alpha = 1."""
    target_entropy: float | None = None
    """None = -action_dim (A-cql:62-65: -np.prod(action_space.shape))."""
    deterministic_backup: bool = True
    """No entropy term in the TD target (A-launch:163, 174: --deterministic_backup default "True")."""
    compile: bool = False
    """Compile the whole update, losses, gradients, optimizer steps and target update, into one
    torch.compile graph (``CQL.update_in_graph``; the same results as eager to float tolerance)."""

    def __post_init__(self) -> None:
        C.check_hidden("actor_hidden", self.actor_hidden)
        C.check_hidden("critic_hidden", self.critic_hidden)
        for name in ("actor_lr", "critic_lr", "temperature"):
            C.check_positive(name, getattr(self, name))
        for name in ("alpha_lr", "alpha_prime_lr"):
            if getattr(self, name) is not None:
                C.check_positive(name, getattr(self, name))
        C.check_positive("min_q_weight", self.min_q_weight, allow_zero=True)
        C.check_int("batch_size", self.batch_size, minimum=1)
        C.check_int("num_random", self.num_random, minimum=1)
        C.check_int("policy_eval_start", self.policy_eval_start, minimum=0)
        if self.policy_eval_fraction is not None and not (
            isinstance(self.policy_eval_fraction, (int, float)) and not isinstance(self.policy_eval_fraction, bool)
            and 0.0 <= self.policy_eval_fraction < 1.0
        ):
            raise C.ConfigError(f"policy_eval_fraction must be in [0, 1) or None, got {self.policy_eval_fraction!r}")
        if self.network_init not in INIT_SCHEMES:
            raise C.ConfigError(f"network_init must be one of {', '.join(INIT_SCHEMES)}, got {self.network_init!r}")
        C.check_unit("gamma", self.gamma)
        C.check_unit("tau", self.tau, closed=True)
        if not math.isfinite(self.lagrange_thresh):
            raise C.ConfigError(f"lagrange_thresh must be finite, got {self.lagrange_thresh}")
        if self.target_entropy is not None and not math.isfinite(self.target_entropy):
            raise C.ConfigError(f"target_entropy must be finite or None, got {self.target_entropy}")
        for name in ("with_lagrange", "automatic_entropy_tuning", "deterministic_backup", "compile"):
            if not isinstance(getattr(self, name), bool):
                raise C.ConfigError(f"{name} must be a bool, got {getattr(self, name)!r}")


# What the reward-shifting authors ran (RS-README:37 on RS-launch), field by field; every
# field not named here is A-launch's, which RS-launch keeps (RS-launch differs from A-launch
# only by --conservative_factor and the 100,000-transition buffer: see the module docstring).
PAPER: dict[str, Any] = {
    "with_lagrange": True,  # RS-README:37 --lagrange_thresh=5.0 >= 0 keeps RS-launch:149 (RS-launch:182-183)
    "lagrange_thresh": 5.0,  # RS-README:37 --lagrange_thresh=5.0 (RS-launch:168, 180)
    "min_q_weight": 5.0,  # RS-README:37 --min_q_weight=5.0 (RS-launch:165, 176)
    "actor_lr": 1e-4,  # RS-README:37 --policy_lr=1e-4 (RS-launch:166, 177)
    "policy_eval_start": 40_000,  # not in RS-README:37: RS-launch:164 default 40000
    "deterministic_backup": True,  # not in RS-README:37: RS-launch:163 default "True"
    "network_init": "rlkit",  # RS-launch:35-59 builds rlkit's FlattenMlp / TanhGaussianPolicy
}

# The small preset's warm-up: the 40,000 BC updates of the paper are 8% of the 500k gradient
# steps at which the CQL README reports its results (A-README:46); a run of N updates warms
# up for 0.08*N. (A-launch:123-125 would train 3000 epochs x 1000 = 3M updates: 1.3%.)
SMALL_WARMUP_FRACTION = 0.08

PRESETS: dict[str, dict[str, Any]] = {
    "paper": PAPER,
    "cql-authors": {},  # Config(): A-README:41-43 on A-launch (Lagrange off, min_q_weight 5)
    # Small: the paper's configuration with 3x64 policy and critics (the paper's depth, 1/4
    # of its width: about 1/14 of its FLOPs per update) and the warm-up as a fraction of the budget.
    "small": {
        **PAPER,
        "actor_hidden": (64, 64, 64),
        "critic_hidden": (64, 64, 64),
        "policy_eval_fraction": SMALL_WARMUP_FRACTION,
    },
}


# -- pure loss helpers --------------------------------------------------------------------
def policy_terms(
    actor: C.TanhGaussianActor, critic: VectorizedMLP, obs: torch.Tensor, data_actions: torch.Tensor,
    eps: torch.Tensor, *, bc: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The policy at ``obs [B,O]`` with noise ``eps [B, 1+K, A]``.

    Returns ``(log_pi [M,B], value [M,B], samples [M,B,K,A], sample_log_pi [M,B,K], mean [M,B,A])``:
    ``log_pi`` of the reparameterised action ``a~`` (with gradient), ``value`` = min(Q1,Q2)(s, a~)
    through detached critic weights or, when ``bc``, log pi(dataset action | s); the K further
    samples (no gradient) are the CQL "current policy" actions.
    """
    m = actor.net.members
    mean, log_std = actor(obs.expand(m, -1, -1) if obs.dim() == 3 else obs[None].expand(m, -1, -1))  # [M, B, A]
    a_new, log_pi = C.tanh_gaussian_sample(mean, log_std, eps[:, 0], actor.max_action)  # [M,B,A], [M,B]
    if bc:
        value = C.tanh_gaussian_log_prob(mean, log_std, data_actions, actor.max_action)  # [M, B]
    else:
        value = C.twin_q(critic, obs[None], a_new, detach_params=True).min(0).values  # [M, B]
    with torch.no_grad():
        samples, sample_log_pi = C.tanh_gaussian_sample(
            mean.detach()[:, :, None], log_std.detach()[:, :, None], eps[:, 1:], actor.max_action
        )  # [M, B, K, A], [M, B, K]
    return log_pi, value, samples, sample_log_pi, mean


@torch.no_grad()
def next_policy_terms(
    actor: C.TanhGaussianActor, critic_target: VectorizedMLP, next_obs: torch.Tensor, eps: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The policy at ``next_obs`` with noise ``eps [B, 1+K, A]`` (no gradient anywhere).

    Returns ``(target_q [M,B], log_pi [M,B], samples [M,B,K,A], sample_log_pi [M,B,K])``:
    ``target_q = min(Q1', Q2')(s', a')`` of the first sample; the K further samples are the
    CQL "next policy" actions (scored at s, as in rlkit).
    """
    m = actor.net.members
    mean, log_std = actor(next_obs[None].expand(m, -1, -1))  # [M, B, A]
    a, log_pi = C.tanh_gaussian_sample(mean[:, :, None], log_std[:, :, None], eps, actor.max_action)
    target_q = C.twin_q(critic_target, next_obs[None], a[:, :, 0]).min(0).values  # [M, B]
    return target_q, log_pi[:, :, 0], a[:, :, 1:], log_pi[:, :, 1:]


def critic_terms(
    critic: VectorizedMLP, obs: torch.Tensor, data_actions: torch.Tensor, target: torch.Tensor,
    random_actions: torch.Tensor, random_log_density: float, curr_actions: torch.Tensor, curr_log_pi: torch.Tensor,
    next_actions: torch.Tensor, next_log_pi: torch.Tensor, *, temperature: float, gap_weight: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """``(td [2,M], gap [2,M], q_data [2,M,B], grads)``: every critic at every action, and the
    gradient of the critic loss ``sum_i td_i + gap_weight * gap_i`` (summed over members) with
    respect to ``critic``'s parameters, in ``critic.parameters()`` order.

    Rows per state: the dataset action, ``K`` uniform, ``K`` from pi(.|s), ``K`` from pi(.|s').
    ``gap = T*logsumexp((Q - log density)/T) - Q(s, a_data)``, batch-averaged (CQL(H), min_q_version 3).
    ``gap_weight [M]``: ``w`` (w*alpha' with the Lagrange version, alpha' held fixed).

    The gradient is written out instead of left to autograd: the loss is a sum over states,
    and a state's term needs only that state's 1+3K rows, so each cache-sized slice of the
    states (C.num_slices) runs its forward, its loss gradient and its backward while its
    activations are still in cache, and no activation outlives its slice.
    ``tests/test_cql.py`` checks the values and the gradient against autograd on a plain
    per-critic loop, and the reference update (tests/test_reference_cql.py) checks the parameters.
    """
    m, b, k, _ = curr_actions.shape
    acts = torch.cat(
        [
            data_actions[None, :, None].expand(m, b, 1, -1),
            random_actions[None].expand(m, b, k, -1),
            curr_actions,
            next_actions,
        ],
        dim=2,
    )  # [M, B, 1+3K, A]
    log_density = torch.cat(
        [
            torch.full((m, b, k), random_log_density, dtype=obs.dtype, device=obs.device),
            curr_log_pi,
            next_log_pi,
        ],
        dim=2,
    )  # [M, B, 3K]
    rows = acts.shape[2]
    obs_rows = obs[:, None, :].expand(b, rows, obs.shape[-1])  # [B, 1+3K, O]
    layers = list(critic.layers)
    assert isinstance(critic.activation, torch.nn.ReLU), "critic_terms back-propagates through ReLUs only"
    weights = [layer.weight.detach() for layer in layers]
    biases = [layer.bias.detach() for layer in layers]
    grad_w = [torch.zeros_like(w) for w in weights]
    grad_b = [torch.zeros_like(x) for x in biases]
    q_data, lse_all = [], []
    coef = (gap_weight / b)[None, :, None]  # [1, M, 1]: d(gap_weight * gap)/d(T*lse) per state
    width = max(layer.out_features for layer in layers)
    n = C.num_slices(b, 2 * m * rows * width * obs.element_size(), obs.device)
    with torch.no_grad():
        for o, a, ld, y in zip(obs_rows.chunk(n, 0), acts.chunk(n, 1), log_density.chunk(n, 1), target.chunk(n, 1)):
            s = o.shape[0]
            h = C.twin_input(o.reshape(1, s * rows, -1), a.reshape(m, s * rows, -1))  # [2M, s*rows, O+A]
            inputs = []
            for i, (w, bias) in enumerate(zip(weights, biases)):
                inputs.append(h)
                h = C.affine(bias, h, w)
                if i < len(layers) - 1:
                    h = h.relu_()
            q = h.view(2, m, s, rows)
            qd = q[..., 0]  # [2, M, s]
            z = (q[..., 1:] - ld[None]) / temperature  # [2, M, s, 3K]
            lse = temperature * torch.logsumexp(z, dim=-1)  # [2, M, s]
            q_data.append(qd)
            lse_all.append(lse)
            # dL/dQ: 2*(Q_data - y)/B - gap_weight/B at the data row, gap_weight*softmax/B at the sampled rows
            grad_data = (qd - y[None]).mul_(2.0 / b).sub_(coef)
            grad_q = torch.cat([grad_data[..., None], torch.softmax(z, dim=-1).mul_(coef[..., None])], dim=-1)
            g = grad_q.view(2 * m, s * rows, 1)
            for i in reversed(range(len(layers))):
                x = inputs[i]
                C.weight_grad_(grad_w[i], x, g)
                grad_b[i].add_(g.sum(1, keepdim=True))
                if i > 0:  # through the ReLU: x is its output, positive where it passed
                    g = torch.ops.aten.threshold_backward(C.input_grad(g, weights[i]), x, 0)
        q_all = torch.cat(q_data, dim=2)  # [2, M, B]
        gap = (torch.cat(lse_all, dim=2) - q_all).mean(-1)  # [2, M]
        td = (q_all - target[None]).pow(2).mean(-1)  # [2, M]
    grads = [t for pair in zip(grad_w, grad_b) for t in pair]
    return td, gap, q_all, grads


# -- the agent ----------------------------------------------------------------------------
class CQL:
    """M independent CQL(H) agents in one vectorized model (see the module docstring)."""

    def __init__(
        self, config: Config, spaces: Spaces, *, members: int, seed: int, device: torch.device,
        init_offsets: torch.Tensor | None, dtype: torch.dtype,
    ) -> None:
        cfg = self.config = config
        self.members = self.num_policies = members
        self.device, self.dtype = device, dtype
        self.obs_dim, self.act_dim = spaces.obs_dim, spaces.action_dim
        self.max_action = spaces.max_action
        o, a = self.obs_dim, self.act_dim

        self.actor = C.TanhGaussianActor(o, a, cfg.actor_hidden, members, seed=seed, max_action=self.max_action,
                                         init=cfg.network_init)
        self.critic = C.make_twin_critic(o + a, cfg.critic_hidden, members, seed=seed, init=cfg.network_init)
        self.actor.to(device=device, dtype=dtype)
        self.critic.to(device=device, dtype=dtype)
        C.add_init_offsets(self.critic, init_offsets)  # in the agent's dtype: no float32 rounding of -b/(1-gamma)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # log alpha and log alpha' start at 0 (cql.py: ptu.zeros(1)), one per member.
        self.log_alpha = torch.nn.Parameter(torch.zeros(members, device=device, dtype=dtype))
        self.log_alpha_prime = torch.nn.Parameter(torch.zeros(members, device=device, dtype=dtype))
        self.target_entropy = float(cfg.target_entropy if cfg.target_entropy is not None else -a)
        # uniform actions on [-max, max]^A: log density -A*log(2*max) (cql.py: log(0.5**A) for max=1)
        self.random_log_density = -a * math.log(2.0 * self.max_action)

        self.actor_optimizer = C.adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_optimizer = C.adam(self.critic.parameters(), cfg.critic_lr)
        self.alpha_optimizer = C.adam([self.log_alpha], cfg.alpha_lr or cfg.actor_lr)
        self.alpha_prime_optimizer = C.adam([self.log_alpha_prime], cfg.alpha_prime_lr or cfg.critic_lr)

        self.generator = C.seeded_generator(seed, C.STREAM_UPDATE, device)
        self.act_generator = C.seeded_generator(seed, C.STREAM_ACT, device)
        self.num_updates = 0

        self._in_graph = C.compile_whole(self.update_in_graph) if cfg.compile else None
        # update_in_graph's optimizers; a temperature's only where it steps (eager leaves the others' state empty)
        self._stepped_in_graph = (self.actor_optimizer, self.critic_optimizer,
                                  self.alpha_optimizer if cfg.automatic_entropy_tuning else None,
                                  self.alpha_prime_optimizer if cfg.with_lagrange else None)

    # -- training -----------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg, m = self.config, self.members
        cast = C.batch_cast(batch, self.dtype, self.device, m)
        b, k, g, a_dim, like = cast[0].shape[0], cfg.num_random, self.generator, self.act_dim, cast[0]
        # All noise of this update, [B, ...], shared by every member (common random numbers).
        eps_obs = C.randn((b, 1 + k, a_dim), g, like)  # a~ for the policy loss, then K CQL samples at s
        eps_next = C.randn((b, 1 + k, a_dim), g, like)  # a' for the target, then K CQL samples at s'
        random_actions = C.uniform((b, k, a_dim), -self.max_action, self.max_action, g, like)
        bc = self.num_updates < cfg.policy_eval_start  # rlkit counts from 1: one update's difference
        if self._in_graph is not None:
            adams = tuple(None if o is None else C.adam_tensors(o) for o in self._stepped_in_graph)
            metrics = self._in_graph(adams, bc, *cast, eps_obs, eps_next, random_actions)
        else:
            obs, actions, rewards, next_obs, not_done = C.batch_arrange(*cast)
            metrics = self._update_eager(bc, obs, actions, rewards, next_obs, not_done, eps_obs, eps_next,
                                         random_actions)
        self.num_updates += 1
        return metrics

    def _update_eager(
        self, bc: bool, obs: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
        not_done: torch.Tensor, eps_obs: torch.Tensor, eps_next: torch.Tensor, random_actions: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """Steps 1-4 with autograd and the torch optimizers."""
        cfg, m = self.config, self.members
        log_pi, value, curr_actions, curr_log_pi, mean = policy_terms(
            self.actor, self.critic, obs, actions, eps_obs, bc=bc
        )

        # 1. alpha (automatic entropy tuning)
        if cfg.automatic_entropy_tuning:
            alpha_loss = -(self.log_alpha * (log_pi.detach() + self.target_entropy).mean(-1))  # [M]
            self.alpha_optimizer.zero_grad(set_to_none=True)
            alpha_loss.sum().backward()
            self.alpha_optimizer.step()
            alpha = self.log_alpha.detach().exp()  # the alpha just updated, as in rlkit
        else:
            alpha_loss = torch.zeros(m, device=self.device, dtype=self.dtype)
            alpha = torch.ones(m, device=self.device, dtype=self.dtype)

        # 2. policy loss (its step follows rlkit: after every loss is built)
        actor_loss = (alpha[:, None] * log_pi - value).mean(-1)  # [M]

        # 3. critic losses
        alpha_prime = self.log_alpha_prime.exp().clamp(0.0, 1e6) if cfg.with_lagrange else None  # [M]
        target, td, gap, q_data, critic_grads = self._critic_terms(
            alpha, alpha_prime, obs, actions, rewards, next_obs, not_done, eps_next, random_actions, curr_actions,
            curr_log_pi,
        )
        cql = cfg.min_q_weight * gap  # [2, M]
        if alpha_prime is not None:
            alpha_prime_loss = -0.5 * (alpha_prime * (cql.detach() - cfg.lagrange_thresh).sum(0))  # [M]
            self.alpha_prime_optimizer.zero_grad(set_to_none=True)
            alpha_prime_loss.sum().backward()
            self.alpha_prime_optimizer.step()
            cql = self._lagrange_term(cql, alpha_prime)
        critic_loss = (td + cql).sum(0)  # [M]: L_1 + L_2 per member

        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.sum().backward()  # members are independent: the sum's gradient is each member's own
        self.actor_optimizer.step()

        self.critic_optimizer.zero_grad(set_to_none=True)
        for param, grad in zip(self.critic.parameters(), critic_grads, strict=True):
            param.grad = grad  # the gradient of critic_loss.sum(), from critic_terms
        self.critic_optimizer.step()

        self._soft_update_targets()  # 4. targets
        return self._metrics(bc, critic_loss, td, gap, cql, actor_loss, q_data, target, log_pi, alpha, alpha_loss,
                             alpha_prime)

    def _critic_terms(
        self, alpha: torch.Tensor, alpha_prime: torch.Tensor | None, obs: torch.Tensor, actions: torch.Tensor,
        rewards: torch.Tensor, next_obs: torch.Tensor, not_done: torch.Tensor, eps_next: torch.Tensor,
        random_actions: torch.Tensor, curr_actions: torch.Tensor, curr_log_pi: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """Step 3's ``(target [M,B], td, gap, q_data, gradients)`` (:func:`critic_terms`) at the
        update's starting parameters; ``alpha'`` (None: no Lagrange version) as it was before its step."""
        cfg = self.config
        with torch.no_grad():
            target_q, next_log_pi, next_actions, next_sample_log_pi = next_policy_terms(
                self.actor, self.critic_target, next_obs, eps_next
            )
            if not cfg.deterministic_backup:
                target_q = target_q - alpha[:, None] * next_log_pi
            target = rewards + not_done * cfg.gamma * target_q  # [M, B]
        gap_weight = torch.full((self.members,), cfg.min_q_weight, device=obs.device, dtype=obs.dtype)
        if alpha_prime is not None:
            gap_weight = gap_weight * alpha_prime.detach()  # the pre-step alpha', as in rlkit
        td, gap, q_data, grads = critic_terms(
            self.critic, obs, actions, target, random_actions, self.random_log_density,
            curr_actions, curr_log_pi, next_actions, next_sample_log_pi, temperature=cfg.temperature,
            gap_weight=gap_weight,
        )
        return target, td, gap, q_data, grads

    def _lagrange_term(self, cql: torch.Tensor, alpha_prime: torch.Tensor) -> torch.Tensor:
        """The Lagrange version's regulariser ``alpha'*(w*gap - tau)``, with the pre-step alpha' (as in rlkit)."""
        return alpha_prime.detach() * (cql - self.config.lagrange_thresh)

    def _soft_update_targets(self) -> None:
        soft_update(self.critic_target, self.critic, self.config.tau)

    @torch.no_grad()
    def update_in_graph(self, adams: Sequence[C.AdamTensors | None], bc: bool, *cast_and_noise: torch.Tensor,
                        ) -> dict[str, torch.Tensor]:
        """The whole update as one function of tensors, which ``compile=True`` compiles: from
        :func:`C.batch_cast`'s tensors and the noise ``(eps_obs, eps_next, random_actions)`` to
        the metrics. ``adams``: :func:`C.adam_tensors` of the actor's, the critic's, alpha's and
        alpha''s optimizers (None for a temperature the config does not learn).

        The losses are :meth:`_update_eager`'s. The policy's gradient comes from
        ``torch.func.vjp``, its cotangent holding the alpha just stepped (as in rlkit); the
        critic's from :func:`critic_terms`; the two temperatures' in closed form; every step is
        :func:`C.adam_step_`. Eager, it computes what the eager path computes to float
        tolerance (tests/test_reference_cql.py); only ``compile=True`` takes it."""
        cfg, m = self.config, self.members
        actor_adam, critic_adam, alpha_adam, alpha_prime_adam = adams
        assert actor_adam is not None and critic_adam is not None
        *cast, eps_obs, eps_next, random_actions = cast_and_noise
        obs, actions, rewards, next_obs, not_done = C.batch_arrange(*cast)
        b = obs.shape[0]

        def policy(ps: list[torch.Tensor]) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, ...]]:
            log_pi, value, samples, sample_log_pi, _ = policy_terms(
                self.actor.at(ps), self.critic, obs, actions, eps_obs, bc=bc
            )
            return (log_pi, value), (samples, sample_log_pi)

        (log_pi, value), policy_vjp, (curr_actions, curr_log_pi) = torch.func.vjp(  # type: ignore[misc]
            policy, actor_adam.params, has_aux=True
        )  # torch's stub omits has_aux's third value
        # 1. alpha: d/dlog_alpha of -(log_alpha * mean(log_pi + H)) is -mean(log_pi + H)
        if alpha_adam is not None:
            entropy_term = (log_pi + self.target_entropy).mean(-1)  # [M]
            alpha_loss = -(self.log_alpha * entropy_term)
            C.adam_step_(alpha_adam, [-entropy_term])
            alpha = self.log_alpha.exp()
        else:
            alpha_loss = torch.zeros(m, device=obs.device, dtype=obs.dtype)
            alpha = torch.ones(m, device=obs.device, dtype=obs.dtype)
        # 2. policy loss mean_b(alpha*log_pi - value): its cotangents alpha/B and -1/B
        actor_loss = (alpha[:, None] * log_pi - value).mean(-1)  # [M]
        (actor_grads,) = policy_vjp((alpha[:, None].expand(m, b) / b, torch.full_like(value, -1.0 / b)))
        # 3. critics
        alpha_prime = exp_alpha_prime = None
        if alpha_prime_adam is not None:
            exp_alpha_prime = self.log_alpha_prime.exp()
            alpha_prime = exp_alpha_prime.clamp(0.0, 1e6)  # [M], pre-step
        target, td, gap, q_data, critic_grads = self._critic_terms(
            alpha, alpha_prime, obs, actions, rewards, next_obs, not_done, eps_next, random_actions, curr_actions,
            curr_log_pi,
        )
        cql = cfg.min_q_weight * gap  # [2, M]
        if alpha_prime_adam is not None and alpha_prime is not None and exp_alpha_prime is not None:
            # d/dlog_alpha' of -alpha'*excess/2 with alpha' = clamp(exp(log_alpha'), 0, 1e6)
            excess = (cql - cfg.lagrange_thresh).sum(0)  # [M]
            grad = torch.where(exp_alpha_prime <= 1e6, -0.5 * excess * exp_alpha_prime, 0.0)
            C.adam_step_(alpha_prime_adam, [grad])
            cql = self._lagrange_term(cql, alpha_prime)
        critic_loss = (td + cql).sum(0)  # [M]
        C.adam_step_(actor_adam, actor_grads)
        C.adam_step_(critic_adam, critic_grads)
        self._soft_update_targets()  # 4. targets
        return self._metrics(bc, critic_loss, td, gap, cql, actor_loss, q_data, target, log_pi, alpha, alpha_loss,
                             alpha_prime)

    def _metrics(self, bc: bool, critic_loss: torch.Tensor, td: torch.Tensor, gap: torch.Tensor, cql: torch.Tensor,
                 actor_loss: torch.Tensor, q_data: torch.Tensor, target: torch.Tensor, log_pi: torch.Tensor,
                 alpha: torch.Tensor, alpha_loss: torch.Tensor, alpha_prime: torch.Tensor | None,
                 ) -> dict[str, torch.Tensor]:
        m = self.members
        metrics = {
            "critic_loss": critic_loss.detach() / 2,
            "td_loss": td.detach().mean(0),
            "cql_gap": gap.detach().mean(0),
            "cql_loss": cql.detach().mean(0),
            "actor_loss": actor_loss.detach(),
            "q_mean": q_data.detach().mean((0, 2)),
            "target_mean": target.mean(-1),
            "log_pi": log_pi.detach().mean(-1),
            "alpha": alpha,
            "alpha_loss": alpha_loss.detach(),
            "bc": torch.full((m,), float(bc), device=self.device, dtype=self.dtype),
        }
        if alpha_prime is not None:
            metrics["alpha_prime"] = alpha_prime.detach()
        return metrics

    # -- acting -------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, observations: torch.Tensor, *, explore: bool = False) -> torch.Tensor:
        """``[M, B, *obs] -> [M, B, A]``: ``max*tanh(mean)`` (rlkit MakeDeterministic), or a sample if ``explore``."""
        m, b = observations.shape[0], observations.shape[1]
        assert m == self.members, (observations.shape, self.members)
        obs = observations.to(self.device, self.dtype).reshape(m, b, -1)
        mean, log_std = self.actor(obs)
        if not explore:
            return self.max_action * torch.tanh(mean)
        eps = C.randn((b, self.act_dim), self.act_generator, obs)
        return C.tanh_gaussian_sample(mean, log_std, eps, self.max_action)[0]

    @torch.no_grad()
    def q_values(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``[2, M, B]``: both critics of every member at ``obs [M|1, B, O]``, ``actions [M, B, A]``."""
        obs = observations.to(self.device, self.dtype)
        return C.twin_q(self.critic, obs.reshape(obs.shape[0], obs.shape[1], -1), actions.to(self.device, self.dtype))

    # -- checkpointing ------------------------------------------------------------------
    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {
            "actor": self.actor_optimizer, "critic": self.critic_optimizer,
            "alpha": self.alpha_optimizer, "alpha_prime": self.alpha_prime_optimizer,
        }

    def _modules(self) -> dict[str, torch.nn.Module]:
        return {"actor": self.actor, "critic": self.critic, "critic_target": self.critic_target}

    def state_dict(self) -> dict[str, Any]:
        state = C.agent_state(self, "cql")
        state["log_alpha"] = self.log_alpha.detach().clone()
        state["log_alpha_prime"] = self.log_alpha_prime.detach().clone()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        C.load_agent_state(self, "cql", state)
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
            self.log_alpha_prime.copy_(state["log_alpha_prime"])


def make(
    config: Config, spaces: Spaces, *, members: int | None = None, seed: int = 0, device: str | torch.device = "cpu",
    init_offsets: torch.Tensor | None = None, dtype: torch.dtype | None = None,
) -> CQL:
    """Build ``members`` (None: 1) CQL agents; ``init_offsets [M]`` is added to every critic's output bias."""
    members = 1 if members is None else members
    C.check_make_args("cql", spaces, members, init_offsets)
    return CQL(config, spaces, members=members, seed=seed, device=torch.device(device),
               init_offsets=init_offsets, dtype=C.resolve_dtype(dtype))
