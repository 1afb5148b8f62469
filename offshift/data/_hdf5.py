"""Small HDF5 helpers shared by the Minari and D4RL readers/writers.

* :func:`encode_value` / :func:`decode_value` turn attribute values into JSON-able data
  and back *with their dtype*, so metadata that passes through :class:`DatasetMeta` is
  written back bit-exactly (an ``int32`` attribute stays ``int32``, a ``uint64`` seed
  stays ``uint64``). Values whose dtype numpy would infer from the plain Python value are
  stored plainly (``5``, ``0.5``, ``"text"``), so ordinary metadata stays readable.
* :class:`FastReader` reads a dataset's raw bytes straight from a memory map of the file
  when its layout allows it (contiguous or chunked, unfiltered, native byte order). That
  skips HDF5's per-read selection and conversion machinery, which dominates the cost of
  Minari's many tiny per-episode datasets; anything else falls back to ``h5py``'s read.
"""

from __future__ import annotations

import math
import mmap
import os
import sys
from collections.abc import Iterator
from typing import Any

import h5py
import numpy as np

_TAG = "__ndarray__"
_NATIVE = "<" if sys.byteorder == "little" else ">"


# -- attribute values <-> JSON ------------------------------------------------------------
def encode_value(value: Any) -> Any:
    """A JSON-able form of an HDF5 attribute value that :func:`decode_value` restores exactly."""
    if isinstance(value, (np.generic, np.ndarray)) and not isinstance(value, np.bytes_):
        pass
    elif isinstance(value, (str, bool, int, float)) or value is None:
        return value
    if isinstance(value, bytes):
        return {_TAG: {"dtype": f"|S{max(len(value), 1)}", "shape": [], "data": value.decode("latin-1")}}
    if isinstance(value, (np.generic, np.ndarray)):
        arr = np.asarray(value)
        if arr.dtype.kind == "S":
            data = np.char.decode(arr, "latin-1").tolist()
            return {_TAG: {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": data}}
        if arr.dtype.kind == "O":  # variable-length strings
            data = [x.decode("utf-8") if isinstance(x, bytes) else str(x) for x in arr.ravel().tolist()]
            return {_TAG: {"dtype": "vlen-str", "shape": list(arr.shape), "data": data}}
        plain = arr.tolist()
        if arr.size and np.asarray(plain).dtype == arr.dtype:
            return plain  # numpy infers this dtype from the plain value again
        return {_TAG: {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": plain}}
    if isinstance(value, (list, tuple)):
        return [encode_value(v) for v in value]
    if isinstance(value, dict):
        return {str(k): encode_value(v) for k, v in value.items()}
    raise TypeError(f"cannot encode attribute value of type {type(value).__name__}")


def decode_value(value: Any) -> Any:
    """Inverse of :func:`encode_value`: numpy values where a dtype was recorded."""
    if isinstance(value, dict):
        if set(value) == {_TAG}:
            spec = value[_TAG]
            shape = tuple(spec["shape"])
            if spec["dtype"] == "vlen-str":
                arr = np.array(spec["data"], dtype=object).reshape(shape)
                return arr if shape else arr.item()
            if np.dtype(spec["dtype"]).kind == "S":
                arr = np.char.encode(np.array(spec["data"], dtype=str), "latin-1").astype(spec["dtype"])
                arr = arr.reshape(shape)
                return arr[()] if shape == () else arr
            arr = np.array(spec["data"], dtype=spec["dtype"]).reshape(shape)
            return arr[()] if shape == () else arr
        return {k: decode_value(v) for k, v in value.items()}
    if isinstance(value, list):
        return [decode_value(v) for v in value]
    return value


def plain_value(value: Any) -> Any:
    """JSON-able value without dtype tags (for JSON stores such as Minari's arrow metadata)."""
    value = decode_value(value)
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    if isinstance(value, dict):
        return {k: plain_value(v) for k, v in value.items()}
    if isinstance(value, list):
        return [plain_value(v) for v in value]
    return value


def read_attrs(obj: h5py.Group | h5py.Dataset) -> dict[str, Any]:
    """All attributes of an object, encoded with :func:`encode_value`, in storage order."""
    return {str(k): encode_value(v) for k, v in obj.attrs.items()}


def write_attrs(obj: h5py.Group | h5py.Dataset, attrs: dict[str, Any]) -> None:
    for k, v in attrs.items():
        v = decode_value(v)
        if isinstance(v, np.ndarray) and v.dtype == object:
            obj.attrs.create(k, v, dtype=h5py.string_dtype("utf-8"))
        else:
            obj.attrs[k] = v


# -- datasets -------------------------------------------------------------------------
def dataset_to_array(ds: h5py.Dataset) -> np.ndarray:
    """Read a whole dataset; strings become object arrays (0-d for scalars)."""
    arr = ds[()]
    if isinstance(arr, np.ndarray):
        return arr
    if ds.dtype.kind == "S":  # fixed-length string scalar: keep its dtype
        return np.array(arr, dtype=ds.dtype)
    if isinstance(arr, (bytes, str)):  # variable-length string scalar
        return np.array(arr, dtype=object)
    return np.asarray(arr)


def write_array(group: h5py.Group, name: str, arr: np.ndarray, **kw: Any) -> h5py.Dataset:
    """Create ``name`` holding ``arr``; object arrays are written as variable-length strings."""
    if arr.dtype == object:
        data = [x.decode("utf-8") if isinstance(x, bytes) else str(x) for x in arr.ravel().tolist()]
        out = np.array(data, dtype=object).reshape(arr.shape)
        return group.create_dataset(name, data=out, dtype=h5py.string_dtype("utf-8"))
    if arr.ndim == 0:
        return group.create_dataset(name, data=arr)
    return group.create_dataset(name, data=arr, **kw)


def iter_datasets(group: h5py.Group, prefix: str = "") -> Iterator[tuple[str, h5py.Dataset]]:
    """Every dataset below ``group`` as ``(path, dataset)``, depth first, in storage order."""
    for name, obj in group.items():
        path = f"{prefix}{name}"
        if isinstance(obj, h5py.Group):
            yield from iter_datasets(obj, path + "/")
        elif isinstance(obj, h5py.Dataset):
            yield path, obj


class FastReader:
    """Read many small datasets of one file by memory-mapping the file once.

    Use as a context manager next to an open ``h5py.File`` (read-only). ``read(dsid)``
    returns a fresh-or-mapped array holding the dataset's values; callers copy what they
    keep (``np.concatenate`` does).
    """

    def __init__(self, path: str | os.PathLike[str], file: h5py.File) -> None:
        self.path = os.fspath(path)
        self.file = file
        self._fh = open(self.path, "rb")  # noqa: SIM115 (held by the reader, closed by close())
        size = os.fstat(self._fh.fileno()).st_size
        self._mm = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ) if size else None
        self.buf = np.frombuffer(self._mm, dtype=np.uint8) if self._mm is not None else np.zeros(0, np.uint8)
        self.base = file.id.get_create_plist().get_userblock()
        self._types: list[tuple[h5py.h5t.TypeID, np.dtype]] = []

    def __enter__(self) -> FastReader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.buf = np.zeros(0, np.uint8)
        if self._mm is not None:
            try:
                self._mm.close()
            except BufferError:  # a caller still holds a view; the map closes when it is freed
                pass
        self._fh.close()

    def _view(self, offset: int, nbytes: int) -> np.ndarray:
        start = self.base + offset
        if start + nbytes > len(self.buf):
            raise OSError(f"data at byte {start} runs past the end of the file (truncated file?)")
        return self.buf[start : start + nbytes]

    def _dtype(self, tid: h5py.h5t.TypeID) -> np.dtype:
        # Converting an HDF5 type to numpy costs more than reading a small dataset; compare
        # against the few types seen so far instead (H5Tequal is cheap).
        for ref, dt in self._types:
            if tid.equal(ref):
                return dt
        dt = tid.dtype
        self._types.append((tid, dt))
        return dt

    def read(self, dsid: h5py.h5d.DatasetID) -> np.ndarray:
        dtype = self._dtype(dsid.get_type())
        if dtype.kind not in "biuf" or dtype.byteorder not in ("=", "|", _NATIVE):
            return self._slow(dsid)
        offset = dsid.get_offset()  # an address only for contiguous storage, which cannot be filtered
        if offset is not None:
            shape = dsid.shape
            nbytes = math.prod(shape) * dtype.itemsize
            if len(shape) == 0 or nbytes == 0:
                return self._slow(dsid)
            return self._view(offset, nbytes).view(dtype).reshape(shape)
        shape = dsid.shape
        plist = dsid.get_create_plist()
        if len(shape) == 0 or plist.get_nfilters() > 0 or plist.get_layout() != h5py.h5d.CHUNKED:
            return self._slow(dsid)
        n_items = math.prod(shape)
        if n_items == 0:
            return np.zeros(shape, dtype)
        nbytes = n_items * dtype.itemsize
        chunk = tuple(int(c) for c in plist.get_chunk())
        grid = [-(-s // c) for s, c in zip(shape, chunk)]
        expected = math.prod(grid)
        if dsid.get_num_chunks() != expected:
            return self._slow(dsid)  # some chunks unallocated (fill value)
        chunk_bytes = math.prod(chunk) * dtype.itemsize
        if expected == 1 and chunk[1:] == tuple(shape[1:]):
            info = dsid.get_chunk_info(0)  # one chunk whose rows are the dataset's rows
            if info.size != chunk_bytes:
                return self._slow(dsid)
            return self._view(info.byte_offset, nbytes).view(dtype).reshape(shape)
        # Chunks tile the dataset; each is stored whole (edge chunks padded), row-major.
        out = np.empty(shape, dtype)
        for i in range(expected):
            info = dsid.get_chunk_info(i)
            if info.size != chunk_bytes:
                return self._slow(dsid)
            block = self._view(info.byte_offset, chunk_bytes).view(dtype).reshape(chunk)
            dst = tuple(slice(o, min(o + c, s)) for o, c, s in zip(info.chunk_offset, chunk, shape))
            out[dst] = block[tuple(slice(0, d.stop - d.start) for d in dst)]
        return out

    def read_attrs(self, gid: h5py.h5g.GroupID, skip: frozenset[bytes] = frozenset()) -> dict[str, Any]:
        """Attributes of a group, encoded (:func:`encode_value`); numeric scalars on a fast path."""
        out: dict[str, Any] = {}
        for i in range(h5py.h5a.get_num_attrs(gid)):
            aid = h5py.h5a.open(gid, index=i)
            name = aid.name
            if name in skip:
                continue
            dtype = self._dtype(aid.get_type())
            if dtype.kind in "biuf" and aid.get_storage_size() == dtype.itemsize and aid.shape == ():
                buf = np.empty((), dtype)
                aid.read(buf)
                out[name.decode()] = encode_value(buf[()])
            else:
                key = name.decode()
                out[key] = encode_value(h5py.AttributeManager(h5py.Group(gid))[key])
        return out

    @staticmethod
    def _slow(dsid: h5py.h5d.DatasetID) -> np.ndarray:
        return dataset_to_array(h5py.Dataset(dsid))


class FastWriter:
    """Create many small contiguous datasets and scalar attributes through h5py's low-level API.

    Equivalent to ``group.create_dataset(name, data=arr)`` / ``group.attrs[name] = value``
    for numeric arrays and scalars (same HDF5 types h5py would choose), without the
    high-level layer's per-call overhead; anything else goes through the high-level API.
    """

    def __init__(self) -> None:
        self._types: dict[np.dtype, h5py.h5t.TypeID] = {}
        self._scalar = h5py.h5s.create(h5py.h5s.SCALAR)

    def _tid(self, dtype: np.dtype) -> h5py.h5t.TypeID:
        tid = self._types.get(dtype)
        if tid is None:
            tid = self._types[dtype] = h5py.h5t.py_create(dtype, logical=True)
        return tid

    def group(self, parent: h5py.h5g.GroupID, name: str) -> h5py.h5g.GroupID:
        return h5py.h5g.create(parent, name.encode())

    def dataset(self, gid: h5py.h5g.GroupID, name: str, arr: np.ndarray) -> None:
        arr = np.ascontiguousarray(arr)
        if arr.dtype.kind not in "biuf" or arr.ndim == 0 or arr.size == 0:
            write_array(h5py.Group(gid), name, arr)
            return
        space = h5py.h5s.create_simple(arr.shape)
        dsid = h5py.h5d.create(gid, name.encode(), self._tid(arr.dtype), space)
        dsid.write(h5py.h5s.ALL, h5py.h5s.ALL, arr)

    def attr(self, gid: h5py.h5g.GroupID, name: str, value: Any) -> None:
        value = decode_value(value)
        if value is None:
            return
        arr = np.asarray(value)
        if arr.ndim == 0 and arr.dtype.kind in "biuf":
            aid = h5py.h5a.create(gid, name.encode(), self._tid(arr.dtype), self._scalar)
            aid.write(np.ascontiguousarray(arr))
            return
        write_attrs(h5py.Group(gid), {name: value})
