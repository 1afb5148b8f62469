"""offshift.data._minari_compat: every Minari name beyond its public API has a fallback that gives the same result.

Two kinds of change in Minari are simulated: a private name gone (each is deleted from its
module), and a storage layout offshift's readers do not know (the known versions emptied), which
must read through Minari's public ``MinariDataset`` and give the direct readers' arrays bit for bit.
"""

from __future__ import annotations

import json
import re

import gymnasium as gym
import numpy as np
import pytest

import offshift.data._minari_compat as compat
import offshift.data.minari_arrow as minari_arrow
import offshift.data.minari_read as minari_read
from offshift.data.minari_io import check_dataset_id, is_dataset_id, load_minari_folder, save_minari
from offshift.data.minari_io import minari_root as root_of_minari
from offshift.errors import ConfigError, DatasetError

from _data_helpers import make_minari

ARRAYS = ("observations", "actions", "rewards", "next_observations", "terminations", "truncations", "episode_starts")
IDS = ["ns/name-v0", "a/b/c-d_e-v12", "ns/name", "a/b-v0", "ns/na.me-v0", "name-v3", "ns/name-vX", "", "ns/-v0"]
SPACES = [
    gym.spaces.Box(0, 255, (64, 64, 3), np.uint8),
    gym.spaces.Box(0, 255, (32, 40), np.uint8),
    gym.spaces.Box(0, 255, (16, 16, 3), np.uint8),  # too small to count as an image (MiniGrid)
    gym.spaces.Box(0, 1, (64, 64, 3), np.uint8),
    gym.spaces.Box(0.0, 255.0, (64, 64, 3), np.float32),
    gym.spaces.Box(-1.0, 1.0, (3,), np.float32),
]


def _same(a, b):
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert sorted(a.extras) == sorted(b.extras)
    for k in a.extras:
        x, y = a.extras[k], b.extras[k]
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), k
    assert a.checksum() == b.checksum()


def _ids(pattern: re.Pattern[str]) -> list[tuple[str | None, ...] | None]:
    return [m.group("namespace", "dataset", "version") if (m := pattern.fullmatch(i)) else None for i in IDS]


def test_the_copies_are_minaris_rules():
    from minari.dataset.minari_dataset import DATASET_ID_RE
    from minari.dataset.minari_storage import is_image_space

    assert compat._DATASET_ID_RE.pattern == DATASET_ID_RE.pattern
    assert _ids(compat._DATASET_ID_RE) == _ids(DATASET_ID_RE)
    answers = [is_image_space(s) for s in SPACES]
    assert answers == [True, True, False, False, False, False]


def test_private_names_gone_same_answers(monkeypatch, minari_root):
    import minari.dataset.minari_dataset as md
    import minari.dataset.minari_storage as ms
    import minari.storage.datasets_root_dir as rd

    make_minari("tests/compat-v0", "hdf5", infos=True)  # with Minari intact
    ref = load_minari_folder(minari_root / "tests/compat-v0", cache=False)
    ids = [(i, is_dataset_id(i)) for i in IDS]
    images = [compat.is_image_space(s) for s in SPACES]
    for module, name in ((md, "DATASET_ID_RE"), (rd, "get_dataset_path"), (ms, "is_image_space")):
        monkeypatch.delattr(module, name)
        with pytest.raises(ImportError):
            exec(f"from {module.__name__} import {name}", {})
    assert [(i, is_dataset_id(i)) for i in IDS] == ids
    assert check_dataset_id("a/b/c-d_e-v12") == ("a/b", "c-d_e", 12)
    with pytest.raises(ConfigError, match="not a valid Minari dataset id"):
        check_dataset_id("ns/name")
    assert [compat.is_image_space(s) for s in SPACES] == images
    assert root_of_minari() == minari_root  # MINARI_DATASETS_PATH, as Minari documents it
    # and a whole load -> save -> load still runs, with the same data
    back = load_minari_folder(minari_root / "tests/compat-v0", cache=False)
    _same(ref, back)
    save_minari(back, "tests/compat-copy-v0", data_format="arrow")
    _same(ref, load_minari_folder(minari_root / "tests/compat-copy-v0", cache=False))


