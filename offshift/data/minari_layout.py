"""Minari's storage layout as offshift reads and writes it: names, ids, and episodes <-> flat arrays.

Minari 0.5.x stores a dataset at ``<root>/<namespace>/<name>-vN/data/``:

* ``metadata.json`` -- ``dataset_id``, ``data_format`` (``hdf5`` | ``arrow`` | ``parquet``),
  serialized ``observation_space`` / ``action_space``, ``env_spec``, totals, reference
  scores, ``minari_version`` and free metadata (author, description, ...).
* HDF5: ``main_data.hdf5`` with one group ``episode_{i}`` per episode holding
  ``observations`` (T+1 rows: the reset observation and every step's result), ``actions``,
  ``rewards``, ``terminations``, ``truncations`` (T rows), an optional ``infos`` group,
  and attributes ``id``, ``seed``, ``options/...``, ``total_steps`` and any episode
  metadata a collector added.
* Arrow/Parquet: one folder ``{i}/`` per episode with ``part-0.arrow`` (all columns T+1
  rows; actions, rewards and flags padded by one row) and ``metadata.json`` (``id``,
  ``total_steps``, ``seed``, ``options``, ...): :mod:`offshift.data.minari_arrow`.

Flattening: inside episode e with observation rows ``o[0..T]``, transition t has
``observations[t] = o[t]`` and ``next_observations[t] = o[t+1]``; the last transition
carries the episode's final observation. Transition i of the flat arrays therefore reads
rows ``i + e(i)`` and ``i + e(i) + 1`` of the concatenated observation rows, where e(i) is
its episode index -- the offset that a loader which concatenates observations and drops
only the very last row gets wrong for every episode after the first (:func:`gather`, and
its inverse :func:`episode_observations`).

Minari's private names (the id rule, the root, the image-space test) are reached through
:mod:`offshift.data._minari_compat` only.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offshift.data import _minari_compat as compat
from offshift.data.transitions import Transitions
from offshift.errors import ConfigError, DatasetError

DATA_FORMATS = ("hdf5", "arrow")
"""Backends :func:`offshift.data.minari_write.save_minari` writes."""
METADATA_FILE = "metadata.json"
HDF5_FILE = "main_data.hdf5"
EXTRAS_FILE = "offshift_extras.hdf5"
"""Side file for extras that are not Minari infos (Minari ignores it)."""
FLAT_FILE = "offshift_flat.hdf5"
"""In-folder read cache of a dataset offshift wrote (:mod:`offshift.data.minari_cache`)."""
NAMESPACE_FILE = "namespace_metadata.json"
INFO_PREFIX = "minari/infos/"
"""Key prefix of Minari infos in :attr:`Transitions.extras`."""
MANAGED_KEYS = frozenset(
    {
        "total_episodes",
        "total_steps",
        "data_format",
        "observation_space",
        "action_space",
        "env_spec",
        "dataset_id",
        "minari_version",
        "dataset_size",
        "ref_min_score",
        "ref_max_score",
        "offshift",
    }
)
"""metadata.json keys offshift computes or maps to DatasetMeta fields; the rest pass through."""
NATIVE_ATTRS = ("episodes", "minari_metadata", "minari_infos")
"""meta.attrs keys stored natively in Minari's layout (not inside the "offshift" blob)."""
CORE_EP_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


# -- ids and roots ---------------------------------------------------------------------
def minari_root() -> Path:
    """The local Minari root (``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``), via Minari."""
    try:
        return compat.datasets_root()  # created if it is missing
    except OSError as exc:
        where = os.environ.get("MINARI_DATASETS_PATH") or "~/.minari/datasets"
        raise DatasetError(f"{where}: cannot use it as the Minari root ({exc.strerror or exc}); check "
                           "MINARI_DATASETS_PATH") from None


def check_dataset_id(dataset_id: str) -> tuple[str | None, str, int]:
    """Parse ``(namespace/)name-vN`` with Minari's own rules; raise :class:`ConfigError`."""
    match = compat.dataset_id_re().fullmatch(dataset_id) if isinstance(dataset_id, str) else None
    if not match or match.group("version") is None:
        raise ConfigError(
            f"'{dataset_id}' is not a valid Minari dataset id: it must look like "
            "namespace/name-v0 (letters, digits, '-' or '_'; a namespace has at least 2 characters; "
            "the -vN version suffix is required)"
        )
    return match.group("namespace"), match.group("dataset"), int(match.group("version"))


