"""``offshift train``: a round trip on a tiny D4RL-style file, and every bad input as one line + exit 2."""

from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from offshift.records import RunRecord, load_records

from cli_helpers import assert_one_line_error, run_cli

TINY_BCQ = ["--set", "actor_hidden=[16,16]", "--set", "critic_hidden=[16,16]", "--set", "vae_hidden=[16,16]",
            "--set", "num_eval_actions=4"]


def write_d4rl_hdf5(path, *, episodes=3, length=20, discrete=False, act_scale=1.0, seed=0):
    """A tiny D4RL-layout file (observations, actions, rewards, terminals, timeouts, next_observations)
    of random Pendulum-v1 transitions (test_train's ``pendulum_data``)."""
    from test_train import pendulum_data

    data = pendulum_data(episodes=episodes, length=length, seed=seed)
    cols = {
        "observations": data.observations,
        "actions": np.zeros(len(data), dtype=np.int64) if discrete else data.actions * act_scale,
        "rewards": data.rewards,
        "next_observations": data.next_observations,
        "terminals": data.terminations,
        "timeouts": data.truncations,
    }
    with h5py.File(path, "w") as f:
        for k, v in cols.items():
            f.create_dataset(k, data=v)
    return path  # like a real D4RL file, it names no env: pass --env


def base_args(tmp_path, *extra):
    return ["train", "--algo", "bcq", "--dataset", str(tmp_path / "none.hdf5"), "--steps", "10",
            "--out", str(tmp_path / "out"), "--no-progress", *extra]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--algo", "sac"], "unknown algorithm 'sac'"),
        (["--algo", "dqn"], "unknown algorithm 'dqn'"),  # online algorithms are not for `train`
        (["--preset", "huge"], "unknown preset 'huge'"),
        (["--shifts", "0,x,8"], "'x' is not a number"),
        (["--shifts", "0,,8"], "--shifts"),
        (["--shift", "abc"], "'abc' is not a number"),  # --shift B: the older spelling of --shifts B
        (["--shift", "1", "--shifts", "0,1"], "give the shifts once"),
        (["--shifts", "0,1", "--shifts", "2"], "give the shifts once"),
        (["--shift", "0,1"], "--shift takes one shift"),
        (["--device", "cuda"] if not torch.cuda.is_available() else ["--device", "cuda:99"], "CUDA"),
        (["--device", "tpu"], "device"),
        (["--terminal-mode", "sticky"], "terminal_mode"),
        (["--shift-via", "init"], "absorbing"),
        (["--shift-via", "magic"], "shift_via"),
        (["--scale", "0"], "scale"),
        (["--gamma", "1.5"], "gamma"),
        (["--set", "no_such_field=1"], "no_such_field"),
        (["--set", "novalue"], "FIELD=VALUE"),
        (["--set", "gamma=2"], "gamma"),
        (["--steps", "0"], "steps"),
        (["--threads", "0"], "--threads"),
        (["--batch-size", "8", "--set", "batch_size=9"], "disagrees"),
        (["--eval-episodes", "0"], "eval_episodes"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, message):
    code, out, err = run_cli(base_args(tmp_path, *extra), capsys)
    assert_one_line_error(code, err, "train", message)
    assert not (tmp_path / "out").exists()  # nothing written for bad input


def test_real_entry_point_prints_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "offshift", *base_args(tmp_path, "--shifts", "1,two")],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["offshift train: error: --shifts: 'two' is not a number "
                                                "(expected a comma-separated list like 0,1,8,-8)"]


