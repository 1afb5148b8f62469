"""What every algorithm offers the Trainer and the evaluator.

An algorithm is a frozen config dataclass plus a small state (networks, targets,
optimizers, its own ``torch.Generator``). It never logs, evaluates, samples the buffer or
touches files: the Trainer hands it a :class:`~offshift.buffer.Batch` and logs what
``update`` returns.

Member axis: an agent holds ``members`` value functions (a shift sweep's M agents, or
RRS's K shifted critics) as one vectorized model, and ``num_policies`` policies that the
evaluator scores separately (M for a sweep; 1 for RRS, TD3, Ensemble TD3).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch

from offshift.buffer import Batch


@runtime_checkable
class Agent(Protocol):
    members: int
    """Number of reward columns the agent trains on (``Batch.rewards`` is ``[B, members]``)."""
    num_policies: int
    """Number of separately scored policies (leading axis of :meth:`act`)."""

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One gradient step (all members at once). Metrics stay tensors: scalars or ``[members]``."""
        ...

    def act(self, observations: torch.Tensor, *, explore: bool = False) -> torch.Tensor:
        """``[num_policies, B, *obs] -> [num_policies, B, *act]``; deterministic unless ``explore``."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume bit-exactly: networks, targets, optimizers, generator state."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...
