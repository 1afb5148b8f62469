""":class:`Transitions` -> a Minari dataset in the local root, written atomically.

The layout is Minari 0.5's (:mod:`offshift.data.minari_layout`), in either backend: HDF5 (with
offshift's in-folder flat index next to it, :mod:`offshift.data.minari_cache`) or Arrow
(:mod:`offshift.data.minari_arrow`). What survives a round trip (load -> save -> load, either
backend) bit-exactly: every array and dtype, per-episode metadata, infos, the free metadata of
``metadata.json``, and offshift's own metadata (provenance, reference-score source, other
attrs) under the ``offshift`` key of ``metadata.json``. Extras that are not Minari infos (e.g.
a D4RL file's ``infos/*``) go to ``data/offshift_extras.hdf5``, a side file Minari ignores.
"""

from __future__ import annotations

import errno
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from offshift.atomic import atomic_path
from offshift.data import _minari_compat as compat
from offshift.data import minari_arrow
from offshift.data._hdf5 import FastWriter, write_array
from offshift.data.minari_cache import write_flat_index
from offshift.data.minari_layout import (
    DATA_FORMATS,
    EXTRAS_FILE,
    HDF5_FILE,
    METADATA_FILE,
    NAMESPACE_FILE,
    NATIVE_ATTRS,
    check_dataset_id,
    episode_meta,
    episode_observations,
    flatten_dict,
    json_default,
    minari_root,
    split_extras,
)
from offshift.data.minari_read import load_minari_folder
from offshift.data.transitions import Transitions
from offshift.errors import ConfigError, DatasetError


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
                side = minari_arrow.write_episodes(data, data_dir, act_json)
            if side:
                _write_side_extras(data_dir / EXTRAS_FILE, side)
            _write_metadata(data, dataset_id, data_dir, data_format, obs_json, act_json)
            if verify:
                back = load_minari_folder(tmp, allow_nonfinite=True, cache=False)  # tmp: nothing to cache
                if back.checksum() != data.checksum():
                    raise DatasetError(f"{dest}: verification failed, the written dataset reads back differently")
    except FileExistsError:
        raise DatasetError(f"{dest}: Minari dataset '{dataset_id}' already exists (pass "
                           "--force to replace it)") from None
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

    serialize_space = compat.serialize_space
    obs, act = data.meta.observation_space, data.meta.action_space
    if (obs is None or act is None) and data.meta.env_id:
        try:
            env = gym.make(data.meta.env_id)
            env_obs, env_act = env.observation_space, env.action_space
            env.close()
            if obs is None and isinstance(env_obs, gym.spaces.Box) and env_obs.shape == data.observations.shape[1:]:
                obs = serialize_space(
                    gym.spaces.Box(env_obs.low.astype(data.observations.dtype),
                                   env_obs.high.astype(data.observations.dtype), dtype=data.observations.dtype)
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


def _write_hdf5(data: Transitions, data_dir: Path) -> dict[str, np.ndarray]:
    """``main_data.hdf5`` and its flat index; returns the extras that are not Minari infos (for the side file)."""
    import h5py

    obs_rows = episode_observations(data)
    starts, ends = data.episode_starts, data.episode_ends
    ep_meta = episode_meta(data)
    native, side = split_extras(data, lambda spec: True)
    # Minari creates the file with track_order=True; contiguous datasets keep it small and fast to read.
    writer = FastWriter()
    with h5py.File(data_dir / HDF5_FILE, "w", track_order=True) as f:
        for e in range(data.num_episodes):
            s, t = int(starts[e]), int(ends[e])
            gid = writer.group(f.id, f"episode_{e}")
            writer.attr(gid, "id", e)
            for k, v in flatten_dict(ep_meta[e]).items():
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
    write_flat_index(data, data_dir, obs_rows, ep_meta, native)
    return side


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


def _write_metadata(data: Transitions, dataset_id: str, data_dir: Path, data_format: str, obs_json: str,
                    act_json: str) -> None:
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
        "layout": compat.WRITTEN_LAYOUT,
        "ref_source": m.ref_source,
        "provenance": list(m.provenance),
        "attrs": {k: v for k, v in m.attrs.items() if k not in NATIVE_ATTRS},
    }
    raw["dataset_size"] = 0.0
    text = json.dumps(raw, default=json_default)
    (data_dir / METADATA_FILE).write_text(text)
    raw["dataset_size"] = _folder_size_mb(data_dir)
    (data_dir / METADATA_FILE).write_text(json.dumps(raw, default=json_default))
