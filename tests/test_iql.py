"""IQL: defaults and their sources, presets, the release's initialisation, validation, the actor's lr
schedule, one update, determinism, resume, acting, member == single run, shift == init offset (Q *and*
V offset), and a short ``train_offline`` run with ``--shift-via init``. (The update against a
release-structured reference: test_reference_iql.py.)"""

from __future__ import annotations

import math

import pytest
import torch

from offshift.algos import iql
from offshift.algos.base import Agent
from offshift.algos.registry import Spaces
from offshift.buffer import Buffer, reward_columns
from offshift.errors import ConfigError

from offline_utils import SPACES, buffer_for, network_params, random_transitions, roundtrip, snapshot, tiny_config


def tiny(**overrides) -> iql.Config:
    return tiny_config(iql, **overrides)


def run_updates(agent, buf, n):
    for _ in range(n):
        agent.update(buf.sample(agent.config.batch_size))


def test_defaults_are_the_authors():
    # ikostrikov/implicit_q_learning: configs/mujoco_config.py, learner.py, actor.py, policy.py, train_offline.py
    c = iql.Config()
    assert c.actor_hidden == c.critic_hidden == c.value_hidden == (256, 256)
    assert (c.actor_lr, c.critic_lr, c.value_lr) == (3e-4, 3e-4, 3e-4)
    assert (c.actor_lr_schedule, c.actor_lr_decay_steps) == ("cosine", 1_000_000)
    assert (c.batch_size, c.gamma, c.tau, c.expectile, c.beta, c.exp_adv_max) == (256, 0.99, 0.005, 0.7, 3.0, 100.0)
    assert (c.log_std_min, c.log_std_max, c.network_init) == (-5.0, 2.0, "orthogonal")
    # the release's cosine schedule spans the whole run (train_offline.py:26, 91): the registry
    # line declares the field, so the runner sets it to --steps unless given
    from offshift.algos.registry import spec as algorithm_spec
    assert algorithm_spec("iql").budget_fields == ("actor_lr_decay_steps",)


def test_presets_paper_is_the_release_and_small_is_narrower_at_the_same_depth():
    paper, small = iql.Config(**iql.PRESETS["paper"]), iql.Config(**iql.PRESETS["small"])
    assert iql.PRESETS["paper"] == {} and paper == iql.Config()
    for name in ("actor_hidden", "critic_hidden", "value_hidden"):
        assert len(getattr(small, name)) == len(getattr(paper, name)) and set(getattr(small, name)) == {64}
    assert {f for f in iql.PRESETS["small"] if getattr(small, f) != getattr(paper, f)} == {
        "actor_hidden", "critic_hidden", "value_hidden"}


@pytest.mark.parametrize("name", sorted(iql.PRESETS))
def test_presets_build_and_update(name):
    agent = iql.make(iql.Config(**iql.PRESETS[name]), SPACES, members=2, seed=0)
    metrics = agent.update(buffer_for(random_transitions(200), [0.0, 1.0]).sample(8))
    assert all(torch.isfinite(v).all() for v in metrics.values())


def test_release_init_is_orthogonal_with_gain_sqrt2_zero_biases_and_zero_log_std():
    cfg = tiny(actor_hidden=(24, 8), critic_hidden=(12, 20), value_hidden=(6, 10))
    agent = iql.make(cfg, SPACES, members=3, seed=0)
    for net in (agent.actor.net, agent.critic, agent.value, agent.critic_target):
        for layer in net.layers:
            w = layer.weight.detach()  # [M, in, out]
            k = min(layer.in_features, layer.out_features)
            gram = w @ w.transpose(1, 2) if layer.in_features == k else w.transpose(1, 2) @ w  # [M, k, k]
            torch.testing.assert_close(gram, 2.0 * torch.eye(k).expand_as(gram), rtol=0, atol=1e-5)
            assert torch.equal(layer.bias, torch.zeros_like(layer.bias))
    assert torch.equal(agent.actor.log_std, torch.zeros(3, 1, SPACES.action_dim))
    # members are identical (shared seeding), Q1 and Q2 are not, nor are different streams
    for net in (agent.actor.net, agent.critic, agent.value):
        w = net.layers[0].weight
        assert torch.equal(w[0], w[1]) and torch.equal(w[0], w[2])
    c = agent.critic.layers[0].weight
    assert torch.equal(c[0], c[2]) and not torch.equal(c[0], c[3])  # [Q1 x3, Q2 x3]
    assert torch.equal(agent.critic_target.layers[0].weight, c)
    torch_init = iql.make(tiny(network_init="torch"), SPACES, members=1, seed=0)
    assert torch_init.critic.layers[0].bias.abs().max() > 0  # nn.Linear's fan-in bias (CORL)


