"""Dataset cards: small TOML files in ``datasets/`` that say how to make a dataset.

A card ``datasets/<name>.toml`` describes one of three kinds of data.

**One behaviour policy** (the random cards; ``medium``, ``expert``, BCQ's ``imitate`` and
``imperfect``)::

    dataset_id = "offshift/hopper-random-v0"   # Minari id it is built into
    env_id = "Hopper-v5"                        # gymnasium id
    policy = "random"                           # or "policies/hopper-expert.npz" (format: offshift.data.npz_actor)
    action_noise = 0.0                          # Gaussian std added to the policy's actions (clipped);
                                                # for Discrete actions: probability of a uniform random action
    random_action_prob = 0.0                    # probability of a uniformly random action instead (BCQ's imperfect)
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
    [policy_info]                               # optional: how the policy was trained (shown by `datasets list/info`)
    command = "offshift online --algo td3 --env Hopper-v5 --steps 1000000 --seed 0 --out runs/hopper-td3-s0"
    steps = 1_000_000                           # env steps of training at the exported checkpoint
    seed = 0
    mean_return = 3210.5                        # evaluation return of the exported (deterministic) policy
    eval_episodes = 10                          # optional, as are return_std, normalized_score,
                                                # checkpoint, wall_time_s (training cost) and notes
    [generated_with]                            # informational: versions the checksum was made with
    gymnasium = "1.4.0"

**A mixture** (``medium-expert``): no top-level ``policy``/``action_noise``/
``random_action_prob``/``[policy_info]``; instead one ``[[segments]]`` table per part, each
with its own ``policy``, ``action_noise``, ``random_action_prob``, ``transitions`` and optional
``[segments.policy_info]``. Segments are generated one after the other; each ends with its
own cut (truncated) episode, so no episode spans two segments. The top-level
``transitions`` is optional and, if given, must equal the sum. Seeds: see
:mod:`offshift.collect.rollout`.

**The replay buffer of a training run** (``medium-replay``)::

    source = "replay"
    run_checkpoint = "../runs/hopper-td3-s0/checkpoints/step_000150000.pt"   # relative to the card's folder
    train_command = "offshift online --algo td3 --env Hopper-v5 ... --out runs/hopper-td3-s0"
    transitions = 10_000                        # optional: keep N of the buffer's transitions (default: all)
    replay_select = "first"                     # "first" N, or "episodes": a seeded random subset of whole
                                                # episodes (chronological order), the last one cut to fit N

No ``policy``/``action_noise``/``segments``; ``observation_dtype``/``reward_dtype`` must be
float32 (what the buffer holds). See :func:`offshift.collect.replay.replay_transitions`.

Relative paths (``policy``, ``shipped``, ``run_checkpoint``) are relative to the card's folder.
Unknown keys are errors at every level (a typo must not silently change a dataset).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from offshift.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

_DTYPES = ("float32", "float64")


def datasets_dir() -> Path:
    """The cards folder: ``$OFFSHIFT_DATASETS_DIR``, else the shipped ``datasets/`` (the
    installed package's copy, or the checkout's: :func:`offshift._resources.shipped_datasets_dir`)."""
    from offshift._resources import shipped_datasets_dir

    env = os.environ.get("OFFSHIFT_DATASETS_DIR")
    if env:
        return Path(env)
    return shipped_datasets_dir()


def _where(path: Path | None, name: str) -> str:
    return str(path) if path is not None else name


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True, kw_only=True)
class PolicyInfo:
    """How a behaviour policy was trained, as a card's ``[policy_info]`` table records it."""

    command: str
    """The command that trained it (``offshift online ...``)."""
    steps: int
    """Environment steps of training at the exported checkpoint."""
    seed: int
    """Seed of the training run."""
    mean_return: float
    """Mean evaluation return of the exported policy (raw task return, deterministic actions)."""
    return_std: float | None = None
    eval_episodes: int | None = None
    normalized_score: float | None = None
    checkpoint: str | None = None
    """The checkpoint the actor was exported from (``offshift datasets export-policy``)."""
    wall_time_s: float | None = None
    """Training cost: wall-clock seconds of the run up to ``steps``."""
    notes: str = ""

    def check(self, where: str) -> None:
        if not isinstance(self.command, str) or not self.command.strip():
            raise ConfigError(f"{where}: field 'command' must be a non-empty string")
        for name in ("steps", "seed"):
            v = getattr(self, name)
            if not _is_int(v) or v < 0:
                raise ConfigError(f"{where}: field '{name}' must be an integer >= 0, got {v!r}")
        if not _is_number(self.mean_return):
            raise ConfigError(f"{where}: field 'mean_return' must be a finite number, got {self.mean_return!r}")
        for name in ("return_std", "normalized_score", "wall_time_s"):
            v = getattr(self, name)
            if v is not None and not _is_number(v):
                raise ConfigError(f"{where}: field '{name}' must be a finite number, got {v!r}")
        if self.eval_episodes is not None and (not _is_int(self.eval_episodes) or self.eval_episodes < 1):
            raise ConfigError(f"{where}: field 'eval_episodes' must be an integer >= 1, got {self.eval_episodes!r}")
        for name in ("checkpoint", "notes"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, str):
                raise ConfigError(f"{where}: field '{name}' must be a string, got {v!r}")

    def summary(self) -> str:
        """One line: return, steps, seed (and cost); the command is shown separately."""
        ret = f"return {self.mean_return:.6g}"
        if self.return_std is not None:
            ret += f" ± {self.return_std:.3g}"
        if self.eval_episodes is not None:
            ret += f" ({self.eval_episodes} episodes)"
        if self.normalized_score is not None:
            ret += f", normalized {self.normalized_score:.4g}"
        out = f"{ret}; trained {self.steps} steps, seed {self.seed}"
        if self.wall_time_s is not None:
            out += f", {self.wall_time_s / 3600:.3g} h"
        return out


