"""The replay recording (``offshift online --record-replay``) and replay datasets read from it."""

from __future__ import annotations

import json
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch

from offshift.cli import main as cli_main
from offshift.collect.generate import generate
from offshift.data.cards import load_card
from offshift.data.replay_log import MANIFEST, ReplayLogWriter, read_manifest, read_steps
from offshift.errors import CheckpointError, DatasetError
from offshift.online import OnlineRunConfig, train_online
from offshift.trainer import list_checkpoints

TINY_TD3 = {"hidden": (16, 16), "start_steps": 100, "batch_size": 16}
ENV_KW = {"max_episode_steps": 70}


def _run(out, steps, *, resume=False, record=True, **kw):
    fields = {"algo": "td3", "env_id": "Pendulum-v1", "seed": 1, "overrides": TINY_TD3, "env_kwargs": ENV_KW,
              "eval_every": 300, "eval_episodes": 1, "log_every": 100, "checkpoint_every": 100,
              "keep_checkpoints": 10, "buffer_size": 250, **kw}
    (rec,) = train_online(OnlineRunConfig(steps=steps, record_replay=record, **fields), out, resume=resume,
                          progress=False)
    assert rec.status == "completed"
    return rec


def _recorded(out, steps=None):
    log = read_manifest(out / "replay")
    return log, read_steps(log, log.steps if steps is None else steps)


def _card(tmp_path, name, ckpt, **kw):
    fields = {"dataset_id": f"offshift/{name}-v0", "env_id": "Pendulum-v1", "source": "replay",
              "run_checkpoint": str(ckpt), "train_command": "offshift online --algo td3 --record-replay", **kw}
    path = tmp_path / f"{name}.toml"
    path.write_text("".join(f"{k} = {json.dumps(v)}\n" for k, v in fields.items()))
    return load_card(path)


def _tensors(state, prefix=""):
    """Every tensor in a nested state dict, as ``{path: bytes}`` (for an exact comparison)."""
    if isinstance(state, torch.Tensor):
        return {prefix: (state.dtype, tuple(state.shape), state.numpy().tobytes())}
    items = state.items() if isinstance(state, dict) else enumerate(state) if isinstance(state, list) else ()
    return {k: v for key, sub in items for k, v in _tensors(sub, f"{prefix}/{key}").items()}


# -- the online run writes it ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """`offshift online --record-replay`: TD3 on Pendulum, 70-step episodes, a 250-row ring over 300 steps."""
    out = tmp_path_factory.mktemp("rec") / "pendulum-td3"
    code = cli_main(["online", "--algo", "td3", "--env", "Pendulum-v1", "--steps", "300", "--seed", "1",
                     "--set", "hidden=[16,16]", "--set", "start_steps=100", "--batch-size", "16",
                     "--env-kwarg", "max_episode_steps=70", "--buffer-size", "250", "--eval-every", "300",
                     "--eval-episodes", "1", "--checkpoint-every", "100", "--keep-checkpoints", "10",
                     "--log-every", "100", "--no-progress", "--record-replay", "--out", str(out)])
    assert code == 0
    return out


def test_the_recording_holds_every_raw_transition(recorded_run):
    log, d = _recorded(recorded_run)
    assert (log.env_id, log.seed, log.algorithm, log.buffer_size, log.env_steps_per_step) == \
        ("Pendulum-v1", 1, "td3", 250, 1)
    assert log.steps == 300 and log.episodes == 4 and [(p.start, p.steps) for p in log.parts] == \
        [(0, 100), (100, 100), (200, 100)]  # one part per checkpoint
    assert list(d["episode_start"]) == [0, 70, 140, 210, 280] and list(d["episode_index"]) == [0, 1, 2, 3, 4]
    assert list(np.flatnonzero(d["truncations"])) == [69, 139, 209, 279] and not d["terminations"].any()
    _replays_exactly(d)


def _replays_exactly(d):
    """A fresh env, reset with each recorded seed and fed the recorded actions, gives the recorded
    observations, flags and raw float64 rewards bit for bit."""
    env = gym.make("Pendulum-v1", **ENV_KW)
    n = len(d["rewards"])
    for e, (s, seed) in enumerate(zip(d["episode_start"], d["episode_seed"])):
        obs, _ = env.reset(seed=int(seed))
        assert np.array_equal(np.float32(obs), d["observations"][s])
        for t in range(s, min(s + 70, n)):
            obs, r, te, tr, _ = env.step(d["actions"][t])
            assert r == d["rewards"][t] and np.array_equal(np.float32(obs), d["next_observations"][t]), (e, t)
            assert (te, tr) == (d["terminations"][t], d["truncations"][t])


