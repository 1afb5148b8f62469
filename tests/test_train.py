"""Trainer: resume ≡ uninterrupted, determinism, non-finite stop, Ctrl-C, checkpoints, online path.

A tiny real agent (vectorized BC actor + TD critic, Adam, its own generator) stands in for
BCQ/CQL so that these tests exercise the harness alone and run in seconds.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import os
import signal
import types
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
import torch

from offshift.algos.registry import AlgorithmSpec
from offshift.buffer import Buffer
from offshift.commands._shared import parse_shifts
from offshift.data.transitions import DatasetMeta, Transitions, episode_starts_from_flags
from offshift.errors import CheckpointError, ConfigError, TrainingError
from offshift.evaluate import EvalSpec
from offshift.nets import VectorizedMLP, expand_members, member_generators, soft_update
from offshift.offline import OfflineRunConfig, train_offline
from offshift.records import RunRecord
from offshift.relabel import shifted_rewards
from offshift.trainer import (
    EpisodeStats,
    Trainer,
    TrainerConfig,
    list_checkpoints,
    load_checkpoint,
)


# -- a tiny agent that honours the Agent protocol -----------------------------------------
@dataclass(frozen=True, kw_only=True)
class TinyConfig:
    hidden: tuple[int, ...] = (16,)
    lr: float = 1e-2
    gamma: float = 0.9
    batch_size: int = 16
    """The Trainer samples this many rows (the batch size is the algorithm config's)."""
    noise: float = 0.1
    nan_at: int = 0
    """Make the critic loss NaN at this update (1-based); 0 = never."""


class TinyAgent:
    def __init__(self, config, spaces, *, members, seed, device, init_offsets=None):
        self.config, self.members, self.num_policies = config, members, members
        self.device = torch.device(device)
        o, a = spaces.obs_dim, spaces.action_dim
        self.max_action = spaces.max_action
        self.actor = VectorizedMLP(o, config.hidden, a, members,
                                   member_generators(seed, members, shared=True, stream=0))
        self.critic = VectorizedMLP(o + a, config.hidden, 1, members,
                                    member_generators(seed, members, shared=True, stream=1))
        if init_offsets is not None:
            self.critic.add_output_bias(init_offsets)
        self.critic_target = copy.deepcopy(self.critic)
        for mod in (self.actor, self.critic, self.critic_target):
            mod.to(self.device)
        self.optimizer = torch.optim.Adam([*self.actor.parameters(), *self.critic.parameters()], lr=config.lr)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed * 7 + 3)
        self.updates = 0

    def update(self, batch):
        m, cfg = self.members, self.config
        obs = expand_members(batch.observations, m)  # [M, B, O]
        act = expand_members(batch.actions, m)  # [M, B, A]
        noise = cfg.noise * torch.randn(batch.actions.shape, generator=self.generator, device=self.device)
        pred = self.max_action * torch.tanh(self.actor(obs))
        actor_loss = ((pred - (act + noise)) ** 2).mean(dim=(1, 2))  # [M]
        q = self.critic(torch.cat([obs, act], -1)).squeeze(-1)  # [M, B]
        with torch.no_grad():
            nobs = expand_members(batch.next_observations, m)
            na = self.max_action * torch.tanh(self.actor(nobs))
            qn = self.critic_target(torch.cat([nobs, na], -1)).squeeze(-1)
            y = batch.rewards.T + cfg.gamma * (1.0 - batch.terminations) * qn  # [M, B]
        critic_loss = ((q - y) ** 2).mean(dim=1)  # [M]
        self.updates += 1
        if self.updates == cfg.nan_at:
            critic_loss = critic_loss * float("nan")
        self.optimizer.zero_grad()
        (actor_loss + critic_loss).sum().backward()
        self.optimizer.step()
        soft_update(self.critic_target, self.critic, 0.1)
        return {"actor_loss": actor_loss.detach(), "critic_loss": critic_loss.detach(), "q_mean": q.detach().mean()}

    @torch.no_grad()
    def act(self, observations, *, explore=False):
        return self.max_action * torch.tanh(self.actor(observations.reshape(*observations.shape[:2], -1)))

    def q_values(self, obs, act):
        return self.critic(torch.cat([obs, act], -1)).squeeze(-1)

    def state_dict(self):
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "updates": self.updates,
        }

    def load_state_dict(self, state):
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.updates = int(state["updates"])


