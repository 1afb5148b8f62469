"""Behaviour policy files: a plain MLP actor in a ``.npz``, read without pickle or torch.

A card's ``policy = "policies/NAME.npz"`` names one; it is read with
``numpy.load(allow_pickle=False)``::

    w0 [in, h0]  b0 [h0]  w1 [h0, h1]  b1 [h1] ...  w{L-1} [h, out]  b{L-1} [out]
    activation   0-d string, hidden activation: "relu" (default) or "tanh"
    action_scale [act_dim], action_bias [act_dim]   (optional; default from the action bounds)
    obs_mean [obs_dim], obs_std [obs_dim]           (optional input normalisation)

Weights are ``[in, out]`` (``y = x @ w + b``), the layout of one member of
:class:`offshift.nets.VectorizedLinear`. Continuous action spaces:
``action = tanh(y) * action_scale + action_bias`` (TD3's actor); Discrete: ``argmax(y)``.
Computed in float32. :func:`save_actor_npz` writes the format; ``offshift datasets
export-policy`` (:func:`offshift.policies.export_actor`) writes one from a TD3 checkpoint.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from offshift.errors import ConfigError


class NpzActor:
    """A tanh-MLP actor loaded from the ``.npz`` format in the module docstring."""

    def __init__(self, path: str | os.PathLike[str], action_space: Any) -> None:
        from gymnasium import spaces

        self.path = Path(path)
        try:
            with np.load(self.path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{self.path}: cannot read policy file ({exc})") from None
        layers: list[tuple[np.ndarray, np.ndarray]] = []
        i = 0
        while f"w{i}" in arrays:
            if f"b{i}" not in arrays:
                raise ConfigError(f"{self.path}: field 'b{i}' is missing (every w{i} needs a bias)")
            w, b = arrays[f"w{i}"].astype(np.float32), arrays[f"b{i}"].astype(np.float32)
            if w.ndim != 2 or b.shape != (w.shape[1],):
                raise ConfigError(f"{self.path}: field 'w{i}'/'b{i}' must be [in, out] and [out], got "
                                  f"{w.shape} {b.shape}")
            if layers and layers[-1][0].shape[1] != w.shape[0]:
                raise ConfigError(f"{self.path}: field 'w{i}' takes {w.shape[0]} inputs, previous layer gives "
                                  f"{layers[-1][0].shape[1]}")
            layers.append((w, b))
            i += 1
        if not layers:
            raise ConfigError(f"{self.path}: no layers (expected arrays w0, b0, w1, b1, ...)")
        self.layers = layers
        act = str(arrays["activation"]) if "activation" in arrays else "relu"
        if act not in ("relu", "tanh"):
            raise ConfigError(f"{self.path}: field 'activation' must be relu or tanh, got {act!r}")
        self.activation = act
        if ("obs_mean" in arrays) != ("obs_std" in arrays):
            given, missing = ("obs_mean", "obs_std") if "obs_mean" in arrays else ("obs_std", "obs_mean")
            raise ConfigError(f"{self.path}: field '{missing}' is missing ({given} normalises with both)")
        self.obs_norm = (arrays["obs_mean"], arrays["obs_std"]) if "obs_mean" in arrays else None
        self.discrete = isinstance(action_space, spaces.Discrete)
        out = layers[-1][0].shape[1]
        if self.discrete:
            if out != action_space.n:
                raise ConfigError(f"{self.path}: last layer has {out} outputs, the env has {action_space.n} actions")
            self.start = int(action_space.start)
        else:
            if (out,) != action_space.shape:
                raise ConfigError(f"{self.path}: last layer has {out} outputs, the action space is "
                                  f"{action_space.shape}")
            low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
            self.scale = arrays.get("action_scale", ((high - low) / 2).astype(np.float32)).astype(np.float32)
            self.bias = arrays.get("action_bias", ((high + low) / 2).astype(np.float32)).astype(np.float32)
            self.dtype = action_space.dtype

    def __call__(self, obs: np.ndarray) -> Any:
        x = np.asarray(obs, dtype=np.float32).reshape(-1)
        if self.obs_norm is not None:
            mean, std = self.obs_norm
            x = (x - mean.astype(np.float32)) / std.astype(np.float32)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < len(self.layers) - 1:
                x = np.maximum(x, 0) if self.activation == "relu" else np.tanh(x)
        if self.discrete:
            return int(np.argmax(x)) + self.start
        return (np.tanh(x) * self.scale + self.bias).astype(self.dtype)


def save_actor_npz(
    path: str | os.PathLike[str],
    layers: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    activation: str = "relu",
    action_scale: np.ndarray | None = None,
    action_bias: np.ndarray | None = None,
    obs_mean: np.ndarray | None = None,
    obs_std: np.ndarray | None = None,
) -> None:
    """Write an actor in the ``.npz`` format (weights ``[in, out]``, float32)."""
    # Any, not np.ndarray: mypy checks savez(**arrays) against savez's allow_pickle too
    arrays: dict[str, Any] = {"activation": np.array(activation)}
    for i, (w, b) in enumerate(layers):
        arrays[f"w{i}"] = np.asarray(w, dtype=np.float32)
        arrays[f"b{i}"] = np.asarray(b, dtype=np.float32).reshape(-1)
    for name, v in (("action_scale", action_scale), ("action_bias", action_bias), ("obs_mean", obs_mean),
                    ("obs_std", obs_std)):
        if v is not None:
            arrays[name] = np.asarray(v, dtype=np.float32)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