def test_expectile_loss_is_the_asymmetric_l2():
    u = torch.tensor([-2.0, -0.5, 0.0, 0.5, 2.0], dtype=torch.float64)
    corl = torch.abs(0.8 - (u < 0).double()) * u**2  # CORL iql.py:255-256
    torch.testing.assert_close(iql.expectile_loss(u, 0.8), corl, rtol=0, atol=0)
    assert iql.expectile_loss(u, 0.8).dtype == torch.float64  # the weights are not rounded to float32


def test_actor_lr_is_optax_cosine_decay_and_stays_at_zero_after_the_schedule():
    c = tiny(actor_lr=1e-3, actor_lr_decay_steps=100)
    assert iql.actor_lr_at(c, 0) == 1e-3
    assert iql.actor_lr_at(c, 50) == pytest.approx(0.5e-3, rel=1e-12)
    assert iql.actor_lr_at(c, 25) == pytest.approx(1e-3 * 0.5 * (1 + math.cos(math.pi / 4)), rel=1e-12)
    assert iql.actor_lr_at(c, 100) == iql.actor_lr_at(c, 150) == pytest.approx(0.0, abs=1e-20)
    constant = tiny(actor_lr=1e-3, actor_lr_schedule="constant", actor_lr_decay_steps=3)
    assert {iql.actor_lr_at(constant, t) for t in (0, 3, 10)} == {1e-3}
    # the agent applies it: the actor's optimizer has the lr of the update just made
    agent = iql.make(tiny(actor_lr_decay_steps=4), SPACES, members=1, seed=0, dtype=torch.float64)
    buf = buffer_for(random_transitions(), [0.0])
    lrs = [agent.update(buf.sample(32))["actor_lr"].item() for _ in range(6)]
    want = [iql.actor_lr_at(agent.config, t) for t in range(6)]
    assert lrs == pytest.approx(want) and lrs[0] == 3e-4 and lrs[4] == lrs[5] == pytest.approx(0.0, abs=1e-20)
    assert agent.actor_optimizer.param_groups[0]["lr"] == pytest.approx(want[-1], abs=1e-20)
    assert agent.critic_optimizer.param_groups[0]["lr"] == agent.config.critic_lr  # only the actor is scheduled
    assert agent.value_optimizer.param_groups[0]["lr"] == agent.config.value_lr


@pytest.mark.parametrize(
    "field, value",
    [("gamma", 1.0), ("tau", -0.1), ("expectile", 1.0), ("expectile", 0.0), ("beta", -1.0), ("exp_adv_max", 0.0),
     ("actor_lr", 0.0), ("value_lr", float("nan")), ("actor_lr_decay_steps", 0), ("actor_lr_schedule", "linear"),
     ("network_init", "rlkit"), ("value_hidden", ()), ("log_std_min", 3.0), ("log_std_max", float("inf")),
     ("batch_size", 0), ("compile", 1)],
)
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ConfigError, match=field):
        iql.Config(**{field: value})


def test_make_rejects_discrete_actions_and_asymmetric_bounds():
    with pytest.raises(ConfigError, match="continuous"):
        iql.make(tiny(), Spaces(obs_shape=(3,), discrete=True, action_dim=4), members=1, seed=0)
    skew = Spaces(obs_shape=(3,), discrete=False, action_dim=1, action_low=(0.0,), action_high=(1.0,))
    with pytest.raises(ConfigError, match="symmetric"):
        iql.make(tiny(), skew, members=1, seed=0)
    with pytest.raises(ConfigError, match="init_offsets"):
        iql.make(tiny(), SPACES, members=2, seed=0, init_offsets=torch.zeros(3))


