"""Minari datasets <-> :class:`Transitions`, reading and writing Minari's storage directly.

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
  ``total_steps``, ``seed``, ``options``, ...).

Flattening: inside episode e with observation rows ``o[0..T]``, transition t has
``observations[t] = o[t]`` and ``next_observations[t] = o[t+1]``; the last transition
carries the episode's final observation. Transition i of the flat arrays therefore reads
rows ``i + e(i)`` and ``i + e(i) + 1`` of the concatenated observation rows, where e(i) is
its episode index -- the offset that a loader which concatenates observations and drops
only the very last row gets wrong for every episode after the first.

Minari's per-episode API decodes every episode through Python objects; here each array
is read once per episode from a memory map of the file (HDF5) or a memory-mapped Arrow
IPC file, and the flat arrays are built with one vectorized gather. HDF5's per-object
lookups still cost ~0.1 ms per array per episode, so HDF5 datasets that offshift writes
also carry ``data/offshift_flat.hdf5``, a read cache of the concatenated arrays that is
used only while it matches ``main_data.hdf5`` byte for byte (size and CRC-32); see
``_write_flat_index``. Datasets offshift did not write (Minari's ``DataCollector`` or
``create_dataset_from_buffers``, downloads, any Arrow dataset) get the same flat file in a
user-level cache instead, ``$OFFSHIFT_CACHE_DIR/minari/<hash of the real path>.hdf5``
(default ``~/.cache/offshift/minari/``), written after the first episode-by-episode read
and used while every storage file of the dataset keeps its size and mtime and
``metadata.json`` its CRC-32; the dataset folder itself is never written. See
:func:`cache_file`.

What survives a round trip (load -> save -> load, either backend) bit-exactly: every
array and dtype, per-episode metadata (seeds, options, collector statistics; kept in
``meta.attrs["episodes"]`` with their HDF5 dtypes), infos (``extras["minari/infos/..."]``,
rows per episode in ``meta.attrs["minari_infos"]``), the free metadata of
``metadata.json`` (``meta.attrs["minari_metadata"]``), and offshift's own metadata
(provenance, reference-score source, other attrs) under the ``offshift`` key of
``metadata.json``. Extras that are not Minari infos (e.g. a D4RL file's ``infos/*``)
go to ``data/offshift_extras.hdf5``, a side file that Minari ignores.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import time
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from offshift.atomic import atomic_path
from offshift.data._hdf5 import FastReader, encode_value, plain_value, write_array
from offshift.data.transitions import DatasetMeta, Transitions
from offshift.errors import ConfigError, DatasetError

DATA_FORMATS = ("hdf5", "arrow")
METADATA_FILE = "metadata.json"
HDF5_FILE = "main_data.hdf5"
EXTRAS_FILE = "offshift_extras.hdf5"
FLAT_FILE = "offshift_flat.hdf5"
CACHE_ENV = "OFFSHIFT_CACHE_DIR"
_CACHE_FORMAT = 1  # bump when the user cache's layout or meaning changes: old files then miss
NAMESPACE_FILE = "namespace_metadata.json"
INFO_PREFIX = "minari/infos/"
# metadata.json keys offshift computes or maps to DatasetMeta fields; the rest pass through.
_MANAGED_KEYS = frozenset(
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
# meta.attrs keys stored natively in Minari's layout (not inside the "offshift" blob).
_NATIVE_ATTRS = ("episodes", "minari_metadata", "minari_infos")
_SKIP_ATTRS = frozenset({b"id", b"total_steps"})  # recomputed on save
_CORE_EP_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


# -- ids and roots ---------------------------------------------------------------------
def minari_root() -> Path:
    """The local Minari root (``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``), via Minari."""
    from minari.storage.datasets_root_dir import get_dataset_path

    try:
        return Path(get_dataset_path())  # Minari creates the root folder if it is missing
    except OSError as exc:
        where = os.environ.get("MINARI_DATASETS_PATH") or "~/.minari/datasets"
        raise DatasetError(f"{where}: cannot use it as the Minari root ({exc.strerror or exc}); check MINARI_DATASETS_PATH") from None


def check_dataset_id(dataset_id: str) -> tuple[str | None, str, int]:
    """Parse ``(namespace/)name-vN`` with Minari's own rules; raise :class:`ConfigError`."""
    from minari.dataset.minari_dataset import DATASET_ID_RE

    match = DATASET_ID_RE.fullmatch(dataset_id) if isinstance(dataset_id, str) else None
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


# -- loading ---------------------------------------------------------------------------
def load_minari(
    dataset_id: str,
    *,
    root: str | os.PathLike[str] | None = None,
    allow_nonfinite: bool = False,
    cache: bool = True,
) -> Transitions:
    """Load Minari dataset ``dataset_id`` from the local root (downloading it through Minari if absent).

    Offline, a dataset that is not local raises one :class:`DatasetError` sentence that
    says how to build one or where to point ``MINARI_DATASETS_PATH``. ``cache=False``
    neither reads nor writes the user-level read cache (see :func:`cache_file`).
    """
    check_dataset_id(dataset_id)
    base = Path(root) if root is not None else minari_root()
    folder = base / dataset_id
    if data_path_of(folder) is None:
        if root is not None:
            raise DatasetError(f"Minari dataset '{dataset_id}' not found under {base}")
        _download(dataset_id, base)
    return load_minari_folder(folder, allow_nonfinite=allow_nonfinite, cache=cache)


def _download(dataset_id: str, base: Path) -> None:
    """Fetch through Minari's own API; any failure becomes one actionable sentence."""
    try:
        import minari

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            minari.download_dataset(dataset_id)
    except Exception as exc:  # offline: ImportError (no huggingface_hub), connection errors, not found
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        from offshift.data.cards import card_for_dataset_id

        card = card_for_dataset_id(dataset_id)
        how = (
            f"build it with `offshift datasets build {card}`"
            if card
            else "build one from a card with `offshift datasets build NAME` (`offshift datasets list` shows them)"
        )
        raise DatasetError(
            f"Minari dataset '{dataset_id}' is not in the local Minari root {base} and could not be "
            f"downloaded ({type(exc).__name__}: {reason}); {how}, or set MINARI_DATASETS_PATH to a folder "
            "that holds it"
        ) from None
    if data_path_of(base / dataset_id) is None:
        raise DatasetError(f"Minari dataset '{dataset_id}': the download finished but {base / dataset_id} holds no data")


