"""The dataset suite's card mechanics: mixtures, BCQ's imperfect noise, replay-buffer cards, policy info."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from offshift.cli import main as cli_main
from offshift.collect.generate import build, generate
from offshift.data.cards import PolicyInfo, get_card, load_card
from offshift.data.npz_actor import NpzActor, save_actor_npz
from offshift.errors import CheckpointError, ConfigError, DatasetError
from offshift.online import OnlineRunConfig, train_online
from offshift.trainer import list_checkpoints

TINY_TD3 = {"hidden": (16, 16), "start_steps": 100, "batch_size": 16}
POLICY_INFO = {"command": "offshift online --algo td3 --env Pendulum-v1 --steps 300", "steps": 300, "seed": 0,
               "mean_return": -1234.5, "eval_episodes": 5, "wall_time_s": 7.0}


def _toml_value(v) -> str:
    return json.dumps(v) if isinstance(v, (str, bool, list)) else repr(v)


def _write_card(tmp_path, name, fields, segments=(), policy_info=None):
    lines = [f"{k} = {_toml_value(v)}" for k, v in fields.items()]
    if policy_info is not None:
        lines += ["[policy_info]"] + [f"{k} = {_toml_value(v)}" for k, v in policy_info.items()]
    for seg in segments:
        seg = dict(seg)
        info = seg.pop("policy_info", None)
        lines += ["[[segments]]"] + [f"{k} = {_toml_value(v)}" for k, v in seg.items()]
        if info is not None:
            lines += ["[segments.policy_info]"] + [f"{k} = {_toml_value(v)}" for k, v in info.items()]
    path = tmp_path / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _actor(path, obs_dim=3, act_dim=1, seed=0, scale=0.1):
    """A small relu actor whose tanh outputs stay well inside the bounds (little clipping)."""
    rng = np.random.default_rng(seed)
    layers = [(rng.standard_normal((obs_dim, 16)) * scale, rng.standard_normal(16) * scale),
              (rng.standard_normal((16, act_dim)) * scale, rng.standard_normal(act_dim) * scale)]
    save_actor_npz(path, layers)
    return path


PENDULUM = {"dataset_id": "offshift/tiny-mix-v0", "env_id": "Pendulum-v1", "seed": 3}


# -- mixtures ---------------------------------------------------------------------------------
def test_single_policy_card_is_a_one_segment_mixture():
    """Segment 0 draws the streams of a single-policy card: the shipped card's checksum is reproduced."""
    flat = get_card("pendulum-random-10k")
    import dataclasses

    from offshift.data.cards import Segment

    mix = dataclasses.replace(flat, segments=(Segment(transitions=10_000, policy="random"),), transitions=None)
    assert mix.segments and mix.transitions == 10_000
    assert generate(mix, progress=False).checksum() == flat.checksum


def test_mixture_is_deterministic_and_segments_do_not_share_episodes(tmp_path):
    _actor(tmp_path / "actor.npz")
    segments = [{"policy": "random", "transitions": 250},
                {"policy": "actor.npz", "transitions": 130, "policy_info": POLICY_INFO}]
    card = load_card(_write_card(tmp_path, "mix", PENDULUM, segments))
    assert card.transitions == 380 and [s.transitions for s in card.parts] == [250, 130]
    a, b = generate(card, progress=False), generate(card, progress=False)
    assert a.checksum() == b.checksum() and len(a) == 380

    seg = a.meta.attrs["segments"]
    assert [s["start"] for s in seg] == [0, 250] and [s["policy"] for s in seg] == ["random", "actor.npz"]
    # 200-step Pendulum episodes: 200 + 50 (cut) | 130 (cut): an episode starts exactly at the boundary
    assert list(a.episode_starts) == [0, 200, 250] and list(a.episode_lengths) == [200, 50, 130]
    ends = a.episode_ends - 1
    assert a.truncations[ends].all() and a.truncations.sum() == 3 and not a.terminations.any()
    ep_segment = np.array([m["segment"] for m in a.meta.attrs["episodes"]])
    assert list(ep_segment) == [0, 0, 1]
    row_segment = np.repeat(ep_segment, a.episode_lengths)
    assert np.array_equal(row_segment, (np.arange(len(a)) >= 250).astype(int))  # no episode spans two segments
    assert a.meta.provenance[0]["segments"][1]["policy"] == "actor.npz"

    # segment 0 is the single-policy card with the same seed; segment 1 is the actor, noise-free
    flat = load_card(_write_card(tmp_path, "flat", {**PENDULUM, "policy": "random", "transitions": 250}))
    f = generate(flat, progress=False)
    assert np.array_equal(a.observations[:250], f.observations) and np.array_equal(a.actions[:250], f.actions)
    actor = NpzActor(tmp_path / "actor.npz", gym.make("Pendulum-v1").action_space)
    assert np.array_equal(a.actions[250:], np.stack([actor(o) for o in a.observations[250:]]))
    # segment 1 does not reuse segment 0's reset seeds
    seeds = [m["seed"] for m in a.meta.attrs["episodes"]]
    assert len(set(seeds)) == 3

    swapped = load_card(_write_card(tmp_path, "swapped", PENDULUM, segments[::-1]))
    other_seed = load_card(_write_card(tmp_path, "seed4", {**PENDULUM, "seed": 4}, segments))
    assert generate(swapped, progress=False).checksum() != a.checksum()
    assert generate(other_seed, progress=False).checksum() != a.checksum()

    # built into a Minari root and read back: same data, per-episode segment tags survive
    path, built = build(card, root=tmp_path / "root", progress=False)
    from offshift.data.minari_io import load_minari_folder

    back = load_minari_folder(path)
    assert back.checksum() == a.checksum()
    assert [int(m["segment"]) for m in back.meta.attrs["episodes"]] == [0, 0, 1]


