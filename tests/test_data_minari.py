"""Minari storage <-> Transitions: alignment in every episode, both backends, bit-exact round trips."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from offshift.data.minari_io import check_dataset_id, load_minari, load_minari_folder, save_minari
from offshift.errors import ConfigError, DatasetError

from _data_helpers import file_hash, install_fake_jax, make_minari, minari_flat, obs_value

FORMATS = ["hdf5", "arrow"]


def _assert_same_arrays(a, b):
    for name in ("observations", "actions", "rewards", "next_observations", "terminations", "truncations",
                 "episode_starts"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        assert np.array_equal(x, y), name
    assert sorted(a.extras) == sorted(b.extras)
    for k in a.extras:
        assert a.extras[k].dtype == b.extras[k].dtype and np.array_equal(a.extras[k], b.extras[k]), k


@pytest.mark.parametrize("fmt", FORMATS)
def test_next_observations_aligned_inside_every_episode(fmt):
    specs, _ = make_minari(f"tests/align-{fmt}-v0", fmt)
    data = load_minari(f"tests/align-{fmt}-v0")
    assert data.num_episodes == len(specs) and len(data) == sum(s["T"] for s in specs)
    for e, (s, end) in enumerate(zip(data.episode_starts, data.episode_ends)):
        T = specs[e]["T"]
        assert end - s == T
        for t in range(T):
            assert np.array_equal(data.observations[s + t], obs_value(e, t).astype(np.float32))
            # the T+1 layout: the successor of step t is row t+1 of the same episode, also for the last step
            assert np.array_equal(data.next_observations[s + t], obs_value(e, t + 1).astype(np.float32))
        assert data.terminations[end - 1] == (specs[e]["end"] == "term")
        assert data.truncations[end - 1] == (specs[e]["end"] == "trunc")
        assert not data.terminations[s : end - 1].any() and not data.truncations[s : end - 1].any()
    # and the same arrays as Minari's own per-episode API gives
    ref = minari_flat(f"tests/align-{fmt}-v0")
    for k, v in ref.items():
        assert np.array_equal(getattr(data, k), v), k


@pytest.mark.parametrize("fmt", FORMATS)
def test_discrete_actions(fmt):
    make_minari(f"tests/disc-{fmt}-v0", fmt, discrete=True)
    data = load_minari(f"tests/disc-{fmt}-v0")
    ref = minari_flat(f"tests/disc-{fmt}-v0")
    assert data.actions.ndim == 1 and np.issubdtype(data.actions.dtype, np.integer)
    assert np.array_equal(data.actions, ref["actions"])


@pytest.mark.parametrize("fmt", FORMATS)
def test_metadata_seeds_and_references(fmt):
    make_minari(f"tests/meta-{fmt}-v0", fmt)
    data = load_minari(f"tests/meta-{fmt}-v0")
    eps = data.meta.attrs["episodes"]
    assert [m["seed"] for m in eps] == [1000 + e if e % 2 == 0 else 2**63 + e for e in range(data.num_episodes)]
    assert [m["options"]["level"] for m in eps] == list(range(data.num_episodes))
    assert data.meta.ref_min_score == 0.0 and data.meta.ref_max_score == 10.0
    assert data.meta.dataset_id == f"tests/meta-{fmt}-v0"
    assert data.meta.attrs["minari_metadata"]["description"] == "synthetic"


@pytest.mark.parametrize("src_fmt", FORMATS)
@pytest.mark.parametrize("dst_fmt", FORMATS)
def test_round_trip_bit_exact_and_minari_opens_it(src_fmt, dst_fmt):
    import minari

    make_minari(f"tests/src-{src_fmt}-v0", src_fmt)
    a = load_minari(f"tests/src-{src_fmt}-v0")
    dest = f"tests/copy-{src_fmt}-to-{dst_fmt}-v0"
    save_minari(a.replace(meta=a.meta.replace(dataset_id=dest)), dest, data_format=dst_fmt)
    b = load_minari(dest)
    _assert_same_arrays(a, b)
    assert b.checksum() == a.checksum()
    assert b.meta.attrs == a.meta.attrs
    assert (b.meta.ref_min_score, b.meta.ref_max_score) == (a.meta.ref_min_score, a.meta.ref_max_score)
    # Minari's own reader sees the same episodes and the same per-episode seeds
    ref_src, ref_dst = minari_flat(f"tests/src-{src_fmt}-v0"), minari_flat(dest)
    for k in ref_src:
        assert np.array_equal(ref_src[k], ref_dst[k]) and ref_src[k].dtype == ref_dst[k].dtype, k
    d_src, d_dst = minari.load_dataset(f"tests/src-{src_fmt}-v0"), minari.load_dataset(dest)
    seeds = lambda d: [m.get("seed") for m in d.storage.get_episode_metadata(range(d.total_episodes))]  # noqa: E731
    assert seeds(d_src) == seeds(d_dst)
    assert d_dst.total_steps == len(a) and d_dst.total_episodes == a.num_episodes
    assert d_dst.spec.dataset_id == dest


def test_hdf5_attribute_dtypes_round_trip(minari_root):
    import h5py

    make_minari("tests/attrs-v0", "hdf5")
    data = load_minari("tests/attrs-v0")
    save_minari(data, "tests/attrs-copy-v0")
    read = lambda i: dict(h5py.File(minari_root / i / "data/main_data.hdf5")["episode_1"].attrs)  # noqa: E731
    a, b = read("tests/attrs-v0"), read("tests/attrs-copy-v0")
    assert a.keys() == b.keys()
    for k in a:
        assert np.asarray(a[k]).dtype == np.asarray(b[k]).dtype and a[k] == b[k], k


@pytest.mark.parametrize("fmt", FORMATS)
def test_infos_round_trip(fmt):
    make_minari(f"tests/infos-{fmt}-v0", fmt, infos=True)
    a = load_minari(f"tests/infos-{fmt}-v0")
    assert set(a.extras) == {"minari/infos/x", "minari/infos/vec"}
    assert len(a.extras["minari/infos/x"]) == len(a) + a.num_episodes  # T+1 rows per episode
    for dst in FORMATS:
        save_minari(a, f"tests/infos-{fmt}-{dst}-v0", data_format=dst)
        b = load_minari(f"tests/infos-{fmt}-{dst}-v0")
        _assert_same_arrays(a, b)


def test_source_never_modified(minari_root):
    make_minari("tests/ro-v0", "hdf5")
    before = file_hash(minari_root / "tests/ro-v0")
    data = load_minari("tests/ro-v0")
    save_minari(data, "tests/ro-copy-v0")
    assert file_hash(minari_root / "tests/ro-v0") == before


@pytest.mark.parametrize("fmt", FORMATS)
def test_datacollector_datasets(fmt, monkeypatch):
    """DataCollector (minari[create] is not installed: JAX's tree_map is stood in for)."""
    import gymnasium as gym
    import minari

    install_fake_jax(monkeypatch)
    env = minari.DataCollector(gym.make("CartPole-v1"), record_infos=False, data_format=fmt)
    env.action_space.seed(0)
    env.reset(seed=0)
    steps = 0
    while steps < 300:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        steps += 1
        if term or trunc:
            env.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.create_dataset(f"tests/collector-{fmt}-v0", algorithm_name="random")
    env.close()
    data = load_minari(f"tests/collector-{fmt}-v0")
    ref = minari_flat(f"tests/collector-{fmt}-v0")
    assert data.num_episodes > 5
    for k, v in ref.items():
        assert np.array_equal(getattr(data, k), v), k
    # the collector's per-episode statistics and seeds are kept
    assert all("seed" in m and "rewards_sum" in m for m in data.meta.attrs["episodes"])
    save_minari(data, f"tests/collector-copy-{fmt}-v0", data_format=fmt)
    assert load_minari(f"tests/collector-copy-{fmt}-v0").checksum() == data.checksum()
    assert minari_flat(f"tests/collector-copy-{fmt}-v0")["observations"].shape == ref["observations"].shape


def test_saved_dataset_listed_by_minari_cli(minari_root):
    make_minari("tests/cli-src-v0", "arrow")
    data = load_minari("tests/cli-src-v0")
    save_minari(data, "tests/listed-v0")
    minari_bin = os.path.join(os.path.dirname(sys.executable), "minari")
    env = dict(os.environ, COLUMNS="200", MINARI_DATASETS_PATH=str(minari_root))
    out = subprocess.run([minari_bin, "list", "local"], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "tests/listed-v0" in out.stdout
    import minari

    assert "tests/listed-v0" in minari.list_local_datasets()


def test_existing_id_refused_unless_force(minari_root):
    make_minari("tests/exists-v0", "hdf5")
    data = load_minari("tests/exists-v0")
    with pytest.raises(DatasetError, match="already exists"):
        save_minari(data, "tests/exists-v0")
    shifted = data.replace(rewards=data.rewards + 1)
    save_minari(shifted, "tests/exists-v0", force=True)
    assert np.array_equal(load_minari("tests/exists-v0").rewards, data.rewards + 1)
    assert not [p for p in (minari_root / "tests").iterdir() if p.name.startswith(".")]


def test_failed_write_leaves_nothing(minari_root, monkeypatch):
    import offshift.data.minari_write as minari_write

    make_minari("tests/fail-src-v0", "hdf5")
    data = load_minari("tests/fail-src-v0")

    def boom(*a, **k):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(minari_write, "_write_metadata", boom)
    with pytest.raises(RuntimeError):
        save_minari(data, "newns/failed-v0")
    assert not (minari_root / "newns").exists()
    with pytest.raises(RuntimeError):
        save_minari(data, "tests/failed-v0")
    assert sorted(p.name for p in (minari_root / "tests").iterdir()) == ["fail-src-v0", "namespace_metadata.json"]


def test_remote_id_offline_is_one_clear_sentence():
    with pytest.raises(DatasetError) as exc:
        load_minari("nobody/missing-v0")
    msg = str(exc.value)
    assert "\n" not in msg
    assert "not in the local Minari root" in msg and "offshift datasets build" in msg and "MINARI_DATASETS_PATH" in msg


@pytest.mark.parametrize("bad", ["noversion", "a/b-v0", "ns/name-vX", "ns/na.me-v0", "ns/name v0-v1"])
def test_malformed_ids(bad):
    with pytest.raises(ConfigError, match="not a valid Minari dataset id"):
        check_dataset_id(bad)


def test_unsupported_space_is_a_clear_error(minari_root):
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    obs_space = gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (2,))})
    buf = EpisodeBuffer(
        observations={"a": np.zeros((3, 2), np.float32)},
        actions=np.zeros(2, np.int64),
        rewards=[0.0, 1.0],
        terminations=[False, True],
        truncations=[False, False],
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            "tests/dict-v0", [buf], observation_space=obs_space, action_space=gym.spaces.Discrete(2)
        )
    with pytest.raises(DatasetError, match="observation_space.*Dict.*Box and Discrete"):
        load_minari("tests/dict-v0")


