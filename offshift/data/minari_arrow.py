"""Minari's Arrow (and Parquet, read only) backend: one folder per episode, columns padded to T+1 rows.

Episode ``i`` is ``data/{i}/part-0.arrow`` (an Arrow IPC file, memory-mapped on reading) plus
``data/{i}/metadata.json`` (``id``, ``total_steps``, ``seed``, ``options``, ...). Every column
has the T+1 rows of the observations: actions, rewards and the two flags carry one padding
row at the end (:func:`_pad` writes it, :func:`read_episodes` drops it). Multi-dimensional
values are fixed-size lists; infos are one struct column, nested the way Minari encodes them.
Reading and writing live together because each is the other's inverse.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from offshift.data._hdf5 import plain_value
from offshift.data.minari_layout import (
    CORE_EP_KEYS,
    METADATA_FILE,
    Episodes,
    episode_meta,
    episode_observations,
    split_extras,
    unflatten,
)
from offshift.data.transitions import Transitions
from offshift.errors import DatasetError


# -- reading ------------------------------------------------------------------------------
def read_episodes(data_path: Path, total: int, fmt: str, obs_space: Any, act_space: Any) -> Episodes:
    """The ``total`` episodes under ``data_path`` (``fmt`` is ``arrow`` or ``parquet``)."""
    import pyarrow as pa
    import pyarrow.ipc as ipc

    ext = "arrow" if fmt == "arrow" else "parquet"
    if ext == "parquet":
        import pyarrow.parquet as pq
    tables = []
    eps = Episodes()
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
            raise DatasetError(f"{files[0]}: cannot read {ext} data, the file may be truncated "
                               f"or damaged ({exc})") from None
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
    for key in CORE_EP_KEYS:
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


# -- writing ------------------------------------------------------------------------------
def write_episodes(data: Transitions, data_dir: Path, act_json: str) -> dict[str, np.ndarray]:
    """Write every episode under ``data_dir``; returns the extras Arrow cannot hold (for the side file)."""
    import pyarrow as pa
    import pyarrow.ipc as ipc

    obs_rows = episode_observations(data)
    starts, ends = data.episode_starts, data.episode_ends
    ep_meta = episode_meta(data)
    native, side = split_extras(data, lambda spec: spec == "obs")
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

    tree = unflatten(values)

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
