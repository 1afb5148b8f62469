"""Online collection and runs: reward columns, terminations vs truncations, masks, the switch
rule in the loop, short runs of every algorithm on the Trainer, determinism, exact resume,
bad input (CLI included)."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from offshift.cli import main as cli_main
from offshift.errors import CheckpointError, ConfigError, DatasetError
from offshift.online import OnlineRunConfig, build, train_online
from offshift.records import load_records
from offshift.relabel import shifted_rewards
from offshift.trainer import list_checkpoints

from cli_helpers import assert_one_line_error, run_cli


def target(agent, b):
    """``agent.td_target`` on a Batch: reward columns ``[M, B]``, next observations, ``1 - terminations``."""
    return agent.td_target(b.rewards.T, b.next_observations, 1.0 - b.terminations)


TINY_TD3 = {"hidden": (16, 16), "start_steps": 20, "batch_size": 16}
TINY_DQN = {"hidden": (16, 16), "batch_size": 16, "rnd_hidden": (16, 16, 16), "rnd_out": 8}


class Recorder(gym.Wrapper):
    """Keeps every (reward, next observation, terminated, truncated) the env returns."""

    def __init__(self, env):
        super().__init__(env)
        self.steps = []
        self.resets = []

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self.resets.append(np.asarray(obs, dtype=np.float32))
        return obs, info

    def step(self, action):
        out = self.env.step(action)
        self.steps.append((float(out[1]), np.asarray(out[0], dtype=np.float32), bool(out[2]), bool(out[3])))
        return out


def _setup(algo, env_id, seed=0, wrap=None, env_kwargs=None, **kw):
    from offshift.envs import make_env

    base = TINY_DQN if algo in ("dqn", "rnd") else TINY_TD3
    env = make_env(env_id, env_kwargs=env_kwargs)
    if wrap is not None:
        env = wrap(env)
    return build(algo, env_id, seed=seed, buffer_size=2000, env=env, overrides={**base, **kw})


def _interleave(setup, steps):
    """Collect one env step, then update once warm-up is over (the Trainer's online schedule)."""
    s = setup
    out = []
    for _ in range(steps):
        out += s.collector.collect(s.agent, s.buffer, 1)
        if s.collector.steps > s.config.start_steps:
            s.agent.update(s.buffer.sample(s.config.batch_size))
    return out


# -- what enters the buffer ---------------------------------------------------------------
def test_reward_columns_are_the_relabel_of_the_raw_reward():
    s = _setup("rrs", "Hopper-v5", wrap=Recorder, start_steps=1000)
    s.collector.collect(s.agent, s.buffer, 120)
    rec = s.collector.env
    raw = np.array([r for r, *_ in rec.steps])
    term = np.array([d for _, _, d, _ in rec.steps])
    cols = s.buffer.rewards[:120].numpy()
    assert cols.shape == (120, 3)
    for k, b in enumerate((-0.5, 0.0, 0.5)):
        np.testing.assert_array_equal(cols[:, k], shifted_rewards(raw, term, shift=b).astype(np.float32))


def test_truncation_bootstraps_termination_does_not():
    # MountainCar cut at 5 steps: every episode end is a truncation
    s = _setup("dqn", "MountainCar-v0", wrap=Recorder, env_kwargs={"max_episode_steps": 5})
    episodes = s.collector.collect(s.agent, s.buffer, 12)
    rec = s.collector.env
    assert [e.length for e in episodes] == [5, 5]
    assert s.buffer.terminations[:12].sum() == 0  # truncations are not terminal
    np.testing.assert_array_equal(s.buffer.next_observations[4].numpy(), rec.steps[4][1])  # the true final obs
    np.testing.assert_array_equal(s.buffer.observations[5].numpy(), rec.resets[1])  # next episode starts fresh
    assert not np.array_equal(s.buffer.next_observations[4].numpy(), s.buffer.observations[5].numpy())
    b = s.buffer.gather(torch.tensor([4]))
    y = target(s.agent, b)
    assert (y - b.rewards.T).abs().item() > 0  # the truncated step bootstraps through s'

    # Hopper under random actions falls: those ends are terminations
    h = _setup("td3", "Hopper-v5", wrap=Recorder, start_steps=10_000)
    eps = h.collector.collect(h.agent, h.buffer, 200)
    ends = np.cumsum([e.length for e in eps]) - 1
    term = h.buffer.terminations[:200].numpy()
    flags = np.array([d for _, _, d, _ in h.collector.env.steps])
    np.testing.assert_array_equal(term, flags.astype(np.float32))
    assert term.sum() >= 1 and set(np.flatnonzero(term)) <= set(ends)
    i = int(np.flatnonzero(term)[0])
    b = h.buffer.gather(torch.tensor([i]))
    torch.testing.assert_close(target(h.agent, b), b.rewards.T)  # y = r: no bootstrap at a termination


def test_timeouts_as_terminals_stores_a_truncation_as_a_terminal(tmp_path):
    from offshift.envs import make_env

    env = Recorder(make_env("MountainCar-v0", env_kwargs={"max_episode_steps": 5}))
    s = build("dqn", "MountainCar-v0", buffer_size=100, env=env, overrides=TINY_DQN, timeouts_as_terminals=True)
    s.collector.collect(s.agent, s.buffer, 12)
    np.testing.assert_array_equal(s.buffer.terminations[:12].numpy(), [0, 0, 0, 0, 1] * 2 + [0, 0])
    b = s.buffer.gather(torch.tensor([4]))
    torch.testing.assert_close(target(s.agent, b), b.rewards.T)  # y = r: old gym's done
    run = OnlineRunConfig(algo="dqn", env_id="MountainCar-v0", steps=20, eval_every=0, checkpoint_every=0,
                          eval_episodes=1, overrides=TINY_DQN, timeouts_as_terminals=True)
    rec = train_online(run, tmp_path / "t", progress=False)[0]
    plain = train_online(OnlineRunConfig(**{**run.__dict__, "timeouts_as_terminals": False}), tmp_path / "p",
                         progress=False)[0]
    assert rec.extra["timeouts_as_terminals"] is True and plain.extra["timeouts_as_terminals"] is False
    assert rec.run_key != plain.run_key


def test_release_rnd_stores_its_insert_time_bonus_in_every_reward_column():
    s = build("rnd", "MiniGrid-Empty-Random-6x6-v0", buffer_size=100, overrides={**TINY_DQN, "shift": -1.0})
    s.collector.env = Recorder(s.collector.env)
    assert s.collector.env.observation_space.shape == (147,)  # the release's raw image, no heading
    obs0 = s.collector._reset()
    assert obs0.max() > 1.0 and np.array_equal(obs0, np.round(obs0))  # raw integers, not scaled
    s.collector._obs = obs0
    expected = s.agent.bonus(torch.from_numpy(obs0)[None])[0].item()  # the predictor before any update
    s.collector.collect(s.agent, s.buffer, 1)
    raw = s.collector.env.steps[0][0]
    assert 0.0 < expected <= 1.0
    assert s.buffer.rewards[0, 0].item() == pytest.approx(raw - 1.0 + expected, abs=1e-6)


def test_bootstrap_masks_are_bernoulli_half():
    s = _setup("bootstrapped-td3", "Hopper-v5")
    s.collector.collect(s.agent, s.buffer, 400)
    m = s.buffer.masks[:400]
    assert m.shape == (400, 3) and set(m.unique().tolist()) <= {0.0, 1.0}
    assert abs(m.mean().item() - 0.5) < 0.05


def test_random_warmup_then_policy_actions():
    from offshift.algos.base import OnlineAgent
    from offshift.trainer import Collector as CollectorProtocol

    s = _setup("td3", "Hopper-v5", start_steps=30)
    assert isinstance(s.collector, CollectorProtocol) and isinstance(s.agent, OnlineAgent)
    s.collector.collect(s.agent, s.buffer, 60)
    a = s.buffer.actions[:60]
    assert (a.abs() <= 1).all()
    # after warm-up, actions are the actor's plus 0.1-std noise: close to the deterministic action
    det = s.agent.act(s.buffer.observations[30:60][None])[0]
    assert (a[30:60] - det).abs().max() < 0.6
    assert (a[:30] - s.agent.act(s.buffer.observations[:30][None])[0]).abs().max() > 0.6


def test_switch_rule_in_the_loop():
    s = _setup("rrs", "Hopper-v5", switch_every=40, start_steps=10_000)
    calls = []
    original = s.agent.end_episode

    def spy(*, step):
        before = (s.agent.driver, s.agent.last_switch)
        original(step=step)
        calls.append((step, before, s.agent.last_switch))

    s.agent.end_episode = spy
    s.collector.collect(s.agent, s.buffer, 400)
    assert calls
    for step, (_, last), new_last in calls:
        assert new_last == (step if step - last >= 40 else last)
    assert sum(1 for step, (_, last), new in calls if new == step) >= 3


def test_nonfinite_reward_from_a_wrapper():
    s = _setup("dqn", "MountainCar-v0", wrap=lambda e: gym.wrappers.TransformReward(e, lambda r: float("nan")))
    with pytest.raises(DatasetError, match="non-finite reward"):
        s.collector.collect(s.agent, s.buffer, 3)


@pytest.mark.parametrize(
    "algo,env_id,kw,match",
    [
        ("td3", "NoSuchEnv-v0", {}, "unknown environment id"),
        ("td3", "MountainCar-v0", {}, "continuous"),
        ("rrs", "MiniGrid-Empty-Random-6x6-v0", {}, "continuous"),
        ("dqn", "Hopper-v5", {}, "discrete"),
        ("rnd", "Hopper-v5", {}, "discrete"),
        ("rrs", "Hopper-v5", {"num_critics": 0}, "num_critics"),
        ("ensemble-td3", "Hopper-v5", {"num_critics": 0}, "num_critics"),
        ("rrs", "Hopper-v5", {"num_critics": 3, "shifts": (0.0, 1.0)}, "shifts has 2 values"),
        ("dqn", "MountainCar-v0", {"shifts": (0.0, -0.5)}, "one policy"),
    ],
)
def test_bad_input(algo, env_id, kw, match):
    with pytest.raises(ConfigError, match=match):
        build(algo, env_id, buffer_size=10, overrides=kw)


# -- runs on the Trainer --------------------------------------------------------------------
@pytest.mark.parametrize(
    "algo,env_id,kw",
    [
        ("td3", "Hopper-v5", {"shifts": (-1.0,)}),
        ("ensemble-td3", "Hopper-v5", {}),
        ("bootstrapped-td3", "Hopper-v5", {}),
        ("rrs", "Hopper-v5", {}),
        ("dqn", "MountainCar-v0", {"shifts": (-0.5,)}),
        ("rnd", "MiniGrid-Empty-Random-6x6-v0", {"shift": -1.0}),  # the older spelling of shifts=(b,)
    ],
)
def test_short_run_of_each_algorithm(tmp_path, algo, env_id, kw):
    base = TINY_DQN if algo in ("dqn", "rnd") else TINY_TD3
    env_kwargs = {"max_episode_steps": 50} if env_id == "MountainCar-v0" else {}  # training episodes end within the run
    run = OnlineRunConfig(
        algo=algo, env_id=env_id, steps=150, seed=0, overrides={**base, **kw}, env_kwargs=env_kwargs,
        eval_every=150, eval_episodes=1, log_every=50, buffer_size=500,
    )
    (rec,) = train_online(run, tmp_path, progress=False)
    assert rec.status == "completed" and rec.kind == "online" and rec.env_steps == 150
    assert rec.final is not None and math.isfinite(rec.final.mean_return)
    assert len(rec.train_episodes) >= 1
    if env_kwargs:  # the training env was cut at 50 steps; evaluation runs the default task (200)
        assert {e.length for e in rec.train_episodes} == {50} and rec.final.lengths == (200,)
    expected_shifts = {"td3": (-1.0,), "rrs": (-0.5, 0.0, 0.5), "dqn": (-0.5,),
                       "rnd": (-1.0,)}.get(algo, (0.0, 0.0, 0.0))
    assert rec.shifts == expected_shifts
    assert rec.shift == (expected_shifts[0] if algo in ("td3", "dqn", "rnd") else None)
    # the Config's shifts as given (rrs: its default grid is derived from shift_range); the record's are the values
    assert rec.algo_config["shifts"] == (list(expected_shifts) if algo in ("td3", "dqn", "rnd") else None)
    assert rec.trainer_config["batch_size"] == rec.algo_config["batch_size"] == 16  # one batch size
    import csv

    with open(tmp_path / "log.csv") as f:
        rows = list(csv.DictReader(f))
    trained = [r for r in rows if r.get("updates") and int(r["updates"]) > 0]
    assert trained
    for r in trained:
        for k, v in r.items():
            if v and k not in ("step",):
                assert math.isfinite(float(v)), (k, v)
    assert (tmp_path / "records").is_dir()


def test_same_seed_same_numbers(tmp_path):
    def one(seed, name):
        run = OnlineRunConfig(algo="rrs", env_id="Hopper-v5", steps=80, seed=seed, overrides=TINY_TD3,
                              eval_every=80, eval_episodes=1, log_every=40, buffer_size=200)
        (rec,) = train_online(run, tmp_path / name, progress=False)
        return rec.numbers()

    a, b, c = one(0, "a"), one(0, "b"), one(1, "c")
    assert a == b
    assert a["train_episodes"] != c["train_episodes"] or a["final"] != c["final"]

    s1, s2 = _setup("rnd", "MountainCar-v0", seed=4), _setup("rnd", "MountainCar-v0", seed=4)
    _interleave(s1, 60), _interleave(s2, 60)
    for name in ("observations", "actions", "rewards", "terminations"):
        assert torch.equal(getattr(s1.buffer, name)[:60], getattr(s2.buffer, name)[:60])
    for p, q in zip(s1.agent.rnd_predictor.parameters(), s2.agent.rnd_predictor.parameters()):
        assert torch.equal(p, q)


def test_resume_mid_episode_is_exact(tmp_path):
    def config():
        return OnlineRunConfig(algo="td3", env_id="Hopper-v5", steps=120, seed=2, overrides=TINY_TD3,
                               eval_every=120, eval_episodes=1, checkpoint_every=50, log_every=10, buffer_size=300)

    (whole,) = train_online(config(), tmp_path / "whole", progress=False)

    def stop(step):
        if step == 57:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_online(config(), tmp_path / "cut", progress=False, on_step=stop)
    (step, path), *_ = list_checkpoints(tmp_path / "cut")
    assert step == 50
    state = torch.load(path, weights_only=True)
    assert state["collector"]["episode_actions"] is not None  # the checkpoint fell inside an episode
    (resumed,) = train_online(config(), tmp_path / "cut", progress=False, resume=True)
    assert resumed.numbers() == whole.numbers()


def test_collector_refuses_a_replay_that_does_not_match():
    s = _setup("td3", "Hopper-v5", start_steps=1000)
    s.collector.collect(s.agent, s.buffer, 7)
    state = s.collector.state_dict()
    assert state["episode_actions"].shape == (7, 3)
    t = _setup("td3", "Hopper-v5", start_steps=1000)
    t.collector.load_state_dict(state)
    np.testing.assert_array_equal(t.collector._obs, s.collector._obs)
    state["observation"] = state["observation"] + 1.0
    with pytest.raises(CheckpointError, match="not deterministic"):
        t.collector.load_state_dict(state)


# -- CLI ------------------------------------------------------------------------------------
def test_cli_online_run_and_errors(tmp_path, capsys):
    rc = cli_main([
        "online", "--algo", "dqn", "--env", "MiniGrid-FourRooms-7x7-v0", "--steps", "60", "--shift", "-0.5",
        "--set", "hidden=[16,16]", "--eval-every", "0", "--eval-episodes", "1", "--buffer-size", "100",
        "--threads", "2", "--no-progress", "--out", str(tmp_path / "run"),
    ])
    try:
        assert torch.get_num_threads() == 2  # --threads is applied, as `train`'s is
    finally:
        torch.set_num_threads(1)
    assert rc == 0
    assert "completed" in capsys.readouterr().out
    assert "--threads=2" in load_records([tmp_path / "run" / "records"])[0].command
    for argv, match in [
        (["--algo", "td3", "--env", "MountainCar-v0"], "continuous"),
        (["--algo", "dqn", "--env", "Hopper-v5"], "discrete"),
        (["--algo", "rrs", "--env", "Hopper-v5", "--num-critics", "0"], "num_critics"),
        (["--algo", "rrs", "--env", "Hopper-v5", "--num-critics", "3", "--shifts=0,1"], "shifts has 2 values"),
        (["--algo", "dqn", "--env", "MountainCar-v0", "--shifts=0,1"], "drives one policy"),
        (["--algo", "td3", "--env", "Hopper-v5", "--shifts=0,1"], "one critic pair"),
        (["--algo", "ensemble-td3", "--env", "Hopper-v5", "--shifts=1"], "raw reward"),
        (["--algo", "td3", "--env", "Hopper-v5", "--reward-shift", "1", "--shifts=2"], "give the shifts once"),
        (["--algo", "dqn", "--env", "MountainCar-v0", "--shift", "0,1"], "--shift takes one shift"),
        (["--algo", "dqn", "--env", "MountainCar-v0", "--num-critics", "3"], "no option num_critics"),
        (["--algo", "dqn", "--env", "MountainCar-v0", "--batch-size", "8", "--set", "batch_size=9"], "disagrees"),
        (["--algo", "dqn", "--env", "NoSuchEnv-v0"], "unknown environment id"),
    ]:
        rc, _, err = run_cli(["online", *argv, "--steps", "10", "--out", str(tmp_path / "x")], capsys)
        assert_one_line_error(rc, err, "online", match)


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--algo", "td3", "--seed", "-1"], "seed"),
        (["--algo", "td3", "--eval-every", "-5"], "eval_every"),
        (["--algo", "td3", "--checkpoint-every", "-1"], "checkpoint_every"),
        (["--algo", "td3", "--log-every", "0"], "log_every"),
        (["--algo", "td3", "--threads", "0"], "--threads"),
        (["--algo", "ensemble-td3", "--shift-range", "1.0"], "shift_range applies to rrs"),
        (["--algo", "bootstrapped-td3", "--shift-range", "1.0"], "shift_range applies to rrs"),
        (["--algo", "td3", "--switch-every", "10"], "switch_every applies"),
        (["--algo", "rrs", "--shifts=0,1", "--shift-range", "1.0"], "not both"),
    ],
)
def test_cli_online_bad_values_fail_before_any_work(tmp_path, capsys, argv, match):
    rc, _, err = run_cli(["online", *argv, "--env", "Hopper-v5", "--steps", "10", "--no-progress",
                          "--out", str(tmp_path / "x")], capsys)
    assert_one_line_error(rc, err, "online", match)
    assert not (tmp_path / "x").exists()


