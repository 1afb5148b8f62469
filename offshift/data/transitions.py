"""The one flat representation every loader returns and every saver takes.

A dataset of N transitions from E episodes is stored as contiguous arrays:

    observations[N, *obs]   actions[N, *act]      rewards[N]
    next_observations[N, *obs]                    terminations[N] (bool)
    truncations[N] (bool)   episode_starts[E] (int64, index of each episode's first step)

Inside every episode ``next_observations[t] == observations[t + 1]``; the last step of an
episode carries the episode's final observation (Minari's T+1-th observation). Arrays keep
the dtype of their source so that savers round-trip bit-exactly; the Buffer casts once.

``extras`` holds the source's additional arrays by their path (``infos/qpos``,
``metadata/policy/fc0/weight``, ...), copied through every operation untouched.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from offshift.errors import DatasetError

CORE_FIELDS = (
    "observations",
    "actions",
    "rewards",
    "next_observations",
    "terminations",
    "truncations",
)


@dataclass(frozen=True, kw_only=True)
class DatasetMeta:
    """What is known about a dataset besides its arrays."""

    dataset_id: str | None = None
    """Minari id (``ns/name-vN``) or None for a plain file."""
    env_id: str | None = None
    """Gymnasium id of the environment the data came from, e.g. ``Hopper-v5``."""
    env_spec: str | None = None
    """Gymnasium ``EnvSpec.to_json()`` when the source recorded one."""
    observation_space: str | None = None
    """Serialized observation space (Minari's JSON serialization) when known."""
    action_space: str | None = None
    """Serialized action space (Minari's JSON serialization) when known."""
    ref_min_score: float | None = None
    """Return of the reference random policy (normalized score 0)."""
    ref_max_score: float | None = None
    """Return of the reference expert policy (normalized score 100)."""
    ref_source: str | None = None
    """Where the reference scores come from (dataset metadata, D4RL table, card)."""
    source: str | None = None
    """The path or id this dataset was loaded from."""
    provenance: tuple[Mapping[str, Any], ...] = ()
    """Chain of operations that made this dataset, oldest first (each a JSON-able dict)."""
    attrs: Mapping[str, Any] = field(default_factory=dict)
    """Other JSON-able metadata the source carried (author, description, ...)."""

    def replace(self, **changes: Any) -> DatasetMeta:
        return dataclasses.replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True, default=_json_default)

    @classmethod
    def from_json(cls, text: str) -> DatasetMeta:
        raw = json.loads(text)
        raw["provenance"] = tuple(raw.get("provenance", ()))
        return cls(**{f.name: raw[f.name] for f in dataclasses.fields(cls) if f.name in raw})

    @property
    def reward_transform(self) -> tuple[float, float]:
        """Net ``(k, b)`` of every relabel in the provenance: ``r_now = k*r_orig + b`` on every step that
        is not a termination. An ``absorbing`` relabel pays ``b/(1-gamma)`` on terminal steps instead of
        ``b`` (:mod:`offshift.relabel`), so there the pair is the shift's size, not the terminal reward's
        transform; each step's ``terminal_mode`` and ``gamma`` stay in the provenance."""
        k, b = 1.0, 0.0
        for step in self.provenance:
            if step.get("op") == "relabel":
                k, b = step["scale"] * k, step["scale"] * b + step["shift"]
        return k, b


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON-serializable: {type(obj).__name__}")