def test_mujoco_mixture_segments_end_cleanly(tmp_path):
    """Random Hopper terminates often: each segment still ends with its own cut episode."""
    card = load_card(_write_card(tmp_path, "hop", {"dataset_id": "offshift/tiny-hop-v0", "env_id": "Hopper-v5"},
                                 [{"policy": "random", "transitions": 90},
                                  {"policy": "random", "transitions": 60, "action_noise": 0.1}]))
    d = generate(card, progress=False)
    assert d.terminations.any() and 90 in set(d.episode_starts.tolist())
    ends = d.episode_ends - 1
    assert np.all(d.terminations[ends] | d.truncations[ends])
    assert not np.any(d.terminations & d.truncations)


# -- BCQ's imitate / imperfect ----------------------------------------------------------------------
def test_imperfect_noise_statistics(tmp_path):
    """random_action_prob replaces the action by a uniform one (no Gaussian on it); action_noise is the std."""
    _actor(tmp_path / "expert.npz")
    base = {**PENDULUM, "policy": "expert.npz", "transitions": 2000}
    coin = generate(load_card(_write_card(tmp_path, "coin", {**base, "random_action_prob": 0.3})), progress=False)
    gauss = generate(load_card(_write_card(tmp_path, "gauss", {**base, "action_noise": 0.3})), progress=False)
    both = generate(load_card(_write_card(tmp_path, "imperfect",
                                          {**base, "action_noise": 0.3, "random_action_prob": 0.3})),
                    progress=False)
    imitate = generate(load_card(_write_card(tmp_path, "imitate", base)), progress=False)
    actor = NpzActor(tmp_path / "expert.npz", gym.make("Pendulum-v1").action_space)

    def greedy(data):
        return np.stack([actor(o) for o in data.observations])[:, 0]

    assert np.array_equal(imitate.actions[:, 0], greedy(imitate))  # imitate: the expert, no noise
    random_steps = coin.actions[:, 0] != greedy(coin)
    assert abs(random_steps.mean() - 0.3) < 0.04  # 4.4 sigma at n = 2000
    u = coin.actions[random_steps, 0]
    assert abs(u.mean()) < 0.15 and abs(u.var() - 16 / 12) < 0.2 and np.all(np.abs(u) <= 2.0)  # U(-2, 2)

    resid = gauss.actions[:, 0] - greedy(gauss)
    inside = np.abs(gauss.actions[:, 0]) < 2.0  # unclipped steps
    assert inside.mean() > 0.99 and abs(resid[inside].std() - 0.3) < 0.02 and abs(resid[inside].mean()) < 0.03

    # The coin and the uniform draws have their own stream: "imperfect" takes random actions at the same
    # steps as "coin", with the same values (no Gaussian noise on top); the other steps are expert + N(0, 0.3).
    assert np.array_equal(both.actions[random_steps, 0], u)
    resid_both = both.actions[~random_steps, 0] - greedy(both)[~random_steps]
    assert abs(resid_both.std() - 0.3) < 0.03
    assert np.all(resid_both != 0)
    prov = both.meta.provenance[0]
    assert prov["action_noise"] == 0.3 and prov["random_action_prob"] == 0.3