def test_truncated_and_inconsistent_storage(minari_root):
    make_minari("tests/trunc-v0", "hdf5")
    main = minari_root / "tests/trunc-v0/data/main_data.hdf5"
    raw = main.read_bytes()
    main.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match="main_data.hdf5"):
        load_minari("tests/trunc-v0")
    make_minari("tests/total-v0", "arrow")
    meta = minari_root / "tests/total-v0/data/metadata.json"
    m = json.loads(meta.read_text())
    m["total_steps"] += 1
    meta.write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="total_steps"):
        load_minari_folder(minari_root / "tests/total-v0")


def test_rejects_data_minari_cannot_hold(minari_root):
    make_minari("tests/bad-align-v0", "hdf5")
    data = load_minari("tests/bad-align-v0")
    nxt = data.next_observations.copy()
    nxt[0] += 1.0  # breaks next_obs[0] == obs[1] inside episode 0
    with pytest.raises(DatasetError, match="next_observations"):
        save_minari(data.replace(next_observations=nxt), "tests/bad-align-copy-v0")
    assert not (minari_root / "tests/bad-align-copy-v0").exists()


@pytest.mark.parametrize("fmt", FORMATS)
def test_flat_index_matches_reading_episodes(fmt, minari_root, monkeypatch):
    """offshift's read cache (offshift_flat.hdf5) gives exactly what reading every episode gives."""
    import gymnasium as gym
    import minari

    from offshift.data.minari_io import FLAT_FILE

    install_fake_jax(monkeypatch)
    env = minari.DataCollector(gym.make("CartPole-v1"), data_format=fmt)
    env.reset(seed=1)
    for _ in range(200):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset(options={"goal": [1, 2], "name": "x", "w": 0.5})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.create_dataset(f"tests/flat-src-{fmt}-v0")
    make_minari(f"tests/flat-infos-{fmt}-v0", fmt, infos=True)
    for src in (f"tests/flat-src-{fmt}-v0", f"tests/flat-infos-{fmt}-v0"):
        a = load_minari(src)
        save_minari(a, src.replace("-src-", "-copy-").replace("-infos-", "-icopy-"))
        dest = minari_root / src.replace("-src-", "-copy-").replace("-infos-", "-icopy-") / "data"
        assert (dest / FLAT_FILE).is_file()
        fast = load_minari_folder(dest)
        (dest / FLAT_FILE).unlink()
        slow = load_minari_folder(dest)
        _assert_same_arrays(fast, slow)
        assert fast.meta.attrs == slow.meta.attrs == a.meta.attrs