@dataclass
class _Loaded:
    """What a reader gives :func:`load_minari_folder`: the episode content, flattened."""

    arrays: dict[str, np.ndarray]
    """observations, next_observations, episode_starts, actions, rewards, terminations, truncations."""
    metadata: list[dict[str, Any]]
    """Per-episode metadata (seed, options, ...), encoded (:func:`~offshift.data._hdf5.encode_value`)."""
    infos: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """Info path -> (values concatenated over episodes, rows per episode), in storage order."""
    obs_rows: np.ndarray | None = None
    """The concatenated T+1 observation rows, when the reader had them (to write a cache)."""


@dataclass
class _Episodes:
    """Per-episode arrays as stored (observations have T+1 rows)."""

    observations: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[np.ndarray] = field(default_factory=list)
    terminations: list[np.ndarray] = field(default_factory=list)
    truncations: list[np.ndarray] = field(default_factory=list)
    metadata: list[dict[str, Any]] = field(default_factory=list)
    infos: dict[str, list[np.ndarray]] = field(default_factory=dict)


def load_minari_folder(
    folder: str | os.PathLike[str], *, allow_nonfinite: bool = False, cache: bool = True
) -> Transitions:
    """Load the Minari dataset stored in ``folder`` (``<root>/<id>`` or its ``data/``).

    Where the episodes come from, fastest first: the in-folder flat index of a dataset
    offshift wrote (HDF5), the user-level cache (:func:`cache_file`; skipped with
    ``cache=False`` or ``OFFSHIFT_CACHE_DIR=off``), else one read per episode, after
    which the user-level cache is written. All three give bit-identical results.
    """
    folder = Path(folder)
    data_path = data_path_of(folder)
    if data_path is None:
        raise DatasetError(f"{folder}: not a Minari dataset folder (no {METADATA_FILE} in it or in data/)")
    meta_file = data_path / METADATA_FILE
    dest = cache_file(data_path) if cache else None
    files = None
    if dest is not None:
        try:  # stat before reading anything: a change made while we read then shows on the next load
            files = _source_files(data_path)
        except OSError:
            dest = None
    try:
        text = meta_file.read_bytes()
        raw = json.loads(text)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{meta_file}: cannot read Minari metadata ({exc})") from None
    if not isinstance(raw, dict):
        raise DatasetError(f"{meta_file}: Minari metadata must be a JSON object")
    fmt = raw.get("data_format", "hdf5")
    obs_space = _space(raw, "observation_space", meta_file)
    act_space = _space(raw, "action_space", meta_file)
    image = bool(raw.get("jpeg_encoding", True))
    _check_space(obs_space, "observation_space", meta_file, image)
    _check_space(act_space, "action_space", meta_file, image)
    try:
        total = int(raw["total_episodes"])
    except (KeyError, TypeError, ValueError):
        raise DatasetError(f"{meta_file}: field 'total_episodes' is missing or not an integer") from None

    if fmt not in ("hdf5", "arrow", "parquet"):
        raise DatasetError(f"{meta_file}: field 'data_format' is '{fmt}', expected one of hdf5, arrow, parquet")
    where = data_path / HDF5_FILE if fmt == "hdf5" else data_path
    loaded = _read_flat_index(data_path, total) if fmt == "hdf5" else None
    identity = None
    if loaded is None and dest is not None and files is not None:
        identity = _identity_text(files, text)
        real = os.path.realpath(data_path)
        loaded = _read_flat(dest, total, lambda f: _cache_matches(f, real, identity))
    if loaded is None:
        if fmt == "hdf5":
            loaded = _read_hdf5_episodes(where, total)
        else:
            eps = _read_arrow_episodes(data_path, total, fmt, obs_space, act_space)
            loaded = _loaded(eps, str(where))
        if dest is not None and files is not None and identity is not None:
            _write_user_cache(dest, data_path, files, identity, loaded)
    arrays = loaded.arrays
    if "total_steps" in raw and int(raw["total_steps"]) != len(arrays["rewards"]):
        raise DatasetError(
            f"{meta_file}: field 'total_steps' says {raw['total_steps']} but the episodes hold "
            f"{len(arrays['rewards'])} steps (incomplete or damaged dataset)"
        )
    extras: dict[str, np.ndarray] = {}
    info_rows: dict[str, Any] = {}
    lengths = np.diff(np.append(arrays["episode_starts"], len(arrays["rewards"])))
    for path, (values, rows) in loaded.infos.items():
        extras[INFO_PREFIX + path] = values
        info_rows[path] = "obs" if np.array_equal(rows, lengths + 1) else "act" if np.array_equal(rows, lengths) else rows.tolist()
    side = data_path / EXTRAS_FILE
    if side.is_file():
        extras.update(_read_side_extras(side))

    blob = raw.get("offshift") if isinstance(raw.get("offshift"), dict) else {}
    attrs = dict(blob.get("attrs", {}))
    passthrough = {k: v for k, v in raw.items() if k not in _MANAGED_KEYS}
    if passthrough:
        attrs["minari_metadata"] = passthrough
    if any(loaded.metadata):
        attrs["episodes"] = loaded.metadata
    if info_rows:
        attrs["minari_infos"] = info_rows
    env_spec = raw.get("env_spec")
    ref_min, ref_max = raw.get("ref_min_score"), raw.get("ref_max_score")
    meta = DatasetMeta(
        dataset_id=raw.get("dataset_id"),
        env_id=_env_id(env_spec),
        env_spec=env_spec,
        observation_space=raw.get("observation_space"),
        action_space=raw.get("action_space"),
        ref_min_score=None if ref_min is None else float(ref_min),
        ref_max_score=None if ref_max is None else float(ref_max),
        ref_source=blob.get("ref_source") or ("Minari metadata" if ref_min is not None or ref_max is not None else None),
        source=str(folder),
        provenance=tuple(blob.get("provenance", ())),
        attrs=attrs,
    )
    return Transitions.validated(where=str(where), allow_nonfinite=allow_nonfinite, meta=meta, extras=extras, **arrays)


def _space(raw: Mapping[str, Any], key: str, where: Path) -> Any:
    from minari.serialization import deserialize_space

    text = raw.get(key)
    if not isinstance(text, str):
        raise DatasetError(f"{where}: field '{key}' is missing (offshift needs the serialized space)")
    try:
        return deserialize_space(text)
    except Exception as exc:
        raise DatasetError(f"{where}: field '{key}' cannot be deserialized ({type(exc).__name__}: {exc})") from None


