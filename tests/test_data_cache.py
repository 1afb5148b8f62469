"""The user-level Minari read cache ($OFFSHIFT_CACHE_DIR/minari): exact, read-only on the source, self-healing."""

from __future__ import annotations

import json
import os
import time
import warnings

import h5py
import pytest

import offshift.data.minari_arrow as minari_arrow
import offshift.data.minari_read as minari_read
from offshift.data.minari_io import cache_file, load_minari, load_minari_folder, save_minari

from _data_helpers import make_minari

ARRAYS = ("observations", "actions", "rewards", "next_observations", "terminations", "truncations", "episode_starts")


def _age(folder, seconds=60):
    """Backdate every file under ``folder``: a dataset written a while ago (see minari_cache._RACY_NS)."""
    t = time.time_ns() - seconds * 10**9
    for dirpath, _, names in os.walk(folder):
        for name in names:
            os.utime(os.path.join(dirpath, name), ns=(t, t))


def _make(minari_root, dataset_id, fmt, **kw):
    make_minari(dataset_id, fmt, **kw)
    _age(minari_root / dataset_id)
    return minari_root / dataset_id


def _snapshot(folder):
    """Every file under ``folder``: relative path -> (bytes, mtime_ns)."""
    out = {}
    for dirpath, _, names in os.walk(folder):
        for name in names:
            p = os.path.join(dirpath, name)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, folder)] = (fh.read(), os.stat(p).st_mtime_ns)
    return out


def _assert_identical(a, b):
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert list(a.extras) == list(b.extras)
    for k in a.extras:
        x, y = a.extras[k], b.extras[k]
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), k
    assert a.checksum() == b.checksum()
    assert a.meta == b.meta


@pytest.fixture
def episode_reads(monkeypatch):
    """Counts episode-by-episode reads (0 new reads: the load came from a cache)."""
    calls = {"n": 0}
    for module, name in ((minari_read, "_read_hdf5_episodes"), (minari_arrow, "read_episodes")):
        real = getattr(module, name)

        def spy(*a, _real=real, **kw):
            calls["n"] += 1
            return _real(*a, **kw)

        monkeypatch.setattr(module, name, spy)
    return calls


@pytest.mark.parametrize("fmt, kw",
                         [("hdf5", {"infos": True}), ("arrow", {"infos": True}), ("hdf5", {"discrete": True})])
def test_cache_hit_is_bit_identical(fmt, kw, minari_root, offshift_cache, episode_reads):
    folder = _make(minari_root, "tests/c-v0", fmt, **kw)
    ref = load_minari("tests/c-v0", cache=False)
    assert episode_reads["n"] == 1 and not any(offshift_cache.rglob("*"))
    first = load_minari("tests/c-v0")  # reads the episodes, writes the cache
    assert episode_reads["n"] == 2
    dest = cache_file(folder)
    assert dest is not None and dest.is_file() and dest.parent == offshift_cache / "minari"
    second = load_minari("tests/c-v0")
    assert episode_reads["n"] == 2  # no episode was read
    _assert_identical(ref, first)
    _assert_identical(ref, second)
    assert len(second.meta.attrs["episodes"]) == ref.num_episodes  # seeds (uint64 ones too) and options
    if kw.get("infos"):
        assert set(second.extras) == {"minari/infos/x", "minari/infos/vec"}
    # and what offshift writes from a cached load is what it writes from an uncached one
    save_minari(second, "tests/c-copy-v0", data_format=fmt)
    assert load_minari("tests/c-copy-v0", cache=False).checksum() == ref.checksum()


def test_datacollector_dataset_cached(minari_root, episode_reads, monkeypatch):
    import gymnasium as gym
    import minari

    from _data_helpers import install_fake_jax

    install_fake_jax(monkeypatch)
    env = minari.DataCollector(gym.make("CartPole-v1"), data_format="hdf5")
    env.reset(seed=3)
    for _ in range(150):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.create_dataset("tests/coll-v0")
    env.close()
    _age(minari_root / "tests/coll-v0")
    ref = load_minari("tests/coll-v0", cache=False)
    load_minari("tests/coll-v0")
    n = episode_reads["n"]
    _assert_identical(ref, load_minari("tests/coll-v0"))
    assert episode_reads["n"] == n


