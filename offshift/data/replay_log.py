"""The replay recording of an ``offshift online --record-replay`` run: format, writer, reader.

An online run that records writes every transition its collector takes, raw, under
``RUN/replay/``; a replay card (D4RL's medium-replay: every transition the run inserted into
its buffer up to a checkpoint) is read from it by :mod:`offshift.collect.replay`. Format
``offshift-replay-log/1``:

``manifest.json`` (written last, atomically: it is the commit point)::

    {"format": "offshift-replay-log/1",
     "env_id": "Hopper-v5", "env_kwargs": {}, "seed": 0, "algorithm": "td3",
     "buffer_size": 1000000,        # the run's replay capacity (a ring: what its buffer held)
     "env_steps_per_step": 1,       # env steps per trainer step: checkpoint step_N.pt is N * this
     "steps": 50000,                # env steps recorded, in order from the run's first
     "episodes": 51,                # episodes finished within them
     "parts": [{"file": "part_000000.npz", "start": 0, "steps": 10000, "episodes": 11,
                "sha256": "..."}, ...]}

``part_NNNNNN.npz`` (``numpy.savez``, no pickles), one per flush, parts contiguous in env
steps; rows are env steps ``start .. start + steps - 1``:

    observations       [n, *obs]  float32   s_t
    actions            [n, *act]  float32 (Box) / int64 (Discrete)
    rewards            [n]        float64   the env's reward, raw: no shift, scale or bonus
    next_observations  [n, *obs]  float32   s_{t+1}, the true final observation at an episode end
    terminations       [n]        bool
    truncations        [n]        bool
    episode_index      [k]        int64     run episode index of each episode that starts here
    episode_start      [k]        int64     its first env step
    episode_seed       [k]        int64     its reset seed

The run flushes a part at each checkpoint, before the checkpoint is written, so a checkpoint
at env step N always has a recorded prefix of N steps; a resumed run cuts the recording back
to its checkpoint's step count (:meth:`ReplayLogWriter.cut`). This module is formats only:
numpy, json and :mod:`offshift.atomic`, nothing above ``data/``.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from offshift.atomic import atomic_path, write_json_atomic
from offshift.errors import DatasetError

FORMAT = "offshift-replay-log/1"
MANIFEST = "manifest.json"
STEP_FIELDS = ("observations", "actions", "rewards", "next_observations", "terminations", "truncations")
EPISODE_FIELDS = ("episode_index", "episode_start", "episode_seed")
_INT_FIELDS = ("seed", "buffer_size", "env_steps_per_step", "steps", "episodes")


def part_name(index: int) -> str:
    return f"part_{index:06d}.npz"


def has_recording(folder: str | os.PathLike[str]) -> bool:
    """Whether ``folder`` (a run's ``replay/``) holds a recording, complete or damaged."""
    return Path(folder).is_dir()


@dataclass(frozen=True)
class PartInfo:
    file: str
    start: int
    steps: int
    episodes: int
    """Episodes that *start* in this part."""
    sha256: str


@dataclass(frozen=True)
class ReplayLog:
    """A recording's manifest, checked."""

    folder: Path
    env_id: str
    env_kwargs: Mapping[str, Any]
    seed: int
    algorithm: str | None
    buffer_size: int
    env_steps_per_step: int
    steps: int
    episodes: int
    parts: tuple[PartInfo, ...]

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT, "env_id": self.env_id, "env_kwargs": dict(self.env_kwargs), "seed": self.seed,
            "algorithm": self.algorithm, "buffer_size": self.buffer_size,
            "env_steps_per_step": self.env_steps_per_step, "steps": self.steps, "episodes": self.episodes,
            "parts": [vars(p) for p in self.parts],
        }


