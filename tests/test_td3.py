"""TD3 family: configs, the RRS target, the switch rule, masks, determinism, parameter updates."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from offshift.algos import common as C
from offshift.algos import td3
from offshift.algos.registry import Spaces, make_config
from offshift.buffer import Batch
from offshift.errors import ConfigError

from offline_utils import assert_states_close, assert_states_equal

SPACES = Spaces(obs_shape=(5,), discrete=False, action_dim=2, action_low=(-1.0, -2.0), action_high=(1.0, 2.0))
SMALL = dict(hidden=(16, 16))


def agent(variant="td3", seed=0, **kw):
    cfg = make_config(variant, **{**SMALL, **kw})
    return td3.make(cfg, SPACES, seed=seed)


def target(a, b):
    """``a.td_target`` on a Batch: its reward columns ``[K, B]``, next observations and ``1 - terminations``."""
    return a.td_target(b.rewards.T, b.next_observations, 1.0 - b.terminations)


def batch(K=1, B=32, seed=0, masks=False, terminal=0.25):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        observations=torch.randn(B, 5, generator=g),
        actions=torch.rand(B, 2, generator=g) * 2 - 1,
        rewards=torch.randn(B, K, generator=g),
        next_observations=torch.randn(B, 5, generator=g),
        terminations=(torch.rand(B, generator=g) < terminal).float(),
        masks=(torch.rand(B, K, generator=g) < 0.5).float() if masks else None,
    )


# -- configs ----------------------------------------------------------------------------
def test_defaults_are_the_authors():
    c = td3.Config()
    assert ((c.hidden, c.actor_lr, c.critic_lr, c.batch_size, c.gamma, c.tau)
            == ((256, 256), 3e-4, 3e-4, 256, 0.99, 0.005))
    assert (c.policy_noise, c.noise_clip, c.policy_delay, c.exploration_noise) == (0.2, 0.5, 2, 0.1)
    assert c.start_steps == 25_000 and isinstance(c.start_steps, int)
    assert c.K == 1 and c.reward_shifts == (0.0,) and c.shifts is None


def test_registry_names_set_the_variant():
    assert make_config("rrs").variant == "rrs" and make_config("rrs").reward_shifts == (-0.5, 0.0, 0.5)
    assert make_config("ensemble-td3").reward_shifts == (0.0, 0.0, 0.0)
    assert make_config("bootstrapped-td3").K == 3
    assert make_config("td3", shifts=(-5.0,)).reward_shifts == (-5.0,)
    # the older spellings of one shift: shifts=(b,), in make_config and in the Config
    assert make_config("td3", reward_shift=-5.0) == make_config("td3", shift=-5.0) == td3.Config(reward_shift=-5.0)
    assert td3.Config(reward_shift=-5.0).shifts == (-5.0,)
    with pytest.raises(ConfigError, match="variant"):
        make_config("td3", variant="rrs")  # a name implies its variant
    assert make_config("td3", preset="small").start_steps == 1000
    with pytest.raises(ConfigError, match="no option"):
        make_config("td3", no_such_field=1)
    with pytest.raises(ConfigError, match="preset"):
        make_config("rrs", preset="huge")


def test_rrs_shift_grids_match_the_paper():
    # Sun et al. appendix C.2: RRS-7 0.5 uses -0.5, -0.33, -0.17, 0, 0.17, 0.33, 0.5; RRS-3 1.0 uses -1, 0, 1
    np.testing.assert_allclose(make_config("rrs", num_critics=7).reward_shifts,
                               [-0.5, -0.33, -0.17, 0, 0.17, 0.33, 0.5], atol=0.005)
    np.testing.assert_allclose(make_config("rrs", shift_range=1.0).reward_shifts, [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(
        make_config("rrs", num_critics=7, shift_range=1.0).reward_shifts, [-1, -0.67, -0.33, 0, 0.33, 0.67, 1],
        atol=0.005
    )
    assert make_config("rrs", shifts=(-2.0, 3.0)).K == 2


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(variant="rrs", num_critics=0), "num_critics"),
        (dict(variant="ensemble-td3", num_critics=-1), "num_critics"),
        (dict(variant="rrs", num_critics=3, shifts=(0.0, 1.0)), "shifts has 2 values but num_critics"),
        (dict(variant="rrs", shifts=()), "shifts"),
        (dict(variant="ensemble-td3", shifts=(0.0, 1.0)), "raw reward"),
        (dict(variant="bootstrapped-td3", shifts=(0.0,)), "raw reward"),
        (dict(variant="td3", shifts=(0.0, 1.0)), "one critic pair"),
        (dict(variant="td3", shifts=(float("nan"),)), "finite"),
        (dict(variant="td3", shifts=(1.0,), reward_shift=1.0), "not both"),
        (dict(variant="rrs", shifts=(0.0, 1.0), shift_range=1.0), "not both"),
        (dict(variant="ensemble-td3", shift_range=1.0), "shift_range applies to rrs"),
        (dict(variant="td3", switch_every=10), "switch_every applies"),
        (dict(variant="rrs", mask_prob=0.3), "mask_prob applies to bootstrapped-td3"),
        (dict(variant="td3", num_critics=2), "num_critics must be 1"),
        (dict(variant="sac"), "variant"),
        (dict(gamma=1.0), "gamma"),
        (dict(tau=1.5), "tau"),
        (dict(hidden=()), "hidden"),
        (dict(mask_prob=0.0), "mask_prob"),
        (dict(start_steps=-1), "start_steps"),
        (dict(compile=1), "compile must be a bool"),
    ],
)
def test_bad_configs(kw, match):
    with pytest.raises(ConfigError, match=match):
        td3.Config(**kw)


def test_make_rejects_discrete_spaces_and_wrong_members():
    with pytest.raises(ConfigError, match="continuous"):
        td3.make(td3.Config(), Spaces(obs_shape=(2,), discrete=True, action_dim=3))
    with pytest.raises(ConfigError, match="members"):
        td3.make(td3.Config(variant="rrs"), SPACES, members=2)


# -- the update ---------------------------------------------------------------------------
def _hand_q(mlp, member, x):
    """Plain per-member MLP, written out (the loop the vectorized model replaces)."""
    for i, layer in enumerate(mlp.layers):
        x = x @ layer.weight[member] + layer.bias[member, 0]
        if i < len(mlp.layers) - 1:
            x = torch.relu(x)
    return x


def test_rrs_critic_k_target_uses_b_k():
    a = agent("rrs", policy_noise=0.0)  # no smoothing noise: the target is a closed form
    K = a.K
    shifts = torch.tensor(a.reward_shifts)
    b = batch(K=1)
    raw = b.rewards[:, 0]
    b = Batch(b.observations, b.actions, raw[:, None] + shifts[None, :], b.next_observations,
              b.terminations)  # collector's columns
    y = target(a, b)  # [K, B]
    with torch.no_grad():
        a_next = _hand_q(a.actor_target, 0, b.next_observations)
        a_next = a.action_low + (a.action_high - a.action_low) * (torch.tanh(a_next) + 1) / 2
        x = torch.cat([b.next_observations, a_next], -1)
        for k in range(K):
            q1 = _hand_q(a.critic_target, k, x)[:, 0]
            q2 = _hand_q(a.critic_target, K + k, x)[:, 0]
            expected = raw + shifts[k] + 0.99 * (1 - b.terminations) * torch.min(q1, q2)
            torch.testing.assert_close(y[k], expected, rtol=1e-5, atol=1e-5)
        # the loss the update minimises is the sum over pairs of both twins' MSE to y_k
        xa = torch.cat([b.observations, b.actions], -1)
        loss = sum(
            ((_hand_q(a.critic, j * K + k, xa)[:, 0] - y[k]) ** 2).mean() for k in range(K) for j in range(2)
        )
    metrics = a.update(b)
    torch.testing.assert_close(metrics["critic_loss"].sum(), loss, rtol=1e-5, atol=1e-6)


def test_identical_pairs_differ_exactly_by_their_shift():
    a = agent("rrs", policy_noise=0.0)
    K = a.K
    with torch.no_grad():  # make every pair a copy of pair 0 so only the shift differs
        for layer in a.critic_target.layers:
            layer.weight[:K] = layer.weight[0]
            layer.weight[K:] = layer.weight[K]
            layer.bias[:K] = layer.bias[0]
            layer.bias[K:] = layer.bias[K]
    b = batch(K=1)
    shifts = torch.tensor(a.reward_shifts)
    b = Batch(b.observations, b.actions, b.rewards + shifts[None, :], b.next_observations, b.terminations)
    y = target(a, b)
    torch.testing.assert_close(y - y[:1], (shifts - shifts[0])[:, None].expand_as(y), rtol=0, atol=1e-6)


def test_termination_stops_bootstrapping_truncation_does_not():
    a = agent("td3")
    b = batch(K=1, terminal=0.0)
    y_cont = target(a, b)
    term = Batch(b.observations, b.actions, b.rewards, b.next_observations, torch.ones(32))
    torch.testing.assert_close(target(a, term)[0], b.rewards[:, 0])  # y = r exactly
    assert (y_cont[0] - b.rewards[:, 0]).abs().min() > 0  # a truncated (non-terminal) row bootstraps


def test_member_slice_forward_matches_full_forward():
    """The actor loss reads one critic through common.mlp_forward's member slice (detached weights)."""
    a = agent("rrs")
    x = torch.randn(1, 7, 7)
    full = a.critic(x.expand(2 * a.K, -1, -1))
    for k in range(2 * a.K):
        torch.testing.assert_close(C.mlp_forward(a.critic, x, detach_params=True, members=slice(k, k + 1))[0], full[k])