def test_random_action_prob_on_discrete_actions(tmp_path):
    card = load_card(_write_card(tmp_path, "mc", {"dataset_id": "offshift/tiny-mc-v0", "env_id": "MountainCar-v0",
                                                  "transitions": 400, "random_action_prob": 1.0}))
    d = generate(card, progress=False)
    assert d.actions.dtype == np.int64 and set(np.unique(d.actions)) == {0, 1, 2}
    assert generate(card, progress=False).checksum() == d.checksum()


# -- policy info and validation --------------------------------------------------------------------
def test_policy_info_is_read_and_shown(tmp_path, capsys, monkeypatch):
    _actor(tmp_path / "expert.npz")
    card = load_card(_write_card(tmp_path, "expert-tiny", {**PENDULUM, "policy": "expert.npz", "transitions": 50},
                                 policy_info=POLICY_INFO))
    assert card.policy_info == PolicyInfo(**POLICY_INFO)
    monkeypatch.setenv("OFFSHIFT_DATASETS_DIR", str(tmp_path))
    assert cli_main(["datasets", "list"]) == 0
    out = capsys.readouterr().out
    assert "expert-tiny" in out and "-1234.5" in out
    assert cli_main(["datasets", "build", "expert-tiny", "--no-progress"]) == 0
    capsys.readouterr()
    assert cli_main(["datasets", "info", "expert-tiny"]) == 0
    out = capsys.readouterr().out
    assert "return -1234.5 (5 episodes); trained 300 steps, seed 0" in out
    assert "trained by: offshift online --algo td3 --env Pendulum-v1 --steps 300" in out
    assert cli_main(["datasets", "list", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)["cards"]}
    assert rows["expert-tiny"]["policy_info"][0]["mean_return"] == -1234.5


@pytest.mark.parametrize(
    "fields, segments, info, match",
    [
        ({"policy": "random"}, [{"policy": "random", "transitions": 5}], None, "belong inside each"),
        ({"transitions": 9}, [{"policy": "random", "transitions": 5}], None, "must equal the sum"),
        ({}, [{"policy": "random", "transitions": 5, "noise": 0.1}], None, r"segments\]\] #1: unknown field"),
        ({}, [{"transitions": 5}], None, "required field 'policy'"),
        ({}, [{"policy": "random", "transitions": 5, "random_action_prob": 1.5}], None, "random_action_prob"),
        ({"transitions": 5, "random_action_prob": -0.1}, [], None, "random_action_prob"),
        ({"transitions": 5}, [], {"command": "x", "steps": 1, "seed": 0}, "required field 'mean_return'"),
        ({"transitions": 5}, [], {**POLICY_INFO, "retrun": 1.0}, "unknown field"),
        ({"transitions": 5}, [], {**POLICY_INFO, "steps": -1}, "field 'steps'"),
        ({"transitions": 5, "run_checkpoint": "x.pt"}, [], None, "only for source"),
        ({"source": "replay", "train_command": "x"}, [], None, "'run_checkpoint' is required"),
        ({"source": "replay", "run_checkpoint": "x.pt"}, [], None, "'train_command' is required"),
        ({"source": "replay", "run_checkpoint": "x.pt", "train_command": "x", "policy": "a.npz"}, [], None,
         "do not apply"),
        ({"source": "replay", "run_checkpoint": "x.pt", "train_command": "x", "replay_select": "episodes"}, [], None,
         "needs 'transitions'"),
        ({"source": "replay", "run_checkpoint": "x.pt", "train_command": "x", "observation_dtype": "float64"}, [],
         None, "must be float32"),
        ({"source": "buffer"}, [], None, "field 'source'"),
    ],
)
def test_bad_suite_cards(tmp_path, fields, segments, info, match):
    with pytest.raises(ConfigError, match=match):
        load_card(_write_card(tmp_path, "bad", {**PENDULUM, **fields}, segments, info))


