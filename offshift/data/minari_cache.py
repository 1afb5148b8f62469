"""Read caches of Minari datasets: one flat file format, two places it is kept.

Minari's per-episode API decodes every episode through Python objects, and even offshift's
direct HDF5 reader pays one HDF5 object lookup per array per episode (~0.1 ms), which
dominates loading when episodes are short (a random-policy Hopper dataset has ~45k episodes
in 1M steps). A *flat file* holds the same arrays concatenated over episodes plus the episode
metadata; loading one costs a few reads whatever the episode count. Both caches give results
bit-identical to reading the episodes, and deleting either is always safe.

* **The in-folder index** (``data/offshift_flat.hdf5``), written by offshift next to the
  ``main_data.hdf5`` of an HDF5 dataset it writes, and used only while it matches that file
  byte for byte (its size and CRC-32; an unchanged modification time and size skip the CRC:
  copies that keep mtimes, the common case, load fastest). Any change to the episodes
  (Minari appending episodes or editing their attributes) falls back to reading them one by
  one. Minari ignores the file.
* **The user-level cache** (``$OFFSHIFT_CACHE_DIR/minari/<hash of the real path>.hdf5``,
  default ``~/.cache/offshift/minari/``) for datasets offshift did not write (Minari's
  ``DataCollector`` or ``create_dataset_from_buffers``, downloads, any Arrow dataset), written
  after the first episode-by-episode read; offshift never writes into a dataset folder it did
  not create. It is stamped with the identity of every file under the dataset's ``data/``
  folder (relative path, size, mtime_ns) plus the CRC-32 of ``metadata.json``, and used only
  when that identity matches exactly. A change that keeps a file's size and mtime_ns is not
  seen (as for make or rsync's quick check); ``metadata.json`` is also compared by content.
  File systems stamp mtimes from a coarse clock (a few ms; 1-2 s on some), so a file changed
  again right after it was stamped can keep its mtime: as git does with "racy" index
  entries, no cache is written for a source with a file modified in the last ``_RACY_NS``
  (the next load writes it).

Every flat file also carries the CRC-32 of its own content (:data:`CONTENT_CRC`), so a
tampered or damaged cache is never read: offshift and ``minari.load_dataset`` never read
different data from one folder.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from offshift.atomic import atomic_path
from offshift.data._hdf5 import FastReader, dataset_to_array, write_array
from offshift.data.minari_layout import FLAT_FILE, HDF5_FILE, Loaded, as_bool, data_path_of, gather, json_default
from offshift.data.transitions import Transitions

CACHE_ENV = "OFFSHIFT_CACHE_DIR"
_CACHE_FORMAT = 1  # bump when the user cache's layout or meaning changes: old files then miss
_RACY_NS = 2_000_000_000
CONTENT_CRC = "content_crc32"
"""Attribute of a flat file: CRC-32 of everything it holds. The stamps say which source it stands
for; this says it still holds what was written (a tampered reward, a flipped bit)."""
_FLAT_COLUMNS = ("actions", "rewards", "terminations", "truncations")


# -- the flat file format (both caches) ----------------------------------------------------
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

    meta_text = json.dumps(ep_meta, default=json_default)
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


def _content_crc(obs_rows: np.ndarray, lengths: np.ndarray, columns: Mapping[str, np.ndarray], meta_text: Any,
                 infos: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> int:
    def add(crc: int, arr: Any) -> int:
        a = np.ascontiguousarray(arr)
        if a.dtype.kind in "biufc":
            return zlib.crc32(a.reshape(-1).view(np.uint8).data, zlib.crc32(f"{a.dtype.str}{a.shape}".encode(), crc))
        text = repr([x.decode() if isinstance(x, bytes) else str(x) for x in a.reshape(-1).tolist()])
        return zlib.crc32(text.encode(), crc)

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


def _read_flat(path: Path, total: int, accept: Callable[[Any], bool]) -> Loaded | None:
    """A flat file's content, or None when it is absent, not ``accept``-ed, damaged, inconsistent,
    or its content checksum does not match (then the episodes are read instead)."""
    import h5py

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
            meta_text: Any = dataset_to_array(f["episode_metadata"])[()]  # a str or bytes scalar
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
            arrays = gather(rows_mapped, lengths)
    except (OSError, KeyError, ValueError, TypeError, RuntimeError):
        return None  # a damaged cache is not an error: read the episodes instead
    arrays.update({k: cols[k] for k in ("actions", "rewards")})
    arrays.update({k: as_bool(cols[k]) for k in ("terminations", "truncations")})
    return Loaded(arrays=arrays, metadata=metadata, infos=infos)


# -- the in-folder index of a dataset offshift wrote -----------------------------------------
def _crc32(path: Path) -> int:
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


def write_flat_index(
    data: Transitions, data_dir: Path, obs_rows: np.ndarray, ep_meta: list[dict[str, Any]],
    infos: Mapping[str, list[np.ndarray]],
) -> None:
    """Write ``data_dir/offshift_flat.hdf5`` for the ``main_data.hdf5`` just written there."""
    main = data_dir / HDF5_FILE
    st = main.stat()
    stamp = {"main_size": st.st_size, "main_mtime_ns": st.st_mtime_ns, "main_crc32": _crc32(main)}
    columns = {k: getattr(data, k) for k in _FLAT_COLUMNS}
    flat_infos = {p: (np.concatenate(parts), np.array([len(x) for x in parts], np.int64)) for p, parts in infos.items()}
    _write_flat(data_dir / FLAT_FILE, obs_rows, data.episode_lengths, columns, ep_meta, flat_infos, stamp)


def read_flat_index(data_path: Path, total: int) -> Loaded | None:
    """The in-folder flat index's content, or None when it is absent or does not match."""
    main = data_path / HDF5_FILE
    if not main.is_file():
        return None
    return _read_flat(data_path / FLAT_FILE, total, lambda f: _stamp_matches(f.attrs, main))


