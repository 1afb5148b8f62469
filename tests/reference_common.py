"""Plain-torch pieces of the reference updates (tests/test_reference_*.py).

The references are written in the authors' structure -- one ``nn.Linear`` per layer and
per member, their own loops, their own ``torch.optim.Adam`` -- and import nothing from
offshift's helpers. Only three things cross the line, and only here:

* :func:`linear_from` copies member ``m`` of one of offshift's vectorized layers
  (weight ``[M, in, out]``, bias ``[M, 1, out]``) into a fresh ``nn.Linear``
  (weight ``[out, in]``), optionally a slice of its output columns;
* :func:`clone_generator` gives the reference a generator in the state offshift's was
  in before the update, so both draw the same noise if they draw in the same order and
  shapes (each test says which order it relies on);
* :class:`Pairs` lists (offshift tensor view, reference parameter) pairs and compares
  the parameters and the Adam moments of both sides.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import nn

ATOL = 1e-6
"""The issue's tolerance on every parameter after 1 and after 10 updates (float64)."""


def linear_from(layer: nn.Module, m: int, cols: slice = slice(None)) -> nn.Linear:
    """Member ``m`` of a vectorized layer (``weight [M, in, out]``) as an ``nn.Linear`` of its dtype."""
    w = layer.weight.detach()[m][:, cols]  # [in, out']
    b = layer.bias.detach()[m, 0][cols]  # [out']
    lin = nn.Linear(w.shape[0], w.shape[1]).to(w.dtype)
    with torch.no_grad():
        lin.weight.copy_(w.T)
        lin.bias.copy_(b)
    return lin


def clone_generator(g: torch.Generator) -> torch.Generator:
    """A new CPU generator in ``g``'s current state."""
    out = torch.Generator()
    out.set_state(g.get_state().clone())
    return out


View = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class Pairs:
    """Which slice of which offshift parameter each reference parameter mirrors."""

    items: list[tuple[str, torch.Tensor, View, torch.Tensor]] = field(default_factory=list)

    def add_linear(self, name: str, layer: nn.Module, m: int, ref: nn.Linear, cols: slice = slice(None)) -> None:
        """``ref`` mirrors member ``m`` (output columns ``cols``) of the vectorized ``layer``."""
        self.items.append((f"{name}.weight", layer.weight, lambda t, m=m, c=cols: t[m][:, c].T, ref.weight))
        self.items.append((f"{name}.bias", layer.bias, lambda t, m=m, c=cols: t[m, 0][c], ref.bias))

    def assert_params_close(self, when: str, atol: float = ATOL) -> None:
        for name, ours, view, ref in self.items:
            diff = (view(ours.detach()) - ref.detach()).abs().max().item()
            assert diff <= atol, f"{when}: {name} differs from the reference by {diff:.3g}"

    def assert_adam_close(self, ours: torch.optim.Optimizer, refs: list[torch.optim.Optimizer], when: str,
                          atol: float = ATOL, grad_scale: float = 1.0) -> None:
        """First and second Adam moments and step counts of every mirrored parameter of ``ours``.

        ``grad_scale``: offshift's loss is this constant times the reference's (its moments
        are then ``grad_scale`` and ``grad_scale**2`` times the reference's).
        """
        ref_state = {}
        for opt in refs:
            ref_state.update({id(p): s for p, s in opt.state.items()})
        owned = {id(p) for group in ours.param_groups for p in group["params"]}
        checked = 0
        for name, p, view, ref in self.items:
            if id(p) not in owned:
                continue
            a, b = ours.state.get(p, {}), ref_state.get(id(ref), {})
            assert bool(a) == bool(b), f"{when}: {name} has Adam state on one side only"
            if not a:
                continue
            assert float(a["step"]) == float(b["step"]), f"{when}: {name} Adam step {a['step']} != {b['step']}"
            for key, c in (("exp_avg", grad_scale), ("exp_avg_sq", grad_scale**2)):
                diff = (view(a[key]) - c * b[key]).abs().max().item()
                assert diff <= atol, f"{when}: {name} Adam {key} differs from the reference by {diff:.3g}"
            checked += 1
        assert checked or not any(ours.state.values()), f"{when}: no Adam state compared"


def minibatches(n: int, *, batch: int, obs_dim: int, act_dim: int, max_action: float, seed: int,
                term_prob: float = 0.25) -> list[dict[str, torch.Tensor]]:
    """``n`` float64 minibatches with raw rewards ``[B]`` and several terminations in each."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        term = (torch.rand(batch, generator=g) < term_prob).double()
        term[0], term[1] = 1.0, 0.0  # at least one of each in every minibatch
        out.append({
            "obs": torch.randn(batch, obs_dim, generator=g, dtype=torch.float64),
            "actions": (torch.rand(batch, act_dim, generator=g, dtype=torch.float64) * 2 - 1) * max_action * 0.95,
            "rewards": torch.randn(batch, generator=g, dtype=torch.float64),
            "next_obs": torch.randn(batch, obs_dim, generator=g, dtype=torch.float64),
            "terminations": term,
        })
    return out
