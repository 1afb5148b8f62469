"""`offshift relabel`: only rewards change, the source is untouched, absorbing mode, derived names."""

from __future__ import annotations

import numpy as np
import pytest

import offshift.data as od
from offshift.cli import main
from offshift.commands.relabel import shift_tag
from offshift.data.minari_io import is_dataset_id
from offshift.relabel import relabel

from _data_helpers import file_hash, make_minari, write_d4rl

UNCHANGED = ("observations", "actions", "next_observations", "terminations", "truncations", "episode_starts")


def _assert_only_rewards_changed(a, b, k, shift, *, terminal=None):
    for name in UNCHANGED:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
    assert sorted(a.extras) == sorted(b.extras)
    for key in a.extras:
        x, y = a.extras[key], b.extras[key]
        assert x.dtype == y.dtype, key
        assert x.tolist() == y.tolist() if x.dtype == object else x.tobytes() == y.tobytes(), key
    expect = (k * a.rewards.astype(np.float64) + shift).astype(a.rewards.dtype)
    if terminal is not None:
        expect = np.where(a.terminations, (k * a.rewards.astype(np.float64) + terminal).astype(a.rewards.dtype), expect)
    assert b.rewards.dtype == a.rewards.dtype
    assert np.array_equal(b.rewards, expect)


def test_python_api_touches_only_rewards(tmp_path):
    write_d4rl(tmp_path / "d.hdf5")
    a = od.load(str(tmp_path / "d.hdf5"))
    b = relabel(a, shift=-3.0, scale=2.0)
    _assert_only_rewards_changed(a, b, 2.0, -3.0)
    step = b.meta.provenance[-1]
    assert step["op"] == "relabel" and step["source_checksum"] == a.checksum()
    assert (step["scale"], step["shift"], step["terminal_mode"]) == (2.0, -3.0, "plain")


def test_cli_d4rl_to_d4rl_source_untouched(tmp_path, capsys):
    src = tmp_path / "d.hdf5"
    write_d4rl(src)
    before = file_hash(src)
    assert main(["relabel", str(src), "--shift", "5", "--scale", "0.5", "--out", str(tmp_path / "out.hdf5")]) == 0
    assert "wrote" in capsys.readouterr().out
    assert file_hash(src) == before
    a, b = od.load(str(src)), od.load(str(tmp_path / "out.hdf5"))
    _assert_only_rewards_changed(a, b, 0.5, 5.0)
    assert b.meta.provenance[-1]["source"] == str(src)


@pytest.mark.parametrize("fmt", ["hdf5", "arrow"])
def test_cli_minari_to_minari_opens_in_minari(fmt, minari_root, capsys):
    import minari

    make_minari(f"tests/rl-{fmt}-v0", fmt, infos=True)
    before = file_hash(minari_root / f"tests/rl-{fmt}-v0")
    assert main(["relabel", f"tests/rl-{fmt}-v0", "--shift", "1.5"]) == 0
    dest = f"tests/rl-{fmt}-shift-plus1p5-v0"  # derived id that says the shift
    assert dest in capsys.readouterr().out
    assert file_hash(minari_root / f"tests/rl-{fmt}-v0") == before
    a, b = od.load(f"tests/rl-{fmt}-v0"), od.load(dest)
    _assert_only_rewards_changed(a, b, 1.0, 1.5)
    assert b.meta.dataset_id == dest
    assert b.meta.attrs["episodes"] == a.meta.attrs["episodes"]  # seeds carried over
    d = minari.load_dataset(dest)
    assert d.storage.metadata["data_format"] == fmt  # backend follows the source
    assert np.array_equal(np.concatenate([ep.rewards for ep in d.iterate_episodes()]), b.rewards)