MAKE_CALLS: list[dict] = []


def make_tiny(config, spaces, *, members, seed, device, init_offsets=None):
    MAKE_CALLS.append({"members": members, "seed": seed, "init_offsets": init_offsets})
    return TinyAgent(config, spaces, members=members, seed=seed, device=device, init_offsets=init_offsets)


TINY = AlgorithmSpec(
    name="tiny", kind="offline", action_space="continuous",
    module=types.SimpleNamespace(__name__="tiny", Config=TinyConfig, PRESETS={"paper": {}, "small": {"hidden": (8,)}},
                                 make=make_tiny),
)


# -- data -------------------------------------------------------------------------------
def pendulum_data(episodes=4, length=30, seed=0, *, terminate_last=False) -> Transitions:
    """Random-action Pendulum-v1 transitions, episodes truncated at ``length``."""
    env = gym.make("Pendulum-v1", max_episode_steps=length)
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminations", "truncations")}
    for e in range(episodes):
        obs, _ = env.reset(seed=seed * 100 + e)
        for t in range(length):
            a = rng.uniform(-2, 2, size=(1,)).astype(np.float32)
            nobs, r, term, trunc, _ = env.step(a)
            last = t == length - 1
            for k, v in zip(cols, (obs, a, r, nobs, bool(terminate_last and last), bool(trunc and not terminate_last))):
                cols[k].append(v)
            obs = nobs
    arr = {k: np.asarray(v) for k, v in cols.items()}
    arr["observations"] = arr["observations"].astype(np.float32)
    arr["next_observations"] = arr["next_observations"].astype(np.float32)
    arr["rewards"] = arr["rewards"].astype(np.float32)
    arr["terminations"] = arr["terminations"].astype(bool)
    arr["truncations"] = arr["truncations"].astype(bool)
    return Transitions.validated(
        **arr,
        episode_starts=episode_starts_from_flags(arr["terminations"], arr["truncations"]),
        meta=DatasetMeta(dataset_id="test/pendulum-random-v0", env_id="Pendulum-v1", source="<test>"),
    )


@pytest.fixture(scope="module")
def data():
    return pendulum_data()


def run_config(steps=40, shifts=(0.0,), **kw) -> OfflineRunConfig:
    tkw = dict(steps=steps, seed=1, eval_every=20, eval_episodes=2, checkpoint_every=10, log_every=5)
    tkw.update(kw.pop("trainer", {}))
    return OfflineRunConfig(
        algo="tiny",
        dataset="<test>",
        trainer=TrainerConfig(**tkw),
        shifts=shifts,
        max_episode_steps=15,
        **kw,
    )


def train(data, out, config, **kw):
    return train_offline(config, out, data=data, spec=TINY, progress=False, **kw)


def agent_state(out, step):
    path = [p for s, p in list_checkpoints(out) if s == step][0]
    return torch.load(path, weights_only=True)["agent"]