def test_a_shifted_run_records_the_raw_reward(tmp_path):
    out = tmp_path / "shifted"
    _run(out, 200, overrides={**TINY_TD3, "shifts": (-1.0,)})
    _, d = _recorded(out)
    _replays_exactly(d)
    buf = torch.load(list_checkpoints(out)[-1][1], weights_only=True)["buffer"]["data"]["rewards"].numpy()
    assert np.array_equal(buf[:, 0], (d["rewards"] - 1.0).astype(np.float32))  # the buffer has k*r + b, shifted


def test_the_flag_changes_no_key_and_no_number(tmp_path, recorded_run):
    plain = tmp_path / "plain"
    rec = _run(plain, 300, record=False)
    (rec_path,) = (recorded_run / "records").glob("*.json")
    recorded = json.loads(rec_path.read_text())
    assert (rec.run_key, rec.group_key) == (recorded["run_key"], recorded["group_key"])
    assert recorded["extra"]["record_replay"] is True and "record_replay" not in rec.extra
    assert "--record-replay" in recorded["command"] and not (plain / "replay").exists()
    a = torch.load(list_checkpoints(plain)[-1][1], weights_only=True)
    b = torch.load(list_checkpoints(recorded_run)[-1][1], weights_only=True)
    assert a["key"] == b["key"]
    assert _tensors(a["agent"]) and _tensors(a["agent"]) == _tensors(b["agent"])
    assert _tensors(a["buffer"]) == _tensors(b["buffer"])
    # resuming a run that did not record, with --record-replay, cannot record its first steps
    with pytest.raises(CheckpointError, match=r"manifest.json: not found.*resume without --record-replay"):
        _run(plain, 400, resume=True)


@pytest.mark.parametrize("lose_last_checkpoint", [False, True])
def test_resume_continues_the_recording_bit_for_bit(tmp_path, recorded_run, lose_last_checkpoint):
    """300 steps + resume + 300 steps == one 600-step recording, also when the recording was ahead of
    the checkpoint resumed from (flushed, then the checkpoint lost): it is cut back to that step."""
    whole = tmp_path / "whole"
    _run(whole, 600)
    split = tmp_path / "split"
    shutil.copytree(recorded_run, split)
    if lose_last_checkpoint:
        list_checkpoints(split)[-1][1].unlink()  # resumes from step 200; the recording holds 300
    _run(split, 600, resume=True)
    (la, a), (lb, b) = _recorded(whole), _recorded(split)
    assert (la.steps, la.episodes) == (lb.steps, lb.episodes) == (600, 8)
    assert [(p.start, p.steps) for p in la.parts] == [(p.start, p.steps) for p in lb.parts]
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
    assert sorted(p.name for p in (split / "replay").glob("part_*")) == [p.file for p in lb.parts]