def _check_space(space: Any, key: str, where: Path, jpeg: bool) -> None:
    from gymnasium import spaces

    from minari.dataset.minari_storage import is_image_space

    if isinstance(space, spaces.Discrete):
        return
    if isinstance(space, spaces.Box):
        if jpeg and is_image_space(space):
            raise DatasetError(f"{where}: field '{key}' is a JPEG-encoded image space, which offshift does not read")
        return
    raise DatasetError(
        f"{where}: field '{key}' is a {type(space).__name__} space; offshift reads Box and Discrete spaces only"
    )


def _env_id(env_spec: Any) -> str | None:
    if not isinstance(env_spec, str):
        return None
    try:
        return json.loads(env_spec).get("id")
    except ValueError:
        return None


def _unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in flat.items():
        *parents, leaf = key.split("/")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def _flatten_dict(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and not (len(v) == 1 and "__ndarray__" in v):
            out.update(_flatten_dict(v, key + "/"))
        else:
            out[key] = v
    return out


def _read_hdf5_episodes(path: Path, total: int) -> _Loaded:
    import h5py

    from offshift.data._hdf5 import iter_datasets

    if not path.is_file():
        raise DatasetError(f"{path}: file is missing")
    if not h5py.is_hdf5(path):
        raise DatasetError(f"{path}: not an HDF5 file")
    eps = _Episodes()
    try:
        with h5py.File(path, "r") as f, FastReader(path, f) as fast:
            fid = f.id
            for e in range(total):
                name = f"episode_{e}".encode()
                try:
                    gid = h5py.h5g.open(fid, name)
                except KeyError:
                    raise DatasetError(f"{path}: group 'episode_{e}' is missing ({total} episodes expected)") from None
                for key in _CORE_EP_KEYS:
                    try:
                        dsid = h5py.h5d.open(gid, key.encode())
                    except KeyError:
                        raise DatasetError(f"{path}: dataset 'episode_{e}/{key}' is missing") from None
                    getattr(eps, key).append(fast.read(dsid))
                eps.metadata.append(_unflatten(fast.read_attrs(gid, skip=_SKIP_ATTRS)))
                seen: set[str] = set()
                if b"infos" in gid:
                    for ipath, ds in iter_datasets(h5py.Group(gid)["infos"]):
                        if ipath not in eps.infos:
                            if e > 0:
                                raise DatasetError(f"{path}: episode_{e} has info '{ipath}' that earlier episodes lack")
                            eps.infos[ipath] = []
                        eps.infos[ipath].append(fast.read(ds.id))
                        seen.add(ipath)
                if len(seen) != len(eps.infos):
                    lacking = sorted(set(eps.infos) - seen)[0]
                    raise DatasetError(f"{path}: episode_{e} lacks info '{lacking}' that other episodes have")
            # flatten (copies) while the memory map is open; then drop the mapped views
            loaded = _loaded(eps, str(path))
            eps = _Episodes()
    except DatasetError:
        raise
    except (OSError, ValueError, TypeError) as exc:
        raise DatasetError(f"{path}: cannot read HDF5 data, the file may be truncated or damaged ({exc})") from None
    return loaded


def _read_arrow_episodes(data_path: Path, total: int, fmt: str, obs_space: Any, act_space: Any) -> _Episodes:
    import pyarrow as pa
    import pyarrow.ipc as ipc

    ext = "arrow" if fmt == "arrow" else "parquet"
    if ext == "parquet":
        import pyarrow.parquet as pq
    tables = []
    eps = _Episodes()
    for e in range(total):
        folder = data_path / str(e)
        files = [folder / f"part-0.{ext}"]
        if not files[0].is_file():
            files = sorted(folder.glob(f"*.{ext}"))
            if not files:
                raise DatasetError(f"{folder}: episode {e} has no .{ext} file ({total} episodes expected)")
        try:
            parts = [
                ipc.open_file(pa.memory_map(str(p))).read_all() if ext == "arrow" else pq.read_table(p) for p in files
            ]
        except (OSError, pa.ArrowInvalid) as exc:
            raise DatasetError(f"{files[0]}: cannot read {ext} data, the file may be truncated or damaged ({exc})") from None
        tables.append(parts[0] if len(parts) == 1 else pa.concat_tables(parts))
        meta_file = folder / METADATA_FILE
        try:
            ep_meta = json.loads(meta_file.read_text()) if meta_file.is_file() else {}
        except ValueError as exc:
            raise DatasetError(f"{meta_file}: invalid JSON ({exc})") from None
        ep_meta.pop("id", None)
        ep_meta.pop("total_steps", None)
        eps.metadata.append(ep_meta)
    if not tables:
        return eps
    try:
        table = pa.concat_tables(tables)
    except pa.ArrowInvalid as exc:
        raise DatasetError(f"{data_path}: episodes have different columns ({exc})") from None
    rows = np.array([t.num_rows for t in tables], dtype=np.int64)
    for key in _CORE_EP_KEYS:
        if key not in table.column_names:
            raise DatasetError(f"{data_path}: column '{key}' is missing")
    obs = _arrow_column(table.column("observations"), obs_space, str(data_path), "observations")
    act = _arrow_column(table.column("actions"), act_space, str(data_path), "actions")
    rew = _arrow_column(table.column("rewards"), None, str(data_path), "rewards")
    term = _arrow_column(table.column("terminations"), None, str(data_path), "terminations")
    trunc = _arrow_column(table.column("truncations"), None, str(data_path), "truncations")
    bounds = np.concatenate([[0], np.cumsum(rows)])
    for e in range(len(tables)):
        a, b = bounds[e], bounds[e + 1]
        eps.observations.append(obs[a:b])
        # actions, rewards and flags are padded by one row to the observations' length
        eps.actions.append(act[a : b - 1])
        eps.rewards.append(rew[a : b - 1])
        eps.terminations.append(term[a : b - 1])
        eps.truncations.append(trunc[a : b - 1])
    if "infos" in table.column_names:
        for ipath, values in _arrow_infos(table.column("infos"), "").items():
            eps.infos[ipath] = [values[bounds[e] : bounds[e + 1]] for e in range(len(tables))]
    return eps


def _arrow_column(col: Any, space: Any, where: str, name: str) -> np.ndarray:
    import pyarrow as pa
    from gymnasium import spaces

    if col.null_count:
        raise DatasetError(f"{where}: column '{name}' has {col.null_count} null values")
    if pa.types.is_fixed_size_list(col.type):
        size = col.type.list_size
        values = np.concatenate([c.flatten().to_numpy(zero_copy_only=False) for c in col.chunks])
        shape = tuple(space.shape) if isinstance(space, spaces.Box) else (size,)
        return values.reshape(-1, *shape)
    return np.concatenate([c.to_numpy(zero_copy_only=False) for c in col.chunks])


def _arrow_infos(col: Any, prefix: str) -> dict[str, np.ndarray]:
    import pyarrow as pa

    out: dict[str, np.ndarray] = {}
    arr = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    for i, fld in enumerate(arr.type):
        child = arr.field(i)
        key = f"{prefix}{fld.name}"
        if pa.types.is_struct(fld.type):
            out.update(_arrow_infos(child, key + "/"))
        elif pa.types.is_fixed_size_list(fld.type):
            values = child.flatten().to_numpy(zero_copy_only=False).reshape(len(child), fld.type.list_size)
            if fld.metadata and b"shape" in fld.metadata:
                text = fld.metadata[b"shape"]
                shape = tuple(int(d) for d in text.split(b",")) if text else ()
                values = values.reshape(len(child), *shape)
            out[key] = values
        else:
            out[key] = child.to_numpy(zero_copy_only=False)
    return out


def _loaded(eps: _Episodes, where: str) -> _Loaded:
    """Per-episode arrays -> flat arrays, infos concatenated over episodes (all copies)."""
    arrays, obs_rows = _flatten(eps, where)
    infos = {
        path: (np.concatenate(parts) if len(parts) > 1 else np.array(parts[0]), np.array([len(p) for p in parts], np.int64))
        for path, parts in eps.infos.items()
    }
    return _Loaded(arrays=arrays, metadata=eps.metadata, infos=infos, obs_rows=obs_rows)


def _flatten(eps: _Episodes, where: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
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
        **_gather(obs_rows, lengths),
        "actions": np.concatenate(actions) if actions else np.zeros((0,)),
        "rewards": np.concatenate(rewards) if rewards else np.zeros((0,)),
        "terminations": _bool(np.concatenate(terminations)) if terminations else np.zeros(0, bool),
        "truncations": _bool(np.concatenate(truncations)) if truncations else np.zeros(0, bool),
    }
    return arrays, obs_rows


def _gather(obs_rows: np.ndarray, lengths: np.ndarray) -> dict[str, np.ndarray]:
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


def _bool(x: np.ndarray) -> np.ndarray:
    return x if x.dtype == np.bool_ else x.astype(np.bool_)


def _read_side_extras(path: Path) -> dict[str, np.ndarray]:
    import h5py

    from offshift.data._hdf5 import dataset_to_array, iter_datasets

    try:
        with h5py.File(path, "r") as f:
            return {p: dataset_to_array(ds) for p, ds in iter_datasets(f)}
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read offshift extras ({exc})") from None


# -- saving ----------------------------------------------------------------------------
def episode_observations(data: Transitions) -> np.ndarray:
    """The T+1 observation rows of every episode, concatenated: ``[N + E, *obs]``."""
    n, e = len(data), data.num_episodes
    out = np.empty((n + e, *data.observations.shape[1:]), dtype=data.observations.dtype)
    ep_of = data.episode_ids()
    rows = np.arange(n, dtype=np.int64) + ep_of
    out[rows] = data.observations
    last = data.episode_ends - 1  # final step of each episode
    out[last + np.arange(1, e + 1)] = data.next_observations[last]
    return out


def _check_alignment(data: Transitions, where: str) -> None:
    """Minari stores T+1 observations per episode, so next_obs[t] must equal obs[t+1] inside episodes."""
    if len(data) < 2:
        return
    inner = np.ones(len(data) - 1, dtype=bool)
    inner[data.episode_starts[1:] - 1] = False  # pairs that straddle an episode boundary
    a = data.next_observations[:-1][inner]
    b = data.observations[1:][inner]
    if a.size and not np.array_equal(_bits(a), _bits(b)):
        bad = int(np.flatnonzero(inner)[np.flatnonzero((_bits(a) != _bits(b)).reshape(len(a), -1).any(1))[0]])
        raise DatasetError(
            f"{where}: next_observations[{bad}] differs from observations[{bad + 1}] inside an episode; "
            "Minari's layout cannot store that (save as D4RL instead)"
        )


def _bits(x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x)
    if x.dtype.kind in "fc":
        return x.view(f"u{x.dtype.itemsize}") if x.dtype.itemsize in (1, 2, 4, 8) else x.view(np.uint8)
    return x


def _spaces_json(data: Transitions) -> tuple[str, str]:
    """Serialized spaces: from the metadata, else the env, else derived from the arrays."""
    import gymnasium as gym

    from minari.serialization import serialize_space

    obs, act = data.meta.observation_space, data.meta.action_space
    if (obs is None or act is None) and data.meta.env_id:
        try:
            env = gym.make(data.meta.env_id)
            env_obs, env_act = env.observation_space, env.action_space
            env.close()
            if obs is None and isinstance(env_obs, gym.spaces.Box) and env_obs.shape == data.observations.shape[1:]:
                obs = serialize_space(
                    gym.spaces.Box(env_obs.low.astype(data.observations.dtype), env_obs.high.astype(data.observations.dtype),
                                   dtype=data.observations.dtype)
                )
            if act is None and env_act.shape == data.actions.shape[1:]:
                act = serialize_space(env_act)
        except Exception:  # unknown env id: fall back to the arrays
            pass
    if obs is None:
        obs = serialize_space(gym.spaces.Box(-np.inf, np.inf, data.observations.shape[1:], data.observations.dtype))
    if act is None:
        if np.issubdtype(data.actions.dtype, np.integer) and data.actions.ndim == 1:
            act = serialize_space(gym.spaces.Discrete(int(data.actions.max()) + 1 if len(data) else 1))
        else:
            act = serialize_space(gym.spaces.Box(-np.inf, np.inf, data.actions.shape[1:], data.actions.dtype))
    return obs, act


def save_minari(
    data: Transitions,
    dataset_id: str,
    *,
    root: str | os.PathLike[str] | None = None,
    force: bool = False,
    data_format: str = "hdf5",
    verify: bool = False,
) -> Path:
    """Write ``data`` as Minari dataset ``dataset_id`` under the local root; return its folder.

    The dataset is written to a hidden temporary folder next to its destination and
    renamed into place, so no reader sees it half-written. An existing id is refused
    unless ``force`` (then it is replaced only once the new one is complete). With
    ``verify`` the written dataset is read back and compared (checksum) before the rename.
    """
    check_dataset_id(dataset_id)
    if data_format not in DATA_FORMATS:
        raise ConfigError(f"data_format must be one of {', '.join(DATA_FORMATS)}, got '{data_format}'")
    base = Path(root) if root is not None else minari_root()
    dest = base / dataset_id
    if dest.exists() and not force:
        raise DatasetError(f"{dest}: Minari dataset '{dataset_id}' already exists (pass --force to replace it)")
    data.validate(where=str(dest), allow_nonfinite=True)
    _check_alignment(data, str(dest))
    obs_json, act_json = _spaces_json(data)

    namespace = check_dataset_id(dataset_id)[0]
    _check_free_space(data, dest)
    created = [p for p in _namespace_dirs(base, namespace) if not p.exists()]
    try:
        with atomic_path(dest, overwrite=force, is_dir=True) as tmp:
            tmp.chmod(0o755)  # mkdtemp makes it private; a dataset folder is readable like Minari's
            data_dir = tmp / "data"
            data_dir.mkdir()
            if data_format == "hdf5":
                side = _write_hdf5(data, data_dir)
            else:
                side = _write_arrow(data, data_dir, obs_json, act_json)
            if side:
                _write_side_extras(data_dir / EXTRAS_FILE, side)
            _write_metadata(data, dataset_id, data_dir, data_format, obs_json, act_json)
            if verify:
                back = load_minari_folder(tmp, allow_nonfinite=True, cache=False)  # tmp: nothing to cache
                if back.checksum() != data.checksum():
                    raise DatasetError(f"{dest}: verification failed, the written dataset reads back differently")
    except FileExistsError:
        raise DatasetError(f"{dest}: Minari dataset '{dataset_id}' already exists (pass --force to replace it)") from None
    except OSError as exc:
        _remove_empty(created)
        raise DatasetError(f"{dest}: cannot write the dataset ({_os_reason(exc)})") from None
    except BaseException:
        _remove_empty(created)
        raise
    _write_namespace_metadata(base, namespace)
    return dest


def _os_reason(exc: OSError) -> str:
    """One line for an OSError; HDF5's messages span lines and bury the errno."""
    text = " ".join(str(exc.strerror or exc).split())
    if exc.errno == errno.ENOSPC or "errno = 28" in text or "No space left" in text:
        return "no space left on the device"
    return text[:300]


def written_size_estimate(data: Transitions) -> int:
    """A slight over-estimate of the bytes :func:`save_minari` writes: the arrays twice (main file and
    flat index), per-episode HDF5 objects, and a fixed overhead (measured on the shipped -10k data)."""
    arrays = sum(getattr(data, k).nbytes for k in ("observations", "actions", "rewards", "terminations", "truncations"))
    arrays += sum(np.asarray(v).nbytes for v in data.extras.values())
    obs_row = data.observations[:1].nbytes
    return int(1.1 * (2 * (arrays + data.num_episodes * obs_row) + 3072 * data.num_episodes) + (1 << 16))


def _check_free_space(data: Transitions, dest: Path) -> None:
    """Refuse to start a write that cannot fit: HDF5 hit by ENOSPC halfway through many small objects
    can crash the interpreter (a segfault and thousands of lines of stderr) instead of raising."""
    import shutil

    probe = dest
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return
    need = written_size_estimate(data)
    if need > free:
        raise DatasetError(f"{dest}: not enough space to write the dataset (needs about {need / 2**20:,.1f} MiB, "
                           f"{free / 2**20:,.1f} MiB free on the device holding {probe})")


def _namespace_dirs(base: Path, namespace: str | None) -> list[Path]:
    if not namespace:
        return []
    parts = namespace.split("/")
    return [base.joinpath(*parts[: i + 1]) for i in range(len(parts))]


def _remove_empty(dirs: list[Path]) -> None:
    for d in reversed(dirs):
        try:
            d.rmdir()
        except OSError:
            pass


def _write_namespace_metadata(base: Path, namespace: str | None) -> None:
    """What ``minari.namespace.create_namespace`` leaves: a ``namespace_metadata.json`` per level."""
    for d in _namespace_dirs(base, namespace):
        f = d / NAMESPACE_FILE
        if not f.exists():
            f.write_text("{}")


def _episode_meta(data: Transitions) -> list[dict[str, Any]]:
    eps = data.meta.attrs.get("episodes")
    if isinstance(eps, list) and len(eps) == data.num_episodes:
        return [dict(m) for m in eps]
    return [{} for _ in range(data.num_episodes)]


def _split_extras(data: Transitions, layout_ok: Any) -> tuple[dict[str, list[np.ndarray]], dict[str, np.ndarray]]:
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


def _write_hdf5(data: Transitions, data_dir: Path) -> dict[str, np.ndarray]:
    import h5py

    from offshift.data._hdf5 import FastWriter

    obs_rows = episode_observations(data)
    starts, ends = data.episode_starts, data.episode_ends
    ep_meta = _episode_meta(data)
    native, side = _split_extras(data, lambda spec: True)
    # Minari creates the file with track_order=True; contiguous datasets keep it small and fast to read.
    writer = FastWriter()
    with h5py.File(data_dir / HDF5_FILE, "w", track_order=True) as f:
        for e in range(data.num_episodes):
            s, t = int(starts[e]), int(ends[e])
            gid = writer.group(f.id, f"episode_{e}")
            writer.attr(gid, "id", e)
            for k, v in _flatten_dict(ep_meta[e]).items():
                writer.attr(gid, k, v)
            writer.attr(gid, "total_steps", t - s)
            writer.dataset(gid, "observations", obs_rows[s + e : t + e + 1])
            writer.dataset(gid, "actions", data.actions[s:t])
            writer.dataset(gid, "rewards", data.rewards[s:t])
            writer.dataset(gid, "terminations", data.terminations[s:t])
            writer.dataset(gid, "truncations", data.truncations[s:t])
            if native:
                ig = h5py.Group(gid).create_group("infos")
                for path, parts in native.items():
                    *parents, leaf = path.split("/")
                    node = ig
                    for p in parents:
                        node = node.require_group(p)
                    write_array(node, leaf, parts[e])
    _write_flat_index(data, data_dir, obs_rows, ep_meta, native)
    return side


# -- the flat index: a read cache next to main_data.hdf5 ------------------------------------
# Minari's HDF5 layout costs one HDF5 object lookup per array per episode, which dominates
# loading when episodes are short (a random-policy Hopper dataset has ~45k episodes in 1M
# steps). Datasets offshift writes therefore carry ``offshift_flat.hdf5``: the same arrays
# concatenated over episodes plus the episode metadata, stamped with the size and CRC-32 of
# main_data.hdf5. It is used only while that stamp matches, so any change to the episodes
# (Minari appending episodes or editing their attributes) falls back to reading them one
# by one; deleting it is always safe. Minari ignores the file. (An unchanged modification
# time and size skip the CRC: copies that keep mtimes, the common case, load fastest.)
def _crc32(path: Path) -> int:
    import zlib

    crc = 0
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 24):
            crc = zlib.crc32(chunk, crc)
    return crc