# -- the user-level cache of a dataset offshift did not write ----------------------------------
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


@dataclass
class UserCache:
    """The user-level cache entry of one dataset, with the identity of its files when opened."""

    path: Path
    data_path: Path
    files: list[list[Any]]
    identity: str | None = None

    @classmethod
    def open(cls, data_path: Path) -> UserCache | None:
        """Call before reading anything of the dataset: a change made while it is read then shows on
        the next load. None when the cache is off or the dataset's files cannot be listed."""
        dest = cache_file(data_path)
        if dest is None:
            return None
        try:
            return cls(dest, data_path, _source_files(data_path))
        except OSError:
            return None

    def read(self, total: int, metadata_bytes: bytes) -> Loaded | None:
        """The cached episodes, or None when there is no entry or it stands for other files."""
        self.identity = json.dumps({"files": self.files, "metadata_crc32": zlib.crc32(metadata_bytes)},
                                   separators=(",", ":"))
        real = os.path.realpath(self.data_path)
        return _read_flat(self.path, total, lambda f: _cache_matches(f, real, self.identity))

    def write(self, loaded: Loaded) -> None:
        """Write ``loaded`` (read from the episodes after :meth:`read` missed) atomically; a failure only warns."""
        if self.identity is None or not _cacheable(loaded) or not len(loaded.arrays["rewards"]):
            return
        assert loaded.obs_rows is not None
        try:
            if _source_files(self.data_path) != self.files:
                return  # the source changed while it was read: the next load reads it again
            now = time.time_ns()
            if any(abs(now - mtime) < _RACY_NS for _, _, mtime in self.files):
                return  # just written: a same-size change within the clock's tick would go unseen
            lengths = np.diff(np.append(loaded.arrays["episode_starts"], len(loaded.arrays["rewards"])))
            stamp = {"cache_format": _CACHE_FORMAT, "source_path": os.path.realpath(self.data_path)}
            with atomic_path(self.path, overwrite=True) as tmp:
                _write_flat(tmp, loaded.obs_rows, lengths, loaded.arrays, loaded.metadata, loaded.infos, stamp,
                            texts={"source_identity": self.identity})
                with open(tmp, "rb") as fh:  # on disk before the rename makes it visible
                    os.fsync(fh.fileno())
        except (OSError, ValueError, TypeError, KeyError, RuntimeError) as exc:
            warnings.warn(
                f"{self.path}: cannot write offshift's Minari read cache ({type(exc).__name__}: {exc}); loading works "
                f"but stays slow. Set {CACHE_ENV} to a writable folder, or to 'off'",
                RuntimeWarning,
                stacklevel=3,
            )


def _cache_matches(f: Any, real: str, identity: str | None) -> bool:
    if f.attrs.get("cache_format") != _CACHE_FORMAT or f.attrs.get("source_path") != real:
        return False
    stored = dataset_to_array(f["source_identity"])[()]
    return (stored.decode() if isinstance(stored, bytes) else stored) == identity


def _cacheable(loaded: Loaded) -> bool:
    """Only what HDF5 stores and gives back bit-exactly with the same dtype (no object/str arrays)."""
    if loaded.obs_rows is None:
        return False
    arrays = [loaded.obs_rows, *(loaded.arrays[k] for k in _FLAT_COLUMNS)]
    arrays += [values for values, _ in loaded.infos.values()]
    names_ok = all("\\" not in p and all(part not in ("", ".") for part in p.split("/")) for p in loaded.infos)
    return names_ok and all(a.dtype.kind in "biufcS" for a in arrays)
