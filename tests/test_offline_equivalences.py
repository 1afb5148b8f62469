"""Exact invariants of the offline algorithms.

* member == single run: member m of a vectorized sweep performs the single run's
  computation with shift b_m and the same seed (same init, same minibatches, same noise).
* shift == init offset: with absorbing terminals, training on r + b from the initial output
  bias is training on r from that bias minus b/(1-gamma) -- the Q-values differ by exactly
  b/(1-gamma) at every step and the policies coincide (float64, to rounding).
"""

from __future__ import annotations

import pytest
import torch

from offshift.algos import bcq, cql
from offshift.buffer import Buffer, reward_columns

from offline_utils import SPACES, buffer_for, random_transitions, tiny_config

SHARED = {"encoder", "decoder"}  # BCQ's one VAE for all members
TWIN = {"critic", "critic_target"}  # 2M members: Q1 of every member, then Q2

CASES = {
    "bcq": (bcq, {}),
    "cql": (cql, {}),
    # Lagrange multiplier, entropy in the backup, a BC warm-up covering the first updates
    "cql-lagrange": (cql, dict(with_lagrange=True, lagrange_thresh=1.0, deterministic_backup=False,
                               policy_eval_start=30)),
}


def member_params(agent, m: int) -> dict[str, torch.Tensor]:
    """Member m's slice of every network parameter (and of log alpha / alpha')."""
    out = {}
    state = agent.state_dict()
    M = agent.members
    for net, params in state["modules"].items():
        for name, p in params.items():
            if net in SHARED:
                out[f"{net}.{name}"] = p
            elif net in TWIN:
                out[f"{net}.{name}"] = p[[m, M + m]]
            else:
                out[f"{net}.{name}"] = p[m]
    for key in ("log_alpha", "log_alpha_prime"):
        if key in state:
            out[key] = state[key][m]
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_member_of_a_sweep_reproduces_the_single_run(case):
    mod, extra = CASES[case]
    cfg = tiny_config(mod, **extra)
    data = random_transitions(300, seed=1)
    shifts = [0.0, 5.0, -3.0]
    steps = 200
    sweep = mod.make(cfg, SPACES, members=3, seed=7)
    sweep_buf = buffer_for(data, shifts, seed=11)
    singles = [mod.make(cfg, SPACES, members=1, seed=7) for _ in shifts]
    single_bufs = [buffer_for(data, [b], seed=11) for b in shifts]
    obs = torch.randn(3, 6, 3, generator=torch.Generator().manual_seed(0))
    for step in range(steps):
        sweep_metrics = sweep.update(sweep_buf.sample(cfg.batch_size))
        for m, (agent, buf) in enumerate(zip(singles, single_bufs)):
            metrics = agent.update(buf.sample(cfg.batch_size))
            if step % 50 == 0 or step == steps - 1:
                for k, v in metrics.items():
                    torch.testing.assert_close(sweep_metrics[k][m], v[0], rtol=1e-4, atol=1e-5, msg=f"{k} step {step}")
    for m, agent in enumerate(singles):
        mine, theirs = member_params(sweep, m), member_params(agent, 0)
        assert mine.keys() == theirs.keys()
        for k in mine:
            torch.testing.assert_close(mine[k], theirs[k].reshape(mine[k].shape), rtol=1e-4, atol=1e-5, msg=k)
    # the policies agree too (BCQ's candidate noise is common to all members, so use one obs per member)
    sweep_actions = sweep.act(obs)
    for m, agent in enumerate(singles):
        torch.testing.assert_close(sweep_actions[m], agent.act(obs[m : m + 1])[0], rtol=1e-4, atol=1e-4)


