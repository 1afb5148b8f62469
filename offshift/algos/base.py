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


@runtime_checkable
class OnlineAgent(Agent, Protocol):
    """What the online collector (:mod:`offshift.online`) needs on top of :class:`Agent`.

    The collector drives one policy (``num_policies == 1``) in one env and writes each
    transition into the buffer with ``members`` reward columns, column m relabeled once with
    ``reward_shifts[m]`` (``k*r + b``; the config's ``shifts`` with its defaults filled in),
    plus ``num_masks`` bootstrap-mask columns.
    """

    reward_shifts: tuple[float, ...]
    """The shift ``b_m`` of each reward column (``len == members``)."""
    num_masks: int
    """Bootstrap-mask columns the buffer stores (0: no masks)."""

    def explore(self, observation: torch.Tensor, *, step: int) -> torch.Tensor:
        """One exploratory action ``[*act]`` for one observation ``[*obs]`` at global env step ``step``."""
        ...

    def insert_bonus(self, observation: torch.Tensor, next_observation: torch.Tensor) -> float:
        """An intrinsic reward stored with the transition ``(s, s')`` at insert, added to every
        reward column after the relabel (RND as the release computes it; 0 for the others)."""
        ...

    def end_episode(self, *, step: int) -> None:
        """The collector finished an episode at global env step ``step`` (switch rules live here)."""
        ...