@pytest.mark.parametrize("variant", td3.VARIANTS)
def test_one_update_changes_every_trained_parameter(variant):
    a = agent(variant)
    b = batch(K=a.K, masks=a.bootstrapped)
    before = {n: p.detach().clone() for n, p in [*a.actor.named_parameters(),
                                                 *[("c." + n, p) for n, p in a.critic.named_parameters()]]}
    targets = [p.detach().clone() for p in [*a.actor_target.parameters(), *a.critic_target.parameters()]]
    a.update(b)
    a.update(b)  # policy_delay 2: the second update moves the actor and the targets
    after = {n: p for n, p in [*a.actor.named_parameters(), *[("c." + n, p) for n, p in a.critic.named_parameters()]]}
    for n, p in after.items():
        changed = (p.detach() != before[n]).flatten(1).any(1)  # per member
        assert changed.all(), \
            f"{variant}: parameter {n} unchanged for members {(~changed).nonzero().flatten().tolist()}"
    for t0, t1 in zip(targets, [*a.actor_target.parameters(), *a.critic_target.parameters()]):
        assert (t0 != t1).any()


def test_bootstrap_masks_select_each_heads_rows():
    a = agent("bootstrapped-td3")
    b = batch(K=3, masks=True)
    masks = b.masks.clone()
    masks[:, 1] = 0.0  # head 1 sees no row of this batch
    b = Batch(b.observations, b.actions, b.rewards, b.next_observations, b.terminations, masks)
    before = [layer.weight.detach().clone() for layer in a.critic.layers]
    a.update(b)
    for w0, layer in zip(before, a.critic.layers):
        changed = (layer.weight.detach() != w0).flatten(1).any(1)  # [2K]
        assert changed.tolist() == [True, False, True, True, False, True]