def _shift_vs_init(mod, cfg, *, terminal_mode: str, shift: float, steps: int):
    """Member 0 trains on r + b from offset 0, member 1 on r from offset -b/(1-gamma), in float64.

    Yields per step: (Q0 - Q1 at data and at random actions, both critics), the two members' actions.
    """
    gamma = cfg.gamma
    c = shift / (1.0 - gamma)
    data = random_transitions(300, seed=2, term_prob=0.1)
    rewards = reward_columns(data, [shift], terminal_mode=terminal_mode, gamma=gamma)
    raw = reward_columns(data, [0.0])
    buf = Buffer.from_transitions(data, torch.cat([torch.as_tensor(rewards), torch.as_tensor(raw)], 1).numpy(), seed=5)
    agent = mod.make(cfg, SPACES, members=2, seed=3, dtype=torch.float64, init_offsets=torch.tensor([0.0, -c]))
    g = torch.Generator().manual_seed(0)
    probe_obs = torch.randn(1, 64, 3, generator=g, dtype=torch.float64)
    for step in range(steps):
        metrics = agent.update(buf.sample(cfg.batch_size))
        probe_act = torch.rand(1, 64, 2, generator=g, dtype=torch.float64) * 2 - 1
        q = agent.q_values(probe_obs, probe_act.expand(2, -1, -1))  # [2 critics, 2 members, 64]
        actions = agent.act(probe_obs.expand(2, -1, -1))
        yield step, c, q[:, 0] - q[:, 1], actions, metrics


@pytest.mark.parametrize("case", sorted(CASES))
def test_shift_equals_init_offset_in_absorbing_mode(case):
    mod, extra = CASES[case]
    cfg = tiny_config(mod, **extra)
    worst_q, worst_a = 0.0, 0.0
    for _step, c, dq, actions, metrics in _shift_vs_init(mod, cfg, terminal_mode="absorbing", shift=1.0, steps=150):
        worst_q = max(worst_q, (dq - c).abs().max().item())
        worst_a = max(worst_a, (actions[0] - actions[1]).abs().max().item())
        # the metrics that must not see the offset, and the ones that see exactly c
        torch.testing.assert_close(metrics["critic_loss"][0], metrics["critic_loss"][1], rtol=1e-7, atol=1e-8)
        torch.testing.assert_close(metrics["q_mean"][0] - metrics["q_mean"][1], torch.tensor(c, dtype=torch.float64))
        if mod is cql:
            for k in ("cql_gap", "td_loss", "alpha", "log_pi", *(["alpha_prime"] if "alpha_prime" in metrics else [])):
                torch.testing.assert_close(metrics[k][0], metrics[k][1], rtol=1e-7, atol=1e-8, msg=k)
    assert c == pytest.approx(100.0)
    assert worst_q < 1e-9, worst_q  # Q(r + b) - Q(r; offset -c) == c, everywhere, at every step
    assert worst_a < 1e-10, worst_a  # identical policies


@pytest.mark.parametrize("case", ["bcq", "cql"])
def test_shift_is_not_an_init_offset_in_plain_mode_with_terminations(case):
    # The negative control: a plain shift stops paying b at a termination, so the runs part.
    mod, extra = CASES[case]
    cfg = tiny_config(mod, **extra)
    worst = 0.0
    for _step, c, dq, _actions, _metrics in _shift_vs_init(mod, cfg, terminal_mode="plain", shift=1.0, steps=60):
        worst = max(worst, (dq - c).abs().max().item())
    assert worst > 1e-3, worst


@pytest.mark.parametrize("case", ["bcq", "cql"])
def test_init_offsets_shift_every_critic_and_target_at_construction(case):
    mod, _ = CASES[case]
    cfg = tiny_config(mod)
    plain = mod.make(cfg, SPACES, members=2, seed=0)
    shifted = mod.make(cfg, SPACES, members=2, seed=0, init_offsets=torch.tensor([-10.0, 3.0]))
    obs, act = torch.randn(1, 5, 3), torch.rand(2, 5, 2) * 2 - 1
    dq = shifted.q_values(obs, act) - plain.q_values(obs, act)  # [2, M, 5]
    torch.testing.assert_close(dq, torch.tensor([-10.0, 3.0]).view(1, 2, 1).expand(2, 2, 5))
    for name in ("critic_target",):
        db = (shifted.state_dict()["modules"][name]["layers.2.bias"]
              - plain.state_dict()["modules"][name]["layers.2.bias"])
        torch.testing.assert_close(db[:, 0, 0], torch.tensor([-10.0, 3.0, -10.0, 3.0]))
    # everything else is untouched
    torch.testing.assert_close(shifted.act(torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(1))),
                               plain.act(torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(1))))