# -- replay cards ------------------------------------------------------------------------------------
def _train(out, **kw):
    run = OnlineRunConfig(eval_every=300, eval_episodes=1, log_every=100, checkpoint_every=300, **kw)
    (rec,) = train_online(run, out, progress=False)
    assert rec.status == "completed"
    return list_checkpoints(out)[-1][1], rec


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    """A real `offshift online` run: TD3 with a reward shift, 70-step training episodes, 300 steps."""
    out = tmp_path_factory.mktemp("run") / "pendulum-td3"
    ckpt, rec = _train(out, algo="td3", env_id="Pendulum-v1", steps=300, seed=1,
                       overrides={**TINY_TD3, "reward_shift": -1.0}, env_kwargs={"max_episode_steps": 70},
                       buffer_size=1000)
    return ckpt, rec


def _replay_card(tmp_path, ckpt, name="replay", **kw):
    fields = {"dataset_id": f"offshift/{name}-v0", "env_id": "Pendulum-v1", "source": "replay",
              "run_checkpoint": str(ckpt), "train_command": "offshift online --algo td3 --env Pendulum-v1 --steps 300",
              **kw}
    return load_card(_write_card(tmp_path, name, fields))


def _replay_env(data, env_id, env_kwargs):
    """Replay every episode from its recorded seed and stored actions in a fresh env: (obs, rewards, ends)."""
    env = gym.make(env_id, **env_kwargs)
    obs, rew, te, tr = [], [], [], []
    for s, n, meta in zip(data.episode_starts, data.episode_lengths, data.meta.attrs["episodes"]):
        o, _ = env.reset(seed=meta["seed"])
        obs.append(np.asarray(o, np.float32))
        for t in range(n):
            o, r, term, trunc, _ = env.step(data.actions[s + t])
            obs.append(np.asarray(o, np.float32)), rew.append(r), te.append(term), tr.append(trunc)
    return obs, np.array(rew), np.array(te), np.array(tr)


def test_replay_card_extracts_the_buffer(tmp_path, pendulum_run):
    ckpt, rec = pendulum_run
    card = _replay_card(tmp_path, ckpt)
    d = generate(card, progress=False)
    state = torch.load(ckpt, weights_only=True)
    buf = {k: v.numpy() for k, v in state["buffer"]["data"].items()}
    assert len(d) == 300 and list(d.episode_lengths) == [70, 70, 70, 70, 20]  # four finished + the unfinished one
    assert [e.length for e in rec.train_episodes] == [70, 70, 70, 70]
    assert np.array_equal(d.observations, buf["observations"]) and np.array_equal(d.actions, buf["actions"])
    assert np.array_equal(d.next_observations, buf["next_observations"])
    assert np.allclose(d.rewards, buf["rewards"][:, 0] + 1.0, atol=1e-5)  # the run's shift -1 undone
    assert not d.terminations.any() and list(np.flatnonzero(d.truncations)) == [69, 139, 209, 279, 299]
    assert np.allclose(d.episode_returns()[:4], [e.episode_return for e in rec.train_episodes], atol=1e-3)
    # the recorded reset seeds reproduce every episode in a fresh env (the collector's seeding rule)
    obs, rew, te, tr = _replay_env(d, "Pendulum-v1", {"max_episode_steps": 70})
    rows = np.concatenate([np.arange(s, s + n + 1) + i
                           for i, (s, n) in enumerate(zip(d.episode_starts, d.episode_lengths))])
    from offshift.data.minari_io import episode_observations

    assert np.array_equal(np.stack(obs), episode_observations(d)) and len(rows) == len(obs)
    assert np.allclose(rew, d.rewards, atol=1e-5) and not te.any() and list(np.flatnonzero(tr)) == [69, 139, 209, 279]
    prov = d.meta.provenance[0]
    assert prov["op"] == "replay" and prov["run_shifts"] == [-1.0] and not prov["rewards_exact"]
    assert prov["run_env_kwargs"] == {"max_episode_steps": 70} and prov["run_env_steps"] == 300

    # the first N: whole episodes, then a cut one
    first = generate(_replay_card(tmp_path, ckpt, "first", transitions=100), progress=False)
    assert list(first.episode_lengths) == [70, 30] and first.truncations[[69, 99]].all()
    assert np.array_equal(first.observations, d.observations[:100]) and np.array_equal(first.rewards, d.rewards[:100])

    # a seeded subset of whole episodes, chronological, the last drawn one cut
    sub_card = _replay_card(tmp_path, ckpt, "sub", transitions=150, replay_select="episodes")
    sub = generate(sub_card, progress=False)
    assert generate(sub_card, progress=False).checksum() == sub.checksum() and len(sub) == 150
    picked = [m["run_episode"] for m in sub.meta.attrs["episodes"]]
    assert picked == sorted(picked) and len(picked) == 3 and sorted(sub.episode_lengths.tolist())[1:] == [70, 70]
    for e, s, n in zip(picked, sub.episode_starts, sub.episode_lengths):
        start = int(d.episode_starts[e])
        assert np.array_equal(sub.observations[s:s + n], d.observations[start:start + n])
    other = generate(_replay_card(tmp_path, ckpt, "sub2", transitions=150, replay_select="episodes", seed=5),
                     progress=False)
    assert other.checksum() != sub.checksum() or [m["run_episode"] for m in other.meta.attrs["episodes"]] != picked

    with pytest.raises(DatasetError, match="holds 300 transitions"):
        generate(_replay_card(tmp_path, ckpt, "big", transitions=301), progress=False)
    with pytest.raises(DatasetError, match="trained on Pendulum-v1"):
        generate(load_card(_write_card(tmp_path, "wrongenv", {
            "dataset_id": "offshift/w-v0", "env_id": "MountainCarContinuous-v0", "source": "replay",
            "run_checkpoint": str(ckpt), "train_command": "x"})), progress=False)

    # checksum-verified build
    built_card = _replay_card(tmp_path, ckpt, "pinned", checksum=d.checksum())
    path, _ = build(built_card, root=tmp_path / "root", progress=False)
    from offshift.data.minari_io import load_minari_folder

    assert load_minari_folder(path).checksum() == d.checksum()


