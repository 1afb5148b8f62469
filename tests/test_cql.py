"""CQL(H): defaults, presets and their sources, rlkit's initialisation, the warm-up as a fraction of
the budget, validation, the fast regulariser against a plain loop, one update, BC warm-up, Lagrange and
entropy switches, determinism, resume, acting. (The update against an rlkit-structured reference:
test_reference_cql.py.)"""

from __future__ import annotations

import math

import pytest
import torch

from offshift.algos import common as C
from offshift.algos import cql
from offshift.algos.base import Agent
from offshift.algos.registry import Spaces
from offshift.errors import ConfigError

from offline_utils import (
    SPACES,
    assert_resumed_agent_continues,
    assert_same_seed_is_bitwise_deterministic,
    assert_states_close,
    buffer_for,
    network_params,
    random_transitions,
    roundtrip,
    run_updates,
    snapshot,
    tiny_config,
)


def test_defaults_are_the_authors():
    # aviralkumar2907/CQL: README MuJoCo command, examples/cql_mujoco_new.py, rlkit/torch/sac/cql.py
    c = cql.Config()
    assert c.actor_hidden == c.critic_hidden == (256, 256, 256)
    assert (c.actor_lr, c.critic_lr, c.batch_size, c.gamma, c.tau) == (1e-4, 3e-4, 256, 0.99, 5e-3)
    assert (c.min_q_weight, c.num_random, c.temperature) == (5.0, 10, 1.0)
    assert (c.with_lagrange, c.policy_eval_start, c.automatic_entropy_tuning, c.deterministic_backup) == (
        False, 40_000, True, True)
    assert c.network_init == "rlkit" and c.policy_eval_fraction is None
    agent = cql.make(c, SPACES, members=1, seed=0)
    assert agent.target_entropy == -SPACES.action_dim
    assert agent.random_log_density == pytest.approx(math.log(0.5**SPACES.action_dim))
    assert agent.alpha_optimizer.param_groups[0]["lr"] == c.actor_lr  # rlkit: alpha lr = policy lr
    assert agent.alpha_prime_optimizer.param_groups[0]["lr"] == c.critic_lr  # alpha' lr = qf lr


def test_presets_say_whose_settings_they_are():
    """paper = the reward-shifting release (Offline-CQL/README.md:37), cql-authors = Config()
    (aviralkumar2907/CQL README), small = paper at width 64, same depth, warm-up a fraction."""
    paper = cql.Config(**cql.PRESETS["paper"])
    assert (paper.with_lagrange, paper.lagrange_thresh, paper.min_q_weight, paper.actor_lr) == (True, 5.0, 5.0, 1e-4)
    assert (paper.policy_eval_start, paper.deterministic_backup, paper.network_init) == (40_000, True, "rlkit")
    assert cql.PRESETS["cql-authors"] == {} and not cql.Config(**cql.PRESETS["cql-authors"]).with_lagrange
    small = cql.Config(**cql.PRESETS["small"])
    assert len(small.actor_hidden) == len(paper.actor_hidden) and len(small.critic_hidden) == len(paper.critic_hidden)
    assert set(small.actor_hidden) == set(small.critic_hidden) == {64}
    assert small.policy_eval_fraction == cql.SMALL_WARMUP_FRACTION == 0.08
    differ = {f for f in cql.PRESETS["small"] if getattr(small, f) != getattr(paper, f)}
    assert differ == {"actor_hidden", "critic_hidden", "policy_eval_fraction"}
    from offshift.algos.registry import spec

    assert dict(spec("cql").warmups) == {"policy_eval_start": "policy_eval_fraction"}