def test_one_update_changes_every_parameter_and_metrics_are_finite():
    agent = iql.make(tiny(), SPACES, members=2, seed=0)
    buf = buffer_for(random_transitions(), [0.0, 3.0])
    before = network_params(agent)
    metrics = agent.update(buf.sample(32))
    after = network_params(agent)
    assert len(before) == (3 * 2 + 1) + 3 * 2 * 3  # actor 3 layers + log-std; critic, target, value
    unchanged = [k for k in before if torch.equal(before[k], after[k])]
    assert not unchanged, f"parameters not updated: {unchanged}"
    assert set(metrics) == {"critic_loss", "value_loss", "actor_loss", "q_mean", "v_mean", "target_mean", "adv_mean",
                            "weight_mean", "weight_clipped", "actor_lr"}
    for k, v in metrics.items():
        assert v.shape == (2,) and torch.isfinite(v).all() and not v.requires_grad, k


def test_same_seed_is_bitwise_deterministic():
    data = random_transitions()
    states = []
    for seed in (5, 5, 6):
        agent = iql.make(tiny(), SPACES, members=2, seed=seed)
        run_updates(agent, buffer_for(data, [0.0, 1.0], seed=1), 20)
        states.append(snapshot(agent))
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    assert not all(torch.equal(states[0][k], states[2][k]) for k in states[0])


def test_resume_is_bit_exact_inside_the_schedule():
    data = random_transitions()
    cfg = tiny(actor_lr_decay_steps=15)  # resume at update 10 of a 15-update schedule
    a = iql.make(cfg, SPACES, members=2, seed=0)
    buf_a = buffer_for(data, [0.0, 1.0], seed=3)
    run_updates(a, buf_a, 10)
    state = roundtrip(a.state_dict())
    assert state["algo"] == "iql" and set(state["modules"]) == {"actor", "critic", "critic_target", "value"}
    b = iql.make(cfg, SPACES, members=2, seed=42)
    b.load_state_dict(state)
    buf_b = buffer_for(data, [0.0, 1.0], seed=0)
    buf_b.load_state_dict(buf_a.state_dict(include_data=False))
    run_updates(a, buf_a, 10)
    run_updates(b, buf_b, 10)
    sa, sb = snapshot(a), snapshot(b)
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    obs = torch.randn(2, 5, 3)
    assert torch.equal(a.act(obs, explore=True), b.act(obs, explore=True))
    with pytest.raises(ValueError, match="algo"):
        b.load_state_dict({**state, "algo": "cql"})


def test_act_is_the_mean_and_explore_samples_within_the_bounds():
    spaces = Spaces(obs_shape=(3,), discrete=False, action_dim=2, action_low=(-2.0, -2.0), action_high=(2.0, 2.0))
    agent = iql.make(tiny(), spaces, members=2, seed=0)
    assert isinstance(agent, Agent) and agent.num_policies == agent.members == 2
    assert agent.critic.members == 4 and agent.actor.net.members == agent.value.members == 2
    obs = torch.randn(2, 200, 3) * 3
    greedy = agent.act(obs)
    torch.testing.assert_close(greedy, 2.0 * torch.tanh(iql.C.mlp_forward(agent.actor.net, obs)))
    with torch.no_grad():
        agent.actor.log_std.fill_(1.0)
    g_train = agent.generator.get_state()
    sampled = agent.act(obs, explore=True)
    assert sampled.shape == (2, 200, 2) and sampled.abs().max() == 2.0 and not torch.equal(sampled, greedy)
    assert torch.equal(agent.generator.get_state(), g_train)  # evaluation never touches the training state
    assert torch.equal(agent.act(obs), greedy)


def test_float64_agent():
    agent = iql.make(tiny(), SPACES, members=1, seed=0, dtype=torch.float64)
    metrics = agent.update(buffer_for(random_transitions(), [0.0]).sample(16))
    assert metrics["critic_loss"].dtype == torch.float64


# -- exact invariants ---------------------------------------------------------------------
def member_params(agent, m: int) -> dict[str, torch.Tensor]:
    M = agent.members
    out = {}
    for net, params in agent.state_dict()["modules"].items():
        for name, p in params.items():
            out[f"{net}.{name}"] = p[[m, M + m]] if net in ("critic", "critic_target") else p[m]
    return out


