"""D4RL-style HDF5 files <-> :class:`Transitions`.

Layout (one flat file, N rows per array)::

    observations [N, *obs]   actions [N, *act]   rewards [N] (or [N, 1])
    terminals [N]            timeouts [N]        next_observations [N, *obs] (optional)
    infos/...                metadata/...        (any nesting, carried as extras)

* ``terminals`` are terminations (the MDP ended: no bootstrap); ``timeouts`` are
  truncations (a time limit cut the episode: bootstrap through it). A timeout is never
  turned into a termination.
* Episodes end after every step flagged ``terminals`` or ``timeouts``. When
  ``next_observations`` is present, an episode also ends wherever
  ``next_observations[t] != observations[t + 1]`` without a flag (files that splice
  episodes without marking the cut), so that inside every episode next_obs[t] == obs[t+1].
* Without ``next_observations`` it is derived: ``observations[t + 1]`` inside an episode.
  The last step of each episode has no stored successor (D4RL's known issue: a loader
  that uses ``observations[t + 1]`` there bootstraps from the *next episode's* first
  state). offshift never crosses an episode: that step's next observation is set to its
  own observation. For a termination this is harmless (the target does not bootstrap);
  for a timeout it is an approximation -- the count of such steps is recorded in
  ``meta.attrs["d4rl"]["placeholder_next_observations"]`` and the file is marked
  ``"next_observations": "derived"``. (d4rl's ``qlearning_dataset`` drops those steps
  instead.) Files offshift writes always store ``next_observations``, so they never
  need this.
* ``timeouts`` may be absent (D4RL v0 files): then episodes end only at terminals.
* Everything else in the file (``infos/*``, ``metadata/*``, other datasets) is kept in
  ``extras`` by its path, attributes of every object in ``meta.attrs["hdf5_attrs"]``;
  offshift's own :class:`DatasetMeta` is stored as JSON text in ``metadata/offshift``, so
  provenance survives. A round trip is bit-exact for every array and attribute.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Any

import numpy as np

from offshift.atomic import atomic_path
from offshift.data._hdf5 import dataset_to_array, read_attrs, write_array, write_attrs
from offshift.data.transitions import DatasetMeta, Transitions, episode_starts_from_flags
from offshift.errors import DatasetError

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
CORE_KEYS = REQUIRED_KEYS + ("timeouts", "next_observations")
META_KEY = "metadata/offshift"
STARTS_KEY = "episode_starts"  # written only when flags and observations cannot recover the episodes


def load_d4rl(path: str | os.PathLike[str], *, allow_nonfinite: bool = False) -> Transitions:
    """Load a D4RL-style HDF5 file; every problem raises :class:`DatasetError` naming file and field."""
    import h5py

    path = Path(path)
    where = str(path)
    if not path.exists():
        raise DatasetError(f"{where}: no such file")
    if not path.is_file():
        raise DatasetError(f"{where}: not a file")
    try:
        if not h5py.is_hdf5(path):
            raise DatasetError(f"{where}: not an HDF5 file")
        with h5py.File(path, "r") as f:
            for key in REQUIRED_KEYS:
                if key not in f or not isinstance(f[key], h5py.Dataset):
                    raise DatasetError(f"{where}: required dataset '{key}' is missing")
            arrays = {key: dataset_to_array(f[key]) for key in CORE_KEYS
                      if key in f and isinstance(f[key], h5py.Dataset)}
            extras: dict[str, np.ndarray] = {}
            attrs: dict[str, dict[str, Any]] = {}
            root_attrs = read_attrs(f)
            if root_attrs:
                attrs["/"] = root_attrs
            meta_text = None
            starts = None
            for p, ds in _walk(f):
                a = read_attrs(ds)
                if a:
                    attrs[p] = a
                if isinstance(ds, h5py.Group):
                    continue
                if p in CORE_KEYS:
                    continue
                if p == META_KEY:
                    meta_text = dataset_to_array(ds)[()]
                    continue
                if p == STARTS_KEY:
                    starts = dataset_to_array(ds)
                    continue
                extras[p] = dataset_to_array(ds)
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise DatasetError(f"{where}: cannot read HDF5 data, the file may be truncated or damaged ({exc})") from None

    n = len(arrays["rewards"]) if arrays["rewards"].ndim else 0
    d4rl: dict[str, Any] = {}
    rewards = arrays["rewards"]
    if rewards.ndim == 2 and rewards.shape[1] == 1:
        rewards = rewards[:, 0]
        d4rl["rewards_shape"] = "column"
    if rewards.ndim != 1:
        raise DatasetError(f"{where}: dataset 'rewards' must be 1-D (or [N, 1]), got shape {arrays['rewards'].shape}")
    for key, arr in arrays.items():
        if arr.ndim == 0 or len(arr) != n:
            rows = 0 if arr.ndim == 0 else len(arr)
            raise DatasetError(f"{where}: dataset '{key}' has {rows} rows, expected {n} (the length of 'rewards')")
    if not np.issubdtype(rewards.dtype, np.number):
        raise DatasetError(f"{where}: dataset 'rewards' must be numeric, got {rewards.dtype}")
    terms = _flags(arrays["terminals"], "terminals", where, d4rl)
    truncs = _flags(arrays["timeouts"], "timeouts", where, d4rl) if "timeouts" in arrays else np.zeros(n, bool)
    if "timeouts" not in arrays:
        d4rl["timeouts"] = "absent"
    obs = arrays["observations"]

    if "next_observations" in arrays:
        next_obs = arrays["next_observations"]
        if next_obs.shape != obs.shape:
            raise DatasetError(
                f"{where}: dataset 'next_observations' has shape {next_obs.shape}, expected {obs.shape} "
                "(as 'observations')"
            )
        if starts is None:
            starts = _episode_starts(obs, next_obs, terms, truncs)
        else:
            starts = np.asarray(starts, dtype=np.int64)
    else:
        if starts is None:
            starts = episode_starts_from_flags(terms, truncs)
        next_obs, placeholders = _derive_next(obs, starts)
        d4rl["next_observations"] = "derived"
        d4rl["placeholder_next_observations"] = placeholders

    stored = _parse_meta(meta_text, where)
    meta_attrs = dict(stored.attrs) if stored is not None else {}
    if attrs:
        meta_attrs["hdf5_attrs"] = attrs
    else:
        meta_attrs.pop("hdf5_attrs", None)
    d4rl = {**(meta_attrs.get("d4rl") or {}), **d4rl}  # what an earlier load recorded, then this file
    if d4rl:
        meta_attrs["d4rl"] = d4rl
    meta = (stored or DatasetMeta()).replace(source=where, attrs=meta_attrs)
    return Transitions.validated(
        where=where,
        allow_nonfinite=allow_nonfinite,
        observations=obs,
        actions=arrays["actions"],
        rewards=rewards,
        next_observations=next_obs,
        terminations=terms,
        truncations=truncs,
        episode_starts=starts,
        meta=meta,
        extras=extras,
    )


def _walk(group: Any, prefix: str = "") -> Any:
    import h5py

    for name, obj in group.items():
        p = f"{prefix}{name}"
        yield p, obj
        if isinstance(obj, h5py.Group):
            yield from _walk(obj, p + "/")


def _flags(arr: np.ndarray, key: str, where: str, d4rl: dict[str, Any]) -> np.ndarray:
    if arr.dtype == np.bool_:
        return arr
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.number) or not np.all((arr == 0) | (arr == 1)):
        raise DatasetError(f"{where}: dataset '{key}' must hold booleans (or 0/1), got {arr.dtype} {arr.shape}")
    d4rl[f"{key}_dtype"] = arr.dtype.str  # restored on save
    return arr.astype(np.bool_)


def _bits(x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x).reshape(len(x), -1)
    if x.dtype.kind == "f" and x.dtype.itemsize in (2, 4, 8):
        return x.view(f"u{x.dtype.itemsize}")  # bitwise equality (NaN == NaN, -0 != +0)
    return x


def _episode_starts(obs: np.ndarray, next_obs: np.ndarray, terms: np.ndarray, truncs: np.ndarray) -> np.ndarray:
    n = len(obs)
    cut = np.logical_or(terms, truncs)
    if n > 1:
        broken = np.any(_bits(next_obs[:-1]) != _bits(obs[1:]), axis=1)
        cut = cut.copy()
        cut[:-1] |= broken
    return episode_starts_from_flags(cut, np.zeros(n, bool))


def _derive_next(obs: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, int]:
    n = len(obs)
    next_obs = np.empty_like(obs)
    if n == 0:
        return next_obs, 0
    next_obs[:-1] = obs[1:]
    last = np.append(starts[1:], n) - 1
    next_obs[last] = obs[last]  # no successor stored: see the module docstring
    return next_obs, int(len(last))


def _parse_meta(text: Any, where: str) -> DatasetMeta | None:
    if text is None:
        return None
    if isinstance(text, bytes):
        text = text.decode("utf-8")
    try:
        return DatasetMeta.from_json(str(text))
    except (ValueError, TypeError) as exc:
        raise DatasetError(f"{where}: dataset '{META_KEY}' is not valid offshift metadata ({exc})") from None


def save_d4rl(
    data: Transitions, path: str | os.PathLike[str], *, force: bool = False, compression: str | None = None
) -> Path:
    """Write ``data`` as a D4RL-style HDF5 file (temporary file, then rename).

    ``compression`` (e.g. ``"gzip"``) applies to the large arrays; readers decompress
    transparently. An existing file is refused unless ``force``.
    """
    import h5py

    path = Path(path)
    if path.exists() and not force:
        raise DatasetError(f"{path}: file already exists (pass --force to replace it)")
    if path.exists() and path.is_dir():
        raise DatasetError(f"{path}: is a folder, expected a file path ending in .hdf5")
    data.validate(where=str(path), allow_nonfinite=True)
    d4rl = dict(data.meta.attrs.get("d4rl", {}) or {})
    hdf5_attrs = dict(data.meta.attrs.get("hdf5_attrs", {}) or {})
    meta_attrs = {k: v for k, v in data.meta.attrs.items() if k not in ("d4rl", "hdf5_attrs")}
    if d4rl:
        meta_attrs["d4rl"] = d4rl  # how the original file was read (derived next_observations, dtypes)
    meta_json = data.meta.replace(attrs=meta_attrs).to_json()
    big = {"compression": compression, "shuffle": True} if compression else {}
    try:
        with atomic_path(path, overwrite=force) as tmp, h5py.File(tmp, "w") as f:
            rewards = data.rewards[:, None] if d4rl.get("rewards_shape") == "column" else data.rewards
            core = {
                "observations": data.observations,
                "actions": data.actions,
                "rewards": rewards,
                "terminals": _restore(data.terminations, d4rl.get("terminals_dtype")),
                "timeouts": _restore(data.truncations, d4rl.get("timeouts_dtype")),
                "next_observations": data.next_observations,
            }
            if d4rl.get("timeouts") == "absent" and not data.truncations.any():
                del core["timeouts"]
            for key, arr in core.items():
                f.create_dataset(key, data=arr, **(big if arr.nbytes > 1 << 16 else {}))
            for key, arr in data.extras.items():
                *parents, leaf = key.split("/")
                node = f
                for p in parents:
                    node = node.require_group(p)
                arr = np.asarray(arr)
                write_array(node, leaf, arr, **(big if arr.dtype != object and arr.nbytes > 1 << 16 else {}))
            if not np.array_equal(_recovered_starts(data), data.episode_starts):
                f.create_dataset(STARTS_KEY, data=data.episode_starts)
            meta_group = f.require_group("metadata")
            meta_group.create_dataset("offshift", data=meta_json, dtype=h5py.string_dtype("utf-8"))
            for p, a in hdf5_attrs.items():
                obj = f if p == "/" else f.get(p)
                if obj is not None:
                    write_attrs(obj, a)
    except FileExistsError:
        raise DatasetError(f"{path}: file already exists (pass --force to replace it)") from None
    except OSError as exc:
        reason = " ".join(str(exc.strerror or exc).split())[:300]  # HDF5's messages span lines, bury the errno
        if exc.errno == errno.ENOSPC or "errno = 28" in reason:
            reason = "no space left on the device"
        raise DatasetError(f"{path}: cannot write the file ({reason})") from None
    return path


def _restore(flags: np.ndarray, dtype: str | None) -> np.ndarray:
    return flags.astype(np.dtype(dtype)) if dtype else flags


def _recovered_starts(data: Transitions) -> np.ndarray:
    """The episode starts a reader of the written file will derive."""
    return _episode_starts(data.observations, data.next_observations, data.terminations, data.truncations)


__all__ = ["load_d4rl", "save_d4rl", "REQUIRED_KEYS"]