def test_rlkit_init_is_fanin_init_on_the_out_dimension_and_members_are_identical():
    """rlkit's ptu.fanin_init takes size[0] of an nn.Linear weight [out, in] (= out_features),
    hidden biases 0.1, last layers U(+-3e-3) (critic) and U(+-1e-3) (policy heads)."""
    from offshift.nets import VectorizedMLP, member_generators

    net = VectorizedMLP(5, (7, 9), 2, 3, member_generators(0, 3, shared=True, stream=4), init="rlkit", init_w=0.01)
    g = member_generators(0, 1, shared=True, stream=4)[0]
    for i, (n_in, n_out) in enumerate([(5, 7), (7, 9), (9, 2)]):
        w = torch.empty(n_out, n_in)  # nn.Linear's layout, drawn as rlkit does
        bound = 1.0 / math.sqrt(w.size(0)) if i < 2 else 0.01
        w.uniform_(-bound, bound, generator=g)
        b = torch.full((n_out,), 0.1) if i < 2 else torch.empty(n_out).uniform_(-0.01, 0.01, generator=g)
        layer = net.layers[i]
        for m in range(3):
            assert torch.equal(layer.weight[m], w.T) and torch.equal(layer.bias[m, 0], b), (i, m)
    agent = cql.make(tiny_config(cql, actor_hidden=(300, 300), critic_hidden=(300, 300)), SPACES, members=2, seed=0)
    (a0, a1, a2), (c0, c1, c2) = agent.actor.net.layers, agent.critic.layers
    for hidden in (a0, a1, c0, c1):
        assert hidden.weight.abs().max() <= 1 / math.sqrt(300) and torch.all(hidden.bias == 0.1)
        assert hidden.weight.abs().max() > 0.9 / math.sqrt(300)  # the bound is 1/sqrt(out), not 1/sqrt(in)
    assert 0.9e-3 < max(a2.weight.abs().max(), a2.bias.abs().max()) <= 1e-3
    assert 2.7e-3 < max(c2.weight.abs().max(), c2.bias.abs().max()) <= 3e-3
    torch_agent = cql.make(tiny_config(cql, network_init="torch"), SPACES, members=1, seed=0)
    assert torch_agent.critic.layers[0].bias.abs().max() < 1 / math.sqrt(5)  # nn.Linear's fan-in bias


def test_default_init_is_nn_linear_bit_for_bit():
    """BCQ, TD3 and DQN use the default scheme: it must stay torch.nn.Linear's draws exactly."""
    from offshift.nets import VectorizedMLP, member_generators

    net = VectorizedMLP(5, (7,), 3, 2, member_generators(1, 2, shared=True, stream=9))
    g = member_generators(1, 1, shared=True, stream=9)[0]
    torch.manual_seed(0)
    for i, (n_in, n_out) in enumerate([(5, 7), (7, 3)]):
        ref = torch.nn.Linear(n_in, n_out)
        torch.nn.init.kaiming_uniform_(ref.weight, a=math.sqrt(5), generator=g)
        torch.nn.init.uniform_(ref.bias, -1 / math.sqrt(n_in), 1 / math.sqrt(n_in), generator=g)
        for m in range(2):
            assert (torch.equal(net.layers[i].weight[m], ref.weight.T)
                    and torch.equal(net.layers[i].bias[m, 0], ref.bias))


def test_warmup_fraction_resolves_against_the_budget_and_an_explicit_count_wins():
    from offshift.algos.registry import make_config

    cfg = make_config("cql", "small", steps=3000)
    assert (cfg.policy_eval_start, cfg.policy_eval_fraction) == (240, 0.08)
    cfg = make_config("cql", "small", {"policy_eval_start": 7}, steps=3000)
    assert (cfg.policy_eval_start, cfg.policy_eval_fraction) == (7, None)
    cfg = make_config("cql", "paper", {"policy_eval_fraction": 0.25}, steps=1000)
    assert cfg.policy_eval_start == 250
    cfg = make_config("cql", "paper", steps=1000)
    assert cfg.policy_eval_start == 40_000  # a fixed count: checked, not scaled
    assert make_config("cql", "small").policy_eval_start == 40_000  # no budget given: the fraction stays unresolved
    with pytest.raises(ConfigError, match="both set"):
        make_config("cql", "small", {"policy_eval_start": 7, "policy_eval_fraction": 0.1}, steps=100)
    with pytest.raises(ConfigError, match="policy_eval_fraction"):
        cql.Config(policy_eval_fraction=1.0)


def test_check_warmup_names_the_field_and_the_numbers():
    from offshift.trainer import check_warmup

    check_warmup("cql.policy_eval_start", 240, 3000)
    check_warmup("cql.policy_eval_start", 0, 1)
    for budget in (300, 40_000):
        with pytest.raises(ConfigError) as exc:
            check_warmup("cql.policy_eval_start", 40_000, budget)
        msg = str(exc.value)
        assert "cql.policy_eval_start=40,000" in msg and f"{budget:,} updates" in msg and "\n" not in msg


