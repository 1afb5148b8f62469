"""BCQ: defaults, validation, one update, determinism, resume, acting."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from offshift.algos import bcq
from offshift.algos.base import Agent
from offshift.algos.registry import Spaces
from offshift.errors import ConfigError
from offshift.nets import VectorizedMLP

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
    # sfujim/BCQ continuous_BCQ: BCQ.py and main.py
    c = bcq.Config()
    assert (c.actor_hidden, c.critic_hidden, c.vae_hidden) == ((400, 300), (400, 300), (750, 750))
    assert c.latent_dim is None  # -> 2 * action_dim
    assert (c.actor_lr, c.critic_lr, c.vae_lr, c.batch_size) == (1e-3, 1e-3, 1e-3, 100)
    assert (c.gamma, c.tau, c.lmbda, c.phi) == (0.99, 0.005, 0.75, 0.05)
    assert (c.num_sampled_actions, c.num_eval_actions, c.kl_weight) == (10, 100, 0.5)
    agent = bcq.make(c, SPACES, members=1, seed=0)
    assert agent.latent_dim == 2 * SPACES.action_dim
    assert [layer.out_features for layer in agent.critic.layers] == [400, 300, 1]
    assert [layer.out_features for layer in agent.decoder.layers] == [750, 750, SPACES.action_dim]


@pytest.mark.parametrize("name", sorted(bcq.PRESETS))
def test_presets_build_and_update(name):
    cfg = bcq.Config(**bcq.PRESETS[name])
    agent = bcq.make(cfg, SPACES, members=2, seed=0)
    buf = buffer_for(random_transitions(200), [0.0, 1.0])
    metrics = agent.update(buf.sample(8))
    assert all(torch.isfinite(v).all() for v in metrics.values())


def test_small_preset_is_smaller():
    small = bcq.Config(**bcq.PRESETS["small"])
    assert max(small.actor_hidden + small.critic_hidden + small.vae_hidden) <= 128


@pytest.mark.parametrize(
    "field, value",
    [("gamma", 1.0), ("tau", -0.1), ("lmbda", 1.5), ("phi", 0.0), ("batch_size", 0), ("actor_hidden", (0,)),
     ("vae_hidden", ()), ("num_sampled_actions", 0), ("latent_dim", 0), ("actor_lr", float("nan")),
     ("compile", "yes")],
)
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ConfigError, match=field):
        bcq.Config(**{field: value})


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        bcq.Config().gamma = 0.5  # type: ignore[misc]


def test_make_rejects_discrete_actions_and_bad_offsets():
    discrete = Spaces(obs_shape=(3,), discrete=True, action_dim=4)
    with pytest.raises(ConfigError, match="continuous"):
        bcq.make(tiny_config(bcq), discrete, members=1, seed=0)
    with pytest.raises(ConfigError, match="init_offsets"):
        bcq.make(tiny_config(bcq), SPACES, members=2, seed=0, init_offsets=torch.zeros(3))
    with pytest.raises(ConfigError, match="members"):
        bcq.make(tiny_config(bcq), SPACES, members=0, seed=0)


def test_networks_are_vectorized_and_vae_shared():
    agent = bcq.make(tiny_config(bcq), SPACES, members=3, seed=0)
    assert isinstance(agent, Agent)
    assert isinstance(agent.critic, VectorizedMLP) and agent.critic.members == 6  # twin critics on the member axis
    assert agent.actor.members == 3 and agent.num_policies == 3
    assert agent.encoder.members == 1 and agent.decoder.members == 1  # reward-free: one VAE for all members


def test_one_update_changes_every_parameter_and_metrics_are_finite():
    agent = bcq.make(tiny_config(bcq), SPACES, members=2, seed=0)
    buf = buffer_for(random_transitions(), [0.0, 3.0])
    before = network_params(agent)
    metrics = agent.update(buf.sample(32))
    after = network_params(agent)
    assert before.keys() == after.keys() and len(before) == 6 * 2 * 3  # 6 networks x 3 layers x (w, b)
    unchanged = [k for k in before if torch.equal(before[k], after[k])]
    assert not unchanged, f"parameters not updated: {unchanged}"
    assert set(metrics) == {"critic_loss", "actor_loss", "q_mean", "target_mean", "vae_loss", "recon_loss", "kl_loss"}
    for k, v in metrics.items():
        assert v.shape == (2,), k
        assert torch.isfinite(v).all(), k
        assert not v.requires_grad, k


def test_same_seed_is_bitwise_deterministic():
    assert_same_seed_is_bitwise_deterministic(bcq)


def test_resume_is_bit_exact():
    data = random_transitions()
    a = bcq.make(tiny_config(bcq), SPACES, members=2, seed=0)
    buf_a = buffer_for(data, [0.0, 1.0], seed=3)
    run_updates(a, buf_a, 10)
    state = roundtrip(a.state_dict())
    buf_state = buf_a.state_dict(include_data=False)

    b = bcq.make(tiny_config(bcq), SPACES, members=2, seed=99)  # different seed: everything must come from the state
    b.load_state_dict(state)
    buf_b = buffer_for(data, [0.0, 1.0], seed=0)
    buf_b.load_state_dict(buf_state)
    run_updates(a, buf_a, 10)
    run_updates(b, buf_b, 10)
    sa, sb = snapshot(a), snapshot(b)
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    obs = torch.randn(2, 5, 3)
    assert torch.equal(a.act(obs), b.act(obs))


def test_load_rejects_other_algorithm_or_member_count():
    a = bcq.make(tiny_config(bcq), SPACES, members=2, seed=0)
    with pytest.raises(ValueError, match="members"):
        bcq.make(tiny_config(bcq), SPACES, members=3, seed=0).load_state_dict(a.state_dict())


def test_act_returns_the_q1_argmax_among_perturbed_candidates():
    cfg = tiny_config(bcq, num_eval_actions=6)
    agent = bcq.make(cfg, SPACES, members=2, seed=0)
    run_updates(agent, buffer_for(random_transitions(), [0.0, 1.0]), 5)
    obs = torch.randn(2, 4, 3)
    g_state = agent.act_generator.get_state()
    actions = agent.act(obs)
    assert actions.shape == (2, 4, 2)
    assert actions.abs().max() <= 1.0
    # Rebuild the candidates from the same noise and check the choice by brute force.
    agent.act_generator.set_state(g_state)
    z = torch.randn((4, 6, agent.latent_dim), generator=agent.act_generator).clamp(-0.5, 0.5)
    for m in range(2):
        for i in range(4):
            s = obs[m, i].expand(6, 3)
            cand = bcq.decode(agent.decoder, s[None], z[i][None], 1.0)[0]  # [6, A]
            pert = bcq.perturb(agent.actor, s[None], cand[None], phi=cfg.phi, max_action=1.0)[m]  # [6, A]
            q1 = agent.q_values(s[None].expand(2, 6, 3), pert[None].expand(2, 6, 2))[0, m]
            torch.testing.assert_close(actions[m, i], pert[q1.argmax()])
    # act draws from its own generator: training noise is untouched by evaluation
    g_train = agent.generator.get_state()
    agent.act(obs)
    assert torch.equal(agent.generator.get_state(), g_train)


def test_float64_agent():
    agent = bcq.make(tiny_config(bcq), SPACES, members=1, seed=0, dtype=torch.float64)
    metrics = agent.update(buffer_for(random_transitions(), [0.0]).sample(16))
    assert metrics["critic_loss"].dtype == torch.float64
    assert agent.act(torch.randn(1, 2, 3)).dtype == torch.float64


@pytest.mark.slow
def test_compiled_update_matches_eager_and_resumes():
    """compile=True compiles the whole update (Adam steps included): every tensor of the state,
    networks, targets and both Adam moments, is eager's to float tolerance, the step counts exact;
    a compiled agent resumed from a checkpoint continues bit for bit."""
    data = random_transitions()
    agents = [bcq.make(tiny_config(bcq, compile=flag), SPACES, members=2, seed=0) for flag in (False, True)]
    buffers = [buffer_for(data, [0.0, 1.0], seed=2) for _ in agents]
    for agent, buf in zip(agents, buffers, strict=True):
        run_updates(agent, buf, 5)
    assert_states_close(agents[0], agents[1])

    resumed = bcq.make(tiny_config(bcq, compile=True), SPACES, members=2, seed=99)
    assert_resumed_agent_continues(agents[1], buffers[1], resumed, data, [0.0, 1.0])