def _stamp_matches(attrs: Any, main: Path) -> bool:
    st = main.stat()
    if int(attrs["main_size"]) != st.st_size:
        return False
    if int(attrs["main_mtime_ns"]) == st.st_mtime_ns:
        return True
    return int(attrs["main_crc32"]) == _crc32(main)


def _write_flat_index(
    data: Transitions, data_dir: Path, obs_rows: np.ndarray, ep_meta: list[dict[str, Any]],
    infos: Mapping[str, list[np.ndarray]],
) -> None:
    main = data_dir / HDF5_FILE
    st = main.stat()
    stamp = {"main_size": st.st_size, "main_mtime_ns": st.st_mtime_ns, "main_crc32": _crc32(main)}
    columns = {k: getattr(data, k) for k in ("actions", "rewards", "terminations", "truncations")}
    flat_infos = {p: (np.concatenate(parts), np.array([len(x) for x in parts], np.int64)) for p, parts in infos.items()}
    _write_flat(data_dir / FLAT_FILE, obs_rows, data.episode_lengths, columns, ep_meta, flat_infos, stamp)


def _read_flat_index(data_path: Path, total: int) -> _Loaded | None:
    """The in-folder flat index's content, or None when it is absent or does not match."""
    main = data_path / HDF5_FILE
    if not main.is_file():
        return None
    return _read_flat(data_path / FLAT_FILE, total, lambda f: _stamp_matches(f.attrs, main))


