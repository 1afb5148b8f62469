"""Behaviour policies from training runs: export a checkpoint's actor to the ``.npz`` format.

The format (see :mod:`offshift.data.npz_actor`) is read with ``numpy.load(allow_pickle=False)``,
so a dataset card's policy never unpickles anything; checkpoints are read with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from offshift.atomic import atomic_path
from offshift.errors import CheckpointError, ConfigError


def actor_layers(checkpoint: str | os.PathLike[str], *, head: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(w [in, out], b [out]), ...]`` of member ``head`` of a TD3-family actor checkpoint."""
    import torch

    path = Path(checkpoint)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as exc:  # torch raises several types for a corrupt or foreign file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    agent = state.get("agent", {}) if isinstance(state, dict) else {}
    # The shared agent state (offshift.algos.common.agent_state) keeps networks under "modules";
    # checkpoints written before it had the actor at the top level.
    actor = agent.get("modules", {}).get("actor") if isinstance(agent.get("modules"), dict) else agent.get("actor")
    if not isinstance(actor, dict):
        raise CheckpointError(f"{path}: field 'agent.actor' missing (not a TD3-family checkpoint)")
    layers = []
    i = 0
    while f"layers.{i}.weight" in actor:
        w, b = actor[f"layers.{i}.weight"], actor[f"layers.{i}.bias"]  # [M, in, out], [M, 1, out]
        if not 0 <= head < w.shape[0]:
            raise ConfigError(f"--head must be in [0, {w.shape[0] - 1}], got {head}")
        layers.append((w[head].numpy().astype(np.float32), b[head, 0].numpy().astype(np.float32)))
        i += 1
    if not layers:
        raise CheckpointError(f"{path}: field 'agent.actor' has no layers.N.weight entries")
    return layers


def export_actor(checkpoint: str | os.PathLike[str], out: str | os.PathLike[str], *, head: int = 0,
                 force: bool = False) -> list[tuple[np.ndarray, np.ndarray]]:
    """Write member ``head`` of the checkpoint's actor as a relu/tanh ``.npz`` actor (atomically)."""
    from offshift.data.npz_actor import save_actor_npz

    out = Path(out)
    if out.is_dir():  # --force replaces a file, never a folder and everything in it
        raise ConfigError(f"{out} is a folder; --out names the .npz file to write")
    if out.exists() and not force:
        raise ConfigError(f"{out} already exists; pass --force to replace it")
    layers = actor_layers(checkpoint, head=head)
    with atomic_path(out, overwrite=force) as tmp:
        save_actor_npz(tmp, layers, activation="relu")
    return layers