def read_manifest(folder: str | os.PathLike[str]) -> ReplayLog:
    """The manifest of the recording in ``folder``; :class:`DatasetError` naming the file and field."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{path}: not found (a replay recording's manifest; the run was interrupted before "
                           "its first checkpoint, or the file was removed)")
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not readable JSON ({type(exc).__name__}: {exc}); truncated?") from None
    if not isinstance(raw, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(raw).__name__}")
    if raw.get("format") != FORMAT:
        raise DatasetError(f"{path}: field 'format' is {raw.get('format')!r}, this offshift reads {FORMAT!r}")
    for name in (*_INT_FIELDS, "env_id", "parts"):
        if name not in raw:
            raise DatasetError(f"{path}: field '{name}' is missing")
    for name in _INT_FIELDS:
        v = raw[name]
        if not isinstance(v, int) or isinstance(v, bool) or v < (1 if name in ("buffer_size", "env_steps_per_step")
                                                                   else 0):
            raise DatasetError(f"{path}: field '{name}' must be a non-negative integer, got {v!r}")
    if not isinstance(raw["env_id"], str):
        raise DatasetError(f"{path}: field 'env_id' must be a string, got {raw['env_id']!r}")
    if not isinstance(raw["parts"], list):
        raise DatasetError(f"{path}: field 'parts' must be a list, got {type(raw['parts']).__name__}")
    parts: list[PartInfo] = []
    at = 0
    for i, p in enumerate(raw["parts"]):
        where = f"{path}: field 'parts[{i}]'"
        if not isinstance(p, dict) or set(p) != {"file", "start", "steps", "episodes", "sha256"}:
            raise DatasetError(f"{where} must have exactly file, start, steps, episodes, sha256, got {p!r}")
        for name in ("start", "steps", "episodes"):
            if not isinstance(p[name], int) or isinstance(p[name], bool) or p[name] < 0:
                raise DatasetError(f"{where}.{name} must be a non-negative integer, got {p[name]!r}")
        if p["start"] != at:
            raise DatasetError(f"{where}.start is {p['start']}, expected {at} (parts are contiguous)")
        if not isinstance(p["file"], str) or "/" in p["file"] or not isinstance(p["sha256"], str):
            raise DatasetError(f"{where}: file and sha256 must be strings (a file name in {folder})")
        at += p["steps"]
        parts.append(PartInfo(p["file"], p["start"], p["steps"], p["episodes"], p["sha256"]))
    if at != raw["steps"]:
        raise DatasetError(f"{path}: field 'steps' is {raw['steps']}, its parts hold {at}")
    kwargs = raw.get("env_kwargs") or {}
    if not isinstance(kwargs, dict):
        raise DatasetError(f"{path}: field 'env_kwargs' must be an object, got {kwargs!r}")
    algorithm = raw.get("algorithm")
    return ReplayLog(folder, raw["env_id"], kwargs, raw["seed"], algorithm if isinstance(algorithm, str) else None,
                     raw["buffer_size"], raw["env_steps_per_step"], raw["steps"], raw["episodes"], tuple(parts))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_part(log: ReplayLog, index: int) -> dict[str, np.ndarray]:
    """Part ``index``'s arrays, checked against the manifest; :class:`DatasetError` naming file and field."""
    info = log.parts[index]
    path = log.folder / info.file
    if not path.is_file():
        raise DatasetError(f"{path}: not found (part {index} of the recording in {log.folder / MANIFEST})")
    if _sha256(path) != info.sha256:
        raise DatasetError(f"{path}: content does not match field 'parts[{index}].sha256' of {log.folder / MANIFEST} "
                           "(truncated or overwritten)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise DatasetError(f"{path}: not a readable part ({type(exc).__name__}: {exc})") from None
    for name in (*STEP_FIELDS, *EPISODE_FIELDS):
        if name not in arrays:
            raise DatasetError(f"{path}: field '{name}' is missing")
        want = info.steps if name in STEP_FIELDS else info.episodes
        if arrays[name].ndim < 1 or arrays[name].shape[0] != want:
            raise DatasetError(f"{path}: field '{name}' has shape {arrays[name].shape}, the manifest says "
                               f"{want} rows")
    return arrays


def read_steps(log: ReplayLog, steps: int) -> dict[str, np.ndarray]:
    """The first ``steps`` recorded env steps (and the episodes starting in them), parts concatenated."""
    if not 0 <= steps <= log.steps:
        raise DatasetError(f"{log.folder / MANIFEST}: field 'steps' is {log.steps}, {steps} were asked for")
    chunks: list[dict[str, np.ndarray]] = []
    for i, info in enumerate(log.parts):
        if info.start >= steps:
            break
        a = read_part(log, i)
        n = min(info.steps, steps - info.start)
        keep = a["episode_start"] < info.start + n
        chunks.append({**{k: a[k][:n] for k in STEP_FIELDS}, **{k: a[k][keep] for k in EPISODE_FIELDS}})
    if not chunks:
        raise DatasetError(f"{log.folder / MANIFEST}: the recording holds no steps")
    return {k: np.concatenate([c[k] for c in chunks]) for k in (*STEP_FIELDS, *EPISODE_FIELDS)}


class ReplayLogWriter:
    """Appends raw transitions and flushes them as parts; :meth:`cut` rolls back on resume."""

    def __init__(self, folder: str | os.PathLike[str], *, env_id: str, env_kwargs: Mapping[str, Any] | None = None,
                 seed: int, algorithm: str | None, buffer_size: int, env_steps_per_step: int) -> None:
        self.log = ReplayLog(Path(folder), env_id, dict(env_kwargs or {}), int(seed), algorithm, int(buffer_size),
                             int(env_steps_per_step), 0, 0, ())
        self._fresh = True  # nothing of this run on disk yet: a first flush replaces whatever is there
        self._rows: dict[str, list[Any]] = {k: [] for k in (*STEP_FIELDS, *EPISODE_FIELDS)}

    @property
    def steps(self) -> int:
        """Env steps recorded so far, flushed or not."""
        return self.log.steps + len(self._rows["rewards"])

    def start_episode(self, episode: int, seed: int) -> None:
        self._rows["episode_index"].append(int(episode))
        self._rows["episode_start"].append(self.steps)
        self._rows["episode_seed"].append(int(seed))

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray,
            terminated: bool, truncated: bool) -> None:
        # copies: an env may hand out (and later overwrite) the same observation array
        for name, v in zip(STEP_FIELDS, (np.array(obs), np.array(action), float(reward), np.array(next_obs),
                                         bool(terminated), bool(truncated))):
            self._rows[name].append(v)

    def flush(self) -> None:
        """Write the pending rows as one part, then the manifest (nothing pending: only the manifest)."""
        r = self._rows
        n = len(r["rewards"])
        parts = list(self.log.parts)
        if n:
            arrays = {
                "observations": np.asarray(np.stack(r["observations"]), dtype=np.float32),
                "actions": np.stack(r["actions"]),
                "rewards": np.asarray(r["rewards"], dtype=np.float64),
                "next_observations": np.asarray(np.stack(r["next_observations"]), dtype=np.float32),
                "terminations": np.asarray(r["terminations"], dtype=bool),
                "truncations": np.asarray(r["truncations"], dtype=bool),
                **{k: np.asarray(r[k], dtype=np.int64) for k in EPISODE_FIELDS},
            }
            parts.append(self._write_part(len(parts), self.log.steps, arrays))
        elif not self._fresh:
            return
        finished = int(sum(r["terminations"][i] or r["truncations"][i] for i in range(n)))
        self._commit(parts, self.log.steps + n, self.log.episodes + finished)
        self._rows = {k: [] for k in self._rows}

    def cut(self, steps: int) -> ReplayLog:
        """Cut the recording on disk back to its first ``steps`` env steps and continue from there.

        :class:`DatasetError` if it holds fewer (the run recorded less than its checkpoint: it
        was not recording then) or was made by another run (env, seed)."""
        log = read_manifest(self.log.folder)
        path = self.log.folder / MANIFEST
        for name in ("env_id", "seed", "buffer_size", "env_steps_per_step"):
            if getattr(log, name) != getattr(self.log, name):
                raise DatasetError(f"{path}: field '{name}' is {getattr(log, name)!r}, this run's is "
                                   f"{getattr(self.log, name)!r}")
        if log.steps < steps:
            raise DatasetError(f"{path}: field 'steps' is {log.steps}, the checkpoint is at env step {steps}: the "
                               "recording does not cover it (was the run started without --record-replay?)")
        parts: list[PartInfo] = []
        finished = 0
        for i, info in enumerate(log.parts):
            if info.start >= steps:
                break
            a = read_part(log, i)
            if info.start + info.steps > steps:  # the part straddles the checkpoint: rewrite its prefix
                n = steps - info.start
                keep = a["episode_start"] < steps
                a = {**{k: a[k][:n] for k in STEP_FIELDS}, **{k: a[k][keep] for k in EPISODE_FIELDS}}
                info = self._write_part(i, info.start, a)
            finished += int(np.sum(a["terminations"] | a["truncations"]))
            parts.append(info)
        self._rows = {k: [] for k in self._rows}
        self.log = log
        self._commit(parts, steps, finished)
        return self.log

    # -- internals ----------------------------------------------------------------------
    def _write_part(self, index: int, start: int, arrays: Mapping[str, np.ndarray]) -> PartInfo:
        dest = self.log.folder / part_name(index)
        named: dict[str, Any] = dict(arrays)  # Any: numpy's stub would match a value to allow_pickle
        with atomic_path(dest, overwrite=True) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **named)
            sha = _sha256(tmp)
        return PartInfo(dest.name, int(start), int(arrays["rewards"].shape[0]),
                        int(arrays["episode_index"].shape[0]), sha)

    def _commit(self, parts: list[PartInfo], steps: int, episodes: int) -> None:
        import dataclasses

        self.log = dataclasses.replace(self.log, steps=int(steps), episodes=int(episodes), parts=tuple(parts))
        write_json_atomic(self.log.folder / MANIFEST, self.log.to_json())
        self._fresh = False
        listed = {p.file for p in parts}
        for stale in self.log.folder.glob("part_*.npz"):  # beyond a cut, or from a replaced attempt
            if stale.name not in listed:
                stale.unlink(missing_ok=True)
