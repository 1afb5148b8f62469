"""Fault injection, training: damaged checkpoints, unwritable run folders, hostile flags and data.

Each test reproduces one case of the reliability issue and checks the promise: one line
naming the file and field (exit 2), or a run that survives the fault with nothing lost.
"""

from __future__ import annotations

import dataclasses
import errno
import io
import os
from pathlib import Path

import numpy as np
import pytest
import torch

import offshift.data as od
from offshift.records import load_records

from cli_helpers import assert_one_line_error, run_cli

TINY_BCQ = ["--set", "actor_hidden=[8,8]", "--set", "critic_hidden=[8,8]", "--set", "vae_hidden=[8,8]",
            "--set", "num_eval_actions=2", "--set", "num_sampled_actions=2"]


@pytest.fixture(scope="module")
def pendulum_file(tmp_path_factory) -> Path:
    from test_train import pendulum_data

    path = tmp_path_factory.mktemp("data") / "p.hdf5"
    od.save(pendulum_data(episodes=2, length=10), str(path))
    return path


def train_args(data: Path, out: Path, *extra: str, steps: int = 6) -> list[str]:
    return ["train", "--algo", "bcq", "--dataset", str(data), "--preset", "small", *TINY_BCQ, "--steps", str(steps),
            "--batch-size", "4", "--eval-every", "0", "--eval-episodes", "1", "--max-episode-steps", "2",
            "--checkpoint-every", "2", "--out", str(out), "--no-progress", *extra]


# -- checkpoints ------------------------------------------------------------------------
def _stop_after(monkeypatch, step: int) -> None:
    """Make the trainer raise Ctrl-C once ``step`` is done (after its checkpoint)."""
    import offshift.trainer as tr

    original = tr.Trainer._save_checkpoint

    def save_then_stop(self):
        path = original(self)
        if self.step == step:
            raise KeyboardInterrupt
        return path

    monkeypatch.setattr(tr.Trainer, "_save_checkpoint", save_then_stop)


def test_half_written_latest_checkpoint_falls_back_to_the_previous(pendulum_file, tmp_path, capsys, monkeypatch):
    clean, broken = tmp_path / "clean", tmp_path / "broken"
    assert run_cli(train_args(pendulum_file, clean), capsys)[0] == 0
    with monkeypatch.context() as m:
        _stop_after(m, 4)
        code, _, _ = run_cli(train_args(pendulum_file, broken), capsys)
    assert code == 130
    ckpts = sorted((broken / "checkpoints").glob("step_*.pt"))
    assert [p.name for p in ckpts] == ["step_000000002.pt", "step_000000004.pt"]
    ckpts[-1].write_bytes(ckpts[-1].read_bytes()[:1000])  # half-written
    code, _, err = run_cli([*train_args(pendulum_file, broken), "--resume"], capsys)
    assert code == 0, err
    assert "step_000000004.pt: not a loadable checkpoint" in err
    assert "resuming from the previous checkpoint" in err and "step 2" in err
    assert (broken / "checkpoints" / "step_000000004.pt.damaged").exists()  # kept, not deleted
    a, b = load_records([clean / "records"]), load_records([broken / "records"])
    assert [r.numbers()["final"] for r in a] == [r.numbers()["final"] for r in b]  # still exact