def test_online_run_config_validates_schedule_fields():
    for field, value in (("seed", -1), ("eval_every", -5), ("checkpoint_every", -1), ("log_every", 0),
                         ("eval_episodes", 0), ("keep_checkpoints", 0)):
        with pytest.raises(ConfigError, match=field):
            OnlineRunConfig(algo="td3", env_id="Hopper-v5", steps=10, **{field: value})


def test_cli_online_negative_shift_list_parses_without_equals():
    from offshift.cli import build_parser

    args = build_parser().parse_args(["online", "--algo", "rrs", "--env", "Hopper-v5", "--steps", "1", "--out", "o",
                                      "--shifts", "-0.5,0,0.5"])
    assert args.shifts == "-0.5,0,0.5"


def test_trainer_schedule_follows_the_algorithm():
    from offshift.algos.registry import make_config
    from offshift.online import trainer_config

    td = trainer_config(OnlineRunConfig(algo="td3", env_id="Hopper-v5", steps=30_000), make_config("td3"))
    assert (td.steps, td.env_steps_per_step, td.update_after) == (30_000, 1, 25_000)
    cl = make_config("dqn", preset="cleanrl")  # one update per 10 env steps, learning starts at 10k
    t = trainer_config(OnlineRunConfig(algo="dqn", env_id="MountainCar-v0", steps=50_000, eval_every=5000), cl)
    assert (t.steps, t.env_steps_per_step, t.update_after, t.eval_every) == (5000, 10, 1000, 500)
    assert "batch_size" not in {f.name for f in dataclasses.fields(t)}  # the batch size is the algorithm config's
    with pytest.raises(ConfigError, match="multiple of"):
        trainer_config(OnlineRunConfig(algo="dqn", env_id="MountainCar-v0", steps=1005), cl)