def test_member_of_a_sweep_reproduces_the_single_run():
    cfg = tiny()
    data = random_transitions(300, seed=1)
    shifts = [0.0, 5.0, -3.0]
    sweep = iql.make(cfg, SPACES, members=3, seed=7)
    sweep_buf = buffer_for(data, shifts, seed=11)
    singles = [iql.make(cfg, SPACES, members=1, seed=7) for _ in shifts]
    single_bufs = [buffer_for(data, [b], seed=11) for b in shifts]
    for step in range(100):
        sweep_metrics = sweep.update(sweep_buf.sample(cfg.batch_size))
        for m, (agent, buf) in enumerate(zip(singles, single_bufs)):
            metrics = agent.update(buf.sample(cfg.batch_size))
            if step % 25 == 0 or step == 99:
                for k, v in metrics.items():
                    torch.testing.assert_close(sweep_metrics[k][m], v[0], rtol=1e-4, atol=1e-5, msg=f"{k} step {step}")
    for m, agent in enumerate(singles):
        mine, theirs = member_params(sweep, m), member_params(agent, 0)
        assert mine.keys() == theirs.keys()
        for k in mine:
            torch.testing.assert_close(mine[k], theirs[k].reshape(mine[k].shape), rtol=1e-4, atol=1e-5, msg=k)
    obs = torch.randn(3, 6, 3, generator=torch.Generator().manual_seed(0))
    for m, agent in enumerate(singles):
        torch.testing.assert_close(sweep.act(obs)[m], agent.act(obs[m : m + 1])[0], rtol=1e-4, atol=1e-4)


def shift_vs_init(cfg, *, terminal_mode: str, shift: float, steps: int):
    """Member 0 trains on r + b from offset 0, member 1 on r from offset -b/(1-gamma), in float64.

    Yields per step: c = b/(1-gamma), (Q0 - Q1) [2, 64], (V0 - V1) [64], both members' actions, metrics.
    """
    c = shift / (1.0 - cfg.gamma)
    data = random_transitions(300, seed=2, term_prob=0.1)
    shifted = reward_columns(data, [shift], terminal_mode=terminal_mode, gamma=cfg.gamma)
    raw = reward_columns(data, [0.0])
    buf = Buffer.from_transitions(data, torch.cat([torch.as_tensor(shifted), torch.as_tensor(raw)], 1).numpy(), seed=5)
    agent = iql.make(cfg, SPACES, members=2, seed=3, dtype=torch.float64,
                     init_offsets=torch.tensor([0.0, -c], dtype=torch.float64))
    g = torch.Generator().manual_seed(0)
    probe_obs = torch.randn(1, 64, 3, generator=g, dtype=torch.float64)
    for step in range(steps):
        metrics = agent.update(buf.sample(cfg.batch_size))
        probe_act = torch.rand(1, 64, 2, generator=g, dtype=torch.float64) * 2 - 1
        q = agent.q_values(probe_obs, probe_act.expand(2, -1, -1))  # [2 critics, 2 members, 64]
        v = agent.v_values(probe_obs)  # [2 members, 64]
        yield step, c, q[:, 0] - q[:, 1], v[0] - v[1], agent, metrics


def test_shift_equals_init_offset_on_q_and_v_in_absorbing_mode():
    cfg = tiny(actor_lr_decay_steps=200, gamma=0.99)
    worst_q = worst_v = 0.0
    for step, c, dq, dv, agent, metrics in shift_vs_init(cfg, terminal_mode="absorbing", shift=1.0, steps=150):  # noqa: B007 (the last agent is read below)
        worst_q = max(worst_q, (dq - c).abs().max().item())
        worst_v = max(worst_v, (dv - c).abs().max().item())
        for k in ("critic_loss", "value_loss", "actor_loss", "adv_mean", "weight_mean", "weight_clipped"):
            torch.testing.assert_close(metrics[k][0], metrics[k][1], rtol=1e-7, atol=1e-8, msg=f"{k} step {step}")
        for k in ("q_mean", "v_mean", "target_mean"):
            torch.testing.assert_close(metrics[k][0] - metrics[k][1], torch.tensor(c, dtype=torch.float64), msg=k)
    assert c == pytest.approx(100.0)
    assert worst_q < 1e-9 and worst_v < 1e-9, (worst_q, worst_v)
    # the policies: the same parameters, hence the same actions
    for name, p in agent.actor.named_parameters():
        assert (p[0] - p[1]).abs().max().item() < 1e-9, name
    obs = torch.randn(2, 32, 3, dtype=torch.float64)
    assert (agent.act(obs[:1].expand(2, -1, -1))[0] - agent.act(obs[:1].expand(2, -1, -1))[1]).abs().max() < 1e-9
    moved = (agent.actor.net.layers[0].weight[0] - iql.make(cfg, SPACES, members=2, seed=3, dtype=torch.float64)
             .actor.net.layers[0].weight[0]).abs().max()
    assert moved > 1e-3  # the policy did train