_POLICY_INFO_FIELDS = {f.name for f in dataclasses.fields(PolicyInfo)}


def _policy_info(raw: Any, where: str) -> PolicyInfo:
    if isinstance(raw, PolicyInfo):
        raw.check(where)
        return raw
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where} must be a table, got {raw!r}")
    unknown = sorted(set(raw) - _POLICY_INFO_FIELDS)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)} (known: "
                          f"{', '.join(sorted(_POLICY_INFO_FIELDS))})")
    for req in ("command", "steps", "seed", "mean_return"):
        if req not in raw:
            raise ConfigError(f"{where}: required field '{req}' is missing")
    info = PolicyInfo(**raw)
    info.check(where)
    return info


def _check_policy_fields(where: str, policy: Any, action_noise: Any, random_action_prob: Any) -> None:
    if not isinstance(policy, str) or not (policy == "random" or policy.endswith(".npz")):
        raise ConfigError(f"{where}: field 'policy' must be \"random\" or a path to a .npz actor, got {policy!r}")
    if not _is_number(action_noise) or action_noise < 0:
        raise ConfigError(f"{where}: field 'action_noise' must be a finite number >= 0, got {action_noise!r}")
    if not _is_number(random_action_prob) or not 0.0 <= random_action_prob <= 1.0:
        raise ConfigError(f"{where}: field 'random_action_prob' must be a number in [0, 1], got {random_action_prob!r}")


@dataclass(frozen=True, kw_only=True)
class Segment:
    """One part of a generated dataset: a behaviour policy, its noise and a transition count."""

    transitions: int
    policy: str = "random"
    action_noise: float = 0.0
    random_action_prob: float = 0.0
    policy_info: PolicyInfo | None = None


_SEGMENT_FIELDS = {f.name for f in dataclasses.fields(Segment)}


