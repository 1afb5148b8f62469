"""Reward relabeling ``r' = k*r + b``: a pure function ``Transitions -> Transitions``.

Two terminal modes:

* ``plain`` -- the paper's shift: every reward becomes ``k*r + b``. In a task that
  terminates (Hopper, Walker2d) this is not policy-invariant: a terminal transition stops
  the stream of ``+b``, so a positive shift also pays the agent for staying alive (a
  survival bonus) and a negative shift pays it to end the episode early.
* ``absorbing`` -- a termination enters an absorbing state that keeps paying ``b`` forever,
  worth ``b/(1-gamma)`` from then on. Terminal transitions get ``k*r + b/(1-gamma)`` and
  every other one ``k*r + b``. Then ``Q'* = k*Q* + b/(1-gamma)`` exactly, everywhere, so
  the optimal policy is unchanged and training on ``r'`` from an output bias ``beta`` is
  the same computation as training on ``k*r`` from ``beta - b/(1-gamma)``: the shift is
  purely an initialisation offset, which isolates the paper's mechanism from the
  survival-bonus effect.

Truncations (time limits) are not terminations: they bootstrap, so they get ``k*r + b``
in both modes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from offshift import __version__
from offshift.data.transitions import Transitions
from offshift.errors import ConfigError

TERMINAL_MODES: tuple[str, ...] = ("plain", "absorbing")


def check_shift_args(shift: float, scale: float, terminal_mode: str, gamma: float | None) -> None:
    """Validate relabel arguments; raise :class:`ConfigError` naming the field."""
    if not math.isfinite(shift):
        raise ConfigError(f"shift must be a finite number, got {shift}")
    if not math.isfinite(scale) or scale <= 0:
        raise ConfigError(f"scale must be a finite number > 0 (k > 0 keeps the optimal policy), got {scale}")
    if terminal_mode not in TERMINAL_MODES:
        raise ConfigError(f"terminal_mode must be one of {', '.join(TERMINAL_MODES)}, got '{terminal_mode}'")
    if terminal_mode == "absorbing" and (gamma is None or not 0.0 < gamma < 1.0):
        raise ConfigError(f"terminal_mode 'absorbing' needs gamma in (0, 1), got {gamma}")


def shifted_rewards(
    rewards: np.ndarray,
    terminations: np.ndarray,
    *,
    shift: float,
    scale: float = 1.0,
    terminal_mode: str = "plain",
    gamma: float | None = None,
) -> np.ndarray:
    """``k*r + b`` (multiply first), with ``b/(1-gamma)`` on terminal steps in absorbing mode.

    Computed in float64 and cast back to the input dtype, so the result does not depend
    on where it is applied (file, buffer, or online collector).
    """
    check_shift_args(shift, scale, terminal_mode, gamma)
    r = scale * rewards.astype(np.float64) + shift
    if terminal_mode == "absorbing":
        assert gamma is not None
        r = np.where(terminations, scale * rewards.astype(np.float64) + shift / (1.0 - gamma), r)
    out_dtype = rewards.dtype if np.issubdtype(rewards.dtype, np.floating) else np.float32
    with np.errstate(over="ignore"):
        out = r.astype(out_dtype)
    overflow = ~np.isfinite(out) & np.isfinite(rewards)
    if overflow.any():
        i = int(np.flatnonzero(overflow)[0])
        raise ConfigError(
            f"shift {shift:g} with scale {scale:g} overflows the rewards' {np.dtype(out_dtype).name} "
            f"(reward {float(rewards[i]):g} at index {i} becomes {float(r[i]):g}; the largest is "
            f"{float(np.finfo(out_dtype).max):.4g})"
        )
    return out


def relabel(
    data: Transitions,
    *,
    shift: float,
    scale: float = 1.0,
    terminal_mode: str = "plain",
    gamma: float | None = None,
) -> Transitions:
    """Return a copy of ``data`` with rewards ``k*r + b``; every other array is shared, untouched.

    The provenance gains one entry naming the source (id or path and checksum), k, b, the
    terminal mode, gamma and the offshift version.
    """
    new_rewards = shifted_rewards(
        data.rewards, data.terminations, shift=shift, scale=scale, terminal_mode=terminal_mode, gamma=gamma
    )
    # The provenance must not claim a shift that the data does not carry.
    if len(data) and np.array_equal(new_rewards.view(np.uint8), np.ascontiguousarray(data.rewards).view(np.uint8)):
        what = "is the identity" if (shift, scale) == (0.0, 1.0) else (
            f"changes no reward at the rewards' {data.rewards.dtype} precision")
        raise ConfigError(f"relabel with k={scale:g}, b={shift:g} {what}: the output would equal the source")
    if len(data) and shift != 0.0:
        scaled = shifted_rewards(data.rewards, data.terminations, shift=0.0, scale=scale)
        lost = new_rewards == scaled
        if lost.any():
            i = int(np.flatnonzero(lost)[0])
            raise ConfigError(
                f"shift {shift:g} is lost to rounding in {int(lost.sum()):,} of {len(data):,} rewards at the rewards' "
                f"{data.rewards.dtype} precision (e.g. {float(data.rewards[i]):g} at index {i}); the output would not "
                "carry the shift its provenance records"
            )
    step = {
        "op": "relabel",
        "source": data.meta.dataset_id or data.meta.source,
        "source_checksum": data.checksum(),
        "scale": float(scale),
        "shift": float(shift),
        "terminal_mode": terminal_mode,
        "gamma": None if gamma is None else float(gamma),
        "offshift_version": __version__,
    }
    meta = data.meta.replace(provenance=tuple(data.meta.provenance) + (step,))
    return data.replace(rewards=new_rewards, meta=meta)


def prior_relabels(meta: Any) -> list[Mapping[str, Any]]:
    """The relabel steps a dataset's provenance records, oldest first."""
    return [step for step in getattr(meta, "provenance", ())
            if isinstance(step, Mapping) and step.get("op") == "relabel"]


