"""Vectorized networks: the leading dimension of every parameter is a member axis.

``VectorizedLinear`` holds weights ``[M, in, out]`` and computes all members with one
batched matmul (``baddbmm``), so an ensemble of K critics or a sweep of M shifted agents
costs one kernel per layer instead of a Python loop over modules.

Initialisation is per member from an explicit ``torch.Generator`` each, drawn exactly as
``torch.nn.Linear`` draws (Kaiming-uniform weights, fan-in uniform bias). Passing M
generators seeded alike gives M identical members -- what a paired shift sweep wants, so
that the shift is the only difference; seeding them differently gives an ensemble.

``init="rlkit"`` (opt-in) is the scheme of rlkit's ``Mlp`` as CQL's authors ran it
(aviralkumar2907/CQL ``d4rl/rlkit/torch/networks.py`` lines 27-64 and
``pytorch_util.py`` lines 17-26): hidden weights ``U(+-1/sqrt(size[0]))`` of the
``[out, in]`` weight -- ``fanin_init`` takes ``size[0]``, which for an ``nn.Linear`` weight is
the number of *outputs* -- hidden biases 0.1, and the last layer's weight and bias
``U(+-init_w)``. It is drawn from the same per-member generators, in the same layer order.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, cast, overload

import torch
from torch import nn


def stream_seed(seed: int, stream: int, member: int = 0) -> int:
    """The integer a generator is seeded with for one use (``stream``) of the run seed and one member."""
    return int(seed) * 1_000_003 + stream * 7_919 + member


def member_generators(seed: int, members: int, *, shared: bool, stream: int = 0) -> list[torch.Generator]:
    """One CPU generator per member. ``shared``: all seeded alike (identical members).

    ``stream`` separates independent uses of one run seed (actor vs critic, ...).
    """
    gens = []
    for m in range(members):
        g = torch.Generator()
        g.manual_seed(stream_seed(seed, stream, 0 if shared else m))
        gens.append(g)
    return gens


class VectorizedLinear(nn.Module):
    """``y[m] = x[m] @ W[m] + b[m]`` for every member m; x is ``[M, B, in]``."""

    def __init__(self, in_features: int, out_features: int, members: int) -> None:
        super().__init__()
        self.in_features, self.out_features, self.members = in_features, out_features, members
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))  # [M, in, out]
        self.bias = nn.Parameter(torch.empty(members, 1, out_features))  # [M, 1, out]

    @torch.no_grad()
    def reset_parameters(self, generators: Sequence[torch.Generator]) -> None:
        """Per-member init identical in distribution and draw order to ``nn.Linear``."""
        assert len(generators) == self.members
        bound_w = 1.0 / math.sqrt(self.in_features)  # kaiming_uniform_(a=sqrt(5)) on fan_in
        bound_b = 1.0 / math.sqrt(self.in_features)
        for m, g in enumerate(generators):
            # nn.Linear stores [out, in]; draw in that layout so the values match it.
            w = torch.empty(self.out_features, self.in_features).uniform_(-bound_w, bound_w, generator=g)
            b = torch.empty(self.out_features).uniform_(-bound_b, bound_b, generator=g)
            self.weight[m].copy_(w.T)
            self.bias[m, 0].copy_(b)

    @torch.no_grad()
    def reset_parameters_uniform(
        self, generators: Sequence[torch.Generator], weight_bound: float, bias: float | None = None,
        *, bias_bound: float | None = None,
    ) -> None:
        """Weights ``U(+-weight_bound)`` drawn in ``nn.Linear``'s ``[out, in]`` layout; biases
        the constant ``bias``, or ``U(+-bias_bound)`` drawn after the weight (one of the two)."""
        assert len(generators) == self.members
        assert (bias is None) != (bias_bound is None), "give a constant bias or a bias bound"
        for m, g in enumerate(generators):
            w = torch.empty(self.out_features, self.in_features).uniform_(-weight_bound, weight_bound, generator=g)
            self.weight[m].copy_(w.T)
            if bias_bound is not None:
                self.bias[m, 0].copy_(torch.empty(self.out_features).uniform_(-bias_bound, bias_bound, generator=g))
            else:
                assert bias is not None  # one of the two, asserted above
                self.bias[m].fill_(bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        assert x.dim() == 3 and x.shape[0] == self.members, (x.shape, self.members)
        return torch.baddbmm(self.bias, x, self.weight)  # [M, B, out]


class LinearStack(nn.ModuleList):
    """The ``nn.ModuleList`` of a :class:`VectorizedMLP`'s layers, typed: its items are
    :class:`VectorizedLinear` (``nn.ModuleList`` types them as any ``nn.Module``). Nothing
    else differs: the same modules, state-dict keys and slicing."""

    if TYPE_CHECKING:
        def __iter__(self) -> Iterator[VectorizedLinear]: ...

        @overload
        def __getitem__(self, idx: slice) -> LinearStack: ...

        @overload
        def __getitem__(self, idx: int) -> VectorizedLinear: ...

        def __getitem__(self, idx: int | slice) -> VectorizedLinear | LinearStack: ...


INIT_SCHEMES = ("torch", "rlkit")
RLKIT_HIDDEN_BIAS = 0.1  # rlkit Mlp b_init_value (networks.py line 31)


class VectorizedMLP(nn.Module):
    """An MLP per member: ``[M, B, in] -> [M, B, out]``, ReLU between layers.

    ``init``: ``"torch"`` (default, ``nn.Linear``'s draws) or ``"rlkit"`` (see the module
    docstring; ``init_w`` is the last layer's bound, rlkit's ``Mlp(init_w=...)``).
    """

    def __init__(
        self,
        in_features: int,
        hidden: Sequence[int],
        out_features: int,
        members: int,
        generators: Sequence[torch.Generator],
        *,
        activation: type[nn.Module] = nn.ReLU,
        init: str = "torch",
        init_w: float = 3e-3,
    ) -> None:
        super().__init__()
        if init not in INIT_SCHEMES:
            raise ValueError(f"init must be one of {', '.join(INIT_SCHEMES)}, got {init!r}")
        sizes = [in_features, *hidden, out_features]
        self.layers = LinearStack(VectorizedLinear(a, b, members) for a, b in zip(sizes[:-1], sizes[1:]))
        self.activation = activation()
        self.members = members
        for i, layer in enumerate(self.layers):
            if init == "torch":
                layer.reset_parameters(generators)
            elif i < len(self.layers) - 1:  # rlkit hidden layer: ptu.fanin_init(fc.weight), bias 0.1
                layer.reset_parameters_uniform(generators, 1.0 / math.sqrt(layer.out_features), RLKIT_HIDDEN_BIAS)
            else:  # rlkit last_fc: weight and bias U(-init_w, init_w)
                layer.reset_parameters_uniform(generators, init_w, bias_bound=init_w)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers[:-1]:
            x = self.activation(layer(x))
        return self.layers[-1](x)

    def at(self, tensors: Sequence[torch.Tensor]) -> VectorizedMLP:
        """This MLP evaluated at other parameter values: ``tensors`` in ``parameters()`` order
        (``[w0, b0, w1, b1, ...]``). What :func:`torch.func.grad` differentiates is a function of
        such tensors, not of the module's own parameters; the result carries exactly the
        attributes ``offshift.algos.common.mlp_forward`` reads (each layer's ``weight`` and
        ``bias``, ``activation``, ``members``), so every loss helper runs on it unchanged."""
        assert len(tensors) == 2 * len(self.layers), (len(tensors), len(self.layers))
        return cast(VectorizedMLP, _MLPAt(self, tensors))

    @torch.no_grad()
    def add_output_bias(self, offset: torch.Tensor | float) -> None:
        """Shift every member's output by ``offset`` (scalar or ``[M]``): an initialisation offset."""
        last = self.layers[-1]
        off = torch.as_tensor(offset, dtype=last.bias.dtype, device=last.bias.device).reshape(-1, 1, 1)
        last.bias.add_(off)


class _LayerAt:
    __slots__ = ("weight", "bias")

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        self.weight, self.bias = weight, bias


class _MLPAt:
    """See :meth:`VectorizedMLP.at`: a plain object, so that ``torch.compile`` traces it freely."""

    def __init__(self, mlp: VectorizedMLP, tensors: Sequence[torch.Tensor]) -> None:
        self.layers = [_LayerAt(tensors[2 * i], tensors[2 * i + 1]) for i in range(len(mlp.layers))]
        self.activation, self.members = mlp.activation, mlp.members


def expand_members(x: torch.Tensor, members: int) -> torch.Tensor:
    """``[B, ...] -> [M, B, ...]`` as a broadcast view (no copy)."""
    return x.unsqueeze(0).expand(members, *x.shape)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging ``target <- tau*source + (1-tau)*target`` with fused foreach ops."""
    t_params: list[torch.Tensor] = list(target.parameters())
    s_params: list[torch.Tensor] = list(source.parameters())
    torch._foreach_lerp_(t_params, s_params, tau)