def _segment(raw: Any, where: str) -> Segment:
    if isinstance(raw, Segment):
        seg = raw
    else:
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{where} must be a table, got {raw!r}")
        unknown = sorted(set(raw) - _SEGMENT_FIELDS)
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)} (known: "
                              f"{', '.join(sorted(_SEGMENT_FIELDS))})")
        for req in ("policy", "transitions"):
            if req not in raw:
                raise ConfigError(f"{where}: required field '{req}' is missing")
        raw = dict(raw)
        if raw.get("policy_info") is not None:
            raw["policy_info"] = _policy_info(raw["policy_info"], f"{where}.policy_info")
        seg = Segment(**raw)
    if not _is_int(seg.transitions) or seg.transitions < 1:
        raise ConfigError(f"{where}: field 'transitions' must be an integer >= 1, got {seg.transitions!r}")
    _check_policy_fields(where, seg.policy, seg.action_noise, seg.random_action_prob)
    if seg.policy_info is not None:
        _policy_info(seg.policy_info, f"{where}.policy_info")
    return seg


SOURCES = ("generate", "replay")
REPLAY_SELECT = ("first", "episodes")


@dataclass(frozen=True, kw_only=True)
class DatasetCard:
    """How to make one dataset, read from ``datasets/<name>.toml`` (format: module docstring)."""

    name: str
    """Card name (file stem), what ``offshift datasets build NAME`` takes."""
    dataset_id: str
    """Minari id the dataset is built into (namespace ``offshift``)."""
    env_id: str
    """Gymnasium environment id, e.g. ``Hopper-v5``."""
    transitions: int | None = None
    """Transitions to collect (the last episode of each segment is cut, truncated, to fit); for
    a mixture the sum of its segments; for a replay card the number kept (None = all)."""
    seed: int = 0
    """Seeds the episode resets, the behaviour policy's randomness and the action noise."""
    source: str = "generate"
    """``generate`` (roll out behaviour policies) or ``replay`` (an online run's replay buffer)."""
    policy: str = "random"
    """``random`` (uniform over the action space) or a ``.npz`` actor relative to the card's folder."""
    action_noise: float = 0.0
    """Gaussian std added to continuous actions (then clipped); epsilon for discrete actions."""
    random_action_prob: float = 0.0
    """Probability of a uniformly random action in place of the policy's (then no Gaussian noise)."""
    segments: tuple[Segment, ...] = ()
    """A mixture's parts, generated in order; empty for a single-policy card."""
    policy_info: PolicyInfo | None = None
    """How the (single) policy was trained; for a replay card, the run at ``run_checkpoint``."""
    run_checkpoint: str | None = None
    """Replay cards: the ``offshift online`` checkpoint whose buffer is the data."""
    train_command: str | None = None
    """Replay cards: the command that writes ``run_checkpoint``."""
    replay_select: str = "first"
    """Replay cards with ``transitions``: ``first`` N, or ``episodes`` (seeded subset of whole episodes)."""
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    ref_source: str | None = None
    checksum: str | None = None
    """Expected ``Transitions.checksum()``; ``datasets build`` refuses a mismatch."""
    shipped: str | None = None
    """Path (relative to the card's folder) of a shipped D4RL file holding exactly this card's data."""
    data_format: str = "hdf5"
    observation_dtype: str = "float32"
    reward_dtype: str = "float32"
    description: str = ""
    generated_with: Mapping[str, str] = field(default_factory=dict)
    path: Path | None = None
    """The card file."""

    def __post_init__(self) -> None:
        from offshift.data.minari_layout import check_dataset_id  # here: `import offshift.data.cards` stays numpy-free

        where = _where(self.path, self.name)
        try:
            check_dataset_id(self.dataset_id)
        except ConfigError as exc:
            raise ConfigError(f"{where}: field 'dataset_id': {exc}") from None
        if not _is_int(self.seed) or self.seed < 0:
            raise ConfigError(f"{where}: field 'seed' must be an integer >= 0, got {self.seed!r}")
        if self.source not in SOURCES:
            raise ConfigError(f"{where}: field 'source' must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if self.transitions is not None and (not _is_int(self.transitions) or self.transitions < 1):
            raise ConfigError(f"{where}: field 'transitions' must be an integer >= 1, got {self.transitions!r}")
        _check_policy_fields(where, self.policy, self.action_noise, self.random_action_prob)
        if self.policy_info is not None:
            object.__setattr__(self, "policy_info", _policy_info(self.policy_info, f"{where}: [policy_info]"))
        segments = tuple(_segment(s, f"{where}: [[segments]] #{i + 1}") for i, s in enumerate(self.segments))
        object.__setattr__(self, "segments", segments)
        single = ("policy", "action_noise", "random_action_prob")
        if self.source == "replay":
            self._check_replay(where)
        else:
            for name in ("run_checkpoint", "train_command"):
                if getattr(self, name) is not None:
                    raise ConfigError(f"{where}: field '{name}' is only for source = \"replay\" cards")
            if self.replay_select != "first":
                raise ConfigError(f"{where}: field 'replay_select' is only for source = \"replay\" cards")
            if segments:
                given = [n for n in single if getattr(self, n) != _DEFAULTS[n]]
                if given or self.policy_info is not None:
                    names = ", ".join(given + (["policy_info"] if self.policy_info is not None else []))
                    raise ConfigError(f"{where}: field(s) {names} belong inside each [[segments]] table "
                                      "of a mixture card")
                total = sum(s.transitions for s in segments)
                if self.transitions is None:
                    object.__setattr__(self, "transitions", total)
                elif self.transitions != total:
                    raise ConfigError(
                        f"{where}: field 'transitions' ({self.transitions}) must equal the sum of the "
                        f"segments' ({total})"
                    )
            elif self.transitions is None:
                raise ConfigError(f"{where}: required field 'transitions' is missing")
        for name in ("ref_min_score", "ref_max_score"):
            v = getattr(self, name)
            if v is not None and not _is_number(v):
                raise ConfigError(f"{where}: field '{name}' must be a finite number, got {v!r}")
        if (self.ref_min_score is not None and self.ref_max_score is not None
                and self.ref_max_score <= self.ref_min_score):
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

    def _check_replay(self, where: str) -> None:
        bad = [n for n in ("policy", "action_noise", "random_action_prob") if getattr(self, n) != _DEFAULTS[n]]
        if self.segments:
            bad.append("segments")
        if bad:
            raise ConfigError(f"{where}: field(s) {', '.join(bad)} do not apply to a source = \"replay\" card")
        for name in ("run_checkpoint", "train_command"):
            v = getattr(self, name)
            if not isinstance(v, str) or not v.strip():
                raise ConfigError(f"{where}: field '{name}' is required for a source = \"replay\" card")
        if not self.run_checkpoint.endswith(".pt"):  # type: ignore[union-attr]
            raise ConfigError(f"{where}: field 'run_checkpoint' must name a checkpoint .pt file, got "
                              f"{self.run_checkpoint!r}")
        if self.replay_select not in REPLAY_SELECT:
            raise ConfigError(f"{where}: field 'replay_select' must be one of {', '.join(REPLAY_SELECT)}, got "
                              f"{self.replay_select!r}")
        if self.replay_select != "first" and self.transitions is None:
            raise ConfigError(f"{where}: field 'replay_select' = {self.replay_select!r} needs 'transitions'")
        for name in ("observation_dtype", "reward_dtype"):
            if getattr(self, name) != "float32":
                raise ConfigError(f"{where}: field '{name}' must be float32 for a replay card (the "
                                  "buffer stores float32)")

    # -- derived ---------------------------------------------------------------------------
    @property
    def base_dir(self) -> Path:
        return self.path.parent if self.path is not None else datasets_dir()

    def resolve(self, relative: str) -> Path:
        """A path named in the card, relative to the card's folder (absolute paths kept)."""
        return self.base_dir / Path(relative).expanduser()

    @property
    def parts(self) -> tuple[Segment, ...]:
        """What a generate card rolls out: its segments, or the one implied by the top-level fields."""
        if self.source != "generate":
            return ()
        if self.segments:
            return self.segments
        assert self.transitions is not None
        return (Segment(transitions=self.transitions, policy=self.policy, action_noise=self.action_noise,
                        random_action_prob=self.random_action_prob, policy_info=self.policy_info),)

    def policy_path_of(self, policy: str) -> Path | None:
        return None if policy == "random" else self.resolve(policy)

    @property
    def shipped_path(self) -> Path | None:
        return None if self.shipped is None else self.resolve(self.shipped)

    @property
    def checkpoint_path(self) -> Path | None:
        return None if self.run_checkpoint is None else self.resolve(self.run_checkpoint)

    @property
    def policy_label(self) -> str:
        """Short description of where the data comes from, for ``datasets list``."""
        if self.source == "replay":
            return "replay buffer"
        return " + ".join(_part_label(p) for p in self.parts)

    def policy_lines(self) -> list[str]:
        """Human-readable lines: each part's policy, noise and training (``datasets info``)."""
        lines: list[str] = []
        if self.source == "replay":
            lines.append(f"replay buffer of {self.run_checkpoint}"
                         + (f" ({self.replay_select} {self.transitions} transitions)" if self.transitions
                            else " (all)"))
            lines.append(f"  produced by: {self.train_command}")
            if self.policy_info is not None:
                lines += _info_lines(self.policy_info, "  ")
            return lines
        parts = self.parts
        for i, p in enumerate(parts):
            head = f"segment {i + 1}: " if len(parts) > 1 else ""
            lines.append(f"{head}{_part_label(p)}, {p.transitions} transitions")
            if p.policy_info is not None:
                lines += _info_lines(p.policy_info, "  ")
        return lines


_DEFAULTS = {"policy": "random", "action_noise": 0.0, "random_action_prob": 0.0}


def _part_label(p: Segment) -> str:
    name = p.policy if p.policy == "random" else Path(p.policy).stem
    noise = []
    if p.action_noise:
        noise.append(f"noise {p.action_noise:g}")
    if p.random_action_prob:
        noise.append(f"random {p.random_action_prob:g}")
    return name + (f" ({', '.join(noise)})" if noise else "")


def _info_lines(info: PolicyInfo, indent: str) -> list[str]:
    lines = [f"{indent}{info.summary()}", f"{indent}trained by: {info.command}"]
    if info.checkpoint:
        lines.append(f"{indent}checkpoint: {info.checkpoint}")
    if info.notes:
        lines.append(f"{indent}notes: {info.notes}")
    return lines


_FIELDS = {
    "dataset_id", "env_id", "transitions", "seed", "source", "policy", "action_noise", "random_action_prob",
    "segments", "policy_info", "run_checkpoint", "train_command", "replay_select", "ref_min_score",
    "ref_max_score", "ref_source", "checksum", "shipped", "data_format", "observation_dtype", "reward_dtype",
    "description", "generated_with",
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
    for req in ("dataset_id", "env_id"):
        if req not in raw:
            raise ConfigError(f"{path}: required field '{req}' is missing")
    if "segments" in raw:
        if not isinstance(raw["segments"], list) or not raw["segments"]:
            raise ConfigError(f"{path}: field 'segments' must be one or more [[segments]] tables")
        given = [n for n in ("policy", "action_noise", "random_action_prob", "policy_info") if n in raw]
        if given:
            raise ConfigError(f"{path}: field(s) {', '.join(given)} belong inside each [[segments]] table "
                              "of a mixture card")
        raw["segments"] = tuple(raw["segments"])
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
        raise ConfigError(f"no dataset card named '{name}' in {Path(folder) if folder else datasets_dir()} "
                          f"(cards: {names})")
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
