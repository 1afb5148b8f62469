"""Pieces every algorithm shares (BCQ, CQL, the TD3 family, DQN/RND).

* twin critics as one :class:`~offshift.nets.VectorizedMLP` with ``2*M`` members, laid out
  ``[Q1 of members 0..M-1, Q2 of members 0..M-1]`` so that ``q.view(2, M, rows)`` splits
  the twins without a copy;
* a tanh-squashed Gaussian actor with the rlkit/SAC log-std bounds and a numerically
  stable log-density;
* :func:`mlp_forward`, a functional forward that can use detached parameters (the actor's
  loss needs dQ/da, not dQ/dtheta: skipping the critic's weight gradients is free speed)
  and a slice of the member axis (BCQ's actor uses Q1 only);
* generators, optimizers, init offsets, state-dict helpers.

The contract every algorithm module keeps (the registry, :mod:`offshift.algos.registry`,
names the module): ``Config`` (frozen, kw-only, validated with the ``check_*`` helpers
below), ``PRESETS`` and ``make(config, spaces, *, members=None, seed=0, device="cpu",
init_offsets=None, dtype=None)``. The agent counts its updates in ``num_updates``, names its
optimizers ``<network>_optimizer``, draws its training noise from ``generator`` and lists
its networks, optimizers and generators for :func:`agent_state`.

Member axis and common random numbers: every member is built from generators seeded alike
(``member_generators(..., shared=True)``), and all noise an update needs is drawn once with
shape ``[B, ...]`` from the agent's own generator and broadcast over members. Member m of a
sweep therefore performs the same computation as the single run with the same seed.
"""

from __future__ import annotations

import dataclasses
import math
import types
import weakref
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, TypeVar, cast

import torch
import torch.nn.functional as F
from torch import nn

from offshift.algos.registry import Spaces
from offshift.buffer import Batch
from offshift.errors import ConfigError
from offshift.nets import VectorizedMLP, member_generators, stream_seed

# Streams separate the independent uses of one run seed (see member_generators).
STREAM_ACTOR = 1
STREAM_CRITIC_1 = 2
STREAM_CRITIC_2 = 3
STREAM_VAE = 4
STREAM_UPDATE = 101  # the agent's training noise: update (and exploration, for the online agents)
STREAM_ACT = 102  # the agent's noise in act(): evaluation never perturbs training
STREAM_SWITCH = 103  # the TD3 family's switch rule (which critic pair drives, which head acts)

# rlkit TanhGaussianPolicy (aviralkumar2907/CQL d4rl/rlkit/torch/sac/policies.py)
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
MEAN_MIN = -9.0  # used by rlkit only in log_prob of dataset actions (the BC warm-up)
MEAN_MAX = 9.0
ATANH_EPS = 1e-6  # rlkit's atanh clamps 1 +- x at 1e-6

F_ = TypeVar("F_", bound=Callable[..., Any])


# -- validation ---------------------------------------------------------------------------
def check_positive(name: str, value: float, *, allow_zero: bool = False) -> None:
    ok = value >= 0 if allow_zero else value > 0
    if not (isinstance(value, (int, float)) and math.isfinite(value) and ok):
        raise ConfigError(f"{name} must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")


def check_unit(name: str, value: float, *, closed: bool = False) -> None:
    ok = 0.0 <= value <= 1.0 if closed else 0.0 < value < 1.0
    if not (isinstance(value, (int, float)) and ok):
        raise ConfigError(f"{name} must be in {'[0, 1]' if closed else '(0, 1)'}, got {value!r}")


def check_hidden(name: str, hidden: Sequence[int]) -> None:
    if not isinstance(hidden, tuple) or not hidden or not all(isinstance(h, int) and h > 0 for h in hidden):
        raise ConfigError(f"{name} must be a non-empty tuple of positive ints, got {hidden!r}")