def test_replay_card_needs_the_trainer_state(tmp_path, pendulum_run):
    # a checkpoint with buffer and collector but no trainer state (its episode log) was a TypeError
    import shutil

    ckpt, _ = pendulum_run
    state = torch.load(ckpt, weights_only=True)
    del state["trainer"]
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    shutil.copytree(ckpt.parent.parent / "records", tmp_path / "run" / "records")
    torch.save(state, tmp_path / "run" / "checkpoints" / ckpt.name)
    with pytest.raises(CheckpointError, match="no collector or trainer state"):
        generate(_replay_card(tmp_path, tmp_path / "run" / "checkpoints" / ckpt.name, "notrainer"), progress=False)


def test_replay_card_exact_rewards_wrapped_ring_and_terminations(tmp_path):
    """RRS (a zero-shift column: exact rewards) on Hopper (terminations) with a 200-row ring over 300 steps."""
    ckpt, rec = _train(tmp_path / "hopper-rrs", algo="rrs", env_id="Hopper-v5", steps=300, seed=0,
                       overrides={"hidden": (16, 16), "start_steps": 100, "batch_size": 16}, buffer_size=200)
    card = load_card(_write_card(tmp_path, "hop-replay", {
        "dataset_id": "offshift/hop-replay-v0", "env_id": "Hopper-v5", "source": "replay",
        "run_checkpoint": str(ckpt), "train_command": "x"}))
    d = generate(card, progress=False)
    state = torch.load(ckpt, weights_only=True)
    pos = state["buffer"]["pos"]
    assert state["buffer"]["size"] == 200 and state["collector"]["steps"] == 300
    chrono = {k: np.roll(v.numpy(), -pos, axis=0) for k, v in state["buffer"]["data"].items()}
    prov = d.meta.provenance[0]
    assert prov["rewards_exact"] and prov["reward_column"] == 1 and prov["dropped_leading_episodes"] == 1
    lengths = [e.length for e in rec.train_episodes]
    ends = np.cumsum(lengths)
    first_kept = int(np.flatnonzero(ends - lengths >= 100)[0])  # episodes that start inside the ring
    skip = int(ends[first_kept] - lengths[first_kept]) - 100
    assert d.meta.attrs["episodes"][0]["run_episode"] == first_kept and len(d) == 200 - skip
    assert np.array_equal(d.observations, chrono["observations"][skip:])
    assert np.array_equal(d.rewards, chrono["rewards"][skip:, 1])  # the b = 0 column, bit for bit
    assert np.array_equal(d.terminations, chrono["terminations"][skip:] > 0.5) and d.terminations.any()
    # bit-exact against a fresh env replaying each episode from its recorded seed
    obs, rew, te, tr = _replay_env(d, "Hopper-v5", {})
    assert np.array_equal(rew.astype(np.float32), d.rewards) and np.array_equal(te, d.terminations)
    ends_d = d.episode_ends - 1
    assert np.all(d.terminations[ends_d] | d.truncations[ends_d])