def is_dataset_id(text: str) -> bool:
    try:
        check_dataset_id(text)
    except ConfigError:
        return False
    return True


def data_path_of(folder: str | os.PathLike[str]) -> Path | None:
    """``folder/data`` or ``folder`` itself when it holds a Minari ``metadata.json``."""
    folder = Path(folder)
    for cand in (folder / "data", folder):
        if (cand / METADATA_FILE).is_file():
            return cand
    return None


# -- episodes <-> flat arrays -------------------------------------------------------------
@dataclass
class Loaded:
    """What a reader gives :func:`offshift.data.minari_read.load_minari_folder`: the episodes, flattened."""

    arrays: dict[str, np.ndarray]
    """observations, next_observations, episode_starts, actions, rewards, terminations, truncations."""
    metadata: list[dict[str, Any]]
    """Per-episode metadata (seed, options, ...), encoded (:func:`~offshift.data._hdf5.encode_value`)."""
    infos: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """Info path -> (values concatenated over episodes, rows per episode), in storage order."""
    obs_rows: np.ndarray | None = None
    """The concatenated T+1 observation rows, when the reader had them (to write a cache)."""


@dataclass
class Episodes:
    """Per-episode arrays as stored (observations have T+1 rows)."""

    observations: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[np.ndarray] = field(default_factory=list)
    terminations: list[np.ndarray] = field(default_factory=list)
    truncations: list[np.ndarray] = field(default_factory=list)
    metadata: list[dict[str, Any]] = field(default_factory=list)
    infos: dict[str, list[np.ndarray]] = field(default_factory=dict)


def loaded(eps: Episodes, where: str) -> Loaded:
    """Per-episode arrays -> flat arrays, infos concatenated over episodes (all copies)."""
    arrays, obs_rows = _flatten(eps, where)
    infos = {
        path: (np.concatenate(parts) if len(parts) > 1 else np.array(parts[0]),
               np.array([len(p) for p in parts], np.int64))
        for path, parts in eps.infos.items()
    }
    return Loaded(arrays=arrays, metadata=eps.metadata, infos=infos, obs_rows=obs_rows)


