"""Dataset cards: small TOML files in ``datasets/`` that say how to generate a dataset.

A card ``datasets/<name>.toml`` holds::

    dataset_id = "offshift/hopper-random-v0"   # Minari id it is built into
    env_id = "Hopper-v5"                        # gymnasium id
    policy = "random"                           # or "policies/hopper-expert.npz" (format: offshift.data.generate)
    action_noise = 0.0                          # Gaussian std added to the policy's actions (clipped);
                                                # for Discrete actions: probability of a uniform random action
    transitions = 1_000_000
    seed = 0
    ref_min_score = -20.272305                  # normalized score 0
    ref_max_score = 3234.3                      # normalized score 100
    ref_source = "..."                          # where the reference scores come from
    checksum = "sha256:..."                     # Transitions.checksum() of the built data
    shipped = "data/hopper-random-10k.hdf5"     # optional: a D4RL file of the same data in datasets/
    data_format = "hdf5"                        # Minari backend for `datasets build`
    observation_dtype = "float32"               # stored dtype of observations (D4RL's convention)
    reward_dtype = "float32"
    description = "..."
    [generated_with]                            # informational: versions the checksum was made with
    gymnasium = "1.4.0"

Unknown keys are errors (a typo must not silently change a dataset).
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from offshift.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

_DTYPES = ("float32", "float64")


def datasets_dir() -> Path:
    """The cards folder: ``$OFFSHIFT_DATASETS_DIR`` or ``datasets/`` at the repository root."""
    env = os.environ.get("OFFSHIFT_DATASETS_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "datasets"


@dataclass(frozen=True, kw_only=True)
class DatasetCard:
    """How to generate one dataset, read from ``datasets/<name>.toml``."""

    name: str
    """Card name (file stem), what ``offshift datasets build NAME`` takes."""
    dataset_id: str
    """Minari id the dataset is built into (namespace ``offshift``)."""
    env_id: str
    """Gymnasium environment id, e.g. ``Hopper-v5``."""
    transitions: int
    """Number of transitions to collect; the last episode is cut (truncated) to fit."""
    seed: int = 0
    """Seeds the episode resets, the behaviour policy's randomness and the action noise."""
    policy: str = "random"
    """``random`` (uniform over the action space) or a ``.npz`` actor relative to ``datasets/``."""
    action_noise: float = 0.0
    """Gaussian std added to continuous actions (then clipped); epsilon for discrete actions."""
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    ref_source: str | None = None
    checksum: str | None = None
    """Expected ``Transitions.checksum()``; ``datasets build`` refuses a mismatch."""
    shipped: str | None = None
    """Path (relative to ``datasets/``) of a shipped D4RL file holding exactly this card's data."""
    data_format: str = "hdf5"
    observation_dtype: str = "float32"
    reward_dtype: str = "float32"
    description: str = ""
    generated_with: Mapping[str, str] = field(default_factory=dict)
    path: Path | None = None
    """The card file."""

    def __post_init__(self) -> None:
        from offshift.data.minari_io import check_dataset_id

        where = self.path or self.name
        try:
            check_dataset_id(self.dataset_id)
        except ConfigError as exc:
            raise ConfigError(f"{where}: field 'dataset_id': {exc}") from None
        if not isinstance(self.transitions, int) or self.transitions < 1:
            raise ConfigError(f"{where}: field 'transitions' must be an integer >= 1, got {self.transitions!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"{where}: field 'seed' must be an integer >= 0, got {self.seed!r}")
        if not isinstance(self.action_noise, (int, float)) or not math.isfinite(self.action_noise) or self.action_noise < 0:
            raise ConfigError(f"{where}: field 'action_noise' must be a finite number >= 0, got {self.action_noise!r}")
        if not isinstance(self.policy, str) or not (self.policy == "random" or self.policy.endswith(".npz")):
            raise ConfigError(f"{where}: field 'policy' must be \"random\" or a path to a .npz actor, got {self.policy!r}")
        for name in ("ref_min_score", "ref_max_score"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, (int, float)) or not math.isfinite(v)):
                raise ConfigError(f"{where}: field '{name}' must be a finite number, got {v!r}")
        if self.ref_min_score is not None and self.ref_max_score is not None and self.ref_max_score <= self.ref_min_score:
            raise ConfigError(f"{where}: field 'ref_max_score' must exceed 'ref_min_score'")
        if self.checksum is not None and not (isinstance(self.checksum, str) and self.checksum.startswith("sha256:")):
            raise ConfigError(f"{where}: field 'checksum' must look like sha256:<hex>, got {self.checksum!r}")
        if self.data_format not in ("hdf5", "arrow"):
            raise ConfigError(f"{where}: field 'data_format' must be hdf5 or arrow, got {self.data_format!r}")
        for name in ("observation_dtype", "reward_dtype"):
            if getattr(self, name) not in _DTYPES:
                raise ConfigError(f"{where}: field '{name}' must be one of {', '.join(_DTYPES)}")
        if self.shipped is not None and not str(self.shipped).endswith((".hdf5", ".h5")):
            raise ConfigError(f"{where}: field 'shipped' must name a D4RL .hdf5 file, got {self.shipped!r}")

    @property
    def policy_path(self) -> Path | None:
        if self.policy == "random":
            return None
        base = self.path.parent if self.path is not None else datasets_dir()
        return base / self.policy

    @property
    def shipped_path(self) -> Path | None:
        if self.shipped is None:
            return None
        base = self.path.parent if self.path is not None else datasets_dir()
        return base / self.shipped