def test_buffer_checkpoint_holds_only_the_filled_rows():
    """A checkpoint's size follows the rows filled, not the capacity (a 1M buffer after 10 steps)."""
    import io

    from offshift.buffer import Buffer

    buf = Buffer(200_000, (50,), (2,), num_rewards=3, num_masks=3, seed=1)
    rng = np.random.default_rng(0)
    for _ in range(10):
        buf.add(rng.normal(size=50), rng.normal(size=2), rng.normal(size=3), rng.normal(size=50), False, np.ones(3))
    blob = io.BytesIO()
    torch.save(buf.state_dict(), blob)
    assert blob.tell() < 100_000  # the full storage would be about 80 MB
    blob.seek(0)
    other = Buffer(200_000, (50,), (2,), num_rewards=3, num_masks=3, seed=2)
    other.load_state_dict(torch.load(blob, weights_only=True))
    assert other.size == 10 and other.pos == 10
    for name in ("observations", "actions", "rewards", "next_observations", "terminations", "masks"):
        assert torch.equal(getattr(other, name)[:10], getattr(buf, name)[:10])
    assert torch.equal(other.sample(4).observations, buf.sample(4).observations)  # generator state restored


def test_buffer_rows_go_in_as_torch_would_put_them():
    """On CPU add() writes through numpy views of the buffer's tensors: the same float32 values as
    torch's indexed copy of a float64 row, ints kept, masks too, the ring wrapping, and a copy of
    the buffer writing to its own tensors."""
    import copy

    from offshift.buffer import Buffer

    rng = np.random.default_rng(3)
    rows = [(rng.normal(size=5) * 1e3, rng.normal(size=2), rng.normal(size=3), rng.normal(size=5) * 1e-3,
             bool(i % 3 == 0), (rng.random(3) < 0.5).astype(np.float64)) for i in range(7)]
    buf = Buffer(4, (5,), (2,), num_rewards=3, num_masks=3)
    for row in rows:
        buf.add(*row)
    assert buf.size == 4 and buf.pos == 7 % 4
    for j, (o, a, r, n, t, m) in enumerate(rows[3:]):  # rows 3..6 sit at slots 3, 0, 1, 2
        i = (3 + j) % 4
        for got, want in ((buf.observations, o), (buf.actions, a), (buf.rewards, r), (buf.next_observations, n),
                          (buf.masks, m)):
            assert torch.equal(got[i], torch.as_tensor(want, dtype=torch.float32))
        assert buf.terminations[i] == float(t)
    discrete = Buffer(3, (2,), (), discrete_actions=True)
    discrete.add(np.zeros(2), np.asarray(2, dtype=np.int64), np.ones(1), np.zeros(2), False)
    assert discrete.actions[0].item() == 2 and discrete.actions.dtype == torch.int64
    twin = copy.deepcopy(buf)
    twin.add(*rows[0])
    assert torch.equal(twin.observations[3], torch.as_tensor(rows[0][0], dtype=torch.float32))
    assert torch.equal(buf.observations[3], torch.as_tensor(rows[3][0], dtype=torch.float32))