def test_root_fallback_creates_the_folder(monkeypatch, tmp_path):
    import minari.storage.datasets_root_dir as rd

    monkeypatch.delattr(rd, "get_dataset_path")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "new" / "root"))
    assert compat.datasets_root() == tmp_path / "new" / "root" and (tmp_path / "new" / "root").is_dir()
    monkeypatch.delenv("MINARI_DATASETS_PATH")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert compat.datasets_root() == tmp_path / "home" / ".minari" / "datasets"


@pytest.fixture
def readers(monkeypatch):
    """Counts calls of offshift's own episode readers and of the public-API fallback."""
    calls = {"direct": 0, "minari": 0}

    def spy(module, name, kind):
        real = getattr(module, name)

        def wrapped(*a, **kw):
            calls[kind] += 1
            return real(*a, **kw)

        monkeypatch.setattr(module, name, wrapped)

    spy(minari_read, "_read_hdf5_episodes", "direct")
    spy(minari_arrow, "read_episodes", "direct")
    spy(compat, "read_with_minari", "minari")
    return calls


# (not Arrow with infos: Minari 0.5.4 cannot decode the scalar infos its own create_dataset_from_buffers writes)
@pytest.mark.parametrize("fmt, kw", [("hdf5", {"infos": True}), ("arrow", {}), ("hdf5", {"discrete": True}),
                                     ("arrow", {"discrete": True})])
def test_unknown_layout_reads_through_minari_bit_identically(fmt, kw, monkeypatch, minari_root, readers):
    folder = minari_root / "tests/layout-v0"
    make_minari("tests/layout-v0", fmt, **kw)
    ref = load_minari_folder(folder, cache=False)
    assert readers == {"direct": 1, "minari": 0}
    monkeypatch.setattr(compat, "KNOWN_LAYOUTS", ())  # "written by a Minari whose layout offshift does not know"
    got = load_minari_folder(folder, cache=False)
    assert readers == {"direct": 1, "minari": 1}
    _same(ref, got)
    assert _seeds(got) == _seeds(ref) and None not in _seeds(ref)  # per-episode metadata came through
    assert got.meta.attrs.get("minari_infos") == ref.meta.attrs.get("minari_infos")
    assert got.meta.env_spec == ref.meta.env_spec and got.meta.ref_max_score == ref.meta.ref_max_score


def _seeds(data):
    from offshift.data._hdf5 import decode_value

    return [None if m.get("seed") is None else int(decode_value(m["seed"])) for m in data.meta.attrs["episodes"]]


def test_what_offshift_wrote_stays_on_the_direct_path(monkeypatch, minari_root, readers):
    make_minari("tests/src-v0", "hdf5")
    data = load_minari_folder(minari_root / "tests/src-v0", cache=False)
    save_minari(data, "tests/own-v0", data_format="arrow")
    monkeypatch.setattr(compat, "KNOWN_LAYOUTS", ())
    before = dict(readers)
    _same(data, load_minari_folder(minari_root / "tests/own-v0", cache=False))
    assert readers == {"direct": before["direct"] + 1, "minari": 0}  # its own layout tag, not Minari's version


def test_a_layout_nobody_reads_is_one_line(minari_root):
    make_minari("tests/zarr-v0", "hdf5")
    meta_file = minari_root / "tests/zarr-v0/data/metadata.json"
    raw = json.loads(meta_file.read_text())
    raw["data_format"] = "zarr"
    meta_file.write_text(json.dumps(raw))
    with pytest.raises(DatasetError) as exc:
        load_minari_folder(minari_root / "tests/zarr-v0", cache=False)
    msg = str(exc.value)
    assert "\n" not in msg and "'zarr'" in msg and "cannot read it either" in msg