_FIELDS = {
    "dataset_id", "env_id", "transitions", "seed", "policy", "action_noise", "ref_min_score", "ref_max_score",
    "ref_source", "checksum", "shipped", "data_format", "observation_dtype", "reward_dtype", "description",
    "generated_with",
}  # fmt: skip


def load_card(path: str | os.PathLike[str]) -> DatasetCard:
    """Read and validate one card file; :class:`ConfigError` names the file and the field."""
    path = Path(path)
    try:
        raw: dict[str, Any] = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read dataset card ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from None
    unknown = sorted(set(raw) - _FIELDS)
    if unknown:
        raise ConfigError(f"{path}: unknown field(s) {', '.join(unknown)} (known: {', '.join(sorted(_FIELDS))})")
    for req in ("dataset_id", "env_id", "transitions"):
        if req not in raw:
            raise ConfigError(f"{path}: required field '{req}' is missing")
    return DatasetCard(name=path.stem, path=path, **raw)


def list_cards(folder: str | os.PathLike[str] | None = None) -> list[DatasetCard]:
    """Every card in ``folder`` (default :func:`datasets_dir`), sorted by name."""
    folder = Path(folder) if folder is not None else datasets_dir()
    if not folder.is_dir():
        return []
    return [load_card(p) for p in sorted(folder.glob("*.toml"))]


def find_card(name: str, folder: str | os.PathLike[str] | None = None) -> DatasetCard | None:
    """The card called ``name`` (file stem), or None."""
    if not name or "/" in name or os.sep in name or name.startswith("."):
        return None
    folder = Path(folder) if folder is not None else datasets_dir()
    path = folder / f"{name}.toml"
    return load_card(path) if path.is_file() else None


def get_card(name: str, folder: str | os.PathLike[str] | None = None) -> DatasetCard:
    card = find_card(name, folder)
    if card is None:
        names = ", ".join(c.name for c in list_cards(folder)) or "none"
        raise ConfigError(f"no dataset card named '{name}' in {Path(folder) if folder else datasets_dir()} (cards: {names})")
    return card


def card_for_dataset_id(dataset_id: str, folder: str | os.PathLike[str] | None = None) -> str | None:
    """Name of the card that builds ``dataset_id``, if any (for error messages)."""
    try:
        for card in list_cards(folder):
            if card.dataset_id == dataset_id:
                return card.name
    except ConfigError:
        return None
    return None
