"""DQN and DQN+RND: configs, targets, the bonus, gradient hygiene, sweeps, determinism."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from offshift.algos import dqn
from offshift.algos.registry import Spaces, make_config
from offshift.buffer import Batch
from offshift.errors import ConfigError

from offline_utils import assert_states_close, assert_states_equal

SPACES = Spaces(obs_shape=(4,), discrete=True, action_dim=3)
SMALL_RND = dict(rnd_hidden=(32, 32, 32), rnd_out=16)


def agent(name="dqn", seed=0, **kw):
    extra = SMALL_RND if name == "rnd" else {}
    return dqn.make(make_config(name, **{**extra, **kw}), SPACES, seed=seed)


def target(a, b, bonus=None):
    """``a.td_target`` on a Batch: its reward columns ``[M, B]``, next observations and ``1 - terminations``."""
    return a.td_target(b.rewards.T, b.next_observations, 1.0 - b.terminations, bonus)


def batch(M=1, B=32, seed=0, terminal=0.25):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        observations=torch.randn(B, 4, generator=g),
        actions=torch.randint(0, 3, (B,), generator=g),
        rewards=torch.randn(B, M, generator=g),
        next_observations=torch.randn(B, 4, generator=g),
        terminations=(torch.rand(B, generator=g) < terminal).float(),
    )


def test_defaults():
    c = dqn.Config()
    assert c.hidden == (64,) and c.lr == 1e-3  # release QNet in->64->out; paper appendix C
    assert c.rnd_hidden == (512, 512) and c.rnd_out == 512 and c.rnd_lr == 1e-4  # release RND.py NN
    assert (c.rnd_input, c.rnd_bonus_timing, c.rnd_optimizer, c.minigrid_obs) == ("current", "insert", "release", "raw")
    assert make_config("rnd").rnd and not make_config("dqn").rnd
    assert make_config("rnd", shifts=(-1.5,)).reward_shifts == (-1.5,)
    assert make_config("rnd", shift=-1.5) == make_config("rnd", shifts=(-1.5,))  # the older spelling of one shift
    a = agent()
    assert len(a.q.layers) == 2  # fc1, fc2 of the release's QNet


def test_epsilon_schedules():
    c = dqn.Config()
    assert c.epsilon(0) == pytest.approx(0.05 + 0.85 * math.exp(-1 / 200))  # the release counts the first step as 1
    assert c.epsilon(199) == pytest.approx(0.05 + 0.85 / math.e)
    assert c.epsilon(10**6) == pytest.approx(0.05)
    cl = make_config("dqn", preset="cleanrl")
    assert cl.epsilon(0) == 1.0 and cl.epsilon(125_000) == pytest.approx(0.525) and cl.epsilon(10**6) == 0.05


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(shifts=()), "shifts"),
        (dict(shifts=(float("nan"),)), "shifts"),
        (dict(loss="l1"), "loss"),
        (dict(eps_schedule="cosine"), "eps_schedule"),
        (dict(rnd_input="both"), "rnd_input"),
        (dict(tau=0.0), "tau"),
        (dict(hidden=(0,)), "hidden"),
        (dict(eps_start=1.5), "eps_start"),
        (dict(compile="yes"), "compile must be a bool"),
    ],
)
def test_bad_configs(kw, match):
    with pytest.raises(ConfigError, match=match):
        dqn.Config(**kw)


def test_make_rejects_continuous_spaces():
    cont = Spaces(obs_shape=(3,), discrete=False, action_dim=2, action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    with pytest.raises(ConfigError, match="discrete"):
        dqn.make(dqn.Config(), cont)
    with pytest.raises(ConfigError, match="members"):
        dqn.make(dqn.Config(), SPACES, members=2)


def test_td_target_terminal_and_bootstrap():
    a = agent()
    b = batch(terminal=0.0)
    with torch.no_grad():
        q_next = a.q_target(b.next_observations[None]).max(-1).values[0]
    torch.testing.assert_close(target(a, b)[0], b.rewards[:, 0] + 0.98 * q_next)
    t = Batch(b.observations, b.actions, b.rewards, b.next_observations, torch.ones(32))
    torch.testing.assert_close(target(a, t)[0], b.rewards[:, 0])


def test_rnd_bonus_enters_the_target_at_sample_time():
    a = agent("rnd", rnd_bonus_timing="sample", rnd_input="next", rnd_optimizer="corrected")
    b = batch()
    bonus = a.bonus(b.next_observations)  # the current predictor's error, per row
    assert bonus.shape == (32,) and (bonus >= 0).all() and (bonus <= 1.0).all()
    expected_y = target(a, b, bonus)
    torch.testing.assert_close(expected_y - target(a, b), bonus[None].expand(1, 32))
    m = a.update(b)
    torch.testing.assert_close(m["target_mean"], expected_y.mean(-1))
    torch.testing.assert_close(m["bonus"], bonus.mean())
    # the bonus of the same transitions falls as the predictor learns them: recomputed, not stored
    for _ in range(100):
        a.update(b)
    assert a.bonus(b.next_observations).mean() < 0.7 * bonus.mean()


def test_rnd_input_current_state():
    a = agent("rnd", rnd_input="current", rnd_bonus_timing="sample")
    b = batch()
    bonus = a.bonus(b.observations)
    m = a.update(b)
    torch.testing.assert_close(m["bonus"], bonus.mean())


def test_release_rnd_bonus_is_taken_at_insert_and_not_added_again():
    a = agent("rnd")  # the release: insert timing, current state
    b = batch()
    s, s2 = b.observations[3], b.next_observations[3]
    torch.testing.assert_close(torch.tensor(a.insert_bonus(s, s2)), a.bonus(s[None])[0])
    assert agent("dqn").insert_bonus(s, s2) == 0.0
    assert agent("rnd", rnd_bonus_timing="sample").insert_bonus(s, s2) == 0.0
    y = target(a, b)  # the stored rewards already hold the bonus: the target adds nothing
    m = a.update(b)
    torch.testing.assert_close(m["target_mean"], y.mean(-1))


def test_rnd_bonus_is_clipped():
    a = agent("rnd", rnd_bonus_clip=1e-6)
    b = batch()
    assert a.rnd_error(b.next_observations).min() > 1e-6
    assert (a.bonus(b.next_observations) == 1e-6).all()


def test_rnd_softmax_option():
    a = agent("rnd", rnd_softmax=True)
    m = a.update(batch())
    assert all(torch.isfinite(v).all() for v in m.values())
    b = agent("rnd")
    assert a.bonus(batch().next_observations).mean() < b.bonus(batch().next_observations).mean()


def test_release_predictor_gradients_accumulate():
    a = agent("rnd")  # rnd_optimizer="release": RND.update never calls zero_grad
    b0, b1 = batch(seed=0), batch(seed=1)
    fresh = agent("rnd")
    g0 = torch.autograd.grad(fresh.rnd_error(b0.observations).sum(), list(fresh.rnd_predictor.parameters()))
    a.update(b0)
    state = copy.deepcopy(a.state_dict())
    fresh.load_state_dict(state)
    g1 = torch.autograd.grad(fresh.rnd_error(b1.observations).sum(), list(fresh.rnd_predictor.parameters()))
    a.update(b1)
    for p, x, y in zip(a.rnd_predictor.parameters(), g0, g1):
        torch.testing.assert_close(p.grad, x + y)  # the sum of both steps' gradients
    # the accumulated gradient is part of the checkpoint: a resumed run steps on the same sum
    c = agent("rnd", seed=9)
    c.load_state_dict(copy.deepcopy(a.state_dict()))
    ma, mc = a.update(batch(seed=2)), c.update(batch(seed=2))
    for k in ma:
        assert torch.equal(ma[k], mc[k])


def test_corrected_predictor_gradients_are_cleared_every_step():
    a = agent("rnd", rnd_optimizer="corrected", rnd_input="next")
    a.update(batch(seed=0))
    state = copy.deepcopy(a.state_dict())
    a.update(batch(seed=1))
    accumulated = [p.grad.clone() for p in a.rnd_predictor.parameters()]
    fresh = agent("rnd", seed=5, rnd_optimizer="corrected", rnd_input="next")
    fresh.load_state_dict(state)
    err = fresh.rnd_error(batch(seed=1).next_observations).sum()
    grads = torch.autograd.grad(err, list(fresh.rnd_predictor.parameters()))
    for g_step, g_fresh in zip(accumulated, grads):
        torch.testing.assert_close(g_step, g_fresh)  # only this step's gradient, nothing carried over


@pytest.mark.parametrize("name", ["dqn", "rnd"])
def test_one_update_changes_every_trained_parameter(name):
    a = agent(name)
    nets = {"q": a.q} | ({"pred": a.rnd_predictor} if name == "rnd" else {})
    before = {f"{k}.{n}": p.detach().clone() for k, net in nets.items() for n, p in net.named_parameters()}
    fixed = [p.detach().clone() for p in a.rnd_target.parameters()] if name == "rnd" else []
    target_before = [p.detach().clone() for p in a.q_target.parameters()]
    a.update(batch())
    for k, net in nets.items():
        for n, p in net.named_parameters():
            assert (p.detach() != before[f"{k}.{n}"]).any(), f"{k}.{n} unchanged"
    for p0, p in zip(target_before, a.q_target.parameters()):
        assert (p0 != p).any()  # Polyak 0.05 after every update
    for p0, p in zip(fixed, a.rnd_target.parameters() if name == "rnd" else []):
        assert torch.equal(p0, p)  # the random target network never trains


def test_hard_target_update_period():
    a = agent("dqn", tau=1.0, target_update_period=3)
    for i in range(2):
        a.update(batch(seed=i))
    assert not all(torch.equal(p, q) for p, q in zip(a.q.parameters(), a.q_target.parameters()))
    a.update(batch(seed=2))
    assert all(torch.equal(p, q) for p, q in zip(a.q.parameters(), a.q_target.parameters()))


def test_sweep_member_reproduces_the_single_run():
    shifts = (-1.0, 0.0, 0.5)
    sweep = agent("dqn", shifts=shifts, seed=2)
    singles = [agent("dqn", shifts=(b,), seed=2) for b in shifts]
    for i in range(5):
        raw = batch(seed=i)
        cols = raw.rewards + torch.tensor(shifts)[None]  # column m = r + b_m, as the collector writes
        sweep.update(Batch(raw.observations, raw.actions, cols, raw.next_observations, raw.terminations))
        for m, s in enumerate(singles):
            s.update(Batch(raw.observations, raw.actions, cols[:, m : m + 1], raw.next_observations, raw.terminations))
    obs = torch.randn(6, 4)
    q_sweep = sweep.q(obs.expand(3, -1, -1))
    for m, s in enumerate(singles):
        torch.testing.assert_close(q_sweep[m], s.q(obs[None])[0], rtol=1e-5, atol=1e-6)


def test_act_and_explore():
    a = agent()
    obs = torch.randn(1, 10, 4)
    greedy = a.act(obs)
    assert greedy.shape == (1, 10) and greedy.dtype == torch.int64
    assert torch.equal(greedy, a.q(obs).argmax(-1))
    a.epsilon = 0.0
    assert torch.equal(a.act(obs, explore=True), greedy)
    e = a.explore(obs[0, 0], step=10**6)  # epsilon -> 0.05
    assert e.shape == () and 0 <= int(e) < 3 and a.epsilon == pytest.approx(0.05)
    a.epsilon = 1.0
    draws = torch.stack([a.act(obs, explore=True) for _ in range(50)])
    assert set(draws.unique().tolist()) == {0, 1, 2}


@pytest.mark.parametrize("name", ["dqn", "rnd"])
def test_same_seed_same_numbers(name):
    a, b = agent(name, seed=1), agent(name, seed=1)
    for i in range(4):
        ma, mb = a.update(batch(seed=i)), b.update(batch(seed=i))
        for k in ma:
            assert torch.equal(ma[k], mb[k])
    obs = torch.randn(4)
    assert torch.equal(a.explore(obs, step=3), b.explore(obs, step=3))
    c = agent(name, seed=2)
    assert not torch.equal(c.q.layers[0].weight, a.q.layers[0].weight)


def test_state_dict_round_trip():
    a = agent("rnd", seed=1)
    a.update(batch(seed=0))
    b = agent("rnd", seed=7)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    ma, mb = a.update(batch(seed=1)), b.update(batch(seed=1))
    for k in ma:
        assert torch.equal(ma[k], mb[k])


def test_init_offsets():
    a, b = agent(seed=0), dqn.make(dqn.Config(), SPACES, seed=0, init_offsets=torch.tensor([-4.0]))
    obs = torch.randn(1, 5, 4)
    torch.testing.assert_close(b.q(obs) - a.q(obs), torch.full((1, 5, 3), -4.0))
    torch.testing.assert_close(b.q_target(obs), b.q(obs))


@pytest.mark.slow
@pytest.mark.parametrize("name,kw", [("dqn", dict(target_update_period=3)), ("rnd", dict(rnd_bonus_timing="sample"))])
def test_compiled_update_matches_eager_and_resumes(name, kw):
    """compile=True compiles the Q-learning step (with and without the target update): metrics and
    every state tensor are eager's to float tolerance, step counts exact; a compiled agent resumed
    from a checkpoint continues bit for bit."""
    eager, compiled = agent(name, seed=5, **kw), agent(name, seed=5, compile=True, **kw)
    for i in range(7):
        b = batch(seed=i)
        me, mc = eager.update(b), compiled.update(b)
        assert me.keys() == mc.keys()
        for k in me:
            torch.testing.assert_close(mc[k], me[k], rtol=1e-4, atol=1e-5, msg=k)
    assert_states_close(eager, compiled)

    resumed = agent(name, seed=99, compile=True, **kw)
    resumed.load_state_dict(copy.deepcopy(compiled.state_dict()))
    for i in range(3):
        b = batch(seed=20 + i)
        x, y = compiled.update(b), resumed.update(b)
        assert all(torch.equal(x[k], y[k]) for k in x)
    assert_states_equal(compiled, resumed)