# One flat file format serves both read caches (the in-folder index above and the user-level
# cache below); only the stamp that says which source it stands for differs.
_FLAT_COLUMNS = ("actions", "rewards", "terminations", "truncations")


def _write_flat(
    path: Path,
    obs_rows: np.ndarray,
    lengths: np.ndarray,
    columns: Mapping[str, np.ndarray],
    ep_meta: list[dict[str, Any]],
    infos: Mapping[str, tuple[np.ndarray, np.ndarray]],
    stamp: Mapping[str, Any],
    texts: Mapping[str, str] | None = None,
) -> None:
    """Write the flat arrays of a dataset's episodes; ``stamp`` -> attributes, ``texts`` -> string datasets."""
    import h5py

    meta_text = json.dumps(ep_meta, default=_json_default)
    content = _content_crc(obs_rows, lengths, columns, meta_text, infos)
    with h5py.File(path, "w") as f:
        for k, v in stamp.items():
            f.attrs[k] = v
        f.attrs[CONTENT_CRC] = content
        for k, v in (texts or {}).items():
            f.create_dataset(k, data=v, dtype=h5py.string_dtype())
        f.create_dataset("observation_rows", data=obs_rows)
        for key in _FLAT_COLUMNS:
            f.create_dataset(key, data=columns[key])
        f.create_dataset("lengths", data=np.asarray(lengths, np.int64))
        f.create_dataset("episode_metadata", data=meta_text, dtype=h5py.string_dtype())
        if infos:  # creation order kept, so extras come back in the order the source stores them
            values_g = f.create_group("infos", track_order=True)
            rows_g = f.create_group("info_rows", track_order=True)
            for name, (values, rows) in infos.items():
                write_array(values_g, name.replace("/", "\\"), values)
                rows_g.create_dataset(name.replace("/", "\\"), data=np.asarray(rows, np.int64))


