"""Fault injection, data and records: hostile shifts, killed writes, tampered and unreadable files.

Each test reproduces one case of the reliability issue and checks the promise: one line
naming the file and field (exit 2), or the operation survives with nothing half-written.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import offshift.data as od
from offshift.records import RecordError, RunRecord, load_records

from _data_helpers import write_d4rl
from cli_helpers import assert_one_line_error, run_cli

ROOT = Path(__file__).resolve().parent.parent


# -- relabel inputs that were accepted but wrong ------------------------------------------
def test_overflowing_shift_is_refused(tmp_path, capsys):
    write_d4rl(tmp_path / "d.hdf5")
    code, _, err = run_cli(["relabel", str(tmp_path / "d.hdf5"), "--shift", "1e308", "--out", str(tmp_path / "o.hdf5")],
                           capsys)
    assert_one_line_error(code, err, "relabel", "shift 1e+308 with scale 1 overflows the rewards' float32")
    assert not (tmp_path / "o.hdf5").exists()


@pytest.mark.parametrize("shift, scale, match", [("1e-8", "1", "shift 1e-08 is lost to rounding in"),
                                                  ("0", "1", "is the identity")])
def test_shift_that_changes_nothing_is_refused(tmp_path, capsys, shift, scale, match):
    write_d4rl(tmp_path / "d.hdf5")
    code, _, err = run_cli(["relabel", str(tmp_path / "d.hdf5"), "--shift", shift, "--scale", scale, "--out",
                            str(tmp_path / "o.hdf5")], capsys)
    assert_one_line_error(code, err, "relabel", match)
    assert not (tmp_path / "o.hdf5").exists()


def test_nearby_shifts_derive_different_names(tmp_path, capsys):
    from offshift.commands.relabel import shift_tag

    assert shift_tag(0.1) != shift_tag(0.1000001)
    assert (shift_tag(8.0), shift_tag(-0.5), shift_tag(1e-5)) == ("shift-plus8", "shift-minus0p5", "shift-plus1em05")
    src = tmp_path / "d.hdf5"
    write_d4rl(src)
    for b in ("0.1", "0.1000001"):
        assert run_cli(["relabel", str(src), "--shift", b], capsys)[0] == 0
    a, b = tmp_path / "d-shift-plus0p1.hdf5", tmp_path / "d-shift-plus0p1000001.hdf5"
    assert od.load(str(a)).meta.provenance[-1]["shift"] == 0.1
    assert od.load(str(b)).meta.provenance[-1]["shift"] == 0.1000001  # --force would not overwrite 0.1's


# -- killed writes leave nothing behind ---------------------------------------------------
def test_stale_temporary_of_a_dead_writer_is_cleaned_on_the_next_run(tmp_path, capsys):
    src, out = tmp_path / "d.hdf5", tmp_path / "o.hdf5"
    write_d4rl(src)
    dead = _dead_pid()
    host = socket.gethostname()
    stale = tmp_path / f".o.hdf5.{host}-{dead}.abcd1234.tmp"
    stale.mkdir()
    (stale / "o.hdf5").write_bytes(b"\0" * 1000)
    other = tmp_path / f".other.hdf5.{host}-{dead}.efgh5678.tmp"  # any dead writer's, not only this file's
    other.mkdir()
    live = tmp_path / f".o.hdf5.{host}-{os.getpid()}.live.tmp"  # a live writer's: never touched
    live.mkdir()
    assert run_cli(["relabel", str(src), "--shift", "1", "--out", str(out)], capsys)[0] == 0
    assert not stale.exists() and not other.exists() and live.exists()


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.slow
def test_kill_9_of_a_relabel_leaves_no_temporary_after_the_next_run(tmp_path, capsys):
    """A real kill -9 in the middle of the write (held there by a patched step), then a rerun."""
    src, out = tmp_path / "d.hdf5", tmp_path / "o.hdf5"
    write_d4rl(src)
    marker = tmp_path / "writing"
    script = (
        "import sys, time, pathlib\n"
        "import offshift.data.d4rl_io as d\n"
        "orig = d._recovered_starts\n"
        f"def slow(data):\n    pathlib.Path({str(marker)!r}).touch()\n    time.sleep(60)\n    return orig(data)\n"
        "d._recovered_starts = slow\n"
        "from offshift.cli import main\n"
        f"sys.exit(main(['relabel', {str(src)!r}, '--shift', '1', '--out', {str(out)!r}]))\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.time() + 60
    while time.time() < deadline and not marker.exists():
        time.sleep(0.05)
    assert marker.exists()
    temps = [p for p in tmp_path.iterdir() if p.name.startswith(".o.hdf5.")]
    assert temps, "the write was not under way"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists() and all(p.exists() for p in temps)  # the kill leaves it ...
    assert run_cli(["relabel", str(src), "--shift", "1", "--out", str(out)], capsys)[0] == 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o.hdf5.")]  # ... the next run cleans it
    assert out.exists()


# -- full filesystems ---------------------------------------------------------------------
def test_minari_write_onto_a_full_filesystem_is_one_line(tmp_path, capsys, monkeypatch, minari_root):
    """The free-space check (HDF5 hit by ENOSPC mid-write segfaulted); injected, then on a real tmpfs if allowed."""
    import collections

    src = ROOT / "datasets" / "data" / "hopper-medium-10k.hdf5"
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 100_000, 100_000))
    code, _, err = run_cli(["relabel", str(src), "--shift", "1", "--format", "minari", "--out", "tests/full-v0"],
                           capsys)
    assert_one_line_error(code, err, "relabel", "not enough space to write the dataset (needs about 1.5 "
                                                "MiB, 0.1 MiB free")
    assert not list(minari_root.rglob("*full*"))


def test_minari_write_onto_a_real_small_tmpfs(tmp_path, capsys, monkeypatch):
    small = tmp_path / "small"
    small.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(small)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (not root, or no CAP_SYS_ADMIN)")
    try:
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(small))
        src = ROOT / "datasets" / "data" / "hopper-medium-10k.hdf5"
        proc = subprocess.run([sys.executable, "-m", "offshift", "relabel", str(src), "--shift", "1", "--format",
                               "minari", "--out", "tests/full-v0"], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr[-2000:]  # was 139 (a segfault) and ~30,000 lines
        assert len(proc.stderr.strip().splitlines()) == 1 and "not enough space" in proc.stderr
        assert not [p for p in small.rglob("*") if p.is_file() and p.name != "namespace_metadata.json"]
        proc = subprocess.run([sys.executable, "-m", "offshift", "relabel", str(src), "--shift", "1", "--out",
                               str(small / "d.hdf5")], capture_output=True, text=True,
                              timeout=120)  # D4RL: HDF5's ENOSPC
        assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
            f"offshift relabel: error: {small / 'd.hdf5'}: cannot write the file (no space left on the device)"]
        assert not [p for p in small.rglob("*") if p.is_file() and p.name != "namespace_metadata.json"]
    finally:
        subprocess.run(["umount", str(small)], capture_output=True)


# -- tampered and unreadable files ------------------------------------------------------
def test_tampered_flat_index_is_not_trusted(tmp_path, minari_root):
    import minari

    from offshift.data.minari_io import FLAT_FILE

    data = od.load(str(ROOT / "datasets" / "data" / "pendulum-random-10k.hdf5"))
    od.save(data.replace(meta=data.meta.replace(dataset_id=None)), "tests/tamper-v0")
    flat = minari_root / "tests" / "tamper-v0" / "data" / FLAT_FILE
    with h5py.File(flat, "r+") as f:
        f["rewards"][5] = 1234.5  # same size, and the stamp of main_data.hdf5 still matches
    ours = od.load("tests/tamper-v0").rewards
    theirs = np.concatenate([ep.rewards for ep in minari.load_dataset("tests/tamper-v0").iterate_episodes()])
    assert np.array_equal(ours, theirs) and 1234.5 not in ours


@pytest.mark.parametrize("field, value, match", [
    ("seed", "9", "field 'seed' must be an integer, got \"9\""),
    ("shift", "text", "field 'shift' must be a number or null, got \"text\""),
    ("status", "done", "field 'status' must be one of"),
    ("final", {"step": 1}, "field 'final.mean_return' is missing"),
    ("curve",
     [{"step": "x", "mean_return": 1, "std_return": 0, "normalized_score": None, "returns": [], "lengths": []}],
     "field 'curve[0].step' must be an integer"),
    ("dataset", {"checksum": 5}, "field 'dataset.dataset_id' is missing"),
])
def test_mistyped_record_names_the_file_and_field(tmp_path, field, value, match):
    rec = RunRecord(run_key="k", group_key="g", algorithm="bcq", kind="offline", env_id="Pendulum-v1")
    d = rec.to_dict()
    d[field] = value
    path = tmp_path / "r.json"
    path.write_text(json.dumps(d))
    with pytest.raises(RecordError, match="r.json: " + _re(match)):
        load_records([tmp_path])


@pytest.mark.parametrize("text",
                         ["[" * 100_000 + "]" * 100_000, '{"schema": 1, "extra": ' + "[" * 5000 + "]" * 5000 + "}",
                                  b"\xff\xfe not utf-8"])
def test_hostile_record_files_are_record_errors(tmp_path, text):
    path = tmp_path / "r.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(RecordError, match="r.json: "):
        RunRecord.load(path)


def _re(text: str) -> str:
    import re

    return re.escape(text)


def test_datasets_list_shows_broken_entries_and_the_rest(tmp_path, capsys, minari_root, monkeypatch):
    cards = tmp_path / "cards"
    cards.mkdir()
    shutil.copy(ROOT / "datasets" / "pendulum-random-10k.toml", cards)
    (cards / "broken.toml").write_text("this is = not [toml\n")
    monkeypatch.setenv("OFFSHIFT_DATASETS_DIR", str(cards))
    data = od.load(str(ROOT / "datasets" / "data" / "pendulum-random-10k.hdf5"))
    for name in ("good", "bad"):
        od.save(data.replace(meta=data.meta.replace(dataset_id=None)), f"tests/{name}-v0")
    (minari_root / "tests" / "bad-v0" / "data" / "metadata.json").write_text("{ not json")
    code, out, err = run_cli(["datasets", "list"], capsys)
    assert code == 0
    assert "tests/good-v0" in out and "tests/bad-v0" in out and "unreadable" in out
    assert "pendulum-random-10k" in out and "broken" in out and "invalid card" in out
    assert "bad-v0/data/metadata.json: unreadable metadata.json" in err and "broken.toml" in err


# -- read-only output of any command -------------------------------------------------------
def test_cli_turns_a_read_only_folder_into_one_line(tmp_path, capsys, monkeypatch):
    """The CLI's net under every command (leaderboard writes its own files): EROFS is one line, exit 2."""
    import argparse
    import errno

    from offshift.cli import main

    def read_only(args):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(tmp_path / "board.csv"))

    ns = argparse.Namespace(func=read_only, command="leaderboard")
    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", lambda self, argv=None: ns)
    assert main(["leaderboard"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"offshift leaderboard: error: {tmp_path / 'board.csv'}: Read-only file system"
