"""The CUDA path: the same algorithms, vectorized members and trainer on a GPU (marked ``gpu``).

Skipped where torch sees no CUDA device (every CPU machine, CI included); run with
``python -m pytest -m gpu tests/test_gpu.py`` or ``benchmarks/gpu_check.sh`` on a GPU.
CUDA draws other random numbers than the CPU, so these tests check the GPU against itself
(member == single run, the same seed gives the same numbers) and against the CPU only where
no noise is drawn (one critic forward).
"""

from __future__ import annotations

import os

import pytest
import torch

from offshift.algos import bcq, cql, dqn, iql, td3
from offshift.algos.registry import Spaces, make_config, spec
from offshift.buffer import Batch, Buffer, reward_columns

from offline_utils import SPACES, random_transitions, tiny_config

# OFFSHIFT_GPU_TEST_DEVICE=cpu runs these checks' logic on the CPU (how they were checked without a GPU).
DEVICE = os.environ.get("OFFSHIFT_GPU_TEST_DEVICE", "cuda")
pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(DEVICE == "cuda" and not torch.cuda.is_available(), reason="needs a CUDA device")]

OFFLINE = {"bcq": bcq, "cql": cql, "iql": iql}


def _updates(agent, buf: Buffer, batch: int, n: int) -> list[dict[str, torch.Tensor]]:
    return [agent.update(buf.sample(batch)) for _ in range(n)]


def _buffer(data, shifts, seed: int) -> Buffer:
    return Buffer.from_transitions(data, reward_columns(data, shifts), device=DEVICE, seed=seed)


def _assert_nets_close(eager, compiled, nets) -> None:
    """The named networks of an eager and a compiled agent, tensor for tensor, to float tolerance."""
    for net in nets:
        a, b = getattr(eager, net).state_dict(), getattr(compiled, net).state_dict()
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=f"{net} {k}")


@pytest.mark.parametrize("name", sorted(OFFLINE))
def test_member_of_a_gpu_sweep_is_its_single_run(name):
    mod = OFFLINE[name]
    cfg = tiny_config(mod)
    data = random_transitions(300, seed=1)
    shifts = [0.0, 5.0]
    sweep = mod.make(cfg, SPACES, members=2, seed=7, device=DEVICE)
    m_sweep = _updates(sweep, _buffer(data, shifts, 11), cfg.batch_size, 20)
    for m, b in enumerate(shifts):
        single = mod.make(cfg, SPACES, members=1, seed=7, device=DEVICE)
        m_single = _updates(single, _buffer(data, [b], 11), cfg.batch_size, 20)
        for k, v in m_single[-1].items():
            if v.dim() and v.shape[0] == 1:
                torch.testing.assert_close(m_sweep[-1][k][m], v[0], rtol=1e-4, atol=1e-4, msg=f"{name} {k}")


@pytest.mark.parametrize("name", sorted(OFFLINE))
def test_same_seed_same_numbers_on_the_gpu(name):
    mod = OFFLINE[name]
    cfg = tiny_config(mod)
    data = random_transitions(300, seed=2)
    runs = []
    for _ in range(2):
        agent = mod.make(cfg, SPACES, members=2, seed=3, device=DEVICE)
        runs.append([{k: v.cpu() for k, v in m.items()}
                     for m in _updates(agent, _buffer(data, [0.0, 8.0], 5), cfg.batch_size, 10)])
    for a, b in zip(*runs, strict=True):
        for k in a:
            assert torch.equal(a[k], b[k]), k


def test_critic_forward_matches_the_cpu():
    cfg = tiny_config(cql)
    cpu = cql.make(cfg, SPACES, members=2, seed=0)
    gpu = cql.make(cfg, SPACES, members=2, seed=0, device=DEVICE)
    obs, act = torch.randn(1, 32, SPACES.obs_dim), torch.rand(2, 32, SPACES.action_dim) * 2 - 1
    torch.testing.assert_close(gpu.q_values(obs.to(DEVICE), act.to(DEVICE)).cpu(), cpu.q_values(obs, act),
                               rtol=1e-4, atol=1e-5)


def test_td3_family_updates_on_the_gpu():
    spaces = Spaces(obs_shape=(5,), discrete=False, action_dim=2, action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    for kind in ("td3", "rrs", "bootstrapped-td3"):
        cfg = make_config(spec(kind, kind="online"), "small", {"batch_size": 16})
        agent = td3.make(cfg, spaces, seed=0, device=DEVICE)
        g = torch.Generator().manual_seed(0)
        K = agent.members
        batch = Batch(observations=torch.randn(16, 5, generator=g), actions=torch.rand(16, 2, generator=g) * 2 - 1,
                      rewards=torch.randn(16, K, generator=g), next_observations=torch.randn(16, 5, generator=g),
                      terminations=torch.zeros(16),
                      masks=torch.ones(16, K) if kind == "bootstrapped-td3" else None)
        for _ in range(3):
            metrics = agent.update(batch)
        assert all(torch.isfinite(v).all() for v in metrics.values()), kind


def test_bcq_whole_update_compiled_on_the_device_matches_eager():
    """compile=True (the whole update as one graph, Adam as tensor ops whose step counts stay
    on the CPU as torch's Adam keeps them) runs on the device and agrees with eager there."""
    data = random_transitions(300, seed=4)
    agents = [bcq.make(tiny_config(bcq, compile=flag), SPACES, members=2, seed=3, device=DEVICE)
              for flag in (False, True)]
    for agent in agents:
        _updates(agent, _buffer(data, [0.0, 1.0], 5), 16, 4)
    _assert_nets_close(*agents, ("actor", "critic"))


def test_td3_whole_update_compiled_on_the_device_matches_eager():
    """TD3-family compile=True (two graphs, the driving pair a device tensor) runs on the device and
    agrees with eager there, networks and targets."""
    spaces = Spaces(obs_shape=(5,), discrete=False, action_dim=2, action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    g = torch.Generator().manual_seed(0)
    batches = [Batch(observations=torch.randn(16, 5, generator=g), actions=torch.rand(16, 2, generator=g) * 2 - 1,
                     rewards=torch.randn(16, 3, generator=g), next_observations=torch.randn(16, 5, generator=g),
                     terminations=torch.zeros(16)) for _ in range(4)]
    agents = []
    for flag in (False, True):
        cfg = make_config(spec("rrs", kind="online"), "small", {"batch_size": 16, "compile": flag, "hidden": (32, 32)})
        agent = td3.make(cfg, spaces, seed=0, device=DEVICE)
        for b in batches:
            agent.update(b)
        agents.append(agent)
    _assert_nets_close(*agents, ("actor", "critic", "actor_target", "critic_target"))


def test_dqn_q_step_compiled_on_the_device_matches_eager():
    """DQN compile=True (the Q-learning step as a graph) runs on the device and agrees with eager."""
    spaces = Spaces(obs_shape=(4,), discrete=True, action_dim=3)
    g = torch.Generator().manual_seed(0)
    batches = [Batch(observations=torch.randn(32, 4, generator=g), actions=torch.randint(0, 3, (32,), generator=g),
                     rewards=torch.randn(32, 1, generator=g), next_observations=torch.randn(32, 4, generator=g),
                     terminations=torch.zeros(32)) for _ in range(4)]
    agents = []
    for flag in (False, True):
        agent = dqn.make(make_config(spec("dqn", kind="online"), "paper", {"compile": flag}), spaces, seed=0,
                         device=DEVICE)
        for b in batches:
            agent.update(b)
        agents.append(agent)
    _assert_nets_close(*agents, ("q", "q_target"))