@pytest.mark.parametrize("fmt", ["hdf5", "arrow"])
def test_loading_never_touches_the_source(fmt, minari_root, offshift_cache):
    folder = _make(minari_root, "tests/ro-v0", fmt, infos=True)
    before = _snapshot(folder)
    root_before = sorted(p.relative_to(minari_root) for p in minari_root.rglob("*"))
    for _ in range(3):  # miss (writes the cache), hit, hit
        load_minari("tests/ro-v0")
    load_minari_folder(folder)
    assert _snapshot(folder) == before
    assert sorted(p.relative_to(minari_root) for p in minari_root.rglob("*")) == root_before
    assert [p.name for p in offshift_cache.rglob("*") if p.is_file()] == [cache_file(folder).name]


def test_a_fresh_source_is_cached_only_once_it_is_settled(minari_root, episode_reads):
    """A file changed within the file system's clock tick may keep its mtime: no cache yet."""
    make_minari("tests/new-v0", "hdf5")
    load_minari("tests/new-v0")
    assert not cache_file(minari_root / "tests/new-v0").exists()
    _age(minari_root / "tests/new-v0")
    load_minari("tests/new-v0")
    assert cache_file(minari_root / "tests/new-v0").is_file()


def _rewrite_rewards(folder, fmt):
    """Change one reward in place (same file size), as a curator's fix would."""
    if fmt == "hdf5":
        with h5py.File(folder / "data/main_data.hdf5", "r+") as f:
            f["episode_2/rewards"][0] = 99.0
        return
    import pyarrow as pa
    import pyarrow.ipc as ipc

    path = folder / "data/2/part-0.arrow"
    with pa.memory_map(str(path)) as src:
        table = ipc.open_file(src).read_all()
    rewards = table.column("rewards").to_numpy().copy()
    rewards[0] = 99.0
    table = table.set_column(table.column_names.index("rewards"), "rewards", pa.array(rewards))
    with pa.OSFile(str(path), "wb") as sink, ipc.new_file(sink, table.schema) as writer:
        writer.write_table(table)


@pytest.mark.parametrize("fmt", ["hdf5", "arrow"])
def test_changed_storage_invalidates_the_cache(fmt, minari_root, episode_reads):
    folder = _make(minari_root, "tests/chg-v0", fmt)
    old = load_minari("tests/chg-v0")
    load_minari("tests/chg-v0")
    assert episode_reads["n"] == 1
    _rewrite_rewards(folder, fmt)
    _age(folder, 30)  # a later change, long enough ago to be settled
    new = load_minari("tests/chg-v0")
    assert episode_reads["n"] == 2  # the cache was not trusted
    assert new.rewards[int(new.episode_starts[2])] == 99.0
    assert old.rewards[int(old.episode_starts[2])] != 99.0
    _assert_identical(new, load_minari("tests/chg-v0", cache=False))
    assert episode_reads["n"] == 3
    _assert_identical(new, load_minari("tests/chg-v0"))  # rewritten: a hit again
    assert episode_reads["n"] == 3


def test_appended_episodes_invalidate_the_cache(minari_root, episode_reads):
    import dataclasses

    import minari

    from _data_helpers import episode_specs, make_buffers

    folder = _make(minari_root, "tests/app-v0", "hdf5")
    load_minari("tests/app-v0")
    d = minari.load_dataset("tests/app-v0")
    d.update_dataset_from_buffer([dataclasses.replace(b, id=None) for b in make_buffers(episode_specs(3, 2))])
    _age(folder, 30)
    data = load_minari("tests/app-v0")
    assert data.num_episodes == 8 and episode_reads["n"] == 2
    _assert_identical(data, load_minari("tests/app-v0", cache=False))