def test_absorbing_mode_rewards_on_terminating_transitions(tmp_path):
    write_d4rl(tmp_path / "d.hdf5")
    out = tmp_path / "abs.hdf5"
    assert main(["relabel", str(tmp_path / "d.hdf5"), "--shift", "2", "--scale", "3", "--terminal-mode", "absorbing",
                 "--gamma", "0.9", "--out", str(out)]) == 0
    a, b = od.load(str(tmp_path / "d.hdf5")), od.load(str(out))
    assert a.terminations.any() and a.truncations.any()
    _assert_only_rewards_changed(a, b, 3.0, 2.0, terminal=2.0 / (1 - 0.9))
    # truncations (time limits) bootstrap, so they get the plain shift
    t = a.truncations & ~a.terminations
    assert np.array_equal(b.rewards[t], (3.0 * a.rewards[t].astype(np.float64) + 2.0).astype(np.float32))
    step = b.meta.provenance[-1]
    assert step["terminal_mode"] == "absorbing" and step["gamma"] == 0.9


def test_format_conversion_and_derived_names(tmp_path, minari_root):
    make_minari("tests/conv-v0", "hdf5")
    out = tmp_path / "conv.hdf5"
    assert main(["relabel", "tests/conv-v0", "--shift", "-1", "--out", str(out)]) == 0
    b = od.load(str(out))
    assert b.meta.dataset_id is None and b.meta.provenance[-1]["source"] == "tests/conv-v0"
    assert main(["relabel", str(out), "--shift", "1", "--format", "minari", "--allow-reshift"]) == 0  # a second shift
    assert od.load("offshift/conv-shift-plus1-v0").checksum() == relabel(b, shift=1.0).checksum()
    for tag in (shift_tag(8.0), shift_tag(-0.5, 2.0, "absorbing", 0.99), shift_tag(1e-5)):
        assert is_dataset_id(f"offshift/hopper-random-{tag}-v0"), tag
    assert shift_tag(-0.5, 2.0, "absorbing", 0.99) == "scale2-shift-minus0p5-absorbing-gamma0p99"


def test_dest_equal_to_source_refused_even_with_force(tmp_path, minari_root, capsys):
    src = tmp_path / "d.hdf5"
    write_d4rl(src)
    before = file_hash(src)
    assert main(["relabel", str(src), "--shift", "1", "--out", str(src), "--force"]) == 2
    make_minari("tests/same-v0", "hdf5")
    assert main(["relabel", "tests/same-v0", "--shift", "1", "--out", "tests/same-v0", "--force"]) == 2
    err = capsys.readouterr().err
    assert err.count("is the source itself") == 2
    assert file_hash(src) == before


def test_existing_dest_refused_unless_force(tmp_path, capsys):
    src = tmp_path / "d.hdf5"
    write_d4rl(src)
    out = tmp_path / "out.hdf5"
    assert main(["relabel", str(src), "--shift", "1", "--out", str(out)]) == 0
    first = file_hash(out)
    assert main(["relabel", str(src), "--shift", "2", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err and file_hash(out) == first
    assert main(["relabel", str(src), "--shift", "2", "--out", str(out), "--force"]) == 0
    assert od.load(str(out)).meta.provenance[-1]["shift"] == 2.0


def test_card_source_default_dest_is_the_minari_root(minari_root, capsys):
    from offshift.data.cards import datasets_dir

    before = sorted(p.name for p in (datasets_dir() / "data").iterdir())
    assert main(["relabel", "pendulum-random-10k", "--shift", "-2"]) == 0
    assert "offshift/pendulum-random-10k-shift-minus2-v0" in capsys.readouterr().out
    assert sorted(p.name for p in (datasets_dir() / "data").iterdir()) == before
    a, b = od.load("pendulum-random-10k"), od.load("offshift/pendulum-random-10k-shift-minus2-v0")
    _assert_only_rewards_changed(a, b, 1.0, -2.0)
    assert b.meta.provenance[-1]["source"] == "offshift/pendulum-random-10k-v0"


def test_data_format_with_a_d4rl_dest_is_refused(tmp_path, capsys):
    from cli_helpers import assert_one_line_error, run_cli

    src = tmp_path / "d.hdf5"
    write_d4rl(src)
    for extra in (["--out", str(tmp_path / "o.hdf5")], []):  # explicit and derived .hdf5 DEST
        code, _, err = run_cli(["relabel", str(src), "--shift", "1", "--data-format", "arrow", *extra], capsys)
        assert_one_line_error(code, err, "relabel", "--data-format")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.hdf5"]