def describe_relabel(step: Mapping[str, Any]) -> str:
    """``k=1, b=+8, plain`` (``absorbing, gamma=0.99``): one provenance step as users read it."""
    mode = str(step.get("terminal_mode", "plain"))
    if step.get("gamma") is not None and mode == "absorbing":
        mode += f", gamma={float(step['gamma']):g}"
    return f"k={float(step.get('scale', 1.0)):g}, b={float(step.get('shift', 0.0)):+g}, {mode}"


def check_reshift(meta: Any, *, shifting: bool, allow: bool, where: str, how: str = "pass --allow-reshift") -> None:
    """Refuse to shift data that ``offshift relabel`` already shifted (a double shift), unless ``allow``.

    ``shifting`` is whether this operation changes rewards (a b != 0 or a k != 1); training
    on relabeled data as it is (b = 0, k = 1) is fine. Raises :class:`ConfigError` naming the
    data and its latest relabel.
    """
    steps = prior_relabels(meta)
    if not shifting or allow or not steps:
        return
    more = f" and {len(steps) - 1} earlier" if len(steps) > 1 else ""
    raise ConfigError(
        f"{where}: provenance already records a relabel ({describe_relabel(steps[-1])}){more}; {how} to shift again"
    )


def total_transform(meta: Any, *, shift: float, scale: float = 1.0) -> dict[str, Any]:
    """The composed ``r' = K·r + B`` of the provenance chain's relabels and this run's own ``k·r + b``.

    ``r_data = k0·r + b0`` and ``r' = k·r_data + b`` give ``K = k·k0``, ``B = k·b0 + b``;
    ``relabels`` counts the steps (the run's own counts when it changes rewards).
    """
    k0, b0 = meta.reward_transform
    own = shift != 0.0 or scale != 1.0
    return {"scale": float(scale * k0), "shift": float(scale * b0 + shift), "relabels": len(prior_relabels(meta)) + own}


def format_shift(shift: float, scale: float = 1.0) -> str:
    """Short tag for names: ``k2_b+8`` or ``b-0.5``."""
    b = f"b{shift:+g}"
    return b if scale == 1.0 else f"k{scale:g}_{b}"
