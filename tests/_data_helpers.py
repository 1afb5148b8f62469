"""Synthetic datasets for the data-layer tests (Minari via Minari's own writers, D4RL via h5py)."""

from __future__ import annotations

import hashlib
import sys
import types
import warnings
from pathlib import Path

import h5py
import numpy as np

OBS_DIM = 3


def obs_value(e: int, t: int) -> np.ndarray:
    """A distinct, recognisable observation for step t of episode e (misalignment shows)."""
    return np.array([e * 1000 + t, e, t], dtype=np.float64)[:OBS_DIM]


def episode_specs(seed: int = 0, n_eps: int = 6) -> list[dict]:
    """Varying lengths; terminations, truncations and (last) an episode with neither flag."""
    rng = np.random.default_rng(seed)
    specs = []
    for e in range(n_eps):
        t = int(rng.integers(2, 9))
        end = ("term", "trunc", "term", "trunc", "term", "none")[e % 6]
        specs.append({"T": t, "end": end})
    return specs


def make_buffers(specs: list[dict], *, discrete: bool = False, infos: bool = False, seeds: bool = True):
    from minari.data_collector.episode_buffer import EpisodeBuffer

    bufs = []
    for e, sp in enumerate(specs):
        t = sp["T"]
        obs = np.stack([obs_value(e, i) for i in range(t + 1)]).astype(np.float32)
        if discrete:
            actions = (np.arange(t) + e) % 3
        else:
            actions = np.stack([np.array([e, i], dtype=np.float32) / 10.0 for i in range(t)])
        rewards = (np.arange(t, dtype=np.float32) + 100 * e) / 7.0
        term = np.zeros(t, bool)
        trunc = np.zeros(t, bool)
        if sp["end"] == "term":
            term[-1] = True
        elif sp["end"] == "trunc":
            trunc[-1] = True
        info = None
        if infos:
            info = {"x": np.arange(t + 1, dtype=np.float32) + e, "vec": np.ones((t + 1, 2)) * e}
        bufs.append(
            EpisodeBuffer(
                id=e,
                seed=(1000 + e if e % 2 == 0 else 2**63 + e) if seeds else None,
                options={"level": e} if seeds else None,
                observations=obs,
                actions=actions,
                rewards=rewards,
                terminations=term,
                truncations=trunc,
                infos=info,
            )
        )
    return bufs


def spaces(discrete: bool = False):
    import gymnasium as gym

    obs = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    act = gym.spaces.Discrete(3) if discrete else gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    return obs, act


def make_minari(dataset_id: str, fmt: str, *, discrete: bool = False, infos: bool = False, seed: int = 0,
                n_eps: int = 6):
    """Write a dataset with Minari's own ``create_dataset_from_buffers``; returns (specs, buffers)."""
    import minari

    specs = episode_specs(seed, n_eps)
    bufs = make_buffers(specs, discrete=discrete, infos=infos)
    obs_space, act_space = spaces(discrete)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = minari.create_dataset_from_buffers(
            dataset_id,
            bufs,
            observation_space=obs_space,
            action_space=act_space,
            data_format=fmt,
            author="tester",
            description="synthetic",
        )
    # Minari records reference scores only with an evaluation env; add them like a curator would
    d.storage.update_metadata({"ref_min_score": 0.0, "ref_max_score": 10.0})
    return specs, bufs


def minari_flat(dataset_id: str) -> dict[str, np.ndarray]:
    """Reference flattening through Minari's per-episode API (slow, obviously correct)."""
    import minari

    d = minari.load_dataset(dataset_id)
    out: dict[str, list] = {k: [] for k in ("observations", "next_observations", "actions", "rewards",
                                            "terminations", "truncations")}
    for ep in d.iterate_episodes():
        out["observations"].append(ep.observations[:-1])
        out["next_observations"].append(ep.observations[1:])
        out["actions"].append(ep.actions)
        out["rewards"].append(ep.rewards)
        out["terminations"].append(ep.terminations)
        out["truncations"].append(ep.truncations)
    return {k: np.concatenate(v) for k, v in out.items()}


def install_fake_jax(monkeypatch) -> None:
    """``minari[create]`` (JAX) is not installed; DataCollector only needs ``jax.tree_util.tree_map``.

    This stand-in recurses through dicts and tuples and treats everything else as a leaf,
    which is what JAX does for the Box/Discrete observations and flat infos used here.
    """

    def tree_map(f, tree, *rest):
        if isinstance(tree, dict):
            return {k: tree_map(f, tree[k], *[r[k] for r in rest]) for k in tree}
        if isinstance(tree, tuple):
            return tuple(tree_map(f, t, *[r[i] for r in rest]) for i, t in enumerate(tree))
        if tree is None:
            return None
        return f(tree, *rest)

    jax = types.ModuleType("jax")
    tu = types.ModuleType("jax.tree_util")
    tu.tree_map = tree_map
    jax.tree_util = tu
    monkeypatch.setitem(sys.modules, "jax", jax)
    monkeypatch.setitem(sys.modules, "jax.tree_util", tu)


def write_d4rl(path: Path, *, next_obs: bool = True, n_eps: int = 5, seed: int = 0, extras: bool = True,
               float_flags: bool = False):
    """A D4RL-style file with infos/, nested metadata/ and attributes; returns the flat arrays."""
    rng = np.random.default_rng(seed)
    OB, NO, A, R, TE, TO = [], [], [], [], [], []
    for e in range(n_eps):
        t = int(rng.integers(3, 8))
        obs = np.stack([obs_value(e, i) for i in range(t + 1)]).astype(np.float32)
        OB.append(obs[:-1])
        NO.append(obs[1:])
        A.append(rng.uniform(-1, 1, (t, 2)).astype(np.float32))
        R.append(rng.standard_normal(t).astype(np.float32))
        te, to = np.zeros(t, bool), np.zeros(t, bool)
        (te if e % 2 == 0 else to)[-1] = True
        TE.append(te)
        TO.append(to)
    arrays = {
        "observations": np.concatenate(OB),
        "actions": np.concatenate(A),
        "rewards": np.concatenate(R),
        "terminals": np.concatenate(TE),
        "timeouts": np.concatenate(TO),
    }
    if next_obs:
        arrays["next_observations"] = np.concatenate(NO)
    n = len(arrays["rewards"])
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v.astype(np.float32) if (float_flags and k in ("terminals", "timeouts")) else v)
        if extras:
            f.create_dataset("infos/qpos", data=rng.standard_normal((n, 4)))
            f.create_dataset("infos/goal/xy", data=rng.integers(0, 5, (n, 2)).astype(np.int16))
            f.create_dataset("metadata/policy/fc0/weight", data=rng.standard_normal((3, 4)).astype(np.float32))
            f.create_dataset("metadata/algorithm", data=np.bytes_(b"SAC"))
            f.create_dataset("metadata/notes", data="variable length text", dtype=h5py.string_dtype())
            f.create_dataset("metadata/seed", data=np.int32(7))
            f.attrs["creator"] = "tests"
            f.attrs["version"] = np.int32(2)
            f["infos/qpos"].attrs["units"] = "rad"
            f["metadata"].attrs["scale"] = np.float32(0.5)
    return arrays


def file_hash(path: Path) -> str:
    """sha256 of a file, or of every file below a folder (names and bytes)."""
    h = hashlib.sha256()
    path = Path(path)
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for p in files:
        h.update(str(p.relative_to(path.parent)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def tree_listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in Path(root).rglob("*"))
