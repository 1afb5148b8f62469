"""D4RL-style HDF5 <-> Transitions: flags, derived next observations, bit-exact round trips, bad files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from offshift.data._hdf5 import dataset_to_array
from offshift.data.d4rl_io import load_d4rl, save_d4rl
from offshift.errors import DatasetError

from _data_helpers import file_hash, obs_value, write_d4rl


def _h5_contents(path):
    """Every dataset (value, dtype, shape) and every attribute in a file, by path."""
    out = {}
    with h5py.File(path, "r") as f:
        out["/@"] = {k: (np.asarray(v).dtype.str, np.asarray(v).tolist()) for k, v in f.attrs.items()}

        def visit(name, obj):
            out[name + "@"] = {k: (np.asarray(v).dtype.str, np.asarray(v).tolist()) for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                arr = dataset_to_array(obj)
                out[name] = (str(obj.dtype), arr.shape, arr.tolist())

        f.visititems(visit)
    return out


def test_load_flags_and_alignment(tmp_path):
    arrays = write_d4rl(tmp_path / "d.hdf5")
    data = load_d4rl(tmp_path / "d.hdf5")
    assert np.array_equal(data.terminations, arrays["terminals"])
    # timeouts are truncations, never terminations
    assert np.array_equal(data.truncations, arrays["timeouts"])
    assert not np.any(data.terminations & data.truncations)
    assert data.num_episodes == 5
    for e, (s, end) in enumerate(zip(data.episode_starts, data.episode_ends)):
        for t in range(end - s):
            assert np.array_equal(data.observations[s + t], obs_value(e, t).astype(np.float32))
            assert np.array_equal(data.next_observations[s + t], obs_value(e, t + 1).astype(np.float32))
    assert set(data.extras) == {"infos/qpos", "infos/goal/xy", "metadata/policy/fc0/weight", "metadata/algorithm",
                                "metadata/notes", "metadata/seed"}


@pytest.mark.parametrize("float_flags", [False, True])
def test_round_trip_is_bit_exact_including_infos_metadata_attrs(tmp_path, float_flags):
    src = tmp_path / "src.hdf5"
    write_d4rl(src, float_flags=float_flags)
    before = file_hash(src)
    a = load_d4rl(src)
    save_d4rl(a, tmp_path / "copy.hdf5")
    b = load_d4rl(tmp_path / "copy.hdf5")
    assert file_hash(src) == before  # the source is never modified
    assert b.checksum() == a.checksum()
    assert b.meta.attrs == a.meta.attrs
    orig, copy = _h5_contents(src), _h5_contents(tmp_path / "copy.hdf5")
    for key, value in orig.items():
        assert copy[key] == value, key  # every dataset and attribute, with its dtype
    assert set(copy) - set(orig) <= {"metadata/offshift", "metadata/offshift@"}
    # and again: saving what was loaded from the copy gives the same file contents
    save_d4rl(b, tmp_path / "copy2.hdf5")
    c2 = _h5_contents(tmp_path / "copy2.hdf5")
    assert {k: v for k, v in c2.items() if not k.startswith("metadata/offshift")} == {
        k: v for k, v in copy.items() if not k.startswith("metadata/offshift")
    }


def test_provenance_survives_in_metadata_offshift(tmp_path):
    from offshift.relabel import relabel

    write_d4rl(tmp_path / "src.hdf5")
    data = relabel(load_d4rl(tmp_path / "src.hdf5"), shift=2.0)
    save_d4rl(data, tmp_path / "out.hdf5")
    back = load_d4rl(tmp_path / "out.hdf5")
    assert back.meta.provenance == data.meta.provenance
    assert back.meta.provenance[-1]["shift"] == 2.0


def test_without_next_observations_derived_inside_episodes(tmp_path):
    arrays = write_d4rl(tmp_path / "d.hdf5", next_obs=False)
    data = load_d4rl(tmp_path / "d.hdf5")
    obs = arrays["observations"]
    ends = data.episode_ends
    for s, end in zip(data.episode_starts, ends):
        assert np.array_equal(data.next_observations[s : end - 1], obs[s + 1 : end])
        # no successor stored for the last step: it never borrows the next episode's first state
        assert np.array_equal(data.next_observations[end - 1], obs[end - 1])
    assert data.meta.attrs["d4rl"]["next_observations"] == "derived"
    assert data.meta.attrs["d4rl"]["placeholder_next_observations"] == data.num_episodes
    # written back, next_observations are stored and the same Transitions come back
    save_d4rl(data, tmp_path / "copy.hdf5")
    assert load_d4rl(tmp_path / "copy.hdf5").checksum() == data.checksum()


def test_unflagged_episode_cut_splits_episodes(tmp_path):
    n = 6
    obs = np.arange(n * 2, dtype=np.float32).reshape(n, 2)
    nxt = obs + 2.0  # obs[t+1] == obs[t] + 2 ...
    nxt[2] = [100.0, 100.0]  # ... except after step 2: an unmarked cut
    with h5py.File(tmp_path / "d.hdf5", "w") as f:
        f["observations"], f["next_observations"] = obs, nxt
        f["actions"] = np.zeros((n, 1), np.float32)
        f["rewards"] = np.zeros(n, np.float32)
        f["terminals"] = np.zeros(n, bool)
        f["timeouts"] = np.array([0, 0, 0, 0, 0, 1], bool)
    data = load_d4rl(tmp_path / "d.hdf5")
    assert data.episode_starts.tolist() == [0, 3]
    save_d4rl(data, tmp_path / "copy.hdf5")
    assert load_d4rl(tmp_path / "copy.hdf5").episode_starts.tolist() == [0, 3]


def test_timeouts_optional(tmp_path):
    with h5py.File(tmp_path / "d.hdf5", "w") as f:
        f["observations"] = np.arange(8, dtype=np.float32).reshape(4, 2)
        f["actions"] = np.zeros((4, 1), np.float32)
        f["rewards"] = np.ones(4, np.float32)
        f["terminals"] = np.array([0, 1, 0, 0], bool)
    data = load_d4rl(tmp_path / "d.hdf5")
    assert data.episode_starts.tolist() == [0, 2] and not data.truncations.any()
    assert data.meta.attrs["d4rl"]["timeouts"] == "absent"


def test_existing_file_refused_unless_force(tmp_path):
    write_d4rl(tmp_path / "src.hdf5")
    data = load_d4rl(tmp_path / "src.hdf5")
    save_d4rl(data, tmp_path / "out.hdf5")
    with pytest.raises(DatasetError, match="already exists"):
        save_d4rl(data, tmp_path / "out.hdf5")
    save_d4rl(data.replace(rewards=data.rewards * 2), tmp_path / "out.hdf5", force=True)
    assert np.array_equal(load_d4rl(tmp_path / "out.hdf5").rewards, data.rewards * 2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.hdf5", "src.hdf5"]


# -- bad inputs ------------------------------------------------------------------------
def test_missing_file(tmp_path):
    with pytest.raises(DatasetError, match="no such file"):
        load_d4rl(tmp_path / "nope.hdf5")


def test_not_hdf5(tmp_path):
    (tmp_path / "x.hdf5").write_text("hello, not hdf5\n")
    with pytest.raises(DatasetError, match=r"x\.hdf5: not an HDF5 file"):
        load_d4rl(tmp_path / "x.hdf5")


def test_truncated_file(tmp_path):
    write_d4rl(tmp_path / "d.hdf5")
    raw = (tmp_path / "d.hdf5").read_bytes()
    (tmp_path / "t.hdf5").write_bytes(raw[: len(raw) * 2 // 3])
    with pytest.raises(DatasetError, match=r"t\.hdf5.*truncated"):
        load_d4rl(tmp_path / "t.hdf5")


@pytest.mark.parametrize("key", ["observations", "actions", "rewards", "terminals"])
def test_missing_required_key(tmp_path, key):
    write_d4rl(tmp_path / "d.hdf5")
    with h5py.File(tmp_path / "d.hdf5", "a") as f:
        del f[key]
    with pytest.raises(DatasetError, match=f"required dataset '{key}' is missing"):
        load_d4rl(tmp_path / "d.hdf5")


@pytest.mark.parametrize("key", ["observations", "actions", "terminals", "timeouts", "next_observations"])
def test_mismatched_lengths(tmp_path, key):
    write_d4rl(tmp_path / "d.hdf5")
    with h5py.File(tmp_path / "d.hdf5", "a") as f:
        arr = f[key][()]
        del f[key]
        f[key] = arr[:-1]
    with pytest.raises(DatasetError, match=f"'{key}' has {len(arr) - 1} rows, expected {len(arr)}"):
        load_d4rl(tmp_path / "d.hdf5")


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nonfinite_rewards(tmp_path, bad):
    write_d4rl(tmp_path / "d.hdf5")
    with h5py.File(tmp_path / "d.hdf5", "a") as f:
        f["rewards"][3] = bad
    with pytest.raises(DatasetError, match=r"rewards.*non-finite.*index 3.*--allow-nonfinite"):
        load_d4rl(tmp_path / "d.hdf5")
    data = load_d4rl(tmp_path / "d.hdf5", allow_nonfinite=True)
    assert not np.isfinite(data.rewards[3])