def test_cli_refuses_a_budget_that_ends_inside_the_warm_up(tmp_path, capsys):
    """The issue's command: the paper preset's 40,000-update warm-up against --steps 300."""
    from offshift.data import save

    from cli_helpers import assert_one_line_error, run_cli
    from test_train import pendulum_data

    save(pendulum_data(episodes=2, length=10), str(tmp_path / "p.hdf5"))
    argv = ["train", "--algo", "cql", "--dataset", str(tmp_path / "p.hdf5"), "--shifts", "-8,0,1,8,20,50",
            "--steps", "300", "--out", str(tmp_path / "out"), "--no-progress"]
    code, _, err = run_cli(argv, capsys)
    assert_one_line_error(code, err, "train", "cql.policy_eval_start=40,000")
    assert "300 updates" in err and not (tmp_path / "out" / "records").exists()
    # small resolves its fraction: 0.08 * 3 = 0 warm-up updates, so the same budget scale runs
    code, _, err = run_cli([*argv[:-5], "--steps", "3", "--preset", "small", "--set", "actor_hidden=[8]",
                            "--set", "critic_hidden=[8]", "--batch-size", "8", "--eval-episodes", "1",
                            "--max-episode-steps", "5", "--out", str(tmp_path / "ok"), "--no-progress"], capsys)
    assert code == 0, err


@pytest.mark.parametrize("name", sorted(cql.PRESETS))
def test_presets_build_and_update(name):
    agent = cql.make(cql.Config(**cql.PRESETS[name]), SPACES, members=2, seed=0)
    metrics = agent.update(buffer_for(random_transitions(200), [0.0, 1.0]).sample(8))
    assert all(torch.isfinite(v).all() for v in metrics.values())


@pytest.mark.parametrize(
    "field, value",
    [("gamma", 0.0), ("tau", 2.0), ("min_q_weight", -1.0), ("num_random", 0), ("temperature", 0.0),
     ("policy_eval_start", -1), ("critic_hidden", (256, -1)), ("alpha_lr", 0.0), ("lagrange_thresh", float("inf")),
     ("with_lagrange", 1), ("target_entropy", float("nan"))],
)
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ConfigError, match=field):
        cql.Config(**{field: value})


def test_make_rejects_discrete_actions_and_asymmetric_bounds():
    with pytest.raises(ConfigError, match="continuous"):
        cql.make(tiny_config(cql), Spaces(obs_shape=(3,), discrete=True, action_dim=4), members=1, seed=0)
    skew = Spaces(obs_shape=(3,), discrete=False, action_dim=1, action_low=(0.0,), action_high=(1.0,))
    with pytest.raises(ConfigError, match="symmetric"):
        cql.make(tiny_config(cql), skew, members=1, seed=0)


