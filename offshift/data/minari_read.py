"""Minari dataset -> :class:`Transitions`: by id from the local root, or from a folder.

Where the episodes come from, fastest first: the in-folder flat index of a dataset offshift
wrote (HDF5), the user-level read cache (both :mod:`offshift.data.minari_cache`), else one
read per episode -- from a memory map of ``main_data.hdf5`` or the memory-mapped Arrow files
(:mod:`offshift.data.minari_arrow`), with the flat arrays built by one vectorized gather
(:func:`offshift.data.minari_layout.gather`). A dataset whose layout offshift does not know
(another Minari's storage version, another ``data_format``) is read through Minari's public
API instead (:func:`offshift.data._minari_compat.read_with_minari`). All give bit-identical
results.

What is kept from the folder: every array and dtype, per-episode metadata (seeds, options,
collector statistics; ``meta.attrs["episodes"]`` with their HDF5 dtypes), infos
(``extras["minari/infos/..."]``, rows per episode in ``meta.attrs["minari_infos"]``), the free
metadata of ``metadata.json`` (``meta.attrs["minari_metadata"]``), offshift's own metadata
(provenance, reference-score source, other attrs) under its ``offshift`` key, and the extras
of ``data/offshift_extras.hdf5``.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from offshift.data import _minari_compat as compat
from offshift.data import minari_arrow
from offshift.data._hdf5 import FastReader, dataset_to_array, encode_value, iter_datasets
from offshift.data.minari_cache import UserCache, read_flat_index
from offshift.data.minari_layout import (
    CORE_EP_KEYS,
    EXTRAS_FILE,
    HDF5_FILE,
    INFO_PREFIX,
    MANAGED_KEYS,
    METADATA_FILE,
    Episodes,
    Loaded,
    check_dataset_id,
    data_path_of,
    flatten_dict,
    loaded,
    minari_root,
    unflatten,
)
from offshift.data.transitions import DatasetMeta, Transitions
from offshift.errors import DatasetError

_SKIP_ATTRS = frozenset({b"id", b"total_steps"})  # recomputed on save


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
    neither reads nor writes the user-level read cache (see :func:`~offshift.data.minari_cache.cache_file`).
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
        from offshift.data.cards import card_for_dataset_id  # cards import the id rule, never this module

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
        raise DatasetError(f"Minari dataset '{dataset_id}': the download finished but "
                           f"{base / dataset_id} holds no data")


def load_minari_folder(
    folder: str | os.PathLike[str], *, allow_nonfinite: bool = False, cache: bool = True
) -> Transitions:
    """Load the Minari dataset stored in ``folder`` (``<root>/<id>`` or its ``data/``).

    Where the episodes come from: the module docstring (``cache=False`` or
    ``OFFSHIFT_CACHE_DIR=off`` skip the user-level cache).
    """
    folder = Path(folder)
    data_path = data_path_of(folder)
    if data_path is None:
        raise DatasetError(f"{folder}: not a Minari dataset folder (no {METADATA_FILE} in it or in data/)")
    meta_file = data_path / METADATA_FILE
    user_cache = UserCache.open(data_path) if cache else None  # before reading anything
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

    direct = compat.direct_layout(raw)
    where = data_path / HDF5_FILE if fmt == "hdf5" else data_path
    got = read_flat_index(data_path, total) if direct and fmt == "hdf5" else None
    if got is None and user_cache is not None:
        got = user_cache.read(total, text)
    if got is None:
        if not direct:
            got = loaded(_read_with_minari(data_path, raw), str(where))
        elif fmt == "hdf5":
            got = _read_hdf5_episodes(where, total)
        else:
            got = loaded(minari_arrow.read_episodes(data_path, total, fmt, obs_space, act_space), str(where))
        if user_cache is not None:
            user_cache.write(got)
    arrays = got.arrays
    if "total_steps" in raw and int(raw["total_steps"]) != len(arrays["rewards"]):
        raise DatasetError(
            f"{meta_file}: field 'total_steps' says {raw['total_steps']} but the episodes hold "
            f"{len(arrays['rewards'])} steps (incomplete or damaged dataset)"
        )
    extras: dict[str, np.ndarray] = {}
    info_rows: dict[str, Any] = {}
    lengths = np.diff(np.append(arrays["episode_starts"], len(arrays["rewards"])))
    for path, (values, rows) in got.infos.items():
        extras[INFO_PREFIX + path] = values
        info_rows[path] = ("obs" if np.array_equal(rows, lengths + 1) else "act" if np.array_equal(rows, lengths)
                           else rows.tolist())
    side = data_path / EXTRAS_FILE
    if side.is_file():
        extras.update(_read_side_extras(side))

    blob = raw.get("offshift")
    if not isinstance(blob, dict):
        blob = {}
    attrs = dict(blob.get("attrs", {}))
    passthrough = {k: v for k, v in raw.items() if k not in MANAGED_KEYS}
    if passthrough:
        attrs["minari_metadata"] = passthrough
    if any(got.metadata):
        attrs["episodes"] = got.metadata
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
        ref_source=(blob.get("ref_source")
                    or ("Minari metadata" if ref_min is not None or ref_max is not None else None)),
        source=str(folder),
        provenance=tuple(blob.get("provenance", ())),
        attrs=attrs,
    )
    return Transitions.validated(where=str(where), allow_nonfinite=allow_nonfinite, meta=meta, extras=extras, **arrays)


def _space(raw: Mapping[str, Any], key: str, where: Path) -> Any:
    text = raw.get(key)
    if not isinstance(text, str):
        raise DatasetError(f"{where}: field '{key}' is missing (offshift needs the serialized space)")
    try:
        return compat.deserialize_space(text)
    except Exception as exc:
        raise DatasetError(f"{where}: field '{key}' cannot be deserialized ({type(exc).__name__}: {exc})") from None


def _check_space(space: Any, key: str, where: Path, jpeg: bool) -> None:
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return
    if isinstance(space, spaces.Box):
        if jpeg and compat.is_image_space(space):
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


def _read_hdf5_episodes(path: Path, total: int) -> Loaded:
    import h5py

    if not path.is_file():
        raise DatasetError(f"{path}: file is missing")
    if not h5py.is_hdf5(path):
        raise DatasetError(f"{path}: not an HDF5 file")
    eps = Episodes()
    try:
        with h5py.File(path, "r") as f, FastReader(path, f) as fast:
            fid = f.id
            for e in range(total):
                name = f"episode_{e}".encode()
                try:
                    gid = h5py.h5g.open(fid, name)
                except KeyError:
                    raise DatasetError(f"{path}: group 'episode_{e}' is missing ({total} episodes expected)") from None
                for key in CORE_EP_KEYS:
                    try:
                        dsid = h5py.h5d.open(gid, key.encode())
                    except KeyError:
                        raise DatasetError(f"{path}: dataset 'episode_{e}/{key}' is missing") from None
                    getattr(eps, key).append(fast.read(dsid))
                eps.metadata.append(unflatten(fast.read_attrs(gid, skip=_SKIP_ATTRS)))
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
            result = loaded(eps, str(path))
            eps = Episodes()
    except DatasetError:
        raise
    except (OSError, ValueError, TypeError) as exc:
        raise DatasetError(f"{path}: cannot read HDF5 data, the file may be truncated or damaged ({exc})") from None
    return result


def _read_with_minari(data_path: Path, raw: Mapping[str, Any]) -> Episodes:
    """Every episode through Minari's public API (a layout offshift's readers do not know)."""
    eps = Episodes()
    try:
        for e, (arrays, meta) in enumerate(compat.read_with_minari(data_path)):
            for key in CORE_EP_KEYS:
                value = arrays[key]
                if not isinstance(value, np.ndarray):
                    raise DatasetError(f"{data_path}: episode {e} field '{key}' is a {type(value).__name__}; "
                                       "offshift reads Box and Discrete spaces only")
                getattr(eps, key).append(value)
            eps.metadata.append(encode_value(meta))
            infos = flatten_dict(arrays["infos"] or {})
            if e > 0 and set(infos) != set(eps.infos):
                raise DatasetError(f"{data_path}: episode {e} has infos {sorted(infos)}, earlier episodes "
                                   f"{sorted(eps.infos)}")
            for ipath, values in infos.items():
                eps.infos.setdefault(ipath, []).append(np.asarray(values))
    except DatasetError:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever this Minari raises for a dataset it cannot read
        version = raw.get("minari_version", "?")
        raise DatasetError(f"{data_path}: a dataset of Minari {version} in format '{raw.get('data_format', 'hdf5')}', "
                           f"which offshift does not read itself, and the installed Minari cannot read it either "
                           f"({type(exc).__name__}: {' '.join(str(exc).split())[:200]})") from None
    return eps


def _read_side_extras(path: Path) -> dict[str, np.ndarray]:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return {p: dataset_to_array(ds) for p, ds in iter_datasets(f)}
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read offshift extras ({exc})") from None