def test_collector_reward_rows_are_the_relabel_and_stay_so_when_repeated():
    from offshift.online import Collector

    c = Collector("MountainCar-v0", seed=0, scale=2.0, terminal_mode="absorbing", gamma=0.9)
    shifts = (-0.5, 0.0, 3.0)
    for reward, terminal in [(-1.0, False), (-1.0, True), (-1.0, False), (-0.0, False), (0.0, False), (0.3, True)]:
        got = c.reward_row(reward, terminal, shifts)
        want = [shifted_rewards(np.array([reward]), np.array([terminal]), shift=b, scale=2.0,
                                terminal_mode="absorbing", gamma=0.9)[0] for b in shifts]
        assert got.dtype == np.float32 and got.view(np.uint32).tolist() == np.asarray(want, np.float32).view(
            np.uint32).tolist()
        assert not got.flags.writeable  # a kept row cannot be changed by a caller
    # -0.0 and 0.0 compare equal but are two rows: with b = -0.0 only the first stays -0.0
    assert c.reward_row(-0.0, False, (-0.0,)).view(np.uint32)[0] != c.reward_row(0.0, False, (-0.0,)).view(
        np.uint32)[0]


def test_a_budget_that_ends_inside_the_random_warm_up_is_refused(capsys):
    # TD3's paper preset acts at random for its first 25,000 steps (sfujim/TD3 start_timesteps)
    code, _, err = run_cli(["online", "--algo", "td3", "--env", "Hopper-v5", "--steps", "20000", "--out",
                            "/nonexistent/x"], capsys)
    assert code == 2 and "td3.start_steps=25,000" in err and "20,000 env steps" in err
    assert len(err.strip().splitlines()) == 1