def test_tanh_gaussian_density_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mean, log_std = torch.randn(2, 5, 3, generator=g), torch.randn(2, 5, 3, generator=g).clamp(-2, 1)
    eps = torch.randn(5, 3, generator=g)
    a, logp = C.tanh_gaussian_sample(mean, log_std, eps, 2.0)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()),
        [torch.distributions.TanhTransform(), torch.distributions.AffineTransform(0.0, 2.0)],
    )
    torch.testing.assert_close(logp, dist.log_prob(a).sum(-1), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(C.tanh_gaussian_log_prob(mean, log_std, a, 2.0), logp, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("slice_bytes", [1 << 30, 1])
def test_regulariser_and_its_gradient_match_a_plain_per_critic_loop(monkeypatch, slice_bytes):
    """critic_terms (one forward over all 1+3K actions, both critics, all members, its gradient
    written out per slice of the states) == rlkit's loop, in value and in autograd's gradient of
    sum_i td_i + w_m * gap_i; in one slice and in one state per slice."""
    monkeypatch.setattr(C, "CPU_SLICE_BYTES", slice_bytes)
    M, B, K = 2, 5, 3
    agent = cql.make(tiny_config(cql, num_random=K), SPACES, members=M, seed=0)
    g = torch.Generator().manual_seed(1)
    obs, act = torch.randn(B, 3, generator=g), torch.rand(B, 2, generator=g) * 2 - 1
    target = torch.randn(M, B, generator=g)
    rand = torch.rand(B, K, 2, generator=g) * 2 - 1
    curr, nxt = torch.rand(M, B, K, 2, generator=g) * 2 - 1, torch.rand(M, B, K, 2, generator=g) * 2 - 1
    curr_lp, next_lp = torch.randn(M, B, K, generator=g), torch.randn(M, B, K, generator=g)
    weight = torch.tensor([5.0, 0.3])  # a different gap weight per member (w * alpha')
    td, gap, q_data, grads = cql.critic_terms(agent.critic, obs, act, target, rand, agent.random_log_density, curr,
                                              curr_lp, nxt, next_lp, temperature=0.7, gap_weight=weight)
    loss = torch.zeros(())
    for i in range(2):
        for m in range(M):
            member = slice(i * M + m, i * M + m + 1)

            def q(a, member=member):  # a [B, K, 2] -> Q_i of member m at (obs repeated K times, a): [B, K]
                x = torch.cat([obs.repeat_interleave(a.shape[1], 0), a.reshape(-1, 2)], -1)[None]
                return C.mlp_forward(agent.critic, x, members=member).view(B, -1)

            q_pred = q(act[:, None])[:, 0]
            cat = torch.cat([q(rand) - agent.random_log_density, q(nxt[m]) - next_lp[m], q(curr[m]) - curr_lp[m]], 1)
            ref_gap = 0.7 * torch.logsumexp(cat / 0.7, 1).mean() - q_pred.mean()
            ref_td = ((q_pred - target[m]) ** 2).mean()
            torch.testing.assert_close(gap[i, m], ref_gap.detach(), rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(td[i, m], ref_td.detach(), rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(q_data[i, m], q_pred.detach(), rtol=1e-5, atol=1e-5)
            loss = loss + ref_td + weight[m] * ref_gap
    params = list(agent.critic.parameters())
    expected = torch.autograd.grad(loss, params)
    assert len(grads) == len(params)
    for p, mine, ref in zip(params, grads, expected):
        assert mine.shape == p.shape
        torch.testing.assert_close(mine, ref, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("members,rows,width,out", [(2, 1984, 64, 1), (6, 256, 256, 1), (3, 7, 5, 1), (2, 9, 4, 3)])
def test_input_grad_is_the_batched_product_bit_for_bit(dtype, members, rows, width, out):
    """C.input_grad (critic_terms' backward through a layer) is ``bmm(g, w.mT)`` bit for bit, the
    one-output case (a broadcast product) included: the fast path changes the time, not a number."""
    g = torch.Generator().manual_seed(rows)
    grad_out = torch.randn(members, rows, out, generator=g, dtype=dtype)
    weight = torch.randn(members, width, out, generator=g, dtype=dtype)
    mine = C.input_grad(grad_out, weight)
    assert mine.shape == (members, rows, width)
    assert torch.equal(mine, torch.bmm(grad_out, weight.mT))


def test_one_update_changes_every_parameter_and_metrics_are_finite():
    agent = cql.make(tiny_config(cql, with_lagrange=True), SPACES, members=2, seed=0)
    buf = buffer_for(random_transitions(), [0.0, 3.0])
    before = network_params(agent)
    metrics = agent.update(buf.sample(32))
    after = network_params(agent)
    assert len(before) == 3 * 2 * 3 + 2  # actor, critic, target x 3 layers x (w, b) + log alpha, log alpha'
    unchanged = [k for k in before if torch.equal(before[k], after[k])]
    assert not unchanged, f"parameters not updated: {unchanged}"
    expected = {"critic_loss", "td_loss", "cql_gap", "cql_loss", "actor_loss", "q_mean", "target_mean", "log_pi",
                "alpha", "alpha_loss", "bc", "alpha_prime"}
    assert set(metrics) == expected
    for k, v in metrics.items():
        assert v.shape == (2,) and torch.isfinite(v).all() and not v.requires_grad, k


def test_bc_warm_up_ignores_the_critic_then_follows_it():
    """During policy_eval_start the policy clones the data: its update cannot depend on Q."""
    cfg = tiny_config(cql, policy_eval_start=3)
    buf_a, buf_b = (buffer_for(random_transitions(), [0.0], seed=4) for _ in range(2))
    a, b = (cql.make(cfg, SPACES, members=1, seed=0) for _ in range(2))
    with torch.no_grad():
        for p in b.critic.parameters():
            p.add_(0.5)  # a different critic
    for step in range(5):
        ma, _ = a.update(buf_a.sample(32)), b.update(buf_b.sample(32))
        assert ma["bc"].item() == float(step < 3)
        same = all(torch.equal(x, y) for x, y in zip(a.actor.parameters(), b.actor.parameters()))
        assert same == (step < 3), step


def test_switches_lagrange_and_entropy_tuning():
    buf = buffer_for(random_transitions(), [0.0])
    plain = cql.make(tiny_config(cql, automatic_entropy_tuning=False), SPACES, members=1, seed=0)
    for _ in range(3):
        metrics = plain.update(buf.sample(32))
    assert "alpha_prime" not in metrics and metrics["alpha"].item() == 1.0
    assert plain.log_alpha.item() == 0.0 and plain.log_alpha_prime.item() == 0.0
    # Lagrange: gap above the threshold -> alpha' grows; far below -> alpha' shrinks
    for thresh, sign in ((-100.0, 1.0), (100.0, -1.0)):
        agent = cql.make(tiny_config(cql, with_lagrange=True, lagrange_thresh=thresh), SPACES, members=1, seed=0)
        for _ in range(3):
            agent.update(buf.sample(32))
        assert sign * agent.log_alpha_prime.item() > 0


def test_same_seed_is_bitwise_deterministic():
    assert_same_seed_is_bitwise_deterministic(cql)


def test_resume_is_bit_exact():
    data = random_transitions()
    cfg = tiny_config(cql, with_lagrange=True, policy_eval_start=12)  # resume inside the BC warm-up
    a = cql.make(cfg, SPACES, members=2, seed=0)
    buf_a = buffer_for(data, [0.0, 1.0], seed=3)
    run_updates(a, buf_a, 10)
    state = roundtrip(a.state_dict())
    b = cql.make(cfg, SPACES, members=2, seed=42)
    b.load_state_dict(state)
    buf_b = buffer_for(data, [0.0, 1.0], seed=0)
    buf_b.load_state_dict(buf_a.state_dict(include_data=False))
    run_updates(a, buf_a, 10)
    run_updates(b, buf_b, 10)
    sa, sb = snapshot(a), snapshot(b)
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    obs = torch.randn(2, 5, 3)
    assert torch.equal(a.act(obs, explore=True), b.act(obs, explore=True))


def test_act_is_tanh_of_the_mean_and_explore_samples():
    agent = cql.make(tiny_config(cql), SPACES, members=2, seed=0)
    assert isinstance(agent, Agent) and agent.num_policies == agent.members == 2
    assert agent.critic.members == 4 and agent.actor.net.members == 2  # twin critics on the member axis
    run_updates(agent, buffer_for(random_transitions(), [0.0, 1.0]), 3)
    obs = torch.randn(2, 7, 3)
    greedy = agent.act(obs)
    mean, _ = agent.actor(obs)
    torch.testing.assert_close(greedy, torch.tanh(mean))
    assert torch.equal(agent.act(obs), greedy)
    g_train = agent.generator.get_state()
    sampled = agent.act(obs, explore=True)
    assert sampled.shape == (2, 7, 2) and sampled.abs().max() <= 1.0 and not torch.equal(sampled, greedy)
    assert torch.equal(agent.generator.get_state(), g_train)  # evaluation never touches the training noise


def test_float64_agent():
    agent = cql.make(tiny_config(cql), SPACES, members=1, seed=0, dtype=torch.float64)
    metrics = agent.update(buffer_for(random_transitions(), [0.0]).sample(16))
    assert metrics["critic_loss"].dtype == torch.float64


def updates(agent: cql.CQL, buf, n: int) -> list[dict[str, torch.Tensor]]:
    return [agent.update(buf.sample(agent.config.batch_size)) for _ in range(n)]


@pytest.mark.slow
def test_compiled_update_matches_eager_and_resumes():
    """compile=True (the whole update in one graph, a graph each for the BC warm-up and after it)
    against eager over the switch: the metrics and every tensor of the state (networks, targets,
    both temperatures, every Adam moment) to float tolerance, the step counts exact; a compiled
    agent resumed from a checkpoint continues bit for bit."""
    data = random_transitions()
    agents = [cql.make(tiny_config(cql, compile=flag, with_lagrange=True, policy_eval_start=2), SPACES,
                       members=2, seed=0) for flag in (False, True)]
    buffers = [buffer_for(data, [0.0, 1.0], seed=2) for _ in agents]
    metrics = [updates(agent, buf, 5) for agent, buf in zip(agents, buffers, strict=True)]
    assert agents[1]._in_graph is not None
    for ma, mb in zip(*metrics, strict=True):
        assert ma.keys() == mb.keys()
        for k in ma:
            torch.testing.assert_close(ma[k], mb[k], rtol=1e-4, atol=1e-5, msg=k)
    assert_states_close(agents[0], agents[1])

    resumed = cql.make(agents[1].config, SPACES, members=2, seed=99)
    assert_resumed_agent_continues(agents[1], buffers[1], resumed, data, [0.0, 1.0])


@pytest.mark.parametrize("lagrange", [False, True])
def test_in_graph_path_without_learned_temperatures(lagrange):
    """The path compile=True compiles, run eagerly, with alpha fixed at 1 (automatic_entropy_tuning
    off) and with or without the Lagrange multiplier: the eager path's parameters, metrics and
    optimizer state; an optimizer the config never steps keeps an empty state on both paths."""
    data = random_transitions()
    cfg = tiny_config(cql, automatic_entropy_tuning=False, with_lagrange=lagrange, policy_eval_start=1)
    agents = [cql.make(cfg, SPACES, members=2, seed=0, dtype=torch.float64) for _ in range(2)]
    agents[1]._in_graph = agents[1].update_in_graph
    metrics = [updates(agent, buffer_for(data, [0.0, 1.0], seed=2), 3) for agent in agents]
    for ma, mb in zip(*metrics, strict=True):
        assert ma.keys() == mb.keys()
        for k in ma:
            torch.testing.assert_close(ma[k], mb[k], rtol=1e-9, atol=1e-10, msg=k)
    sa, sb = agents[0].state_dict(), agents[1].state_dict()
    for k in sa["modules"]:
        for name in sa["modules"][k]:
            torch.testing.assert_close(sa["modules"][k][name], sb["modules"][k][name], rtol=1e-9, atol=1e-10)
    for name in ("alpha", "alpha_prime"):
        a_state, b_state = agents[0]._optimizers()[name].state_dict(), agents[1]._optimizers()[name].state_dict()
        steps = lambda st: [float(v["step"]) for v in st["state"].values()]  # noqa: E731
        assert steps(a_state) == steps(b_state) == ([3.0] if name == "alpha_prime" and lagrange else [])
    assert (agents[1].log_alpha == 0).all()


def test_row_slices_change_the_layout_not_the_update(monkeypatch):
    """The critic's sampled-action rows are evaluated in cache-sized slices on CPU: forced to many
    slices, two updates give the unsliced update's losses and parameters (float tolerance)."""
    cfg = tiny_config(cql)
    data = random_transitions(200, seed=4)
    shifts = [0.0, 8.0]
    results = []
    real = C.num_slices
    for slice_bytes in (1 << 30, 1):
        monkeypatch.setattr(C, "CPU_SLICE_BYTES", slice_bytes)
        calls: list[int] = []
        monkeypatch.setattr(C, "num_slices", lambda *a, calls=calls: calls.append(real(*a)) or calls[-1])
        agent = cql.make(cfg, SPACES, members=2, seed=3)
        buf = buffer_for(data, shifts, seed=5)
        metrics = [agent.update(buf.sample(cfg.batch_size)) for _ in range(2)]
        results.append((metrics, agent.state_dict()["modules"], max(calls)))
    (m0, p0, n0), (m1, p1, n1) = results
    assert n0 == 1 and n1 == cfg.batch_size  # one slice, then one state per slice
    for a, b in zip(m0, m1):
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    for net in p0:
        for name in p0[net]:
            torch.testing.assert_close(p0[net][name], p1[net][name], rtol=1e-5, atol=1e-6, msg=f"{net}.{name}")
