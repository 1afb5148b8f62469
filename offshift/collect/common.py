"""What every dataset maker shares: seeded streams per card part, episode lists, card metadata.

Determinism: each part of a card -- a single-policy card has one, a mixture one per
``[[segments]]`` table -- draws from generators derived from the card's seed and the part's
index ``i``, each with one job (stream ``s``)::

    s = 0  each episode's reset seed (recorded per episode, as Minari's DataCollector does)
    s = 1  the random behaviour policy
    s = 2  the action noise (Gaussian for Box actions, epsilon-greedy for Discrete)
    s = 3  the random-action coin and the uniformly random action (``random_action_prob``)
    s = 4  a replay card's choice of episodes (``replay_select = "episodes"``)

    part 0: numpy.random.default_rng([seed, s])       part i >= 1: default_rng([seed, s, i])

so a single-policy card and a one-segment mixture give the same data, and the existing
cards' checksums predate (and are unchanged by) mixtures and ``random_action_prob``. No
global RNG state is touched.
"""

from __future__ import annotations

import importlib.metadata
from typing import Any

import numpy as np

from offshift.data.cards import DatasetCard
from offshift.data.transitions import DatasetMeta

RESET, POLICY, NOISE, RANDOM_ACTION, SELECT = 0, 1, 2, 3, 4
"""The streams ``s`` of the module docstring."""


def part_rng(seed: int, stream: int, part: int) -> np.random.Generator:
    """Generator of ``stream`` for part ``part`` of a card (see the module docstring)."""
    return np.random.default_rng([seed, stream] if part == 0 else [seed, stream, part])


def versions() -> dict[str, str]:
    """Versions of the packages a made dataset's bits depend on (recorded with it, and in cards)."""
    out = {}
    for pkg in ("gymnasium", "mujoco", "numpy"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


class EpisodeLists:
    """Per-episode arrays collected so far (T+1 observations each), and each episode's metadata."""

    def __init__(self) -> None:
        self.O: list[np.ndarray] = []
        self.A: list[np.ndarray] = []
        self.R: list[np.ndarray] = []
        self.TE: list[np.ndarray] = []
        self.TR: list[np.ndarray] = []
        self.meta: list[dict[str, Any]] = []

    def add(self, o: np.ndarray, a: np.ndarray, r: np.ndarray, te: np.ndarray, tr: np.ndarray,
            meta: dict[str, Any]) -> None:
        self.O.append(o)
        self.A.append(a)
        self.R.append(r)
        self.TE.append(te)
        self.TR.append(tr)
        self.meta.append(meta)


def card_meta(card: DatasetCard, env_spec: str | None, obs_space: str, act_space: str,
              step: dict[str, Any], attrs: dict[str, Any]) -> DatasetMeta:
    """The metadata every dataset built from a card carries (ids, spaces, references, provenance)."""
    return DatasetMeta(
        dataset_id=card.dataset_id,
        env_id=card.env_id,
        env_spec=env_spec,
        observation_space=obs_space,
        action_space=act_space,
        ref_min_score=card.ref_min_score,
        ref_max_score=card.ref_max_score,
        ref_source=card.ref_source,
        source=f"card:{card.name}",
        provenance=(step,),
        attrs=attrs,
    )