def test_a_replay_buffer_that_cannot_fit_in_memory_is_refused_before_allocating(capsys):
    code, _, err = run_cli(["online", "--algo", "dqn", "--env", "MountainCar-v0", "--steps", "100",
                            "--buffer-size", "100000000000", "--out", "/tmp/never-written"], capsys)
    assert code == 2 and "the replay buffer (100,000,000,000 rows" in err and "GiB" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("algo,env_id", [("td3", "Hopper-v5"), ("dqn", "MountainCar-v0")])
def test_a_checkpoint_in_the_older_agent_layout_is_refused_with_a_checkpoint_error(tmp_path, capsys, algo, env_id):
    """Before the shared contract TD3 and DQN wrote flat agent states (total_it / updates, actor_opt / opt,
    noise_gen); resuming one fails with CheckpointError naming the file, never a traceback."""
    base = TINY_DQN if algo == "dqn" else TINY_TD3
    run = OnlineRunConfig(algo=algo, env_id=env_id, steps=40, overrides=base, eval_every=0, eval_episodes=1,
                          checkpoint_every=20, buffer_size=100)
    train_online(run, tmp_path, progress=False)
    _, path = list_checkpoints(tmp_path)[-1]
    state = torch.load(path, weights_only=True)
    new = state["agent"]
    if algo == "td3":
        old = {**new["modules"], "actor_opt": new["optimizers"]["actor"], "critic_opt": new["optimizers"]["critic"],
               "noise_gen": new["generator"], "draw_gen": new["switch_generator"], "total_it": new["num_updates"],
               "driver": new["driver"], "last_switch": new["last_switch"], "last_actor_loss": new["last_actor_loss"]}
    else:
        old = {**new["modules"], "opt": new["optimizers"]["q"], "generator": new["generator"],
               "updates": new["num_updates"], "epsilon": new["epsilon"]}
    torch.save({**state, "agent": old}, path)
    with pytest.raises(CheckpointError, match=f"{path.name}: checkpoint does not fit this run .*older layout"):
        train_online(dataclasses.replace(run, steps=60), tmp_path, progress=False, resume=True)


@pytest.mark.parametrize("algo,values",
                         [("td3", (-5.0,)), ("rrs", (-1.0, 0.0, 2.0)), ("dqn", (-0.5,)), ("rnd", (-1.5,))])
def test_cli_online_shifts_is_the_configs_shifts_for_every_algorithm(algo, values):
    from offshift.algos.registry import make_config
    from offshift.cli import build_parser
    from offshift.commands._shared import canonical_command
    from offshift.commands.online import overrides

    def parse(*flags):
        return build_parser().parse_args(["online", "--algo", algo, "--env", "E-v0", "--steps", "1", "--out", "o",
                                          *flags])

    text = ",".join(f"{b:g}" for b in values)
    args = parse(f"--shifts={text}")
    assert make_config(algo, **overrides(args)).reward_shifts == values
    if len(values) == 1:  # the hidden older spellings take one shift and mean --shifts B
        for alias in ("--shift", "--reward-shift"):
            old = parse(alias, text)
            assert overrides(old) == overrides(args)
            assert canonical_command(old, "online") == canonical_command(args, "online")