def test_flat_index_ignored_when_episodes_change(minari_root):
    import minari

    from _data_helpers import episode_specs, make_buffers

    make_minari("tests/stale-src-v0", "hdf5")
    save_minari(load_minari("tests/stale-src-v0"), "tests/stale-v0")
    d = minari.load_dataset("tests/stale-v0")
    d.storage.update_episode_metadata([{"note": 1.5}], [0])  # Minari edits an episode's attributes
    assert load_minari("tests/stale-v0").meta.attrs["episodes"][0]["note"] == 1.5
    import dataclasses

    new = [dataclasses.replace(b, id=None) for b in make_buffers(episode_specs(3, 2))]
    d.update_dataset_from_buffer(new)  # and appends episodes
    data = load_minari("tests/stale-v0")
    assert data.num_episodes == 8
    assert np.array_equal(data.observations, minari_flat("tests/stale-v0")["observations"])


def test_flat_index_checks_content_when_mtime_differs(minari_root):
    from offshift.data.minari_io import FLAT_FILE

    make_minari("tests/mt-src-v0", "hdf5")
    a = load_minari("tests/mt-src-v0")
    save_minari(a, "tests/mt-v0")
    data = minari_root / "tests/mt-v0/data"
    main = data / "main_data.hdf5"
    st = main.stat()
    os.utime(main, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a copy that did not keep mtimes
    assert load_minari("tests/mt-v0").checksum() == a.checksum()
    raw = bytearray(main.read_bytes())
    pos = raw.index(b"total_steps")  # change one byte of an attribute name, same size
    raw[pos] = ord("T")
    main.write_bytes(bytes(raw))
    os.utime(main, ns=(st.st_atime_ns, st.st_mtime_ns + 2 * 10**9))
    from offshift.data.minari_cache import read_flat_index

    assert read_flat_index(data, a.num_episodes) is None  # stale: read the episodes instead
    assert (data / FLAT_FILE).is_file()


@pytest.mark.parametrize(
    "chunks, compression", [(None, None), (True, None), ((3, 2), None), ((50, 3), None), ((4, 3), "gzip")]
)
def test_fast_hdf5_reader_matches_h5py(tmp_path, chunks, compression):
    """The memory-mapped reader gives h5py's values for every storage layout."""
    import h5py

    from offshift.data._hdf5 import FastReader

    rng = np.random.default_rng(0)
    arrays = {"f": rng.standard_normal((37, 3)).astype(np.float32), "b": rng.random(37) < 0.5,
              "i": rng.integers(0, 9, (37, 2, 2)).astype(np.int16), "one": np.arange(1.0)}
    p = tmp_path / "x.h5"
    with h5py.File(p, "w") as f:
        for k, v in arrays.items():
            kw = {} if chunks is None else {"chunks": chunks if chunks is True or len(chunks) == v.ndim else True,
                                            "maxshape": (None,) + v.shape[1:], "compression": compression}
            f.create_dataset(k, data=v, **kw)
    with h5py.File(p, "r") as f, FastReader(p, f) as fast:
        for k, v in arrays.items():
            got = np.array(fast.read(f[k].id))
            assert got.dtype == v.dtype and np.array_equal(got, v), k


def test_parquet_backend_loads():
    make_minari("tests/parquet-v0", "parquet")
    data = load_minari("tests/parquet-v0")
    for k, v in minari_flat("tests/parquet-v0").items():
        assert np.array_equal(getattr(data, k), v), k