def assert_same_tensors(a, b):
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same_tensors(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same_tensors(x, y)
    else:
        assert a == b


# -- tests ------------------------------------------------------------------------------
def test_offline_run_writes_one_record_per_member(data, tmp_path):
    recs = train(data, tmp_path / "run", run_config(shifts=(0.0, 8.0)))
    assert [r.shift for r in recs] == [0.0, 8.0]
    assert all(r.status == "completed" and r.steps_done == 40 and r.members == 2 for r in recs)
    assert recs[0].group_key == recs[1].group_key and recs[0].run_key != recs[1].run_key
    assert [p.step for p in recs[0].curve] == [20, 40] and recs[0].final == recs[0].curve[-1]
    assert recs[0].best == max(recs[0].curve, key=lambda p: p.mean_return)
    assert recs[0].references is None and recs[0].final_score is None  # Pendulum: no references
    assert recs[0].dataset.checksum == data.checksum() and recs[0].dataset.transitions == len(data)
    assert recs[0].updates_per_s > 0 and recs[0].wall_time_s > 0
    assert recs[0].code.version and recs[0].packages["torch"]
    assert len(recs[0].eval_seeds) == 2 and all(len(p.returns) == 2 for p in recs[0].curve)
    assert all(np.isfinite(p.mean_return) for r in recs for p in r.curve)
    for r in recs:  # what is on disk is what was returned
        files = sorted((tmp_path / "run" / "records").glob("*.json"))
        assert RunRecord.load(files[r.policy_index]) == r
    # a member's run_key is the single run's: a sweep may skip either
    single = train(data, tmp_path / "single", run_config(shifts=(8.0,)))
    assert single[0].run_key == recs[1].run_key and single[0].group_key != recs[1].group_key
    # logs
    with open(tmp_path / "run" / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [5, 10, 15, 20, 25, 30, 35, 40]
    assert {"actor_loss/m0", "actor_loss/m1", "critic_loss/mean", "q_mean", "updates_per_s"} <= set(rows[0])
    with open(tmp_path / "run" / "eval.csv") as f:
        assert [(r["step"], r["policy"]) for r in csv.DictReader(f)] == [("20", "0"), ("20", "1"), ("40", "0"),
                                                                         ("40", "1")]
    assert [s for s, _ in list_checkpoints(tmp_path / "run")] == [30, 40]  # keep_checkpoints=2


def test_same_seed_same_numbers_and_logging_rate_is_irrelevant(data, tmp_path):
    a = train(data, tmp_path / "a", run_config(shifts=(0.0, -1.0)))
    b = train(data, tmp_path / "b", run_config(shifts=(0.0, -1.0), trainer={"log_every": 3, "checkpoint_every": 7}))
    strip = lambda r: {k: v for k, v in r.numbers().items() if k != "trainer_config"}  # noqa: E731
    assert [strip(r) for r in a] == [strip(r) for r in b]
    assert a[0].run_key == b[0].run_key  # bookkeeping rates are not part of the key
    assert_same_tensors(agent_state(tmp_path / "a", 40), agent_state(tmp_path / "b", 40))
    c = train(data, tmp_path / "c", run_config(shifts=(0.0, -1.0), trainer={"seed": 2}))
    assert [r.curve for r in c] != [r.curve for r in a]


def test_resume_after_crash_equals_uninterrupted(data, tmp_path):
    full = train(data, tmp_path / "full", run_config(shifts=(0.0, 2.0)))

    def crash(step):
        if step == 27:
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        train(data, tmp_path / "crash", run_config(shifts=(0.0, 2.0)), on_step=crash)
    failed = RunRecord.load(tmp_path / "crash" / "records" / "00_b+0.json")
    assert failed.status == "failed" and "boom" in failed.error and failed.steps_done == 27
    assert [s for s, _ in list_checkpoints(tmp_path / "crash")] == [10, 20]
    with pytest.raises(ConfigError, match="--resume"):
        train(data, tmp_path / "crash", run_config(shifts=(0.0, 2.0)))
    resumed = train(data, tmp_path / "crash", run_config(shifts=(0.0, 2.0)), resume=True)
    assert [r.numbers() for r in resumed] == [r.numbers() for r in full]
    assert_same_tensors(agent_state(tmp_path / "crash", 40), agent_state(tmp_path / "full", 40))
    with open(tmp_path / "crash" / "log.csv") as f:  # rows logged after the checkpoint were replaced, not doubled
        assert [int(r["step"]) for r in csv.DictReader(f)] == [5, 10, 15, 20, 25, 30, 35, 40]
    # resuming a completed run changes nothing
    again = train(data, tmp_path / "crash", run_config(shifts=(0.0, 2.0)), resume=True)
    assert [r.numbers() for r in again] == [r.numbers() for r in full]


def test_ctrl_c_leaves_a_checkpoint_and_an_interrupted_record(data, tmp_path):
    full = train(data, tmp_path / "full", run_config())

    def ctrl_c(step):
        if step == 13:
            os.kill(os.getpid(), signal.SIGINT)

    before = signal.getsignal(signal.SIGINT)  # SIG_IGN when the suite runs under nohup or `cmd &`
    with pytest.raises(KeyboardInterrupt):
        train(data, tmp_path / "int", run_config(), on_step=ctrl_c)
    rec = RunRecord.load(tmp_path / "int" / "records" / "00_b+0.json")
    assert rec.status == "interrupted" and rec.steps_done == 13 and rec.final is None
    assert [s for s, _ in list_checkpoints(tmp_path / "int")][-1] == 13
    assert signal.getsignal(signal.SIGINT) is before  # the caller's handler restored
    resumed = train(data, tmp_path / "int", run_config(), resume=True)
    assert [r.numbers() for r in resumed] == [r.numbers() for r in full]
    assert_same_tensors(agent_state(tmp_path / "int", 40), agent_state(tmp_path / "full", 40))


def test_nonfinite_loss_stops_keeps_last_good_checkpoint(data, tmp_path):
    cfg = run_config(overrides={"nan_at": 17})
    with pytest.raises(TrainingError, match="critic_loss") as info:
        train(data, tmp_path / "nan", cfg)
    assert "last good checkpoint: step 10" in str(info.value)
    rec = RunRecord.load(tmp_path / "nan" / "records" / "00_b+0.json")
    assert rec.status == "failed" and "critic_loss" in rec.error and rec.steps_done == 20 and rec.final is None
    ckpts = list_checkpoints(tmp_path / "nan")
    assert [s for s, _ in ckpts] == [10]
    state = torch.load(ckpts[-1][1], weights_only=True)
    assert all(torch.isfinite(v).all() for v in state["agent"]["actor"].values())


def test_checkpoint_of_another_config_is_refused(data, tmp_path):
    train(data, tmp_path / "run", run_config(steps=20))
    with pytest.raises(CheckpointError, match="another configuration"):
        train(data, tmp_path / "run", run_config(steps=20, shifts=(1.0,)), resume=True)
    with pytest.raises(CheckpointError, match="another configuration"):
        train(data, tmp_path / "run", run_config(steps=20, overrides={"lr": 0.5}), resume=True)
    path = list_checkpoints(tmp_path / "run")[-1][1]
    path.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not a loadable checkpoint"):
        load_checkpoint(path, key="x", device=torch.device("cpu"))


def test_shift_via_init_passes_offsets_and_raw_rewards(data, tmp_path, monkeypatch):
    built = []
    real = Buffer.from_transitions

    def capture(*a, **kw):
        built.append(real(*a, **kw))
        return built[-1]

    monkeypatch.setattr(Buffer, "from_transitions", staticmethod(capture))
    term = pendulum_data(terminate_last=True)
    MAKE_CALLS.clear()
    cfg = dict(steps=5, shifts=(0.0, 8.0), terminal_mode="absorbing", trainer={"eval_every": 0, "checkpoint_every": 0})
    train(term, tmp_path / "init", run_config(shift_via="init", **cfg))
    train(term, tmp_path / "relabel", run_config(shift_via="relabel", **cfg))
    offsets = MAKE_CALLS[0]["init_offsets"]
    assert offsets.tolist() == pytest.approx([0.0, -8.0 / (1 - 0.9)])
    assert MAKE_CALLS[1]["init_offsets"] is None
    raw = torch.as_tensor(term.rewards)
    assert torch.equal(built[0].rewards[:, 0], raw) and torch.equal(built[0].rewards[:, 1], raw)
    expect = shifted_rewards(term.rewards, term.terminations, shift=8.0, terminal_mode="absorbing", gamma=0.9)
    assert torch.equal(built[1].rewards[:, 1], torch.as_tensor(expect))
    assert built[1].rewards[term.terminations, 1][0].item() == pytest.approx(term.rewards[term.terminations][0] + 80.0)
    with pytest.raises(ConfigError, match="absorbing"):
        run_config(shift_via="init", shifts=(8.0,))


def test_plain_and_absorbing_members_of_one_run_reproduce_the_single_mode_runs(tmp_path):
    """Per-member terminal modes: each member trains its single-mode run, key and numbers alike."""
    term = pendulum_data(terminate_last=True)
    mixed = train(term, tmp_path / "mixed", run_config(shifts=(0.0, 8.0, 8.0),
                                                      terminal_mode=("plain", "plain", "absorbing")))
    assert [(r.shift, r.terminal_mode) for r in mixed] == [(0.0, "plain"), (8.0, "plain"), (8.0, "absorbing")]
    assert len({r.group_key for r in mixed}) == 1 and len({r.run_key for r in mixed}) == 3
    plain = train(term, tmp_path / "plain", run_config(shifts=(0.0, 8.0)))
    absorbing = train(term, tmp_path / "absorbing", run_config(shifts=(8.0,), terminal_mode="absorbing"))
    strip = lambda r: {k: v for k, v in r.numbers().items() if k not in ("trainer_config", "members")}  # noqa: E731
    for got, want in zip(mixed, [*plain, *absorbing], strict=True):
        assert got.run_key == want.run_key
        assert [p.mean_return for p in got.curve] == pytest.approx([p.mean_return for p in want.curve], rel=1e-5)
        assert strip(got).keys() == strip(want).keys()
    # the critics: member m of the mixed run is member m of its single-mode run, and the absorbing
    # member (other rewards at terminations) differs from the plain one of the same shift
    critic = lambda out: agent_state(out, 40)["critic"]  # noqa: E731
    got, plain_c, abs_c = critic(tmp_path / "mixed"), critic(tmp_path / "plain"), critic(tmp_path / "absorbing")
    for name, w in got.items():
        torch.testing.assert_close(w[:2], plain_c[name], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(w[2:], abs_c[name], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(got["layers.0.weight"][1], got["layers.0.weight"][2])
    # one mode for every member is the single-mode run itself (same group key as before)
    same = run_config(shifts=(0.0, 8.0), terminal_mode=("plain", "plain"))
    assert same.terminal_mode == "plain"
    with pytest.raises(ConfigError, match="2 modes for 3 shifts"):
        run_config(shifts=(0.0, 1.0, 8.0), terminal_mode=("plain", "absorbing"))
    with pytest.raises(ConfigError, match="twice"):
        run_config(shifts=(8.0, 8.0), terminal_mode=("absorbing", "absorbing"))
    with pytest.raises(ConfigError, match="terminal_mode"):
        run_config(shifts=(0.0, 8.0), terminal_mode=("plain", "sticky"))
    with pytest.raises(ConfigError, match="absorbing"):
        run_config(shifts=(0.0, 8.0), terminal_mode=("plain", "absorbing"), shift_via="init")


def test_dataset_env_mismatch_and_discrete_data_are_config_errors(data, tmp_path):
    with pytest.raises(ConfigError, match="observations have shape"):
        train(data, tmp_path / "x", run_config(env_id="MountainCarContinuous-v0"))
    wide = data.replace(actions=data.actions * 3.0)  # Pendulum's bounds are [-2, 2]
    with pytest.raises(ConfigError, match="outside the env's bounds"):
        train(wide, tmp_path / "y", run_config())
    discrete = data.replace(actions=np.zeros(len(data), dtype=np.int64))
    with pytest.raises(ConfigError, match="discrete actions"):
        train(discrete, tmp_path / "z", run_config())
    with pytest.raises(ConfigError, match="no environment"):
        train(data.replace(meta=DatasetMeta()), tmp_path / "w", run_config())
    with pytest.raises(ConfigError, match="preset"):
        train(data, tmp_path / "v", run_config(preset="huge"))
    with pytest.raises(ConfigError, match="field"):
        train(data, tmp_path / "u", run_config(overrides={"no_such_field": 1}))


def test_bad_trainer_and_shift_values():
    with pytest.raises(ConfigError, match="steps"):
        TrainerConfig(steps=0)
    with pytest.raises(ConfigError, match="device"):
        TrainerConfig(steps=1, device="tpu")
    assert parse_shifts("0, 1,8,-8,2.5") == (0.0, 1.0, 8.0, -8.0, 2.5)
    for bad in ("0,,1", "a", "1;2", "nan", ""):
        with pytest.raises(ConfigError, match="--shifts"):
            parse_shifts(bad)
    with pytest.raises(ConfigError, match="terminal_mode"):
        run_config(terminal_mode="sticky")
    with pytest.raises(ConfigError, match="scale"):
        run_config(scale=0.0)


# -- the online path: a collector feeding the buffer ------------------------------------
class PendulumCollector:
    """Collector protocol on Pendulum: policy 0 plus seeded noise; env state checkpointed."""

    def __init__(self, shifts, seed, *, limit=12):
        from gymnasium.envs.classic_control import PendulumEnv
        from gymnasium.wrappers import TimeLimit

        self.env = TimeLimit(PendulumEnv(), max_episode_steps=limit)
        self.obs, _ = self.env.reset(seed=seed)
        self.shifts = np.asarray(shifts, dtype=np.float64)
        self.g = torch.Generator()
        self.g.manual_seed(seed)
        self.ret, self.len = 0.0, 0

    def collect(self, agent, buffer, steps):
        finished = []
        for _ in range(steps):
            o = torch.as_tensor(self.obs, dtype=torch.float32).reshape(1, 1, -1).expand(agent.num_policies, 1, -1)
            a = agent.act(o, explore=True)[0, 0] + 0.3 * torch.randn(1, generator=self.g)
            a = a.clamp(-2.0, 2.0).numpy()
            nobs, r, term, trunc, _ = self.env.step(a)
            buffer.add(self.obs, a, (r + self.shifts).astype(np.float32), nobs, term)
            self.ret, self.len = self.ret + float(r), self.len + 1
            if term or trunc:
                finished.append(EpisodeStats(episode_return=self.ret, length=self.len))
                self.obs, _ = self.env.reset()
                self.ret, self.len = 0.0, 0
            else:
                self.obs = nobs
        return finished

    def state_dict(self):
        u = self.env.unwrapped
        return {
            "obs": torch.as_tensor(self.obs),
            "env_state": torch.as_tensor(u.state),
            "elapsed": self.env._elapsed_steps,
            "np_random": u.np_random.bit_generator.state,
            "g": self.g.get_state(),
            "ret": self.ret,
            "len": self.len,
        }

    def load_state_dict(self, s):
        u = self.env.unwrapped
        self.obs = s["obs"].numpy()
        u.state = s["env_state"].numpy()
        self.env._elapsed_steps = int(s["elapsed"])
        u.np_random.bit_generator.state = s["np_random"]
        self.g.set_state(s["g"])
        self.ret, self.len = float(s["ret"]), int(s["len"])


def run_online(out, *, on_step=None, resume=False, steps=30):
    from offshift.algos.registry import Spaces

    shifts = (0.0, -0.5)
    env = gym.make("Pendulum-v1")
    spaces = Spaces.from_gym(env.observation_space, env.action_space)
    agent = make_tiny(TinyConfig(), spaces, members=2, seed=4, device="cpu")
    agent.num_policies = 1  # one behaviour policy, two shifted critics (RRS-like)
    agent.act = (lambda act: (lambda o, explore=False: act(o.expand(2, *o.shape[1:]), explore=explore)[:1]))(agent.act)
    buffer = Buffer(500, (3,), (1,), num_rewards=2, seed=9)
    cfg = TrainerConfig(steps=steps, batch_size=8, seed=4, eval_every=15, eval_episodes=2, checkpoint_every=10,
                        log_every=5, update_after=5)
    template = RunRecord(run_key="online-test", group_key="online-test", algorithm="tiny-online", kind="online",
                         env_id="Pendulum-v1", shift=None, shifts=shifts)
    trainer = Trainer(agent, buffer, cfg, eval_spec=EvalSpec(env="Pendulum-v1", max_episode_steps=10),
                      records=[template], out_dir=out, checkpoint_key="online-test",
                      collector=PendulumCollector(shifts, seed=4), progress=False, on_step=on_step)
    return trainer.run(resume=resume)


def test_online_collector_path_and_exact_resume(tmp_path):
    full = run_online(tmp_path / "full")
    rec = full[0]
    assert rec.env_steps == 30 and rec.steps_done == 30 and rec.status == "completed"
    assert [e.step for e in rec.train_episodes] == [12, 24] and all(e.length == 12 for e in rec.train_episodes)
    assert [p.step for p in rec.curve] == [15, 30]
    ckpt = torch.load(list_checkpoints(tmp_path / "full")[-1][1], weights_only=True)
    assert ckpt["buffer"]["size"] == 30 and "data" in ckpt["buffer"]  # online: contents are checkpointed

    def crash(step):
        if step == 17:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        run_online(tmp_path / "crash", on_step=crash)
    resumed = run_online(tmp_path / "crash", resume=True)
    assert resumed[0].numbers() == rec.numbers()
    assert_same_tensors(agent_state(tmp_path / "crash", 30), agent_state(tmp_path / "full", 30))
    with open(tmp_path / "crash" / "episodes.csv") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [12, 24]


def test_trainer_config_hash_fields():
    cfg = TrainerConfig(steps=10)
    d = cfg.numbers_dict(batch_size=32)
    assert "log_every" not in d and "checkpoint_every" not in d and d["steps"] == 10
    # the hash covers the batch size the run samples, which the algorithm config owns
    assert "batch_size" not in {f.name for f in dataclasses.fields(TrainerConfig)} and d["batch_size"] == 32
    fields = {f.name for f in dataclasses.fields(TrainerConfig)}
    assert set(d) | set(TrainerConfig.BOOKKEEPING) == fields | {"batch_size"}


def test_trainer_batch_size_is_the_runners_and_a_hand_driven_one_may_not_disagree(tmp_path):
    from offshift.trainer import _one_batch_size

    assert _one_batch_size(64, None) == 64 and _one_batch_size(None, 8) == 8 and _one_batch_size(8, 8) == 8
    assert TrainerConfig(steps=1, batch_size=8).hand_batch_size == 8 and TrainerConfig(steps=1).hand_batch_size is None
    with pytest.raises(ConfigError, match="disagrees"):
        _one_batch_size(64, 8)
    with pytest.raises(ConfigError, match="needs a batch size"):
        _one_batch_size(None, None)
    with pytest.raises(ConfigError, match="batch_size"):
        TrainerConfig(steps=1, batch_size=0)


def test_resume_with_more_steps_extends_the_run_exactly(data, tmp_path):
    full = train(data, tmp_path / "full", run_config(steps=40))
    short = train(data, tmp_path / "ext", run_config(steps=20))
    assert short[0].status == "completed" and short[0].steps_done == 20
    extended = train(data, tmp_path / "ext", run_config(steps=40), resume=True)
    assert [r.numbers() for r in extended] == [r.numbers() for r in full]
    assert_same_tensors(agent_state(tmp_path / "ext", 40), agent_state(tmp_path / "full", 40))
    with pytest.raises(CheckpointError, match="past this run's --steps 30"):
        train(data, tmp_path / "ext", run_config(steps=30), resume=True)


def test_evaluation_depends_on_the_parameters_not_on_earlier_evaluations(data, tmp_path):
    """BCQ's act() draws its candidates from ``act_generator``, and an evaluation calls act() until
    the longest episode of *any* policy ends. Were the draws carried over, member m's later scores
    would depend on the other members' episode lengths (the b = 0 member of a plain and of an
    absorbing sweep, bit-identical in training, scored differently from the second evaluation
    on). Every evaluation starts from the act-noise state that training left."""
    nets = dict(actor_hidden=(8,), critic_hidden=(8,), vae_hidden=(8,), num_sampled_actions=2, num_eval_actions=4,
                batch_size=16)

    def run(out, eval_every):
        trainer = {"eval_every": eval_every, "checkpoint_every": 0, "log_every": 3}
        config = dataclasses.replace(run_config(steps=6, trainer=trainer), algo="bcq", overrides=nets)
        return train_offline(config, out, data=data, progress=False)

    every, last = run(tmp_path / "every", 2), run(tmp_path / "last", 0)
    assert [p.step for p in every[0].curve] == [2, 4, 6] and [p.step for p in last[0].curve] == [6]
    assert every[0].final == last[0].final
    assert_same_tensors(agent_state(tmp_path / "every", 6), agent_state(tmp_path / "last", 6))