@dataclass(frozen=True, kw_only=True, eq=False)
class Transitions:
    """Flat transitions plus metadata. Construct through :meth:`validated` in loaders."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    episode_starts: np.ndarray
    meta: DatasetMeta = field(default_factory=DatasetMeta)
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)
    """Additional arrays by path, carried through untouched."""

    # -- construction -------------------------------------------------------------------
    @classmethod
    def validated(cls, *, where: str = "<memory>", allow_nonfinite: bool = False, **kw: Any) -> Transitions:
        """Build and check the contract; raise :class:`DatasetError` naming ``where`` and the field."""
        t = cls(**kw)
        t.validate(where=where, allow_nonfinite=allow_nonfinite)
        return t

    def validate(self, *, where: str = "<memory>", allow_nonfinite: bool = False) -> None:
        n = len(self.rewards)
        for name in CORE_FIELDS:
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray):
                raise DatasetError(f"{where}: field '{name}' is not an array")
            if arr.ndim == 0 or len(arr) != n:
                raise DatasetError(
                    f"{where}: field '{name}' has {0 if arr.ndim == 0 else len(arr)} rows, "
                    f"expected {n} (the length of 'rewards')"
                )
        if self.rewards.ndim != 1:
            raise DatasetError(f"{where}: field 'rewards' must be 1-D, got shape {self.rewards.shape}")
        if self.observations.shape != self.next_observations.shape:
            raise DatasetError(
                f"{where}: field 'next_observations' has shape {self.next_observations.shape}, "
                f"expected {self.observations.shape} (same as 'observations')"
            )
        for name in ("terminations", "truncations"):
            if getattr(self, name).dtype != np.bool_:
                raise DatasetError(f"{where}: field '{name}' must be bool, got {getattr(self, name).dtype}")
        starts = self.episode_starts
        if starts.dtype != np.int64 or starts.ndim != 1:
            raise DatasetError(f"{where}: field 'episode_starts' must be a 1-D int64 array")
        if n > 0 and (len(starts) == 0 or starts[0] != 0 or np.any(np.diff(starts) <= 0) or starts[-1] >= n):
            raise DatasetError(f"{where}: field 'episode_starts' must start at 0 and increase strictly below {n}")
        if not allow_nonfinite and n > 0 and not np.all(np.isfinite(self.rewards)):
            bad = int(np.flatnonzero(~np.isfinite(self.rewards))[0])
            raise DatasetError(
                f"{where}: field 'rewards' has a non-finite value at index {bad} ({self.rewards[bad]}); "
                "training needs finite data (`offshift relabel` and `datasets info` accept it with --allow-nonfinite)"
            )
        if not allow_nonfinite and n > 0:
            # NaN inputs make every loss NaN; say so here, not as a diverged run blaming the learning rate.
            for name in ("observations", "next_observations", "actions"):
                arr = getattr(self, name)
                if arr.dtype.kind != "f":
                    continue
                finite = np.isfinite(arr).reshape(n, -1).all(axis=1)
                if not finite.all():
                    row = int(np.flatnonzero(~finite)[0])
                    value = arr[row].reshape(-1)[~np.isfinite(arr[row].reshape(-1))][0]
                    raise DatasetError(
                        f"{where}: field '{name}' has a non-finite value at row {row} ({value}); "
                        "training needs finite data (`offshift relabel` and `datasets info` accept it with "
                        "--allow-nonfinite)"
                    )

    # -- views --------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_starts)

    @property
    def episode_ends(self) -> np.ndarray:
        """Exclusive end index of each episode, int64 [E]."""
        return np.append(self.episode_starts[1:], len(self)).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        return self.episode_ends - self.episode_starts

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of each episode, float64 [E]."""
        if len(self) == 0:
            return np.zeros(0)
        return np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts)

    def episode_ids(self) -> np.ndarray:
        """Episode index of each transition, int64 [N]."""
        ids = np.zeros(len(self), dtype=np.int64)
        if len(self):
            ids[self.episode_starts[1:]] = 1
            np.cumsum(ids, out=ids)
        return ids

    def replace(self, **changes: Any) -> Transitions:
        return dataclasses.replace(self, **changes)

    # -- identity -----------------------------------------------------------------------
    def checksum(self) -> str:
        """sha256 over every array (name, dtype, shape, bytes); metadata excluded.

        Two datasets with the same checksum hold bit-identical data.
        """
        h = hashlib.sha256()
        arrays = {name: getattr(self, name) for name in CORE_FIELDS}
        arrays["episode_starts"] = self.episode_starts
        arrays.update({f"extras/{k}": v for k, v in self.extras.items()})
        for name in sorted(arrays):
            arr = np.ascontiguousarray(arrays[name])
            h.update(name.encode())
            h.update(str(arr.dtype.str).encode())
            h.update(str(arr.shape).encode())
            # the array's own buffer (no copy); same bytes as arr.tobytes()
            h.update(arr.reshape(-1).view(np.uint8).data if arr.dtype != object else repr(arr.tolist()).encode())
        return "sha256:" + h.hexdigest()

    def summary(self) -> dict[str, Any]:
        """Size, episodes, return and reward statistics, provenance: what ``datasets info`` shows."""
        rets = self.episode_returns()
        lens = self.episode_lengths
        r = self.rewards
        return {
            "dataset_id": self.meta.dataset_id,
            "source": self.meta.source,
            "env_id": self.meta.env_id,
            "transitions": len(self),
            "episodes": self.num_episodes,
            "observation_shape": list(self.observations.shape[1:]),
            "action_shape": list(self.actions.shape[1:]),
            "episode_length": _stats(lens),
            "episode_return": _stats(rets),
            "reward_min": float(r.min()) if len(r) else None,
            "reward_max": float(r.max()) if len(r) else None,
            "terminations": int(self.terminations.sum()),
            "truncations": int(self.truncations.sum()),
            "ref_min_score": self.meta.ref_min_score,
            "ref_max_score": self.meta.ref_max_score,
            "ref_source": self.meta.ref_source,
            "checksum": self.checksum(),
            "provenance": list(self.meta.provenance),
        }


def _stats(x: np.ndarray) -> dict[str, float] | None:
    if len(x) == 0:
        return None
    x = np.asarray(x, dtype=np.float64)
    return {"mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()), "max": float(x.max())}


def episode_starts_from_flags(terminations: np.ndarray, truncations: np.ndarray) -> np.ndarray:
    """Episode starts for flat data whose episodes end at a termination or truncation.

    A trailing partial episode (no end flag on the last row) is kept as an episode.
    """
    ends = np.flatnonzero(np.logical_or(terminations, truncations))
    starts = np.concatenate([[0], ends + 1]).astype(np.int64)
    return starts[starts < len(terminations)]