CONTENT_CRC = "content_crc32"
"""Attribute of a flat file: CRC-32 of everything it holds. The stamps say which source it stands
for; this says it still holds what was written (a tampered reward, a flipped bit), so offshift and
``minari.load_dataset`` never read different data from one folder."""


def _content_crc(obs_rows: np.ndarray, lengths: np.ndarray, columns: Mapping[str, np.ndarray], meta_text: Any,
                 infos: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> int:
    def add(crc: int, arr: Any) -> int:
        a = np.ascontiguousarray(arr)
        if a.dtype.kind in "biufc":
            return zlib.crc32(a.reshape(-1).view(np.uint8), zlib.crc32(f"{a.dtype.str}{a.shape}".encode(), crc))
        return zlib.crc32(repr([x.decode() if isinstance(x, bytes) else str(x) for x in a.reshape(-1).tolist()]).encode(),
                          crc)

    crc = add(0, obs_rows)
    crc = add(crc, np.asarray(lengths, np.int64))
    for key in _FLAT_COLUMNS:
        crc = add(crc, columns[key])
    text = meta_text.decode("utf-8") if isinstance(meta_text, bytes) else str(meta_text)
    crc = zlib.crc32(text.encode("utf-8"), crc)
    for name, (values, rows) in infos.items():
        crc = zlib.crc32(name.encode(), crc)
        crc = add(add(crc, values), np.asarray(rows, np.int64))
    return crc


def _read_flat(path: Path, total: int, accept: Callable[[Any], bool]) -> _Loaded | None:
    """A flat file's content, or None when it is absent, not ``accept``-ed, damaged, inconsistent,
    or its content checksum does not match (then the episodes are read instead)."""
    import h5py

    from offshift.data._hdf5 import dataset_to_array

    if not path.is_file():
        return None
    try:
        with h5py.File(path, "r") as f, FastReader(path, f) as fast:
            if not accept(f):
                return None
            lengths = f["lengths"][()]
            if lengths.shape != (total,) or np.any(lengths < 1):
                return None
            n = int(lengths.sum())
            cols = {k: f[k][()] for k in _FLAT_COLUMNS}
            meta_text = dataset_to_array(f["episode_metadata"])[()]
            metadata = json.loads(meta_text)
            infos: dict[str, tuple[np.ndarray, np.ndarray]] = {}
            if "infos" in f:
                for name, ds in f["infos"].items():
                    rows = f["info_rows"][name][()]
                    infos[name.replace("\\", "/")] = (dataset_to_array(ds), rows.astype(np.int64))
            obs = f["observation_rows"]
            if (
                any(len(cols[k]) != n for k in _FLAT_COLUMNS)
                or obs.ndim == 0
                or len(obs) != n + total
                or not isinstance(metadata, list)
                or len(metadata) != total
                or any(rows.shape != (total,) or int(rows.sum()) != len(values) for values, rows in infos.values())
            ):
                return None
            rows_mapped = fast.read(obs.id)
            if CONTENT_CRC not in f.attrs or int(f.attrs[CONTENT_CRC]) != _content_crc(
                rows_mapped, lengths, cols, meta_text, infos
            ):
                return None  # tampered or damaged (or written before it carried a checksum)
            # gather straight from the memory-mapped rows (one copy less than reading them first)
            arrays = _gather(rows_mapped, lengths)
    except (OSError, KeyError, ValueError, TypeError, RuntimeError):
        return None  # a damaged cache is not an error: read the episodes instead
    arrays.update({k: cols[k] for k in ("actions", "rewards")})
    arrays.update({k: _bool(cols[k]) for k in ("terminations", "truncations")})
    return _Loaded(arrays=arrays, metadata=metadata, infos=infos)


# -- the user-level read cache: the flat file for datasets offshift did not write -----------------
# A dataset written by Minari (or downloaded, or any Arrow dataset) has no in-folder index, and
# offshift never writes into a dataset it did not create. After the first episode-by-episode
# read, the flat file goes to the user's cache folder instead, keyed by a hash of the dataset's
# real path and stamped with the identity of every file under its data/ folder (relative path,
# size, mtime_ns) plus the CRC-32 of metadata.json. A load uses it only when the identity
# matches exactly; anything else (a changed, added or removed file, a damaged cache) falls back
# to reading the episodes and rewrites it. A change that keeps a file's size and mtime_ns is
# not seen (as for make or rsync's quick check); metadata.json is also compared by content.
# File systems stamp mtimes from a coarse clock (a few ms; 1-2 s on some), so a file changed
# again right after it was stamped can keep its mtime: as git does with "racy" index entries,
# no cache is written for a source with a file modified in the last _RACY_NS (the next load
# writes it).
_RACY_NS = 2_000_000_000
def cache_dir() -> Path | None:
    """Folder of the user-level Minari read cache: ``$OFFSHIFT_CACHE_DIR/minari``, or None when off.

    ``OFFSHIFT_CACHE_DIR`` names offshift's cache root (default ``$XDG_CACHE_HOME/offshift``,
    i.e. ``~/.cache/offshift``); the value ``off`` disables the cache.
    """
    value = os.environ.get(CACHE_ENV, "").strip()
    if value.lower() == "off":
        return None
    if value:
        return Path(value).expanduser() / "minari"
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    try:
        base = Path(xdg) if xdg else Path.home() / ".cache"
    except RuntimeError:  # no home folder to put it in
        return None
    return base / "offshift" / "minari"


def cache_file(folder: str | os.PathLike[str]) -> Path | None:
    """The user-level cache file of the Minari dataset in ``folder`` (None when the cache is off).

    It may not exist yet. Deleting it (or the whole cache folder) is always safe.
    """
    root = cache_dir()
    if root is None:
        return None
    data_path = data_path_of(folder) or Path(folder)
    key = hashlib.sha256(os.path.realpath(data_path).encode("utf-8", "surrogateescape")).hexdigest()[:32]
    return root / f"{key}.hdf5"


def _source_files(data_path: Path) -> list[list[Any]]:
    """``[relative path, size, mtime_ns]`` of every file under ``data_path``, sorted (symlinks followed)."""
    out: list[list[Any]] = []

    def walk(folder: str, rel: str, depth: int) -> None:
        with os.scandir(folder) as it:
            entries = sorted(it, key=lambda e: e.name)
        for entry in entries:
            name = rel + entry.name
            if depth < 4 and entry.is_dir():
                walk(entry.path, name + "/", depth + 1)
            else:
                st = entry.stat()
                out.append([name, st.st_size, st.st_mtime_ns])

    walk(os.fspath(data_path), "", 0)
    return out


def _identity_text(files: list[list[Any]], metadata_bytes: bytes) -> str:
    return json.dumps({"files": files, "metadata_crc32": zlib.crc32(metadata_bytes)}, separators=(",", ":"))


def _cache_matches(f: Any, real: str, identity: str) -> bool:
    from offshift.data._hdf5 import dataset_to_array

    if f.attrs.get("cache_format") != _CACHE_FORMAT or f.attrs.get("source_path") != real:
        return False
    stored = dataset_to_array(f["source_identity"])[()]
    return (stored.decode() if isinstance(stored, bytes) else stored) == identity


def _cacheable(loaded: _Loaded) -> bool:
    """Only what HDF5 stores and gives back bit-exactly with the same dtype (no object/str arrays)."""
    if loaded.obs_rows is None:
        return False
    arrays = [loaded.obs_rows, *(loaded.arrays[k] for k in _FLAT_COLUMNS)]
    arrays += [values for values, _ in loaded.infos.values()]
    names_ok = all("\\" not in p and all(part not in ("", ".") for part in p.split("/")) for p in loaded.infos)
    return names_ok and all(a.dtype.kind in "biufcS" for a in arrays)


def _write_user_cache(dest: Path, data_path: Path, files: list[list[Any]], identity: str, loaded: _Loaded) -> None:
    """Write ``loaded`` to the user-level cache ``dest`` atomically; a failure only warns."""
    if not _cacheable(loaded) or not len(loaded.arrays["rewards"]):
        return
    assert loaded.obs_rows is not None
    try:
        if _source_files(data_path) != files:
            return  # the source changed while it was read: the next load reads it again
        now = time.time_ns()
        if any(abs(now - mtime) < _RACY_NS for _, _, mtime in files):
            return  # just written: a same-size change within the clock's tick would go unseen
        lengths = np.diff(np.append(loaded.arrays["episode_starts"], len(loaded.arrays["rewards"])))
        stamp = {"cache_format": _CACHE_FORMAT, "source_path": os.path.realpath(data_path)}
        with atomic_path(dest, overwrite=True) as tmp:
            _write_flat(tmp, loaded.obs_rows, lengths, loaded.arrays, loaded.metadata, loaded.infos, stamp,
                        texts={"source_identity": identity})
            with open(tmp, "rb") as fh:  # on disk before the rename makes it visible
                os.fsync(fh.fileno())
    except (OSError, ValueError, TypeError, KeyError, RuntimeError) as exc:
        warnings.warn(
            f"{dest}: cannot write offshift's Minari read cache ({type(exc).__name__}: {exc}); loading works "
            f"but stays slow. Set {CACHE_ENV} to a writable folder, or to 'off'",
            RuntimeWarning,
            stacklevel=3,
        )


def _write_arrow(data: Transitions, data_dir: Path, obs_json: str, act_json: str) -> dict[str, np.ndarray]:
    import pyarrow as pa
    import pyarrow.ipc as ipc

    obs_rows = episode_observations(data)
    starts, ends = data.episode_starts, data.episode_ends
    ep_meta = _episode_meta(data)
    native, side = _split_extras(data, lambda spec: spec == "obs")
    discrete = json.loads(act_json).get("type") == "Discrete"
    for e in range(data.num_episodes):
        s, t = int(starts[e]), int(ends[e])
        obs = obs_rows[s + e : t + e + 1]
        cols: dict[str, Any] = {
            "observations": _fixed_list(obs),
            "actions": pa.array(_pad(data.actions[s:t])) if discrete else _fixed_list(_pad(data.actions[s:t])),
            "rewards": pa.array(_pad(data.rewards[s:t])),
            "terminations": pa.array(_pad(data.terminations[s:t])),
            "truncations": pa.array(_pad(data.truncations[s:t])),
        }
        if native:
            cols["infos"] = _info_struct({p: parts[e] for p, parts in native.items()})
        batch = pa.RecordBatch.from_pydict(cols)
        folder = data_dir / str(e)
        folder.mkdir()
        with pa.OSFile(str(folder / "part-0.arrow"), "wb") as sink, ipc.new_file(sink, batch.schema) as writer:
            writer.write_batch(batch)
        meta = {"id": e, "total_steps": t - s, **plain_value(ep_meta[e])}
        (folder / METADATA_FILE).write_text(json.dumps(meta))
    return side


def _pad(x: np.ndarray) -> np.ndarray:
    """Minari's arrow layout pads per-step columns with one zero row to the T+1 observation rows."""
    return np.concatenate([x, np.zeros((1, *x.shape[1:]), dtype=x.dtype)])


def _fixed_list(x: np.ndarray) -> Any:
    import pyarrow as pa

    flat = np.ascontiguousarray(x).reshape(len(x), -1)
    typ = pa.list_(pa.from_numpy_dtype(x.dtype), list_size=flat.shape[1])
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), type=typ)


