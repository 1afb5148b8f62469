"""`offshift datasets suite`: picking medium/expert checkpoints and writing a checksummed suite from one TD3 run."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from offshift.cli import main as cli_main
from offshift.collect.generate import build
from offshift.collect.suite import pick_policies, write_suite
from offshift.data.cards import datasets_dir, get_card, list_cards
from offshift.data.npz_actor import NpzActor
from offshift.errors import ConfigError, DatasetError
from offshift.online import OnlineRunConfig, train_online

COMMAND = "offshift online --algo td3 --env Pendulum-v1 --steps 400 --out runs/pendulum-td3-s0"
KINDS = ("medium", "expert", "imitate", "imperfect", "medium-expert", "medium-replay")


def _fake_run(tmp_path, returns, missing=()):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    lines = ["step,policy,mean_return,std_return,normalized_score"]
    for i, r in enumerate(returns, start=1):
        step = 1000 * i
        lines.append(f"{step},0,{r},1.0,")
        if step not in missing:
            (run / "checkpoints" / f"step_{step:09d}.pt").write_bytes(b"")
    (run / "eval.csv").write_text("\n".join(lines) + "\n")
    return run


def test_pick_expert_is_best_and_medium_earliest_in_band(tmp_path):
    run = _fake_run(tmp_path, [10, 200, 350, 420, 300, 900, 1000, 950])
    medium, expert = pick_policies(run)
    assert (expert.step, expert.mean_return) == (7000, 1000.0)
    assert medium.step == 3000  # 350 is the first return in [333.3, 500]; 420 is in the band too, later


def test_pick_skips_missing_checkpoints_and_falls_back_to_nearest(tmp_path):
    # the best evaluation (step 7000) lost its checkpoint; nothing in [300, 450] before 6000 -> nearest 375
    run = _fake_run(tmp_path, [10, 200, 600, 700, 250, 900, 1000], missing={7000})
    medium, expert = pick_policies(run)
    assert expert.step == 6000 and medium.step == 5000  # |250 - 375| < |200 - 375| < |600 - 375|


def test_pick_overrides_are_checked(tmp_path):
    run = _fake_run(tmp_path, [10, 200, 350, 1000])
    medium, expert = pick_policies(run, medium_step=2000, expert_step=3000)
    assert (medium.step, expert.step) == (2000, 3000)
    with pytest.raises(ConfigError, match="--expert-step 3500: .* no evaluated checkpoint"):
        pick_policies(run, expert_step=3500)
    with pytest.raises(ConfigError, match="must come before"):
        pick_policies(run, medium_step=4000, expert_step=3000)
    with pytest.raises(DatasetError, match="no evaluation log"):
        pick_policies(tmp_path)


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    """A real tiny TD3 run on Pendulum and the suite written from it into a scratch datasets folder."""
    tmp = tmp_path_factory.mktemp("suite")
    run = tmp / "runs" / "pendulum-td3-s0"
    cfg = OnlineRunConfig(algo="td3", env_id="Pendulum-v1", steps=400, seed=0, eval_every=100, eval_episodes=1,
                          checkpoint_every=100, keep_checkpoints=10, log_every=100,
                          overrides={"hidden": (16, 16), "start_steps": 100, "batch_size": 16},
                          env_kwargs={"max_episode_steps": 50}, buffer_size=1000)
    train_online(cfg, run, progress=False)
    folder = tmp / "datasets"
    folder.mkdir()
    shutil.copy(datasets_dir() / "pendulum-random.toml", folder / "pendulum-random.toml")
    logs: list[str] = []
    medium, expert, cards = write_suite(run, "pendulum", datasets=folder, run_as="runs/pendulum-td3-s0",
                                        medium_step=200, expert_step=400, full=1000, small=200, log=logs.append,
                                        command=COMMAND, notes="stopped early")
    return folder, run, medium, expert, cards, logs


def test_suite_writes_twelve_loadable_cards_and_two_policies(suite):
    folder, run, medium, expert, cards, logs = suite
    names = {c.name for c in list_cards(folder)}
    for kind in KINDS:
        assert f"pendulum-{kind}" in names and f"pendulum-{kind}-200" in names
    assert (folder / "policies" / "pendulum-medium.npz").is_file()
    e = get_card("pendulum-expert", folder)
    assert e.policy == "policies/pendulum-expert.npz" and e.action_noise == 0.1 and e.transitions == 1000
    assert e.policy_info.steps == 400
    assert e.policy_info.checkpoint == "runs/pendulum-td3-s0/checkpoints/step_000000400.pt"
    assert e.policy_info.command == COMMAND and e.policy_info.notes == "stopped early"
    assert e.checksum is None  # full size: no build unless --build-full
    assert get_card("pendulum-medium-replay", folder).checksum  # ... except the (cheap) replay card
    imp = get_card("pendulum-imperfect-200", folder)
    assert (imp.action_noise, imp.random_action_prob) == (0.3, 0.3)
    me = get_card("pendulum-medium-expert-200", folder)
    assert [s.transitions for s in me.segments] == [100, 100]
    assert [s.policy for s in me.segments] == ["policies/pendulum-medium.npz", "policies/pendulum-expert.npz"]
    rp = get_card("pendulum-medium-replay-200", folder)
    assert rp.source == "replay" and rp.replay_select == "episodes" and rp.run_checkpoint.endswith("step_000000200.pt")
    assert len(logs) == 1 + 6 + 1


def test_shipped_small_files_match_their_checksums_and_rebuild(suite, monkeypatch, tmp_path):
    from offshift.data import io

    folder, run, *_ = suite
    monkeypatch.setenv("OFFSHIFT_DATASETS_DIR", str(folder))
    for kind in KINDS:
        card = get_card(f"pendulum-{kind}-200", folder)
        assert card.checksum and (folder / card.shipped).is_file()
        data = io.load(f"pendulum-{kind}-200")
        assert len(data) == 200 and data.checksum() == card.checksum, kind
    # a generated card rebuilds to its checksum; the replay card from the run's checkpoint
    build(get_card("pendulum-imitate-200", folder), root=tmp_path / "root", progress=False)
    rp = get_card("pendulum-medium-replay-200", folder)
    build(rp, root=tmp_path / "root", progress=False, checkpoint=run / "checkpoints" / "step_000000200.pt")


def test_imitate_is_the_expert_actor_without_noise(suite, monkeypatch):
    from offshift.data import io

    folder, *_ = suite
    monkeypatch.setenv("OFFSHIFT_DATASETS_DIR", str(folder))
    data = io.load("pendulum-imitate-200")
    import gymnasium as gym

    actor = NpzActor(folder / "policies" / "pendulum-expert.npz", gym.make("Pendulum-v1").action_space)
    clean = np.stack([actor(o) for o in data.observations])
    np.testing.assert_allclose(clean, data.actions, atol=1e-6)
    noisy = io.load("pendulum-expert-200")
    assert np.abs(np.stack([actor(o) for o in noisy.observations]) - noisy.actions).max() > 0.05


def test_suite_refuses_to_overwrite_and_names_a_missing_random_card(suite, tmp_path, capsys):
    folder, run, *_ = suite
    with pytest.raises(ConfigError, match="already exists; pass --force"):
        write_suite(run, "pendulum", datasets=folder, medium_step=200, expert_step=400, full=1000, small=200,
                    ship=False, command=COMMAND)
    with pytest.raises(DatasetError, match="nosuch-random.toml"):
        write_suite(run, "nosuch", datasets=folder, medium_step=200, expert_step=400, full=1000, small=200,
                    ship=False, command=COMMAND)
    assert cli_main(["datasets", "suite", str(tmp_path / "absent"), "--name", "hopper"]) == 2
    assert "no evaluation log" in capsys.readouterr().err


def test_train_command_comes_from_the_record_without_resume(tmp_path):
    import json

    from offshift.collect.suite import train_command

    (tmp_path / "records").mkdir()
    rec = {"command": "offshift online --algo=td3 '--command-line=offshift online ...' --env=Hopper-v5 --resume "
                      "--out=/abs/hopper-td3-s0 --steps=1000"}
    (tmp_path / "records" / "00_b+0.json").write_text(json.dumps(rec))
    assert train_command(tmp_path, "runs/hopper-td3-s0") == (
        "offshift online --algo=td3 --env=Hopper-v5 --out=runs/hopper-td3-s0 --steps=1000")
    (tmp_path / "records" / "00_b+0.json").write_text(json.dumps({"command": None}))
    with pytest.raises(DatasetError, match="pass --train-command"):
        train_command(tmp_path, "runs/x")