def check_int(name: str, value: int, *, minimum: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ConfigError(f"{name} must be an int >= {minimum}, got {value!r}")


def check_make_args(
    algo: str, spaces: Spaces, members: int, init_offsets: torch.Tensor | None, *,
    discrete: bool = False, symmetric: bool = True,
) -> None:
    """What every ``make()`` checks: the action space the algorithm needs (``discrete`` or a
    bounded Box, ``symmetric`` ``[-k, k]`` where its actor assumes it), ``members >= 1`` and
    ``init_offsets`` of shape ``[members]``."""
    if discrete and not spaces.discrete:
        raise ConfigError(f"{algo} needs a discrete action space; this one is continuous "
                          f"({spaces.action_dim}-dimensional)")
    if not discrete:
        if spaces.discrete:
            raise ConfigError(f"{algo} needs a continuous (Box) action space; this one has {spaces.action_dim} "
                              "discrete actions")
        if spaces.action_high is None or spaces.action_low is None:
            raise ConfigError(f"{algo} needs the action bounds (Spaces.action_low/action_high)")
        if symmetric and any(abs(lo + hi) > 1e-6 for lo, hi in zip(spaces.action_low, spaces.action_high)):
            raise ConfigError(f"{algo} assumes symmetric action bounds [-k, k], got "
                              f"{spaces.action_low}..{spaces.action_high}")
    check_int("members", members, minimum=1)
    if init_offsets is not None and tuple(torch.as_tensor(init_offsets).shape) != (members,):
        raise ConfigError(f"init_offsets must have shape [members]=[{members}], got {tuple(init_offsets.shape)}")


def resolve_members(algo: str, members: int | None, implied: int) -> int:
    """``make(members=...)``: None means the config's own count ``implied``; another count is refused."""
    if members is None:
        return implied
    if members != implied:
        raise ConfigError(f"'{algo}' has {implied} member(s) by its config (one per shift / critic pair); "
                          f"members={members} disagrees")
    return members


def resolve_dtype(dtype: torch.dtype | None) -> torch.dtype:
    """``make(dtype=None)``: torch's default dtype (float32 unless a caller changed it)."""
    return torch.get_default_dtype() if dtype is None else dtype


# -- randomness ---------------------------------------------------------------------------
def seeded_generator(seed: int, stream: int, device: torch.device) -> torch.Generator:
    """A generator on ``device`` for one use of the run seed (the seed member_generators gives member 0)."""
    g = torch.Generator(device=device)
    g.manual_seed(stream_seed(seed, stream))
    return g


def randn(shape: Sequence[int], g: torch.Generator, like: torch.Tensor) -> torch.Tensor:
    return torch.randn(tuple(shape), generator=g, device=like.device, dtype=like.dtype)


def uniform(shape: Sequence[int], low: float, high: float, g: torch.Generator, like: torch.Tensor) -> torch.Tensor:
    u = torch.rand(tuple(shape), generator=g, device=like.device, dtype=like.dtype)
    return u * (high - low) + low


# -- networks -----------------------------------------------------------------------------
def make_mlp(
    in_dim: int, hidden: Sequence[int], out_dim: int, members: int, *, seed: int, stream: int,
    init: str = "torch", init_w: float = 3e-3, shared: bool = True,
) -> VectorizedMLP:
    """``members`` MLPs drawn from one stream of the run seed.

    ``shared`` (default): identical members (shared seeding), member m equals the single run's
    network -- a paired shift sweep. Otherwise each member draws its own weights (an ensemble).
    ``init``/``init_w``: the scheme of :class:`~offshift.nets.VectorizedMLP` (default ``nn.Linear``'s).
    """
    gens = member_generators(seed, members, shared=shared, stream=stream)
    return VectorizedMLP(in_dim, hidden, out_dim, members, gens, init=init, init_w=init_w)


# rlkit's last-layer bounds (aviralkumar2907/CQL d4rl/rlkit/torch/networks.py line 27: Mlp
# init_w=3e-3 for the critics; sac/policies.py line 45: TanhGaussianPolicy init_w=1e-3).
RLKIT_CRITIC_INIT_W = 3e-3
RLKIT_POLICY_INIT_W = 1e-3


def make_twin_critic(
    in_dim: int, hidden: Sequence[int], members: int, *, seed: int, init: str = "torch",
    ensemble_stream: int | None = None,
) -> VectorizedMLP:
    """Q1 and Q2 of every member as one MLP with ``2*members`` members (Q1s first: member
    ``j*members + m`` is twin j of member m).

    Default: the members of a twin are seeded alike (a paired sweep), Q1 from
    ``STREAM_CRITIC_1``, Q2 from ``STREAM_CRITIC_2``. ``ensemble_stream``: all ``2*members``
    networks drawn independently from that one stream (an ensemble of critic pairs: the TD3
    family's K pairs).
    """
    if ensemble_stream is not None:
        gens = member_generators(seed, 2 * members, shared=False, stream=ensemble_stream)
    else:
        gens = member_generators(seed, members, shared=True, stream=STREAM_CRITIC_1)
        gens += member_generators(seed, members, shared=True, stream=STREAM_CRITIC_2)
    return VectorizedMLP(in_dim, hidden, 1, 2 * members, gens, init=init, init_w=RLKIT_CRITIC_INIT_W)


# A batched product with fewer output columns than this runs in a slow fallback of torch's CPU bmm
# instead of MKL (one thread, this host: [1, 1000, 128] @ [1, 128, N] 299 us at N = 3 and 96 us at
# N = 16; [6, 1000, 64] @ [6, 64, N] 659 us at N = 1, 234 us at N = 16). Inside a compiled graph
# (compile=True) :func:`affine` therefore pads such a layer's weights with zero columns to this width
# and drops the extra outputs: the same values up to rounding. Eager keeps the plain product, whose
# numbers the committed records hold. BCQ small, whole update compiled, paired in one process:
# +11-13 % at M = 1, +11-15 % at M = 6 (2026-12-23).
# A one-output layer (every critic's last) does better still as the row-wise dot product, which
# inductor fuses with the ReLU before it into one pass over the activations ([12, 1000, 64] with
# its ReLU: 144 us, against 599 padded): paired in one process, compiled, 2026-12-24: BCQ small
# +7 % at M = 1 and +13 % at M = 6, TD3 and RRS K=3 (Hopper) +6.6 % and +6.5 %, CQL small
# level (1.00 at M = 1, 0.98 at M = 6). Its weight gradient as the matching column sum was
# slower in CQL's sliced backward (0.90 at M = 6), so :func:`weight_grad_` keeps the padding; so
# does a layer of a few outputs, whose dot products were slower than the padded product
# ([6, 1000, 64] to 3 outputs: 610 us against 338).
MKL_MIN_COLUMNS = 16


def _narrow_pad(out: int) -> tuple[int, int] | None:
    """The zero columns (``F.pad`` widths) that bring a product of ``out`` columns to
    :data:`MKL_MIN_COLUMNS` inside a compiled graph; None outside one or for a wide product."""
    if out < MKL_MIN_COLUMNS and torch.compiler.is_compiling():
        return (0, MKL_MIN_COLUMNS - out)
    return None


def affine(b: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``baddbmm(b, x, w)``: ``[M, R, in] @ [M, in, out] + b``. Inside a compiled graph a
    one-output layer is the row-wise dot product, and a layer of fewer than
    :data:`MKL_MIN_COLUMNS` outputs the product padded to that width (see there)."""
    out = w.shape[-1]
    pad = _narrow_pad(out)
    if pad is not None and out == 1:
        return (x * w.mT).sum(-1, keepdim=True) + b
    if pad is not None:
        return torch.baddbmm(F.pad(b, pad), x, F.pad(w, pad))[..., :out]
    return torch.baddbmm(b, x, w)


def mlp_forward(
    mlp: VectorizedMLP, x: torch.Tensor, *, detach_params: bool = False, members: slice | torch.Tensor | None = None
) -> torch.Tensor:
    """``mlp(x)``, optionally with detached parameters and/or some members (a slice of the member
    axis, or an index tensor: one compiled graph serves every index).

    Detached parameters let a loss take gradients w.r.t. the *input* only (the actor's
    dQ/da) without autograd computing every critic weight gradient that would be thrown away.
    """
    return _layers_forward(mlp, x, 0, detach_params=detach_params, members=members)


def _layers_forward(
    mlp: VectorizedMLP, x: torch.Tensor, start: int, *, detach_params: bool = False,
    members: slice | torch.Tensor | None = None,
) -> torch.Tensor:
    """:func:`mlp_forward` from layer ``start`` on, ``x`` the input of that layer."""
    n = len(mlp.layers)
    w: torch.Tensor
    b: torch.Tensor
    for i in range(start, n):
        layer = mlp.layers[i]
        w, b = layer.weight, layer.bias
        if members is not None:
            w, b = w[members], b[members]
        if detach_params:
            w, b = w.detach(), b.detach()
        x = affine(b, x, w)
        if i < n - 1:
            x = _activate(mlp, x)
    return x


def _activate(mlp: VectorizedMLP, x: torch.Tensor) -> torch.Tensor:
    """The hidden activation of ``mlp`` on a layer's fresh output ``x``. A ReLU runs in place:
    baddbmm's backward does not need its output, and a fresh [M, R, h] buffer per activation
    costs more than the ReLU itself on CPU."""
    return torch.relu_(x) if isinstance(mlp.activation, nn.ReLU) else mlp.activation(x)


# The most columns of a repeated input's per-row part that :func:`mlp_forward_repeated` takes as
# multiply-adds inside a compiled graph (an action, a VAE latent); a wider part is a product.
REPEATED_POINTWISE_COLUMNS = 16


def mlp_forward_repeated(mlp: VectorizedMLP, state: torch.Tensor, other: torch.Tensor, repeat: int) -> torch.Tensor:
    """``mlp(cat([state', other], -1))`` -> ``[M, B*repeat, out]`` (M = ``mlp.members``), where
    ``state [1|M, B, S]`` holds one row per state and ``state'`` repeats each of them ``repeat``
    times to line up with ``other [1|M, B*repeat, X]`` (a state's sampled actions or latents).

    Eager it is exactly that concatenation and :func:`mlp_forward`. Inside a compiled graph the
    first layer takes the state's columns once per state (``B`` rows, not ``B*repeat``) and the
    other columns as ``X`` multiply-adds, which inductor fuses with the broadcast sum, the bias
    and the ReLU: the same sum in another order, without the concatenated copy (BCQ small's
    target critic at M = 6, [12, 1000, 14] to 64 with its ReLU: 275 us against 562)."""
    m, (ms, b, s) = mlp.members, state.shape
    if not torch.compiler.is_compiling() or repeat == 1 or other.shape[-1] > REPEATED_POINTWISE_COLUMNS:
        rows = state[:, :, None, :].expand(ms, b, repeat, s).reshape(ms, b * repeat, s)
        return mlp_forward(mlp, torch.cat([rows.expand(m, -1, -1), other.expand(m, -1, -1)], -1))
    first = mlp.layers[0]
    w, bias = first.weight, first.bias  # [M, S+X, h], [M, 1, h]
    per_state = torch.matmul(state, w[:, :s]) + bias  # [M, B, h]
    h = per_state[:, :, None, :]  # [M, B, 1, h]
    x = other.reshape(other.shape[0], b, repeat, -1)
    for j in range(other.shape[-1]):
        h = h + x[..., j, None] * w[:, None, None, s + j, :]  # [M, B, repeat, h]
    h = h.reshape(m, b * repeat, -1)
    if len(mlp.layers) == 1:
        return h
    return _layers_forward(mlp, _activate(mlp, h), 1)


def weight_grad_(acc: torch.Tensor, x: torch.Tensor, grad_out: torch.Tensor) -> torch.Tensor:
    """``acc += x.mT @ grad_out`` (``[M, in, out]``): a layer's weight gradient, accumulated. Inside
    a compiled graph a layer with fewer than :data:`MKL_MIN_COLUMNS` outputs takes the product
    with ``grad_out`` padded by zero columns (the slow fallback otherwise, as in :func:`affine`)."""
    out = grad_out.shape[-1]
    pad = _narrow_pad(out)
    if pad is not None:
        return acc.add_(torch.bmm(x.mT, F.pad(grad_out, pad))[..., :out])
    return acc.baddbmm_(x.mT, grad_out)


def input_grad(grad_out: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``grad_out [M, R, out] @ weight[M, in, out].mT``: a layer's gradient with respect to its input.

    A one-output layer (every critic's last) makes this a rank-1 outer product, which torch's CPU
    bmm runs in its slow small-N fallback (see :data:`MKL_MIN_COLUMNS`), about 10x slower than the
    broadcast product (1984 rows x 64, M = 2: 335 against 30 us); with a single term per element
    the two are the same numbers bit for bit (``tests/test_cql.py``)."""
    if weight.shape[-1] == 1:
        return grad_out * weight.mT
    return torch.bmm(grad_out, weight.mT)


def twin_input(obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``obs [M or 1, R, O]`` and ``actions [M, R, A]`` -> critic input ``[2M, R, O+A]``."""
    m = actions.shape[0]
    x = torch.cat([obs.expand(m, -1, -1), actions], dim=-1)  # [M, R, O+A]
    return torch.cat([x, x], dim=0)  # [2M, R, O+A]: Q1 and Q2 see the same rows


def twin_q(critic: VectorizedMLP, obs: torch.Tensor, actions: torch.Tensor, *, repeat: int = 1,
           **kw: Any) -> torch.Tensor:
    """``[2, M, R]``: both critics of every member at the same (state, action) rows, one forward.
    ``repeat > 1``: ``obs [1, R/repeat, O]`` holds each state once for its ``repeat`` consecutive
    action rows (:func:`mlp_forward_repeated`)."""
    m, r = actions.shape[0], actions.shape[1]
    if repeat > 1:
        assert not kw, "twin_q(repeat > 1) takes the critic's own parameters, all members"
        return mlp_forward_repeated(critic, obs, torch.cat([actions, actions], 0), repeat).view(2, m, r)
    return mlp_forward(critic, twin_input(obs, actions), **kw).view(2, m, r)


# On CPU a [2M, rows, hidden] activation far larger than the caches makes every elementwise
# pass (ReLU, its backward, bias copies) memory-bound; evaluating the rows in slices of about
# this many bytes per activation is measurably faster (the results are the same rows). With
# the critic's backward run slice by slice right after its forward (cql.critic_terms), CQL
# small, updates per CPU-second, alternated in one process (load ~3, 2026-12-17):
# 256 KiB 59.0 / 512 KiB 61.8 / 1 MiB 62.0 / 2 MiB 56.9 at M = 1, 10.1 / 11.2 / 11.6 / 11.6 at
# M = 6, 5.1 / 5.5 / 5.8 / 5.9 at M = 12 (`benchmarks/bench_offline.py --slices 256,512,1024,2048
# --members 12`, which times M = 1 and 12, and again with `--members 6`). (Before, with
# autograd's backward after every slice's forward, 512 KiB was best.)
CPU_SLICE_BYTES = 1 << 20


# Inside a compiled graph every slice is its own block of ops (torch.compile unrolls the loop),
# and the cold compile grows with their number: CQL small, compile=True, one core, 2026-12-23:
# 72-80 s at M = 2 (8 slices), 186-210 s at M = 6 (24); at the paper preset and M = 6 (93
# slices) the C++ compiler alone was still running after 18 CPU-minutes. So a graph cuts its rows into
# at most this many slices, larger ones where the activations are bigger (CQL paper M = 6:
# 24 of ~4 MiB).
GRAPH_MAX_SLICES = 24


def num_slices(rows: int, bytes_per_row: int, device: torch.device) -> int:
    """How many slices to cut ``rows`` into on CPU (always 1 on accelerators; at most
    :data:`GRAPH_MAX_SLICES` inside a compiled graph)."""
    if device.type != "cpu":
        return 1
    n = max(1, min(rows, math.ceil(rows * bytes_per_row / CPU_SLICE_BYTES)))
    return min(n, GRAPH_MAX_SLICES) if torch.compiler.is_compiling() else n


def add_init_offsets(critic: VectorizedMLP, init_offsets: torch.Tensor | None) -> None:
    """Add ``init_offsets[m]`` to the output bias of both critics of member m."""
    if init_offsets is None:
        return
    off = torch.as_tensor(init_offsets, dtype=torch.float64).reshape(-1)
    critic.add_output_bias(torch.cat([off, off]).to(critic.layers[-1].bias.dtype))


class TanhGaussianActor(nn.Module):
    """``obs [M, B, O] -> (mean, log_std) [M, B, A]``; actions ``max_action * tanh(u)``, u ~ N(mean, std).

    rlkit's TanhGaussianPolicy has a shared trunk with a mean head and a log-std head;
    one output layer of width ``2A`` is the same function class (columns ``[:A]`` are rlkit's
    ``last_fc``, ``[A:]`` its ``last_fc_log_std``). With ``init="rlkit"`` both heads are drawn
    ``U(+-1e-3)`` as in rlkit (policies.py lines 45-63), the trunk as rlkit's Mlp; the
    default draws the whole layer as ``nn.Linear`` does. log_std is clamped to [-5, 2] as in rlkit.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: Sequence[int], members: int, *, seed: int, max_action: float,
        init: str = "torch",
    ):
        super().__init__()
        self.net = make_mlp(obs_dim, hidden, 2 * act_dim, members, seed=seed, stream=STREAM_ACTOR,
                            init=init, init_w=RLKIT_POLICY_INIT_W)
        self.act_dim = act_dim
        self.max_action = float(max_action)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = mlp_forward(self.net, obs)
        mean, log_std = out.split(self.act_dim, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def at(self, tensors: Sequence[torch.Tensor]) -> TanhGaussianActor:
        """This policy at other parameter values (``tensors`` in ``parameters()`` order), as
        :meth:`VectorizedMLP.at`: what ``torch.func`` differentiates in a whole-update graph."""
        return cast(TanhGaussianActor, _ActorAt(self.net.at(tensors), self.act_dim, self.max_action))


class _ActorAt:
    """See :meth:`TanhGaussianActor.at`: a plain object with the attributes its forward reads."""

    def __init__(self, net: VectorizedMLP, act_dim: int, max_action: float) -> None:
        self.net, self.act_dim, self.max_action = net, act_dim, max_action

    def __call__(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return TanhGaussianActor.forward(self, obs)  # type: ignore[arg-type]


def log_one_minus_tanh_sq(u: torch.Tensor) -> torch.Tensor:
    """``log(1 - tanh(u)^2)`` computed stably (rlkit uses ``log(1 - tanh^2 + 1e-6)``)."""
    return 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))


def tanh_gaussian_sample(
    mean: torch.Tensor, log_std: torch.Tensor, eps: torch.Tensor, max_action: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised sample ``a = max*tanh(mean + std*eps)`` and ``log pi(a)`` summed over A.

    ``mean, log_std`` broadcast against ``eps`` (e.g. ``[M, B, 1, A]`` with ``[B, K, A]``);
    the log-density of the Gaussian at ``mean + std*eps`` is ``-eps^2/2 - log_std - log(2pi)/2``
    in value and in gradient.
    """
    u = mean + log_std.exp() * eps
    log_prob = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_prob = log_prob - log_one_minus_tanh_sq(u) - math.log(max_action)
    return max_action * torch.tanh(u), log_prob.sum(-1)


def tanh_gaussian_log_prob(
    mean: torch.Tensor, log_std: torch.Tensor, actions: torch.Tensor, max_action: float
) -> torch.Tensor:
    """``log pi(actions)`` for given (dataset) actions, as rlkit's ``log_prob`` (atanh clamp, mean clamp)."""
    x = (actions / max_action).clamp(-1.0 + ATANH_EPS, 1.0 - ATANH_EPS)
    u = torch.atanh(x)
    mean = mean.clamp(MEAN_MIN, MEAN_MAX)
    z = (u - mean) * torch.exp(-log_std)
    log_prob = -0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_prob = log_prob - log_one_minus_tanh_sq(u) - math.log(max_action)
    return log_prob.sum(-1)


# -- optimisation -------------------------------------------------------------------------
def adam(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Adam:
    """Adam over stacked member weights: elementwise, so it equals one Adam per member.

    ``foreach``, not ``fused``: torch's fused CPU kernel steps a tensor's vectorised body and
    its scalar tail with different rounding, so the members whose parameters fall in the last
    ``numel % width`` elements drifted apart from identical ones within a few updates
    (tests/test_member_invariance.py; BCQ small with 5 identical members split at update 6).
    The foreach ops round every element alike. A checkpoint written by a fused optimizer
    resumes fused (torch restores the flag with the state), so a run finishes as it began. No
    gradient-norm clipping anywhere: a global norm would couple the members.
    """
    return torch.optim.Adam(list(params), lr=lr, foreach=True)


@dataclasses.dataclass(frozen=True)
class AdamTensors:
    """One torch Adam's parameters and state as flat lists, and its hyper-parameters."""

    params: list[torch.Tensor]
    exp_avgs: list[torch.Tensor]
    exp_avg_sqs: list[torch.Tensor]
    steps: list[torch.Tensor]
    lr: float
    beta1: float
    beta2: float
    eps: float


# optimizer -> (its state dict object, its group dict, (lr, betas, eps), the tensors): see adam_tensors
_ADAM_TENSORS: weakref.WeakKeyDictionary[torch.optim.Optimizer, tuple[Any, Any, tuple[Any, ...], AdamTensors]] = (
    weakref.WeakKeyDictionary()
)


def adam_tensors(optimizer: torch.optim.Adam) -> AdamTensors:
    """The state :func:`adam_step_` updates in place: ``optimizer``'s own tensors, so that its
    ``state_dict`` (a checkpoint) is the same whichever path stepped it. A state not made yet is
    made as torch's Adam makes it at its first step (``torch/optim/adam.py`` ``_init_group``:
    ``step`` a 0-dim tensor of the default float dtype, both moments zeros like the parameter).

    Called once per update, outside the compiled graph. The lists are built once per optimizer
    and kept while its ``state`` and group are the same objects with the same hyper-parameters:
    ``Optimizer.load_state_dict`` (a resumed checkpoint) replaces both objects, so the next call
    reads the loaded tensors (20 us an update saved for BCQ's three optimizers)."""
    if len(optimizer.param_groups) != 1:
        raise ValueError("adam_tensors takes an optimizer of one parameter group")
    group = optimizer.param_groups[0]
    hyper = (group["lr"], group["betas"], group["eps"])
    hit = _ADAM_TENSORS.get(optimizer)
    if (hit is not None and hit[0] is optimizer.state and hit[1] is group and hit[2] == hyper
            and len(optimizer.state) == len(hit[3].params)):
        return hit[3]
    plain = dict(weight_decay=0.0, amsgrad=False, maximize=False, capturable=False, differentiable=False)
    if any(group.get(k) != v for k, v in plain.items()) or group.get("fused"):
        raise ValueError(f"adam_tensors implements plain Adam ({plain}, not fused); got {group}")
    params: list[torch.Tensor] = list(group["params"])
    step_dtype = torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32
    for p in params:
        st = optimizer.state[p]
        if not st:
            st["step"] = torch.tensor(0.0, dtype=step_dtype)
            st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
    states = [optimizer.state[p] for p in params]
    beta1, beta2 = group["betas"]
    out = AdamTensors(params, [st["exp_avg"] for st in states], [st["exp_avg_sq"] for st in states],
                      [st["step"] for st in states], float(group["lr"]), float(beta1), float(beta2),
                      float(group["eps"]))
    _ADAM_TENSORS[optimizer] = (optimizer.state, group, hyper, out)
    return out


@torch.no_grad()
def adam_step_(adam: AdamTensors, grads: Sequence[torch.Tensor]) -> None:
    """One Adam step in place, the arithmetic of torch's foreach Adam (``torch/optim/adam.py``
    ``_multi_tensor_adam``, ``capturable=False``) op for op; only its bias corrections come
    from the step tensor in float64 instead of a Python float, so that no value leaves a
    ``torch.compile(fullgraph=True)`` graph. Tested against ``torch.optim.Adam``."""
    torch._foreach_add_(adam.steps, 1)
    torch._foreach_lerp_(adam.exp_avgs, list(grads), 1 - adam.beta1)
    torch._foreach_mul_(adam.exp_avg_sqs, adam.beta2)
    torch._foreach_addcmul_(adam.exp_avg_sqs, list(grads), list(grads), 1 - adam.beta2)
    # beta^step for every parameter at once, as one concatenated buffer: inductor computes a
    # cat once, where it would inline a scalar pow into every element of every parameter's
    # loop (a 140k-parameter group: 750 us a step instead of 270, measured on this machine)
    t = torch.stack(adam.steps).to(torch.float64)
    powers = torch.cat([adam.beta1 ** t, adam.beta2 ** t])
    n = len(adam.params)
    for i, (p, m, v) in enumerate(zip(adam.params, adam.exp_avgs, adam.exp_avg_sqs, strict=True)):
        step_size = (adam.lr / (1 - powers[i])).to(p.dtype)
        bias_correction2_sqrt = (1 - powers[n + i]).sqrt().to(p.dtype)
        p.sub_(step_size * (m / (v.sqrt() / bias_correction2_sqrt + adam.eps)))


def compile_whole(fn: F_) -> F_:
    """``torch.compile`` over a whole update (losses, gradients, optimizer steps, targets):
    ``fullgraph=True``, so a graph break is an error instead of a silent slow path, and
    inductor's C++ wrapper, which calls the graph's kernels without a Python line each.

    Dynamo keeps its compiled graphs per code object, at most ``recompile_limit`` (8) of them,
    and an update method under ``@torch.no_grad()`` enters through torch's one shared wrapper
    frame: every agent of every algorithm in a process would share those 8 entries, and with
    ``fullgraph`` the ninth graph (a sweep worker's fifth TD3 configuration) is an error. So each
    call compiles a function with a code object of its own: an agent's graphs are its own."""

    def update(*args: Any, **kwargs: Any) -> Any:
        return fn(*args, **kwargs)

    own = types.FunctionType(update.__code__.replace(), update.__globals__, getattr(fn, "__name__", "update"),
                             update.__defaults__, update.__closure__)
    return torch.compile(own, fullgraph=True, dynamic=False, options={"cpp_wrapper": True})  # type: ignore[return-value]


def batch_cast(
    batch: Batch, dtype: torch.dtype, device: torch.device, members: int, *, action_dtype: torch.dtype | None = None
) -> tuple[torch.Tensor, ...]:
    """``batch``'s ``(observations, actions, rewards [B, M], next_observations, terminations)`` in
    the agent's dtype and on its device, as stored otherwise; :func:`batch_arrange` lays them out.

    ``action_dtype``: the actions' dtype when it is not the agent's (discrete actions: ``torch.long``).
    """
    rewards = batch.rewards
    if rewards.dim() != 2 or rewards.shape[1] != members:
        raise ValueError(f"Batch.rewards must be [B, members]=[B, {members}], got {tuple(rewards.shape)}")

    def cast(t: torch.Tensor, to: torch.dtype = dtype) -> torch.Tensor:
        return t.to(device=device, dtype=to, non_blocking=True)

    return (cast(batch.observations), cast(batch.actions, action_dtype or dtype), cast(rewards),
            cast(batch.next_observations), cast(batch.terminations))


def batch_arrange(
    observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor, next_observations: torch.Tensor,
    terminations: torch.Tensor,
) -> tuple[torch.Tensor, ...]:
    """``(obs [B,O], actions, rewards [M,B], next_obs [B,O], not_done [B])`` from :func:`batch_cast`'s
    tensors: the arithmetic part, which a compiled update does inside its graph."""
    b = observations.shape[0]
    return (observations.reshape(b, -1), actions, rewards.T, next_observations.reshape(b, -1),
            1.0 - terminations)


def batch_tensors(
    batch: Batch, dtype: torch.dtype, device: torch.device, members: int, *, action_dtype: torch.dtype | None = None
) -> tuple[torch.Tensor, ...]:
    """``(obs [B,O], actions [B,A] or [B], rewards [M,B], next_obs [B,O], not_done [B])`` in the agent's dtype."""
    return batch_arrange(*batch_cast(batch, dtype, device, members, action_dtype=action_dtype))


def maybe_compile(fn: F_, enabled: bool) -> F_:
    """``torch.compile(fn)`` when enabled (tested against eager to float tolerance)."""
    if not enabled:
        return fn
    return torch.compile(fn, dynamic=False)  # type: ignore[return-value]


def config_state(config: Any) -> dict[str, Any]:
    """A config dataclass as plain values (tuples as lists), for a state dict loaded with ``weights_only``."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}


def check_state_owner(state: Mapping[str, Any], algo: str, members: int) -> None:
    """Refuse a state dict written by another algorithm or member count, or in an older layout."""
    if "algo" not in state:
        raise ValueError(f"the {algo} agent state has an older layout (no owner fields: written before the "
                         "algorithms shared one state format); resume it with the offshift version that wrote it")
    if state.get("algo") != algo or state.get("members") != members:
        raise ValueError(f"state is for algo={state.get('algo')!r} members={state.get('members')}, "
                         f"not {algo} members={members}")


def _generators(agent: Any) -> dict[str, torch.Generator]:
    """``agent._generators()`` where the agent lists its own, else ``generator`` and ``act_generator``."""
    listed = getattr(agent, "_generators", None)
    if listed is not None:
        return dict(listed())
    return {"generator": agent.generator, "act_generator": agent.act_generator}


def agent_state(agent: Any, algo: str) -> dict[str, Any]:
    """The state every agent shares: owner, config, ``agent._modules()``, ``agent._optimizers()``,
    its generators (each under its own name) and the update count ``num_updates``. An agent
    adds what only it has (CQL's log-alphas, the TD3 family's switch state) to the result."""
    state = {
        "algo": algo,
        "members": agent.members,
        "config": config_state(agent.config),
        "modules": {k: v.state_dict() for k, v in agent._modules().items()},
        "optimizers": {k: v.state_dict() for k, v in agent._optimizers().items()},
    }
    state.update({k: generator_state(g) for k, g in _generators(agent).items()})
    state["num_updates"] = agent.num_updates
    return state


def load_agent_state(agent: Any, algo: str, state: Mapping[str, Any]) -> None:
    """Inverse of :func:`agent_state`: refuses (``ValueError``) another algorithm's or member
    count's state, and a state of an older layout (``KeyError``; the Trainer turns both into a
    :class:`~offshift.errors.CheckpointError` naming the file)."""
    check_state_owner(state, algo, agent.members)
    for k, mod in agent._modules().items():
        mod.load_state_dict(state["modules"][k])
    for k, opt in agent._optimizers().items():
        opt.load_state_dict(state["optimizers"][k])
    for k, g in _generators(agent).items():
        set_generator_state(g, state[k])
    agent.num_updates = int(state["num_updates"])


def generator_state(g: torch.Generator) -> torch.Tensor:
    return g.get_state().clone()


def set_generator_state(g: torch.Generator, state: torch.Tensor) -> None:
    g.set_state(state.to("cpu", torch.uint8))