def test_round_trip_writes_records_and_resumes(tmp_path, capsys):
    data = write_d4rl_hdf5(tmp_path / "tiny.hdf5")
    out = tmp_path / "out"
    argv = ["train", "--algo", "bcq", "--dataset", str(data), "--env", "Pendulum-v1", "--shifts=0,-8", "--preset",
            "small", *TINY_BCQ,
            "--steps", "20", "--seed", "3", "--batch-size", "16", "--eval-every", "10", "--eval-episodes", "2",
            "--checkpoint-every", "10", "--max-episode-steps", "10", "--out", str(out), "--no-progress"]
    code, stdout, err = run_cli(argv, capsys)
    assert code == 0, err
    recs = load_records([out / "records"])
    assert [r.shift for r in recs] == [0.0, -8.0]
    assert all(r.status == "completed" and r.algorithm == "bcq" and r.seed == 3 and r.preset == "small" for r in recs)
    assert recs[0].dataset.source and recs[0].dataset.checksum.startswith("sha256:")
    assert recs[0].algo_config["actor_hidden"] == [16, 16] and recs[0].trainer_config["batch_size"] == 16
    assert recs[0].algo_config["batch_size"] == 16  # --batch-size is one value, recorded where it is used
    assert recs[0].command.startswith("offshift train") and "--shifts=0,-8" in recs[0].command
    assert "bcq" in stdout and "-8" in stdout and "records:" in stdout
    # the same command again refuses to overwrite; with --resume it reproduces the records
    code, _, err = run_cli(argv, capsys)
    assert code == 2 and "--resume" in err
    code, _, err = run_cli([*argv, "--resume"], capsys)
    assert code == 0, err
    again = load_records([out / "records"])
    assert [r.numbers() for r in again] == [r.numbers() for r in recs]
    # another config on --resume: a checkpoint error, one line
    code, _, err = run_cli([*argv[:-3], "--seed", "4", "--out", str(out), "--no-progress", "--resume"], capsys)
    assert code == 2 and "another configuration" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "kind, extra, message",
    [
        ("discrete", ["--env", "Pendulum-v1"], "discrete actions"),
        ("wide", ["--env", "Pendulum-v1"], "outside the env's bounds"),
        ("ok", [], "names no environment; pass --env"),
        ("ok", ["--env", "MountainCarContinuous-v0"], "observations have shape"),
        ("ok", ["--env", "CartPole-v1"], "Box"),
        ("ok", ["--env", "NoSuchEnv-v9"], "NoSuchEnv-v9"),
    ],
)
def test_dataset_env_mismatch_is_one_line(tmp_path, capsys, kind, extra, message):
    path = write_d4rl_hdf5(tmp_path / "d.hdf5", discrete=kind == "discrete", act_scale=3.0 if kind == "wide" else 1.0)
    argv = ["train", "--algo", "cql", "--dataset", str(path), "--steps", "5", "--out", str(tmp_path / "out"),
            "--no-progress", *extra]
    code, _, err = run_cli(argv, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and message in err, err


def test_dataset_saved_by_offshift_names_its_env(tmp_path, capsys):
    from offshift.data import save

    from test_train import pendulum_data

    save(pendulum_data(episodes=2, length=10), str(tmp_path / "p.hdf5"))
    argv = ["train", "--algo", "cql", "--dataset", str(tmp_path / "p.hdf5"), "--preset", "small", "--steps", "3",
            "--set", "actor_hidden=[8]", "--set", "critic_hidden=[8]", "--batch-size", "8", "--eval-episodes", "1",
            "--max-episode-steps", "5", "--out", str(tmp_path / "out"), "--no-progress"]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    (rec,) = load_records([tmp_path / "out" / "records"])
    assert rec.env_id == "Pendulum-v1" and rec.dataset.dataset_id == "test/pendulum-random-v0"
    assert rec.final is not None and rec.references is None and "n/a" in out


def test_missing_dataset_is_one_line(tmp_path, capsys):
    code, _, err = run_cli(base_args(tmp_path), capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "none.hdf5" in err, err


@pytest.mark.parametrize("algo", ["bcq", "cql"])
def test_real_algorithms_resume_exactly(tmp_path, algo):
    """BCQ and CQL (tiny nets) on the shared Trainer: crash + resume == uninterrupted, bit for bit."""
    from offshift.offline import OfflineRunConfig, train_offline
    from offshift.trainer import TrainerConfig

    from test_train import agent_state, assert_same_tensors, pendulum_data

    data = pendulum_data(episodes=3, length=20)
    overrides = {"bcq": {"actor_hidden": (16, 16), "critic_hidden": (16, 16), "vae_hidden": (16, 16),
                         "num_eval_actions": 4},
                 "cql": {"actor_hidden": (16, 16), "critic_hidden": (16, 16), "policy_eval_start": 5}}[algo]
    cfg = OfflineRunConfig(
        algo=algo, dataset="<test>", preset="small", shifts=(0.0, 8.0), max_episode_steps=10,
        overrides={**overrides, "batch_size": 16},
        trainer=TrainerConfig(steps=24, seed=0, eval_every=8, eval_episodes=2, checkpoint_every=8, log_every=4),
    )
    full = train_offline(cfg, tmp_path / "full", data=data, progress=False)

    def crash(step):
        if step == 13:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        train_offline(cfg, tmp_path / "crash", data=data, progress=False, on_step=crash)
    resumed = train_offline(cfg, tmp_path / "crash", data=data, progress=False, resume=True)
    assert [r.numbers() for r in resumed] == [r.numbers() for r in full]
    assert_same_tensors(agent_state(tmp_path / "crash", 24), agent_state(tmp_path / "full", 24))
    again = train_offline(cfg, tmp_path / "again", data=data, progress=False)  # determinism
    assert [r.numbers() for r in again] == [r.numbers() for r in full]
    assert isinstance(RunRecord.load(tmp_path / "full" / "records" / "01_b+8.json").final.mean_return, float)


def test_quickstart_smoke_prints_a_table_from_records(tmp_path, capsys):
    argv = ["quickstart", "--steps", "4", "--eval-episodes", "1", "--out", str(tmp_path / "qs"), "--no-progress"]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    recs = load_records([tmp_path / "qs"])
    assert sorted((r.algorithm, r.shift) for r in recs) == [("bcq", 0.0), ("bcq", 8.0), ("cql", 0.0), ("cql", 8.0)]
    assert all(r.env_id == "Hopper-v5" and r.status == "completed" and r.final_score is not None for r in recs)
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["dataset", "algo", "shift"] and len([ln for ln in lines if "hopper" in ln]) == 4
    for r in recs:
        assert f"{r.final_score:.1f}" in out
    # a second call reuses the finished runs (same numbers)
    code, out2, _ = run_cli(argv, capsys)
    assert code == 0 and out2.splitlines()[:6] == lines[:6]


def test_negative_shift_lists_parse_without_equals():
    from offshift.cli import build_parser

    args = build_parser().parse_args(["train", "--algo", "bcq", "--dataset", "d", "--steps", "1", "--out", "o",
                                      "--shifts", "-8,0,8", "--shift-via", "relabel"])
    assert args.shifts == "-8,0,8"
    with pytest.raises(SystemExit):  # an unknown option is still an option
        build_parser().parse_args(["train", "--algo", "bcq", "--dataset", "d", "--steps", "1", "--out", "o", "-x,y"])


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--algo", "bcq", "--dataset", "d", "--steps", "1", "--out", "o", "--shifts", "-8,0", "--set",
         "tau=0.01"],
        ["online", "--algo", "rrs", "--env", "Hopper-v5", "--steps", "10", "--out", "o", "--shifts=-0.5,0,0.5"],
    ],
)
def test_recorded_command_parses_back_to_the_same_arguments(argv):
    """The command a run record stores is runnable: no argument the CLI itself added (``command_line``)."""
    import shlex

    from offshift.cli import build_parser
    from offshift.commands._shared import canonical_command

    args = build_parser().parse_args(argv)
    args.command_line = shlex.join(["offshift", *argv])  # what cli.main adds before calling the command
    recorded = canonical_command(args, argv[0])
    assert recorded.startswith(f"offshift {argv[0]} ") and "--command-line" not in recorded
    back = build_parser().parse_args(shlex.split(recorded)[1:])
    assert {k: v for k, v in vars(back).items() if k != "func"} == {
        k: v for k, v in vars(args).items() if k not in ("func", "command_line")
    }