def _info_struct(values: Mapping[str, np.ndarray]) -> Any:
    """Nested infos -> a StructArray the way Minari's arrow storage encodes them."""
    import pyarrow as pa

    tree = _unflatten(values)

    def build(node: Mapping[str, Any]) -> Any:
        arrays, fields = [], []
        for name, v in node.items():
            if isinstance(v, dict):
                arr = build(v)
                fields.append(pa.field(name, arr.type))
            elif v.ndim >= 2:
                arr = _fixed_list(v)
                fields.append(pa.field(name, arr.type, metadata={"shape": ",".join(str(d) for d in v.shape[1:])}))
            else:  # one scalar per row: a plain column (Minari's fixed-list encoding of these does not decode)
                arr = pa.array(v if v.dtype != object else v.tolist())
                fields.append(pa.field(name, arr.type))
            arrays.append(arr)
        return pa.StructArray.from_arrays(arrays, fields=fields)

    return build(tree)


def _write_side_extras(path: Path, extras: Mapping[str, np.ndarray]) -> None:
    import h5py

    with h5py.File(path, "w") as f:
        for key, arr in extras.items():
            *parents, leaf = key.split("/")
            node = f
            for p in parents:
                node = node.require_group(p)
            write_array(node, leaf, np.asarray(arr))


