"""offshift.data.load/save: one entry point for files, Minari folders and ids, and dataset cards."""

from __future__ import annotations

import numpy as np
import pytest

import offshift.data as od
from offshift.data.io import dest_format, resolve
from offshift.errors import ConfigError, DatasetError

from _data_helpers import make_minari, write_d4rl


def test_exports():
    assert od.load is not None and od.save is not None and od.Transitions is not None


def test_dispatch_file_folder_id(tmp_path, minari_root):
    write_d4rl(tmp_path / "d.hdf5")
    assert resolve(str(tmp_path / "d.hdf5")).kind == "d4rl"
    (tmp_path / "weird.bin").write_bytes(b"\x89HDF")  # any existing file is read as HDF5 and fails clearly
    with pytest.raises(DatasetError, match="weird.bin: not an HDF5 file"):
        od.load(tmp_path / "weird.bin")
    make_minari("tests/io-v0", "arrow")
    by_id = od.load("tests/io-v0")
    by_folder = od.load(minari_root / "tests/io-v0")
    by_data = od.load(str(minari_root / "tests/io-v0" / "data"))
    assert by_id.checksum() == by_folder.checksum() == by_data.checksum()
    assert resolve("tests/io-v0").kind == "minari"
    assert resolve("tests/elsewhere-v0").kind == "remote"


def test_cards_load_shipped_then_built(minari_root, monkeypatch):
    data = od.load("pendulum-random-10k")  # no build step: the shipped file
    assert resolve("pendulum-random-10k").kind == "card-shipped"
    assert data.meta.dataset_id == "offshift/pendulum-random-10k-v0"
    od.save(data, "offshift/pendulum-random-10k-v0")  # as if built
    r = resolve("pendulum-random-10k")
    assert r.kind == "minari" and r.path == minari_root / "offshift/pendulum-random-10k-v0"
    assert od.load("pendulum-random-10k").checksum() == data.checksum()
    # a card that is neither built nor shipped says how to build it
    with pytest.raises(DatasetError, match="offshift datasets build hopper-random"):
        od.load("hopper-random")


def test_card_data_with_wrong_checksum_is_refused(minari_root):
    data = od.load("pendulum-random-10k")
    od.save(data.replace(rewards=data.rewards + 1), "offshift/pendulum-random-10k-v0")
    with pytest.raises(DatasetError, match="checksum"):
        od.load("pendulum-random-10k")


def test_unknown_source(tmp_path):
    with pytest.raises(DatasetError, match="not a file, a Minari dataset folder, a dataset card"):
        od.load("no such thing")
    with pytest.raises(DatasetError, match="no such file"):
        od.load(str(tmp_path / "missing.hdf5"))
    with pytest.raises(DatasetError, match="not a Minari dataset"):
        od.load(str(tmp_path))


def test_save_dispatch(tmp_path, minari_root):
    write_d4rl(tmp_path / "d.hdf5")
    data = od.load(str(tmp_path / "d.hdf5"))
    assert od.save(data, tmp_path / "copy.h5").is_file()
    path = od.save(data, "tests/from-d4rl-v0", data_format="arrow")
    back = od.load("tests/from-d4rl-v0")
    # D4RL infos/metadata extras survive the trip through Minari (side file) and back to D4RL
    assert back.checksum() == data.checksum()
    assert back.meta.dataset_id == "tests/from-d4rl-v0" and path == minari_root / "tests/from-d4rl-v0"
    od.save(back, tmp_path / "again.hdf5")
    assert od.load(str(tmp_path / "again.hdf5")).checksum() == data.checksum()
    import minari

    d = minari.load_dataset("tests/from-d4rl-v0")
    assert d.total_steps == len(data)
    assert np.array_equal(np.concatenate([ep.rewards for ep in d.iterate_episodes()]), data.rewards)


def test_dest_format_rules():
    assert dest_format("x/y.hdf5") == "d4rl" and dest_format("ns/name-v0") == "minari"
    with pytest.raises(ConfigError):
        dest_format("ns/name-v0", "d4rl")
    with pytest.raises(ConfigError):
        dest_format("x.hdf5", "minari")


def test_minari_infos_survive_a_trip_through_d4rl(tmp_path, minari_root):
    import minari

    make_minari("tests/infos-src-v0", "hdf5", infos=True)
    a = od.load("tests/infos-src-v0")
    od.save(a, tmp_path / "via.hdf5")
    b = od.load(str(tmp_path / "via.hdf5"))
    assert b.checksum() == a.checksum()
    od.save(b, "tests/infos-back-v0")
    src = list(minari.load_dataset("tests/infos-src-v0").iterate_episodes())
    back = list(minari.load_dataset("tests/infos-back-v0").iterate_episodes())
    for e0, e1 in zip(src, back):
        assert e0.infos.keys() == e1.infos.keys()
        for k in e0.infos:
            assert np.array_equal(e0.infos[k], e1.infos[k]) and e0.infos[k].dtype == e1.infos[k].dtype
