"""A member's numbers do not depend on its place in the batched model.

M members trained on the same rewards from the same initialisation must stay bitwise equal:
nothing in an update may treat member 0 differently from member M-1. torch's fused CPU Adam
broke that (its vectorised loop and its scalar tail round differently, so the parameters that
fall in a tensor's last ``numel % width`` elements were stepped differently: BCQ small with 5
identical members split at update 6, IQL's twelve at update 5), and a long run grows one ulp
into a few points of score. Member counts that are not multiples of a vector width are the
ones that catch it, hence 5 and 7.
"""

from __future__ import annotations

import pytest
import torch

from offshift.algos import bcq, cql, dqn, iql
from offshift.algos.registry import Spaces, make_config
from offshift.buffer import Batch

from offline_utils import SPACES, buffer_for, random_transitions, snapshot, tiny_config

DISCRETE = Spaces(obs_shape=(4,), discrete=True, action_dim=3)
OFFLINE = {
    "bcq": (bcq, {}),
    "cql": (cql, {}),
    "cql-lagrange": (cql, dict(with_lagrange=True, lagrange_thresh=1.0, deterministic_backup=False)),
    "iql": (iql, {}),
}


def unequal_members(state: dict[str, torch.Tensor], members: int) -> list[str]:
    """The state tensors (parameters, targets, optimizer moments) whose member slices are not all
    bitwise equal to member 0's. A leading axis of 2M is the twin critics (Q1 of every member,
    then Q2); a leading axis of 1 is a net all members share (BCQ's VAE, RND's nets), and 0-d
    tensors are step counts. Every other tensor must have a member axis, so nothing is skipped
    by accident."""
    bad, checked = [], 0
    for name, t in state.items():
        if t.dim() == 0 or t.dtype == torch.uint8 or t.shape[0] == 1:  # step counts, generator states, shared nets
            continue
        assert t.shape[0] in (members, 2 * members), f"{name}: leading axis {t.shape[0]} is no member axis"
        checked += 1
        v = t.reshape(-1, members, *t.shape[1:]) if t.shape[0] == 2 * members else t[None]
        if not all(torch.equal(v[:, m], v[:, 0]) for m in range(1, members)):
            bad.append(name)
    assert checked >= 12, f"only {checked} member tensors in the state"
    return bad


def assert_members_equal(agent, members: int, step: int) -> None:
    """After each of the first ten updates, then every tenth (no split seen so far has healed)."""
    if step > 9 and step % 10 != 9:
        return
    bad = unequal_members(snapshot(agent), members)
    assert not bad, f"update {step}: members differ in {bad[:4]}"


@pytest.mark.parametrize("members", [5, 7])
@pytest.mark.parametrize("case", sorted(OFFLINE))
def test_identical_offline_members_stay_bitwise_equal(case, members):
    mod, extra = OFFLINE[case]
    cfg = tiny_config(mod, **extra)
    agent = mod.make(cfg, SPACES, members=members, seed=3)
    buf = buffer_for(random_transitions(300, seed=4), [1.0] * members, seed=5)
    for step in range(60):
        agent.update(buf.sample(cfg.batch_size))
        assert_members_equal(agent, members, step)


@pytest.mark.parametrize("name", ["dqn", "rnd"])
def test_identical_dqn_members_stay_bitwise_equal(name):
    members = 5
    # RND's nets are shared; with the bonus computed per minibatch row ("sample") it enters the
    # Q update, which the default ("insert": the collector stores it in the reward) does not
    extra = dict(rnd_hidden=(32, 32), rnd_out=16, rnd_bonus_timing="sample") if name == "rnd" else {}
    # The shifts name the members; the update reads only the reward columns (the collector
    # writes r + b_m there), so identical columns make identical members.
    shifts = tuple(0.1 * m for m in range(members))
    agent = dqn.make(make_config(name, hidden=(16,), shifts=shifts, **extra), DISCRETE, seed=1)
    g = torch.Generator().manual_seed(0)
    for step in range(60):
        r = torch.randn(32, 1, generator=g).expand(32, members).contiguous()
        agent.update(Batch(torch.randn(32, 4, generator=g), torch.randint(0, 3, (32,), generator=g), r,
                           torch.randn(32, 4, generator=g), (torch.rand(32, generator=g) < 0.25).float()))
        assert_members_equal(agent, members, step)