def _folder_size_mb(folder: Path) -> float:
    total = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    return float(np.round(total / 1e6, 1))


def _write_metadata(data: Transitions, dataset_id: str, data_dir: Path, data_format: str, obs_json: str, act_json: str) -> None:
    import minari

    m = data.meta
    passthrough = dict(m.attrs.get("minari_metadata", {}) or {})
    raw: dict[str, Any] = {
        "total_episodes": data.num_episodes,
        "total_steps": len(data),
        "data_format": data_format,
        "jpeg_encoding": passthrough.pop("jpeg_encoding", True),
        "observation_space": obs_json,
        "action_space": act_json,
    }
    env_spec = m.env_spec
    if env_spec is None and m.env_id:
        try:
            import gymnasium as gym

            env_spec = gym.spec(m.env_id).to_json()
        except Exception:
            env_spec = None
    if env_spec is not None:
        raw["env_spec"] = env_spec
    raw["dataset_id"] = dataset_id
    raw.update(passthrough)
    if m.ref_min_score is not None:
        raw["ref_min_score"] = m.ref_min_score
    if m.ref_max_score is not None:
        raw["ref_max_score"] = m.ref_max_score
    raw["minari_version"] = minari.__version__
    raw["offshift"] = {
        "ref_source": m.ref_source,
        "provenance": list(m.provenance),
        "attrs": {k: v for k, v in m.attrs.items() if k not in _NATIVE_ATTRS},
    }
    raw["dataset_size"] = 0.0
    text = json.dumps(raw, default=_json_default)
    (data_dir / METADATA_FILE).write_text(text)
    raw["dataset_size"] = _folder_size_mb(data_dir)
    (data_dir / METADATA_FILE).write_text(json.dumps(raw, default=_json_default))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.generic, np.ndarray)):
        return encode_value(obj)
    if isinstance(obj, (set, tuple)):
        return list(obj)
    raise TypeError(f"not JSON-serializable: {type(obj).__name__}")


__all__ = [
    "CACHE_ENV",
    "DATA_FORMATS",
    "cache_dir",
    "cache_file",
    "check_dataset_id",
    "data_path_of",
    "episode_observations",
    "flatten_episodes",
    "is_dataset_id",
    "load_minari",
    "load_minari_folder",
    "minari_root",
    "save_minari",
]