def _flatten(eps: Episodes, where: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-episode arrays -> flat Transitions arrays (see the module docstring) and the T+1 rows."""
    n_eps = len(eps.rewards)
    lengths = np.array([len(r) for r in eps.rewards], dtype=np.int64)
    for e in range(n_eps):
        t = lengths[e]
        if t == 0:
            raise DatasetError(f"{where}: episode {e} has no steps")
        if len(eps.observations[e]) != t + 1:
            raise DatasetError(
                f"{where}: episode {e} field 'observations' has {len(eps.observations[e])} rows, expected {t + 1} "
                f"(T+1 for {t} rewards)"
            )
        for key in ("actions", "terminations", "truncations"):
            if len(getattr(eps, key)[e]) != t:
                raise DatasetError(
                    f"{where}: episode {e} field '{key}' has {len(getattr(eps, key)[e])} rows, expected {t} "
                    "(the number of rewards)"
                )
    return _flatten_rows(eps.observations, eps.actions, eps.rewards, eps.terminations, eps.truncations, lengths)


def flatten_episodes(
    observations: list[np.ndarray],
    actions: list[np.ndarray],
    rewards: list[np.ndarray],
    terminations: list[np.ndarray],
    truncations: list[np.ndarray],
    *,
    lengths: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Episodes with T+1 observations each -> flat arrays with aligned next_observations."""
    if lengths is None:
        lengths = np.array([len(r) for r in rewards], dtype=np.int64)
    return _flatten_rows(observations, actions, rewards, terminations, truncations, lengths)[0]


def _flatten_rows(
    observations: list[np.ndarray],
    actions: list[np.ndarray],
    rewards: list[np.ndarray],
    terminations: list[np.ndarray],
    truncations: list[np.ndarray],
    lengths: np.ndarray,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    obs_rows = np.concatenate(observations) if observations else np.zeros((0,))
    arrays = {
        **gather(obs_rows, lengths),
        "actions": np.concatenate(actions) if actions else np.zeros((0,)),
        "rewards": np.concatenate(rewards) if rewards else np.zeros((0,)),
        "terminations": as_bool(np.concatenate(terminations)) if terminations else np.zeros(0, bool),
        "truncations": as_bool(np.concatenate(truncations)) if truncations else np.zeros(0, bool),
    }
    return arrays, obs_rows


def gather(obs_rows: np.ndarray, lengths: np.ndarray) -> dict[str, np.ndarray]:
    """observations / next_observations / episode_starts from the concatenated T+1 rows."""
    lengths = np.asarray(lengths, dtype=np.int64)
    n = int(lengths.sum())
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if len(lengths) else np.zeros(0, np.int64)
    ep_of = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)  # episode index of each transition
    rows = np.arange(n, dtype=np.int64) + ep_of  # row of o[t] in the concatenated T+1 rows
    return {
        "observations": np.take(obs_rows, rows, axis=0),
        "next_observations": np.take(obs_rows, rows + 1, axis=0),
        "episode_starts": starts,
    }


def episode_observations(data: Transitions) -> np.ndarray:
    """The T+1 observation rows of every episode, concatenated: ``[N + E, *obs]`` (inverse of :func:`gather`)."""
    n, e = len(data), data.num_episodes
    out = np.empty((n + e, *data.observations.shape[1:]), dtype=data.observations.dtype)
    ep_of = data.episode_ids()
    rows = np.arange(n, dtype=np.int64) + ep_of
    out[rows] = data.observations
    last = data.episode_ends - 1  # final step of each episode
    out[last + np.arange(1, e + 1)] = data.next_observations[last]
    return out


def as_bool(x: np.ndarray) -> np.ndarray:
    return x if x.dtype == np.bool_ else x.astype(np.bool_)


# -- what a save puts in each episode (both backends) -------------------------------------
def episode_meta(data: Transitions) -> list[dict[str, Any]]:
    """Per-episode metadata to store: ``meta.attrs["episodes"]`` when it has one entry per episode."""
    eps = data.meta.attrs.get("episodes")
    if isinstance(eps, list) and len(eps) == data.num_episodes:
        return [dict(m) for m in eps]
    return [{} for _ in range(data.num_episodes)]


def split_extras(
    data: Transitions, layout_ok: Callable[[Any], bool]
) -> tuple[dict[str, list[np.ndarray]], dict[str, np.ndarray]]:
    """Minari infos that fit the backend (per episode) vs the rest (side file)."""
    lengths = data.episode_lengths
    rows_spec = data.meta.attrs.get("minari_infos", {}) or {}
    native: dict[str, list[np.ndarray]] = {}
    side: dict[str, np.ndarray] = {}
    for key, arr in data.extras.items():
        path = key[len(INFO_PREFIX) :] if key.startswith(INFO_PREFIX) else None
        spec = rows_spec.get(path) if path is not None else None
        if path is not None and spec is not None and layout_ok(spec):
            rows = lengths + 1 if spec == "obs" else lengths if spec == "act" else np.asarray(spec, dtype=np.int64)
            if len(rows) == data.num_episodes and int(rows.sum()) == len(arr):
                bounds = np.concatenate([[0], np.cumsum(rows)])
                native[path] = [arr[bounds[e] : bounds[e + 1]] for e in range(data.num_episodes)]
                continue
        side[key] = arr
    return native, side


# -- nested keys and JSON ---------------------------------------------------------------------
def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    """``{"a/b": v}`` -> ``{"a": {"b": v}}``."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        *parents, leaf = key.split("/")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def flatten_dict(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Inverse of :func:`unflatten` (an encoded array ``{"__ndarray__": ...}`` is a leaf)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and not (len(v) == 1 and "__ndarray__" in v):
            out.update(flatten_dict(v, key + "/"))
        else:
            out[key] = v
    return out


def json_default(obj: Any) -> Any:
    """``json.dumps(default=...)`` for metadata: numpy values encoded exactly, sets and tuples as lists."""
    if isinstance(obj, (np.generic, np.ndarray)):
        from offshift.data._hdf5 import encode_value  # h5py: only when there is metadata to write

        return encode_value(obj)
    if isinstance(obj, (set, tuple)):
        return list(obj)
    raise TypeError(f"not JSON-serializable: {type(obj).__name__}")
