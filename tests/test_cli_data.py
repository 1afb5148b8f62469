"""Bad input through the CLI (exit 2, one line, no traceback, nothing written, source untouched),
and `offshift datasets list | info | build`."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from offshift.cli import main

from _data_helpers import file_hash, tree_listing, write_d4rl
from cli_helpers import assert_one_line_error, run_cli


def _bad_file(kind, tmp_path):
    src = tmp_path / "src" / "data.hdf5"
    src.parent.mkdir()
    if kind == "missing file":
        return tmp_path / "src" / "nope.hdf5", "no such file"
    if kind == "not hdf5":
        src.write_text("observations,actions\n1,2\n")
        return src, "not an HDF5 file"
    write_d4rl(src)
    if kind == "truncated":
        raw = src.read_bytes()
        src.write_bytes(raw[: len(raw) // 2])
        return src, "truncated"
    with h5py.File(src, "a") as f:
        if kind == "missing key":
            del f["actions"]
            return src, "required dataset 'actions' is missing"
        if kind == "mismatched lengths":
            arr = f["terminals"][()]
            del f["terminals"]
            f["terminals"] = arr[:-2]
            return src, "'terminals' has"
        if kind == "nan reward":
            f["rewards"][1] = np.nan
            return src, "non-finite"
        if kind == "inf reward":
            f["rewards"][0] = -np.inf
            return src, "non-finite"
    raise AssertionError(kind)


BAD_FILES = ["missing file", "not hdf5", "truncated", "missing key", "mismatched lengths", "nan reward", "inf reward"]


@pytest.mark.parametrize("kind", BAD_FILES)
def test_bad_source_files(kind, tmp_path, capsys):
    src, match = _bad_file(kind, tmp_path)
    before = file_hash(src) if src.exists() else None
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code, out, err = run_cli(["relabel", str(src), "--shift", "1", "--out", str(out_dir / "x.hdf5")], capsys)
    assert code == 2
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert match in err and str(src.name) in err
    assert list(out_dir.iterdir()) == []  # nothing written
    if before is not None:
        assert file_hash(src) == before  # the source is untouched
    assert sorted(p.name for p in src.parent.iterdir()) == ([src.name] if before else [])
    # `datasets info` reports the same problem
    code, _, err = run_cli(["datasets", "info", str(src)], capsys)
    assert code == 2 and match in err and err.count("\n") == 1


def test_allow_nonfinite_accepts_nan(tmp_path, capsys):
    src, _ = _bad_file("nan reward", tmp_path)
    code, out, err = run_cli(["relabel", str(src), "--shift", "1", "--out", str(tmp_path / "ok.hdf5"),
                              "--allow-nonfinite"], capsys)
    assert code == 0, err
    import offshift.data as od

    r = od.load(str(tmp_path / "ok.hdf5"), allow_nonfinite=True).rewards
    assert np.isnan(r[1]) and np.isfinite(np.delete(r, 1)).all()


def test_unknown_minari_id(tmp_path, capsys, minari_root):
    code, out, err = run_cli(["relabel", "nobody/unknown-v0", "--shift", "1"], capsys)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "not in the local Minari root" in err and "offshift datasets build" in err
    assert tree_listing(minari_root) == []


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--shift", "abc"], "invalid float value: 'abc'"),
        (["--shift", "1", "--terminal-mode", "absorbing"], None),
        (["--shift", "1", "--terminal-mode", "absorbing", "--gamma", "1.5"], "gamma in (0, 1)"),
        (["--shift", "1", "--terminal-mode", "absorbing", "--gamma", "0"], "gamma in (0, 1)"),
        (["--shift", "nan"], "finite"),
        (["--shift", "1", "--scale", "-2"], "scale"),
    ],
)
def test_bad_arguments(extra, match, tmp_path, capsys):
    src = tmp_path / "d.hdf5"
    write_d4rl(src)
    before = file_hash(src)
    argv = ["relabel", str(src), *extra, "--out", str(tmp_path / "o.hdf5")]
    if extra[:2] == ["--shift", "abc"]:
        with pytest.raises(SystemExit) as exc:  # an argparse usage error
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert match in err and "Traceback" not in err
    else:
        code, _, err = run_cli(argv, capsys)
        assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
        assert (match or "needs gamma in (0, 1)") in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.hdf5"]
    assert file_hash(src) == before


@pytest.mark.parametrize("where", ["under a file", "in a missing folder under a file"])
def test_unwritable_dest(where, tmp_path, capsys):
    src = tmp_path / "d.hdf5"
    write_d4rl(src)
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a folder")
    dest = blocker / "x.hdf5" if where == "under a file" else blocker / "sub" / "x.hdf5"
    code, _, err = run_cli(["relabel", str(src), "--shift", "1", "--out", str(dest)], capsys)
    assert code == 2 and err.count("\n") == 1 and "cannot write" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocker", "d.hdf5"]


def test_unwritable_minari_root(tmp_path, capsys, monkeypatch):
    src = tmp_path / "d.hdf5"
    write_d4rl(src)
    blocker = tmp_path / "root-is-a-file"
    blocker.write_text("x")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(blocker))
    code, _, err = run_cli(["relabel", str(src), "--shift", "1", "--out", "tests/x-v0"], capsys)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err


def test_bad_dest_id(tmp_path, capsys):
    src = tmp_path / "d.hdf5"
    write_d4rl(src)
    code, _, err = run_cli(["relabel", str(src), "--shift", "1", "--out", "no-version-suffix"], capsys)
    assert code == 2 and "not a valid Minari dataset id" in err


def test_no_traceback_in_a_real_process(tmp_path):
    (tmp_path / "x.hdf5").write_text("not hdf5")
    r = subprocess.run([sys.executable, "-m", "offshift", "relabel", str(tmp_path / "x.hdf5"), "--shift", "1"],
                       capture_output=True, text=True, timeout=120, env=dict(os.environ))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr


# -- datasets list / info / build -----------------------------------------------------------
def test_datasets_list(capsys, minari_root):
    from _data_helpers import make_minari

    make_minari("tests/listed-v0", "hdf5")
    code, out, _ = run_cli(["datasets", "list"], capsys)
    assert code == 0
    assert "tests/listed-v0" in out and "hopper-random-10k" in out and "shipped" in out and "not built" in out
    code, out, _ = run_cli(["datasets", "list", "--json"], capsys)
    data = json.loads(out)
    assert [d["dataset_id"] for d in data["local"]] == ["tests/listed-v0"]
    cards = {c["name"]: c for c in data["cards"]}
    assert cards["hopper-random-10k"]["shipped"] and not cards["hopper-random"]["built"]


def test_datasets_info(capsys):
    code, out, _ = run_cli(["datasets", "info", "hopper-random-10k"], capsys)
    assert code == 0
    for word in ("offshift/hopper-random-10k-v0", "10000 transitions", "terminations", "ep. return", "rewards",
                 "reference", "D4RL", "provenance", "generate"):
        assert word in out, word
    code, out, _ = run_cli(["datasets", "info", "hopper-random-10k", "--json"], capsys)
    s = json.loads(out)
    assert s["transitions"] == 10000 and s["episodes"] > 100 and s["checksum"].startswith("sha256:")


def test_datasets_build(tmp_path, capsys, monkeypatch, minari_root):
    cards = tmp_path / "cards"
    cards.mkdir()
    (cards / "tiny.toml").write_text('dataset_id = "offshift/tiny-v0"\nenv_id = "Pendulum-v1"\ntransitions = 30\n')
    monkeypatch.setenv("OFFSHIFT_DATASETS_DIR", str(cards))
    code, out, err = run_cli(["datasets", "build", "tiny", "--no-progress"], capsys)
    assert code == 0, err
    assert "built offshift/tiny-v0" in out and "has no checksum" in out
    import minari

    assert minari.load_dataset("offshift/tiny-v0").total_steps == 30
    code, _, err = run_cli(["datasets", "build", "tiny"], capsys)
    assert code == 2 and "already exists" in err
    code, _, _ = run_cli(["datasets", "build", "tiny", "--force", "--no-progress"], capsys)
    assert code == 0
    code, _, err = run_cli(["datasets", "build", "nope"], capsys)
    assert code == 2 and "no dataset card named 'nope'" in err


def test_export_policy_never_replaces_a_folder(tmp_path, capsys):
    """``--out DIR --force`` must not delete DIR to put a file in its place."""
    import torch

    ckpt = tmp_path / "step_000000001.pt"
    torch.save({"agent": {"actor": {"layers.0.weight": torch.zeros(1, 3, 2), "layers.0.bias": torch.zeros(1, 1, 2)}}},
               ckpt)
    folder = tmp_path / "keep"
    folder.mkdir()
    (folder / "precious.txt").write_text("x")
    code, _, err = run_cli(["datasets", "export-policy", str(ckpt), "--out", str(folder), "--force"], capsys)
    assert_one_line_error(code, err, "datasets", "folder")
    assert (folder / "precious.txt").read_text() == "x"
    code, out, err = run_cli(["datasets", "export-policy", str(ckpt), "--out", str(tmp_path / "a.npz")], capsys)
    assert code == 0 and (tmp_path / "a.npz").is_file(), err