def test_missing_checkpoint_is_one_clear_line(tmp_path, capsys, monkeypatch):
    cmd = "offshift online --algo td3 --env Pendulum-v1 --steps 300 --out runs/p"
    _write_card(tmp_path, "gone", {"dataset_id": "offshift/gone-v0", "env_id": "Pendulum-v1", "source": "replay",
                                   "run_checkpoint": "../runs/p/checkpoints/step_000000300.pt", "train_command": cmd,
                                   "transitions": 100})
    card = load_card(tmp_path / "gone.toml")
    with pytest.raises(DatasetError, match="run checkpoint .*step_000000300.pt not found"):
        build(card, root=tmp_path / "root", progress=False)
    monkeypatch.setenv("OFFSHIFT_DATASETS_DIR", str(tmp_path))
    assert cli_main(["datasets", "build", "gone"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and cmd in err and "not found" in err
    assert not (tmp_path / "root").exists()


def test_build_checkpoint_override(tmp_path, pendulum_run, capsys, monkeypatch):
    ckpt, _ = pendulum_run
    _write_card(tmp_path, "elsewhere", {"dataset_id": "offshift/elsewhere-v0", "env_id": "Pendulum-v1",
                                        "source": "replay", "run_checkpoint": "nowhere/step_1.pt", "train_command": "x",
                                        "transitions": 120})
    monkeypatch.setenv("OFFSHIFT_DATASETS_DIR", str(tmp_path))
    assert cli_main(["datasets", "build", "elsewhere", "--checkpoint", str(ckpt), "--no-progress"]) == 0
    assert "120 transitions, 2 episodes" in capsys.readouterr().out
    assert cli_main(["datasets", "info", "elsewhere"]) == 0
    assert "replay buffer of nowhere/step_1.pt (first 120 transitions)" in capsys.readouterr().out


def test_replay_card_checks_the_run_record(tmp_path, pendulum_run):
    import shutil

    ckpt, _ = pendulum_run
    run = tmp_path / "copy"
    shutil.copytree(ckpt.parent.parent, run)
    copied = run / "checkpoints" / ckpt.name
    (rec_path,) = (run / "records").glob("*.json")
    rec = json.loads(rec_path.read_text())
    rec_path.write_text(json.dumps({**rec, "shifts": [0.0]}))  # a wrong shift: the returns no longer match the log
    with pytest.raises(DatasetError, match="does not match the logged"):
        generate(_replay_card(tmp_path, copied), progress=False)
    rec_path.unlink()
    with pytest.raises(DatasetError, match="no run record of this checkpoint"):
        generate(_replay_card(tmp_path, copied), progress=False)


def test_shipped_file_makes_a_replay_card_usable_without_its_checkpoint(tmp_path, pendulum_run, monkeypatch):
    from offshift.data import io
    from offshift.data.d4rl_io import save_d4rl

    ckpt, _ = pendulum_run
    data = generate(_replay_card(tmp_path, ckpt, "src", transitions=150), progress=False)
    (tmp_path / "data").mkdir()
    save_d4rl(data, tmp_path / "data" / "shipped-replay.hdf5")
    _write_card(tmp_path, "shipped-replay", {
        "dataset_id": "offshift/shipped-replay-v0", "env_id": "Pendulum-v1", "source": "replay",
        "run_checkpoint": "runs/absent/checkpoints/step_000000300.pt", "train_command": "offshift online ...",
        "transitions": 150, "shipped": "data/shipped-replay.hdf5", "checksum": data.checksum()})
    monkeypatch.setenv("OFFSHIFT_DATASETS_DIR", str(tmp_path))
    assert io.load("shipped-replay").checksum() == data.checksum()
    with pytest.raises(DatasetError, match="not found.*or load the shipped data/shipped-replay.hdf5"):
        build(get_card("shipped-replay"), root=tmp_path / "root", progress=False)
    # with the checkpoint given elsewhere, the build reproduces the shipped data exactly
    path, built = build(get_card("shipped-replay"), root=tmp_path / "root", progress=False, checkpoint=ckpt)
    assert built.checksum() == data.checksum()