def test_actor_follows_the_driving_pair():
    """The delayed actor loss is -mean Q1_k(s, pi(s)) of the driving pair k, no other."""
    a = agent("rrs")
    b = batch(K=3)
    for k in range(3):
        c = copy.deepcopy(a)
        c.driver = k
        c.update(b)
        actor_before = copy.deepcopy(c.actor)
        m = c.update(b)  # second update: critic step, then the actor step against the new critic
        with torch.no_grad():
            pi = _hand_q(actor_before, 0, b.observations)
            pi = c.action_low + (c.action_high - c.action_low) * (torch.tanh(pi) + 1) / 2
            x = torch.cat([b.observations, pi], -1)
            losses = [-_hand_q(c.critic, j, x).mean() for j in range(2 * c.K)]
        torch.testing.assert_close(m["actor_loss"], losses[k], rtol=1e-5, atol=1e-6)
        assert all((m["actor_loss"] - losses[j]).abs() > 1e-4 for j in range(2 * c.K) if j != k)


# -- the switch rule ------------------------------------------------------------------
def test_switch_rule_redraws_only_after_switch_every_steps():
    a = agent("rrs", switch_every=1000)
    g = a.draw_gen.get_state()
    a.end_episode(step=999)  # fewer than 1000 steps since the draw at step 0: keep the pair
    assert a.last_switch == 0 and torch.equal(a.draw_gen.get_state(), g)
    a.end_episode(step=1000)
    assert a.last_switch == 1000 and not torch.equal(a.draw_gen.get_state(), g)
    a.end_episode(step=1700)
    assert a.last_switch == 1000
    a.end_episode(step=2200)
    assert a.last_switch == 2200
    drawn = set()
    for step in range(3200, 200_000, 1000):
        a.end_episode(step=step)
        drawn.add(a.driver)
    assert drawn == {0, 1, 2}  # uniform over the K pairs


def test_plain_td3_never_switches():
    a = agent("td3")
    a.end_episode(step=10**6)
    assert a.driver == 0 and a.last_switch == 0


def test_bootstrapped_acting_head_and_value_vote():
    a = agent("bootstrapped-td3")
    obs = torch.randn(1, 6, 5)
    act = a.act(obs)
    assert act.shape == (1, 6, 2)
    cand = a._pi(a.actor, obs[0])  # [K, B, act]
    for i in range(6):
        assert any(torch.equal(act[0, i], cand[k, i]) for k in range(a.K))
    e = a.explore(obs[0, 0], step=0)
    assert e.shape == (2,) and (e >= a.action_low).all() and (e <= a.action_high).all()