def test_metadata_is_compared_by_content(minari_root, episode_reads):
    """A metadata.json edit that keeps its size and mtime is still seen (CRC-32)."""
    folder = _make(minari_root, "tests/meta-v0", "hdf5")
    load_minari("tests/meta-v0")
    meta = folder / "data/metadata.json"
    st = meta.stat()
    text = meta.read_text()
    assert '"synthetic"' in text
    meta.write_text(text.replace('"synthetic"', '"Synthetic"'))
    os.utime(meta, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert meta.stat().st_size == st.st_size and meta.stat().st_mtime_ns == st.st_mtime_ns
    data = load_minari("tests/meta-v0")
    assert episode_reads["n"] == 2
    assert data.meta.attrs["minari_metadata"]["description"] == "Synthetic"


def _garbage(p):
    p.write_bytes(b"not an hdf5 file" * 100)


def _truncated(p):
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _empty(p):
    p.write_bytes(b"")


def _wrong_lengths(p):
    with h5py.File(p, "r+") as f:
        lengths = f["lengths"][()]
        del f["lengths"]
        f.create_dataset("lengths", data=lengths + 1)


def _no_rewards(p):
    with h5py.File(p, "r+") as f:
        del f["rewards"]


def _bad_metadata(p):
    with h5py.File(p, "r+") as f:
        del f["episode_metadata"]
        f.create_dataset("episode_metadata", data="{not json", dtype=h5py.string_dtype())


def _other_source(p):
    with h5py.File(p, "r+") as f:
        f.attrs["source_path"] = "/somewhere/else"


@pytest.mark.parametrize(
    "damage", [_garbage, _truncated, _empty, _wrong_lengths, _no_rewards, _bad_metadata, _other_source]
)
def test_a_damaged_cache_is_replaced_silently(damage, minari_root, episode_reads):
    folder = _make(minari_root, "tests/dmg-v0", "hdf5", infos=True)
    ref = load_minari("tests/dmg-v0")
    dest = cache_file(folder)
    damage(dest)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # not even a warning
        got = load_minari("tests/dmg-v0")
    assert episode_reads["n"] == 2
    _assert_identical(ref, got)
    _assert_identical(ref, load_minari("tests/dmg-v0"))  # replaced: a hit again
    assert episode_reads["n"] == 2


def test_an_unwritable_cache_only_warns(minari_root, tmp_path, monkeypatch):
    _make(minari_root, "tests/unw-v0", "hdf5")
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    monkeypatch.setenv("OFFSHIFT_CACHE_DIR", str(blocker))  # its minari/ subfolder cannot be made
    with pytest.warns(RuntimeWarning, match="OFFSHIFT_CACHE_DIR"):
        data = load_minari("tests/unw-v0")
    _assert_identical(data, load_minari("tests/unw-v0", cache=False))


def test_disabled_cache_writes_and_reads_nothing(minari_root, offshift_cache, monkeypatch, episode_reads):
    folder = _make(minari_root, "tests/off-v0", "arrow")
    load_minari("tests/off-v0", cache=False)
    load_minari("tests/off-v0", cache=False)
    assert not any(offshift_cache.rglob("*"))
    monkeypatch.setenv("OFFSHIFT_CACHE_DIR", "off")
    assert cache_file(folder) is None
    load_minari("tests/off-v0")
    load_minari_folder(folder)
    assert not any(offshift_cache.rglob("*")) and episode_reads["n"] == 4
    # an existing cache is not read either when disabled
    monkeypatch.setenv("OFFSHIFT_CACHE_DIR", str(offshift_cache))
    load_minari("tests/off-v0")
    assert cache_file(folder).is_file()
    load_minari("tests/off-v0", cache=False)
    assert episode_reads["n"] == 6


def test_cache_location(minari_root, tmp_path, monkeypatch):
    folder = _make(minari_root, "tests/loc-v0", "hdf5")
    link = tmp_path / "link"
    link.symlink_to(folder, target_is_directory=True)
    assert cache_file(link) == cache_file(folder) == cache_file(folder / "data")  # keyed by the real path
    load_minari_folder(link)
    with h5py.File(cache_file(folder), "r") as f:
        assert f.attrs["source_path"] == os.path.realpath(folder / "data")
        identity = json.loads(f["source_identity"][()])
    assert [name for name, _, _ in identity["files"]] == ["main_data.hdf5", "metadata.json"]
    monkeypatch.delenv("OFFSHIFT_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_file(folder).parent == tmp_path / "xdg/offshift/minari"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_file(folder).parent == tmp_path / "home/.cache/offshift/minari"