def test_shift_is_not_an_init_offset_in_plain_mode_with_terminations():
    # the negative control: a plain shift stops paying b at a termination, so the runs part
    worst = 0.0
    for _step, c, dq, _dv, _agent, _metrics in shift_vs_init(tiny(), terminal_mode="plain", shift=1.0, steps=60):
        worst = max(worst, (dq - c).abs().max().item())
    assert worst > 1e-3, worst


def test_offset_on_q_alone_is_not_a_shift():
    """Why V needs the offset too: with Q offset and V not, the advantages see c from the first update."""
    agent = iql.make(tiny(), SPACES, members=2, seed=0, dtype=torch.float64)
    with torch.no_grad():
        agent.critic.add_output_bias(torch.tensor([0.0, 5.0, 0.0, 5.0], dtype=torch.float64))
        agent.critic_target.load_state_dict(agent.critic.state_dict())
    metrics = agent.update(buffer_for(random_transitions(), [0.0, 0.0]).sample(32))
    assert (metrics["adv_mean"][1] - metrics["adv_mean"][0]).item() > 4.0


def test_init_offsets_shift_every_critic_its_target_and_v_at_construction():
    plain = iql.make(tiny(), SPACES, members=2, seed=0)
    shifted = iql.make(tiny(), SPACES, members=2, seed=0, init_offsets=torch.tensor([-10.0, 3.0]))
    obs, act = torch.randn(1, 5, 3), torch.rand(2, 5, 2) * 2 - 1
    torch.testing.assert_close(shifted.q_values(obs, act) - plain.q_values(obs, act),
                               torch.tensor([-10.0, 3.0]).view(1, 2, 1).expand(2, 2, 5))
    torch.testing.assert_close(shifted.v_values(obs) - plain.v_values(obs),
                               torch.tensor([-10.0, 3.0]).view(2, 1).expand(2, 5))
    db = shifted.critic_target.layers[-1].bias - plain.critic_target.layers[-1].bias
    torch.testing.assert_close(db[:, 0, 0], torch.tensor([-10.0, 3.0, -10.0, 3.0]))
    obs2 = torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(shifted.act(obs2), plain.act(obs2))  # the policy is untouched


def test_train_offline_runs_iql_with_shift_via_init(tmp_path):
    """IQL in the offline runner through its registry line: a sweep with --shift-via init, and
    the cosine schedule's length set to the run's budget."""
    from offshift.offline import OfflineRunConfig, train_offline
    from offshift.trainer import TrainerConfig

    from test_train import pendulum_data

    run = OfflineRunConfig(
        algo="iql", dataset="<test>", shifts=(0.0, 8.0), terminal_mode="absorbing", shift_via="init",
        trainer=TrainerConfig(steps=6, seed=1, eval_every=0, eval_episodes=1, checkpoint_every=3, log_every=3),
        preset="small",
        overrides={"actor_hidden": (8,), "critic_hidden": (8,), "value_hidden": (8,), "batch_size": 16},
        max_episode_steps=5,
    )
    records = train_offline(run, tmp_path, data=pendulum_data(episodes=2, length=10), progress=False)
    assert [r.shift for r in records] == [0.0, 8.0] and {r.shift_via for r in records} == {"init"}
    assert {r.algo_config["actor_lr_decay_steps"] for r in records} == {6}  # the schedule spans the run
    assert {r.algo_config["batch_size"] for r in records} == {16}
    assert all(r.final is not None and math.isfinite(r.final.mean_return) for r in records)


@pytest.mark.slow
def test_compiled_update_matches_eager():
    data = random_transitions()
    agents = [iql.make(tiny(compile=flag), SPACES, members=2, seed=0) for flag in (False, True)]
    for agent in agents:
        run_updates(agent, buffer_for(data, [0.0, 1.0], seed=2), 5)
    pa, pb = network_params(agents[0]), network_params(agents[1])
    for k in pa:
        torch.testing.assert_close(pa[k], pb[k], rtol=1e-4, atol=1e-5)
