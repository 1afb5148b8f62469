"""Helpers shared by the offline-algorithm tests: tiny data, tiny configs, parameter snapshots."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import torch

from offshift.algos import bcq
from offshift.algos.registry import Spaces
from offshift.buffer import Buffer, reward_columns
from offshift.data.transitions import DatasetMeta, Transitions, episode_starts_from_flags

OBS_DIM, ACT_DIM = 3, 2
SPACES = Spaces(obs_shape=(OBS_DIM,), discrete=False, action_dim=ACT_DIM, action_low=(-1.0,) * ACT_DIM,
                action_high=(1.0,) * ACT_DIM)


def tiny_config(mod: Any, **overrides: Any) -> Any:
    """A config with 2x16 networks and batch 32: each update is ~1 ms."""
    if mod is bcq:
        base = dict(actor_hidden=(16, 16), critic_hidden=(16, 16), vae_hidden=(16, 16), batch_size=32,
                    num_sampled_actions=4, num_eval_actions=8)
    elif mod.__name__.endswith(".iql"):
        base = dict(actor_hidden=(16, 16), critic_hidden=(16, 16), value_hidden=(16, 16), batch_size=32)
    else:
        base = dict(actor_hidden=(16, 16), critic_hidden=(16, 16), batch_size=32, num_random=3, policy_eval_start=0)
    return mod.Config(**{**base, **overrides})


def random_transitions(n: int = 400, *, seed: int = 0, term_prob: float = 0.05) -> Transitions:
    """Random continuous data with terminations (so absorbing vs plain modes differ).

    Rewards are multiples of 2^-12 in (-2, 2), so ``r + b`` and ``r + b/(1-gamma)`` for the
    tests' b = 1, gamma = 0.99 are exact in the buffer's float32: the shift == init-offset test
    then measures the algorithm, not the rounding of the relabeled rewards.
    """
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    next_obs = np.concatenate([obs[1:], rng.normal(size=(1, OBS_DIM)).astype(np.float32)])
    terms = rng.random(n) < term_prob
    truncs = np.zeros(n, dtype=bool)
    truncs[-1] = not terms[-1]
    return Transitions.validated(
        observations=obs,
        actions=rng.uniform(-1, 1, size=(n, ACT_DIM)).astype(np.float32),
        rewards=(np.round(4096 * (np.sin(obs[:, 0]) + 0.1 * rng.normal(size=n)).clip(-1.9, 1.9))
                 / 4096).astype(np.float32),
        next_observations=next_obs,
        terminations=terms,
        truncations=truncs,
        episode_starts=episode_starts_from_flags(terms, truncs),
        meta=DatasetMeta(env_id="Synthetic-v0"),
    )


def buffer_for(data: Transitions, shifts: list[float], *, terminal_mode: str = "plain", gamma: float = 0.99,
               seed: int = 0) -> Buffer:
    rewards = reward_columns(data, shifts, terminal_mode=terminal_mode, gamma=gamma)
    return Buffer.from_transitions(data, rewards, seed=seed)


def snapshot(agent: Any) -> dict[str, torch.Tensor]:
    """Every tensor in the agent's state (networks, targets, optimizers' moments), cloned."""
    out: dict[str, torch.Tensor] = {}

    def walk(prefix: str, obj: Any) -> None:
        if isinstance(obj, torch.Tensor):
            out[prefix] = obj.detach().clone()
        elif isinstance(obj, dict):
            for k, v in obj.items():
                walk(f"{prefix}/{k}", v)
        elif isinstance(obj, (list, tuple)):
            for i, v in enumerate(obj):
                walk(f"{prefix}/{i}", v)

    walk("", agent.state_dict())
    return out


def assert_states_close(eager: Any, compiled: Any, *, rtol: float = 1e-4, atol: float = 1e-5) -> None:
    """Two agents' states hold the same tensors: step counts and integer state (generators) equal,
    the rest to float tolerance (a compiled path against eager)."""
    sa, sb = snapshot(eager), snapshot(compiled)
    assert sa.keys() == sb.keys()
    for k in sa:
        if k.endswith("/step") or not sa[k].is_floating_point():
            assert torch.equal(sa[k], sb[k]), k
        else:
            torch.testing.assert_close(sb[k], sa[k], rtol=rtol, atol=atol, msg=k)


def assert_states_equal(a: Any, b: Any) -> None:
    """Two agents' states, tensor for tensor, bit for bit."""
    sa, sb = snapshot(a), snapshot(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def assert_resumed_agent_continues(agent: Any, buf: Buffer, fresh: Any, data: Transitions, shifts: list[float],
                                   n: int = 3) -> None:
    """``fresh`` (an agent of other seed) loaded from ``agent``'s checkpoint, and a buffer of
    ``data`` and ``shifts`` from ``buf``'s sampling state: ``n`` more updates of each leave the
    two agents' states equal bit for bit."""
    fresh.load_state_dict(roundtrip(agent.state_dict()))
    resumed_buf = buffer_for(data, shifts, seed=0)
    resumed_buf.load_state_dict(buf.state_dict(include_data=False))
    run_updates(agent, buf, n)
    run_updates(fresh, resumed_buf, n)
    assert_states_equal(agent, fresh)


def network_params(agent: Any) -> dict[str, torch.Tensor]:
    return {k: v for k, v in snapshot(agent).items() if k.startswith("/modules/") or k.startswith("/log_alpha")}


def roundtrip(state: dict[str, Any]) -> dict[str, Any]:
    """Save and load a state dict the way a checkpoint does (weights_only: no arbitrary unpickling)."""
    f = io.BytesIO()
    torch.save(state, f)
    f.seek(0)
    return torch.load(f, weights_only=True)


def run_updates(agent: Any, buf: Buffer, n: int) -> None:
    """``n`` updates on minibatches of the agent's configured size."""
    for _ in range(n):
        agent.update(buf.sample(agent.config.batch_size))


def assert_same_seed_is_bitwise_deterministic(mod: Any) -> None:
    """Same seed -> bit-identical state after 20 updates; another seed -> a different one."""
    data = random_transitions()
    states = []
    for seed in (5, 5, 6):
        agent = mod.make(tiny_config(mod), SPACES, members=2, seed=seed)
        run_updates(agent, buffer_for(data, [0.0, 1.0], seed=1), 20)
        states.append(snapshot(agent))
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    assert not all(torch.equal(states[0][k], states[2][k]) for k in states[0])