def test_no_readable_checkpoint_is_one_line_with_a_hint(pendulum_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_cli(train_args(pendulum_file, out), capsys)[0] == 0
    for p in (out / "checkpoints").glob("step_*.pt"):
        p.write_bytes(b"garbage")
    code, _, err = run_cli([*train_args(pendulum_file, out, steps=8), "--resume"], capsys)
    assert_one_line_error(code, err, "train", "no checkpoint reads back")
    assert "another --out" in err


def test_after_every_checkpoint_was_set_aside_a_resume_does_not_start_over(pendulum_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_cli(train_args(pendulum_file, out), capsys)[0] == 0
    for p in (out / "checkpoints").glob("step_*.pt"):
        p.write_bytes(b"garbage")
    run_cli([*train_args(pendulum_file, out, steps=8), "--resume"], capsys)  # sets them aside
    log = (out / "log.csv").read_text()
    code, _, err = run_cli([*train_args(pendulum_file, out, steps=8), "--resume"], capsys)
    assert_one_line_error(code, err, "train", "no usable checkpoint, only 2 set aside as *.damaged")
    assert (out / "log.csv").read_text() == log  # the logs of the run are not emptied by a fresh start


def test_a_checkpoint_that_cannot_be_read_now_is_not_set_aside(pendulum_file, tmp_path, capsys, monkeypatch):
    """An I/O error or a full memory says nothing about the file: it stays a checkpoint."""
    out = tmp_path / "out"
    assert run_cli(train_args(pendulum_file, out), capsys)[0] == 0
    latest = sorted((out / "checkpoints").glob("step_*.pt"))[-1]

    def failing_load(path, *a, **kw):
        raise OSError(errno.EIO, "Input/output error", str(path))

    monkeypatch.setattr(torch, "load", failing_load)
    code, _, err = run_cli([*train_args(pendulum_file, out, steps=8), "--resume"], capsys)
    assert_one_line_error(code, err, "train", "cannot read the checkpoint now")
    assert latest.exists() and not list((out / "checkpoints").glob("*.damaged"))


def test_a_checkpoint_of_another_format_is_not_set_aside(pendulum_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_cli(train_args(pendulum_file, out), capsys)[0] == 0
    latest = sorted((out / "checkpoints").glob("step_*.pt"))[-1]
    blob = io.BytesIO()
    torch.save({"format": 999, "key": "x"}, blob)
    latest.write_bytes(blob.getvalue())
    code, _, err = run_cli([*train_args(pendulum_file, out, steps=8), "--resume"], capsys)
    assert_one_line_error(code, err, "train", "checkpoint format 999")
    assert latest.exists() and not list((out / "checkpoints").glob("*.damaged"))


def test_unsafe_checkpoint_is_refused_without_torchs_advice(pendulum_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_cli(train_args(pendulum_file, out), capsys)[0] == 0
    (latest,) = sorted((out / "checkpoints").glob("step_*.pt"))[-1:]
    blob = io.BytesIO()
    torch.save({"format": 1, "payload": Path("/")}, blob)  # a Python object: needs full unpickling
    latest.write_bytes(blob.getvalue())
    code, _, err = run_cli([*train_args(pendulum_file, out, steps=8), "--resume"], capsys)
    assert_one_line_error(code, err, "train", "refused: the file holds a Python object (pathlib.PosixPath)")
    assert "weights_only=False" not in err and "never unpickles" in err


# -- unwritable run folders --------------------------------------------------------------
@pytest.mark.parametrize("code_", [errno.EROFS, errno.ENOSPC])
def test_unwritable_out_folder_is_one_line_and_leaves_no_files(pendulum_file, tmp_path, capsys, monkeypatch, code_):
    import builtins

    import offshift.atomic

    out = tmp_path / "out"

    def refusing_open(file, mode="r", *a, **kw):
        if "w" in mode and str(file).startswith(str(out)):
            raise OSError(code_, os.strerror(code_), str(file))
        return builtins.open(file, mode, *a, **kw)

    monkeypatch.setattr(offshift.atomic, "open", refusing_open, raising=False)
    code, _, err = run_cli(train_args(pendulum_file, out), capsys)
    assert_one_line_error(code, err, "train", os.strerror(code_))
    assert not [p for p in out.rglob("*") if p.is_file()]  # no 0-byte CSV, no "failed" record


def test_disk_full_mid_run_keeps_the_last_checkpoint(pendulum_file, tmp_path, capsys, monkeypatch):
    import builtins

    import offshift.trainer as tr

    out = tmp_path / "out"
    writes = []

    def full_at_third_checkpoint(file, mode="r", *a, **kw):
        if str(file).endswith(".pt") and "w" in mode:
            writes.append(file)
            if len(writes) == 3:
                raise OSError(errno.ENOSPC, "No space left on device", str(file))
        return builtins.open(file, mode, *a, **kw)

    monkeypatch.setattr(tr, "open", full_at_third_checkpoint, raising=False)
    code, _, err = run_cli(train_args(pendulum_file, out), capsys)
    assert_one_line_error(code, err, "train", "No space left on device")
    assert "checkpoint of step 4 is kept" in err and "--resume" in err
    assert not [p for p in out.rglob("*.csv") if p.stat().st_size == 0]
    monkeypatch.undo()
    code, _, err = run_cli([*train_args(pendulum_file, out), "--resume"], capsys)
    assert code == 0, err
    assert {r.status for r in load_records([out / "records"])} == {"completed"}


# -- flags that were accepted but wrong --------------------------------------------------
@pytest.mark.parametrize("extra, match", [
    (["--shifts=0,0"], "--shifts: '0' appears twice"),
    (["--shifts=-0,0"], "--shifts: '-0' and '0' are the same shift"),
    (["--set", "actor_lr=abc"], '--set actor_lr="abc": bcq.actor_lr must be a finite number'),
    (["--set", "actor_lr=nan"], '--set actor_lr="nan": bcq.actor_lr must be a finite number'),
    (["--set", "actor_lr=NaN"], "--set actor_lr=nan: bcq.actor_lr must be a finite number"),  # JSON's NaN
    (["--set", "actor_hidden=[8,1.5]"], "bcq.actor_hidden must be a list of integers"),
    (["--set", "num_eval_actions=true"], "bcq.num_eval_actions must be an integer"),
    (["--batch-size", "1000000000"], "batch_size 1,000,000,000 needs about"),
])
def test_bad_flags_are_one_line(pendulum_file, tmp_path, capsys, extra, match):
    args = train_args(pendulum_file, tmp_path / "out")
    if extra[0] == "--batch-size":
        i = args.index("--batch-size")
        args[i + 1] = extra[1]
        extra = []
    code, _, err = run_cli([*args, *extra], capsys)
    assert_one_line_error(code, err, "train", match)
    assert not (tmp_path / "out").exists()


def test_library_path_uses_the_algorithms_batch_size(tmp_path):
    """train_offline samples (and records) the algorithm config's batch size, BCQ's 100 by default, like
    the CLI; the overrides set it; a hand-set TrainerConfig batch size that disagrees is refused."""
    from offshift.errors import ConfigError
    from offshift.offline import OfflineRunConfig, train_offline
    from offshift.trainer import TrainerConfig

    from test_train import pendulum_data

    data = pendulum_data(episodes=2, length=10)
    tiny = {"actor_hidden": (8, 8), "critic_hidden": (8, 8), "vae_hidden": (8, 8), "num_eval_actions": 2,
            "num_sampled_actions": 2}
    trainer = TrainerConfig(steps=2, eval_every=0, eval_episodes=1, checkpoint_every=0)
    run = OfflineRunConfig(algo="bcq", dataset="<memory>", trainer=trainer, preset="small", overrides=tiny,
                           max_episode_steps=2)
    (rec,) = train_offline(run, tmp_path / "a", data=data, progress=False)
    assert rec.trainer_config["batch_size"] == rec.algo_config["batch_size"] == 100
    mine = dataclasses.replace(run, overrides={**tiny, "batch_size": 64})
    (rec,) = train_offline(mine, tmp_path / "b", data=data, progress=False)
    assert rec.trainer_config["batch_size"] == rec.algo_config["batch_size"] == 64  # the one that was set
    both = dataclasses.replace(mine, trainer=TrainerConfig(steps=2, batch_size=32, eval_every=0, eval_episodes=1,
                                                           checkpoint_every=0))
    with pytest.raises(ConfigError, match="TrainerConfig batch_size 32 disagrees with the algorithm's batch_size 64"):
        train_offline(both, tmp_path / "c", data=data, progress=False)


# -- data that was accepted but wrong ----------------------------------------------------
def _d4rl(path: Path, n: int, *, nan_obs: bool = False) -> Path:
    import h5py

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    if nan_obs:
        obs[min(2, n - 1), 1] = np.nan
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["next_observations"] = obs
        f["actions"] = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
        f["rewards"] = np.zeros(n, np.float32)
        f["terminals"] = np.zeros(n, bool)
        f["timeouts"] = np.ones(n, bool)
    return path


def test_zero_length_dataset_is_one_line_everywhere(tmp_path, capsys):
    empty = _d4rl(tmp_path / "empty.hdf5", 0)
    code, _, err = run_cli(["relabel", str(empty), "--shift", "1", "--out", str(tmp_path / "o.hdf5")], capsys)
    assert_one_line_error(code, err, "relabel", "empty.hdf5: has no transitions")
    assert not (tmp_path / "o.hdf5").exists()
    code, _, err = run_cli(train_args(empty, tmp_path / "out", "--env", "Pendulum-v1"), capsys)
    assert_one_line_error(code, err, "train", "empty.hdf5: dataset has no transitions")
    code, _, err = run_cli(["datasets", "info", str(empty)], capsys)
    assert_one_line_error(code, err, "datasets", "empty.hdf5: has no transitions")


def test_nan_observations_are_refused_at_load(tmp_path, capsys):
    bad = _d4rl(tmp_path / "nan.hdf5", 8, nan_obs=True)
    code, _, err = run_cli(train_args(bad, tmp_path / "out", "--env", "Pendulum-v1"), capsys)
    assert_one_line_error(code, err, "train", "nan.hdf5: field 'observations' has a non-finite value at row 2")
    assert "learning rate" not in err and "pass --allow-nonfinite" not in err  # train has no such flag
