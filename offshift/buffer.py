"""Replay buffer: tensors held once on one device, indices drawn from its own generator.

The same class serves offline training (filled once from :class:`Transitions`) and online
training (appended to by a collector). Rewards are stored as ``M`` columns, one per member
of a vectorized model (a shift sweep, or RRS's K shifted critics): the relabel is applied
once when a row enters the buffer, never per minibatch.

Only ``terminations`` stop bootstrapping. A time-limit truncation is stored as a normal
transition whose ``next_observation`` is the true final observation, so the TD target
bootstraps through it (gymnasium's terminated/truncated split).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from offshift.data.transitions import Transitions
from offshift.relabel import shifted_rewards


@dataclass(frozen=True)
class Batch:
    """A minibatch; every member of a vectorized model sees the same rows."""

    observations: torch.Tensor  # [B, *obs]
    actions: torch.Tensor  # [B, *act] (float for continuous, int64 for discrete)
    rewards: torch.Tensor  # [B, M] one column per member
    next_observations: torch.Tensor  # [B, *obs]
    terminations: torch.Tensor  # [B] float32, 1.0 where the episode terminated
    masks: torch.Tensor | None = None  # [B, M] bootstrap masks (Bootstrapped TD3), else None


def reward_columns(
    data: Transitions,
    shifts: Sequence[float],
    *,
    scale: float = 1.0,
    terminal_mode: str | Sequence[str] = "plain",
    gamma: float | None = None,
) -> np.ndarray:
    """``[N, M]`` float32 rewards, column m relabeled with ``shifts[m]`` (see :mod:`offshift.relabel`).

    ``terminal_mode``: one mode for every column, or one per column (plain and absorbing members
    side by side on the same minibatches).
    """
    modes = [terminal_mode] * len(shifts) if isinstance(terminal_mode, str) else list(terminal_mode)
    if len(modes) != len(shifts):
        raise ValueError(f"{len(modes)} terminal modes for {len(shifts)} shifts")
    cols = [
        shifted_rewards(data.rewards, data.terminations, shift=b, scale=scale, terminal_mode=mode, gamma=gamma)
        for b, mode in zip(shifts, modes, strict=True)
    ]
    return np.stack(cols, axis=1).astype(np.float32)


# Per row and member, what one update holds besides the batch itself: activations and their
# gradients of a few hidden layers (a rough floor; 256-wide MLPs hold several times this).
_ACTIVATION_FLOATS_PER_ROW = 2048


def memory_estimate(
    rows: int, obs_shape: tuple[int, ...], act_shape: tuple[int, ...], *, num_rewards: int = 1, num_masks: int = 0
) -> int:
    """Bytes of a buffer (or a batch) of ``rows`` float32 rows: obs, next obs, action, rewards, termination, masks."""
    obs, act = math.prod(obs_shape), math.prod(act_shape)
    return int(rows) * 4 * (2 * obs + act + num_rewards + 1 + num_masks)


def batch_memory_estimate(
    batch_size: int, obs_shape: tuple[int, ...], act_shape: tuple[int, ...], *, members: int = 1
) -> int:
    """A floor on the bytes one update of ``batch_size`` rows needs: the gathered batch plus activations."""
    per_row = memory_estimate(1, obs_shape, act_shape, num_rewards=members) + 4 * members * _ACTIVATION_FLOATS_PER_ROW
    return int(batch_size) * per_row


def available_memory(device: str | torch.device = "cpu") -> int | None:
    """Bytes the process may still allocate on ``device`` (None when unknown)."""
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free)
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(nbytes: int, what: str, *, device: str | torch.device = "cpu", fraction: float = 0.9) -> None:
    """Refuse (``ConfigError``, one line) an allocation that cannot fit, before making it: a
    ``--batch-size 1000000000`` is then a message, not a process killed for memory."""
    from offshift.errors import ConfigError

    free = available_memory(device)
    if free is not None and nbytes > fraction * free:
        raise ConfigError(f"{what} needs about {_gib(nbytes)} of memory, {_gib(free)} is available on {device}")


def _gib(n: float) -> str:
    return f"{n / 2**30:,.1f} GiB" if n >= 2**28 else f"{n / 2**20:,.0f} MiB"


class Buffer:
    """Fixed-capacity ring buffer of transitions with ``M`` reward columns."""

    def __init__(
        self,
        capacity: int,
        obs_shape: tuple[int, ...],
        act_shape: tuple[int, ...],
        *,
        num_rewards: int = 1,
        discrete_actions: bool = False,
        num_masks: int = 0,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.device = torch.device(device)
        f32: dict[str, Any] = dict(dtype=torch.float32, device=self.device)
        self.observations = torch.zeros((capacity, *obs_shape), **f32)
        self.next_observations = torch.zeros((capacity, *obs_shape), **f32)
        if discrete_actions:
            self.actions = torch.zeros((capacity, *act_shape), dtype=torch.int64, device=self.device)
        else:
            self.actions = torch.zeros((capacity, *act_shape), **f32)
        self.rewards = torch.zeros((capacity, num_rewards), **f32)
        self.terminations = torch.zeros((capacity,), **f32)
        self.masks = torch.zeros((capacity, num_masks), **f32) if num_masks else None
        # An online collector appends one row per env step. On CPU a row goes in through numpy
        # views of the same storage: ~1 us a field where torch's indexed copy costs ~8, with the
        # same float32 values (both cast a float64 input by rounding to nearest).
        self._make_row_views()
        self.size = 0
        self.pos = 0
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed))

    def _make_row_views(self) -> None:
        on_cpu = self.device.type == "cpu"
        self._row_views = [t.numpy() for t in (self.observations, self.actions, self.rewards,
                                               self.next_observations, self.terminations)] if on_cpu else None
        self._mask_rows = self.masks.numpy() if on_cpu and self.masks is not None else None

    def __getstate__(self) -> dict[str, Any]:  # a copy's views must be of its own tensors
        return {k: v for k, v in self.__dict__.items() if k not in ("_row_views", "_mask_rows")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._make_row_views()

    # -- filling ------------------------------------------------------------------------
    @classmethod
    def from_transitions(
        cls,
        data: Transitions,
        rewards: np.ndarray | None = None,
        *,
        device: str | torch.device = "cpu",
        seed: int = 0,
        discrete_actions: bool = False,
    ) -> Buffer:
        """An offline buffer holding all of ``data``; ``rewards`` is ``[N, M]`` (default: raw, M=1)."""
        if rewards is None:
            rewards = data.rewards.astype(np.float32)[:, None]
        assert rewards.shape[0] == len(data), (rewards.shape, len(data))
        buf = cls(
            max(len(data), 1),
            tuple(data.observations.shape[1:]),
            tuple(data.actions.shape[1:]),
            num_rewards=rewards.shape[1],
            discrete_actions=discrete_actions,
            device=device,
            seed=seed,
        )
        n = len(data)
        buf.observations[:n] = torch.as_tensor(np.asarray(data.observations, dtype=np.float32))
        buf.next_observations[:n] = torch.as_tensor(np.asarray(data.next_observations, dtype=np.float32))
        act_dtype = np.int64 if discrete_actions else np.float32
        buf.actions[:n] = torch.as_tensor(np.asarray(data.actions, dtype=act_dtype))
        buf.rewards[:n] = torch.as_tensor(rewards)
        buf.terminations[:n] = torch.as_tensor(data.terminations.astype(np.float32))
        buf.size = n
        buf.pos = n % buf.capacity
        return buf

    def add(
        self,
        observation: np.ndarray,
        action: np.ndarray,
        rewards: np.ndarray,
        next_observation: np.ndarray,
        terminated: bool,
        mask: np.ndarray | None = None,
    ) -> None:
        """Append one transition; ``rewards`` is ``[M]`` (already relabeled per column)."""
        i = self.pos
        if self.masks is not None:
            assert mask is not None, "this buffer stores bootstrap masks: pass mask"
        if self._row_views is not None:
            obs_rows, act_rows, reward_rows, next_rows, term_rows = self._row_views
            obs_rows[i] = observation
            act_rows[i] = action
            reward_rows[i] = rewards
            next_rows[i] = next_observation
            term_rows[i] = float(terminated)
            if self._mask_rows is not None:
                self._mask_rows[i] = mask
        else:
            self.observations[i] = torch.as_tensor(observation, dtype=torch.float32)
            self.actions[i] = torch.as_tensor(action, dtype=self.actions.dtype)
            self.rewards[i] = torch.as_tensor(rewards, dtype=torch.float32)
            self.next_observations[i] = torch.as_tensor(next_observation, dtype=torch.float32)
            self.terminations[i] = float(terminated)
            if self.masks is not None:
                self.masks[i] = torch.as_tensor(mask, dtype=torch.float32)
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def __len__(self) -> int:
        return self.size

    # -- sampling -----------------------------------------------------------------------
    def sample_indices(self, batch_size: int) -> torch.Tensor:
        """Uniform indices with replacement from this buffer's own generator."""
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty buffer")
        return torch.randint(0, self.size, (batch_size,), generator=self.generator, device=self.device)

    def sample(self, batch_size: int) -> Batch:
        return self.gather(self.sample_indices(batch_size))

    def gather(self, idx: torch.Tensor) -> Batch:
        return Batch(
            observations=self.observations[idx],
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            next_observations=self.next_observations[idx],
            terminations=self.terminations[idx],
            masks=None if self.masks is None else self.masks[idx],
        )

    # -- checkpointing ------------------------------------------------------------------
    def state_dict(self, include_data: bool = True) -> dict[str, object]:
        """Generator state and position; the contents too unless the buffer is rebuilt from data."""
        state: dict[str, object] = {"generator": self.generator.get_state(), "size": self.size, "pos": self.pos}
        if include_data:
            # A copy, not a view: torch.save writes a view's whole storage, so a slice of a
            # 1M-row buffer would cost the full capacity on disk however few rows are filled.
            def filled(t: torch.Tensor) -> torch.Tensor:
                return t[: self.size].to("cpu", copy=True)

            state["data"] = {
                "observations": filled(self.observations),
                "actions": filled(self.actions),
                "rewards": filled(self.rewards),
                "next_observations": filled(self.next_observations),
                "terminations": filled(self.terminations),
                **({"masks": filled(self.masks)} if self.masks is not None else {}),
            }
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.generator.set_state(state["generator"])
        self.size = int(state["size"])
        self.pos = int(state["pos"])
        data = state.get("data")
        if data is not None:
            for name, value in data.items():
                getattr(self, name)[: self.size] = value.to(self.device)