def test_cutting_inside_a_part_rewrites_its_prefix(tmp_path):
    def write(w, lo, hi):
        for t in range(lo, hi):
            if t % 4 == 0:
                w.start_episode(t // 4, 1000 + t)
            w.add(np.full(3, t, np.float32), np.full(1, t, np.float32), t / 3, np.full(3, t + 1, np.float32),
                  False, t % 4 == 3)

    kw = {"env_id": "Pendulum-v1", "seed": 0, "algorithm": "td3", "buffer_size": 100, "env_steps_per_step": 1}
    one = ReplayLogWriter(tmp_path / "one", **kw)
    write(one, 0, 12)
    one.flush()
    two = ReplayLogWriter(tmp_path / "two", **kw)
    write(two, 0, 5)
    two.flush()
    write(two, 5, 10)
    two.flush()
    log = ReplayLogWriter(tmp_path / "two", **kw).cut(7)  # part 1 (steps 5..9) keeps 5, 6
    assert (log.steps, log.episodes, [p.steps for p in log.parts]) == (7, 1, [5, 2])
    again = ReplayLogWriter(tmp_path / "two", **kw)
    again.cut(7)
    write(again, 7, 12)
    again.flush()
    a, b = read_steps(read_manifest(tmp_path / "one"), 12), read_steps(read_manifest(tmp_path / "two"), 12)
    assert all(np.array_equal(a[k], b[k]) for k in a) and list(b["episode_start"]) == [0, 4, 8]
    assert read_manifest(tmp_path / "two").episodes == 3 and len(list((tmp_path / "two").glob("part_*"))) == 3
    with pytest.raises(DatasetError, match="field 'steps' is 12, the checkpoint is at env step 13"):
        ReplayLogWriter(tmp_path / "two", **kw).cut(13)
    with pytest.raises(DatasetError, match="field 'seed' is 0, this run's is 5"):
        ReplayLogWriter(tmp_path / "two", **{**kw, "seed": 5}).cut(4)


# -- replay datasets read from it -------------------------------------------------------------------
@pytest.mark.parametrize("step, fields", [
    (200, {}),                                                   # no wrap; an unfinished last episode
    (300, {}),                                                   # the ring wrapped: the leading episode dropped
    (300, {"transitions": 120}),                                 # the first N, the last episode cut
    (200, {"transitions": 100, "replay_select": "episodes", "seed": 3}),
])
def test_the_recording_and_the_checkpoint_give_the_same_dataset(tmp_path, recorded_run, step, fields):
    """Both paths, same run and step: equal transition for transition (checksum), episode seeds included."""
    old = tmp_path / "old-run"  # the same run as one made without --record-replay: only its checkpoints
    shutil.copytree(recorded_run, old, ignore=shutil.ignore_patterns("replay"))
    name = f"step_{step:09d}.pt"
    from_recording = generate(_card(tmp_path, "rec", recorded_run / "checkpoints" / name, **fields), progress=False)
    from_checkpoint = generate(_card(tmp_path, "ckpt", old / "checkpoints" / name, **fields), progress=False)
    assert from_recording.checksum() == from_checkpoint.checksum() and len(from_recording) > 0
    for k in ("observations", "actions", "rewards", "next_observations", "terminations", "truncations"):
        assert np.array_equal(getattr(from_recording, k), getattr(from_checkpoint, k)), k
    assert from_recording.meta.attrs["episodes"] == from_checkpoint.meta.attrs["episodes"]
    rec_prov, ckpt_prov = from_recording.meta.provenance[0], from_checkpoint.meta.provenance[0]
    assert rec_prov["recording"] == str(recorded_run / "replay") and "recording" not in ckpt_prov
    for k in ("run_env_steps", "checkpoint_step", "dropped_leading_episodes", "transitions", "run_seed",
              "run_env_kwargs", "run_algorithm"):
        assert rec_prov[k] == ckpt_prov[k], k
    assert rec_prov["dropped_leading_episodes"] == (1 if step == 300 else 0)


def test_the_recording_needs_no_checkpoint_file(tmp_path, recorded_run):
    run = tmp_path / "run"
    shutil.copytree(recorded_run, run, ignore=shutil.ignore_patterns("checkpoints"))
    d = generate(_card(tmp_path, "nockpt", run / "checkpoints" / "step_000000200.pt"), progress=False)
    assert len(d) == 200 and list(d.episode_lengths) == [70, 70, 60]
    # a step the recording does not cover falls back to the checkpoint, which is not there
    with pytest.raises(DatasetError, match="run checkpoint .*step_000000400.pt not found"):
        generate(_card(tmp_path, "beyond", run / "checkpoints" / "step_000000400.pt"), progress=False)


def _damage_manifest(folder):
    text = (folder / MANIFEST).read_text()
    (folder / MANIFEST).write_text(text[: len(text) // 2])


def _drop_field(folder):
    m = json.loads((folder / MANIFEST).read_text())
    del m["steps"]
    (folder / MANIFEST).write_text(json.dumps(m))


def _truncate_part(folder):
    p = folder / "part_000001.npz"
    p.write_bytes(p.read_bytes()[:1000])


@pytest.mark.parametrize("damage, message", [
    (lambda f: (f / MANIFEST).unlink(), r"replay/manifest.json: not found"),
    (_damage_manifest, r"replay/manifest.json: not readable JSON"),
    (_drop_field, r"replay/manifest.json: field 'steps' is missing"),
    (lambda f: (f / "part_000001.npz").unlink(), r"replay/part_000001.npz: not found"),
    (_truncate_part, r"replay/part_000001.npz: content does not match field 'parts\[1\].sha256'"),
])
def test_a_damaged_recording_is_one_line_naming_file_and_field(tmp_path, recorded_run, capsys, monkeypatch,
                                                                 damage, message):
    run = tmp_path / "run"
    shutil.copytree(recorded_run, run)
    damage(run / "replay")
    card = _card(tmp_path, "damaged", run / "checkpoints" / "step_000000300.pt")
    with pytest.raises(DatasetError, match=message):
        generate(card, progress=False)
    monkeypatch.setenv("OFFSHIFT_DATASETS_DIR", str(tmp_path))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "root"))
    assert cli_main(["datasets", "build", "damaged", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "replay/" in err