# -- determinism and checkpoints --------------------------------------------------------
def _run(a, n=4, K=1, masks=False):
    out = []
    for i in range(n):
        out.append({k: v.clone() for k, v in a.update(batch(K=K, seed=i, masks=masks)).items()})
    return out


@pytest.mark.parametrize("variant", ["td3", "rrs", "bootstrapped-td3"])
def test_same_seed_same_numbers(variant):
    a, b = agent(variant, seed=3), agent(variant, seed=3)
    K = a.K
    ma, mb = _run(a, K=K, masks=a.bootstrapped), _run(b, K=K, masks=a.bootstrapped)
    for x, y in zip(ma, mb):
        for k in x:
            assert torch.equal(x[k], y[k])
    for p, q in zip(a.actor.parameters(), b.actor.parameters()):
        assert torch.equal(p, q)
    c = agent(variant, seed=4)
    assert not all(torch.equal(p, q) for p, q in zip(a.critic.parameters(), c.critic.parameters()))


def test_state_dict_round_trip_continues_identically():
    a = agent("rrs", seed=1)
    _run(a, n=3, K=3)
    state = copy.deepcopy(a.state_dict())
    b = agent("rrs", seed=9)
    b.load_state_dict(state)
    x, y = a.update(batch(K=3, seed=11)), b.update(batch(K=3, seed=11))
    for k in x:
        assert torch.equal(x[k], y[k])
    obs = torch.randn(5)
    assert torch.equal(a.explore(obs, step=0), b.explore(obs, step=0))


def test_init_offsets_shift_both_twins_of_each_pair():
    a, b = agent("rrs", seed=0), td3.make(make_config("rrs", **SMALL), SPACES, seed=0,
                                          init_offsets=torch.tensor([1.0, -2.0, 3.0]))
    x = torch.randn(1, 4, 7).expand(6, -1, -1)
    diff = (b.critic(x) - a.critic(x))[..., 0]  # [2K, B]
    torch.testing.assert_close(diff, torch.tensor([1.0, -2.0, 3.0, 1.0, -2.0, 3.0])[:, None].expand(6, 4))
    with pytest.raises(ConfigError, match="init_offsets"):
        td3.make(make_config("rrs", **SMALL), SPACES, init_offsets=torch.zeros(2))


def test_export_reads_the_actor_of_the_shared_and_of_the_older_state_layout(tmp_path):
    from offshift.policies import actor_layers

    a = agent("td3")
    torch.save({"agent": a.state_dict()}, tmp_path / "shared.pt")  # networks under "modules"
    torch.save({"agent": {"actor": a.actor.state_dict()}}, tmp_path / "older.pt")  # checkpoints before it
    for name in ("shared.pt", "older.pt"):
        layers = actor_layers(tmp_path / name)
        assert len(layers) == len(a.actor.layers)
        for (w, b), layer in zip(layers, a.actor.layers):
            np.testing.assert_array_equal(w, layer.weight[0].detach().numpy())
            np.testing.assert_array_equal(b, layer.bias[0, 0].detach().numpy())


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["td3", "rrs", "bootstrapped-td3"])
def test_compiled_update_matches_eager_and_resumes(variant):
    """compile=True compiles the whole update (two graphs: with and without the delayed actor
    step): metrics and every tensor of the state are eager's to float tolerance, step counts and
    generators exact, over updates that cross a switch of the driving pair; a compiled agent
    resumed from a checkpoint continues bit for bit."""
    eager, compiled = agent(variant, seed=5), agent(variant, seed=5, compile=True)
    K = eager.K
    for i in range(7):
        if i == 4:  # a new driving pair for the last updates (the same draw on both)
            for a in (eager, compiled):
                a.end_episode(step=10_000)
            assert eager.driver == compiled.driver
        b = batch(K=K, seed=i, masks=eager.bootstrapped)
        me, mc = eager.update(b), compiled.update(b)
        assert me.keys() == mc.keys()
        for k in me:
            torch.testing.assert_close(mc[k], me[k], rtol=1e-4, atol=1e-5, msg=k)
    assert_states_close(eager, compiled)

    resumed = agent(variant, seed=99, compile=True)
    resumed.load_state_dict(copy.deepcopy(compiled.state_dict()))
    for i in range(3):
        b = batch(K=K, seed=20 + i, masks=eager.bootstrapped)
        x, y = compiled.update(b), resumed.update(b)
        assert all(torch.equal(x[k], y[k]) for k in x)
    assert_states_equal(compiled, resumed)
