"""The algorithm contract: one declared spec per name, one config builder, one make() signature."""

from __future__ import annotations

import dataclasses
import inspect
import types

import pytest
import torch

from offshift.algos import registry
from offshift.algos.registry import AlgorithmSpec, Spaces, make_config, names, spec
from offshift.errors import ConfigError

BOX = Spaces(obs_shape=(3,), discrete=False, action_dim=2, action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
DISCRETE = Spaces(obs_shape=(3,), discrete=True, action_dim=4)


@pytest.mark.parametrize("name", names())
def test_every_spec_declares_what_its_runner_reads(name):
    s = spec(name)
    module = s.load()
    fields = {f.name for f in dataclasses.fields(module.Config)}
    assert set(s.reads) <= fields, f"{name}: the runners read {sorted(set(s.reads) - fields)}, its Config lacks them"
    assert set(s.implied) <= fields
    assert "paper" in module.PRESETS
    for preset in module.PRESETS:
        make_config(name, preset)  # every preset builds a valid Config
    assert make_config(name) == module.Config(**{**s.implied, **module.PRESETS["paper"]})  # the default preset: paper


@pytest.mark.parametrize("name", names())
def test_every_algorithm_has_the_same_make_signature(name):
    params = inspect.signature(spec(name).load().make).parameters
    assert list(params) == ["config", "spaces", "members", "seed", "device", "init_offsets", "dtype"]
    assert [p.kind for p in params.values()][2:] == [inspect.Parameter.KEYWORD_ONLY] * 5
    assert {k: params[k].default for k in ("members", "seed", "device", "init_offsets", "dtype")} == {
        "members": None, "seed": 0, "device": "cpu", "init_offsets": None, "dtype": None}


@pytest.mark.parametrize("name", names())
def test_every_agent_keeps_the_shared_names(name):
    s = spec(name)
    agent = s.load().make(make_config(name, **_tiny(name)), DISCRETE if s.discrete else BOX, seed=0)
    assert agent.num_updates == 0 and isinstance(agent.generator, torch.Generator)
    assert all(k.endswith("_optimizer") for k in vars(agent) if "optim" in k)
    state = agent.state_dict()
    assert state["algo"] == name and state["members"] == agent.members and state["num_updates"] == 0
    if s.kind == "online":
        assert len(agent.reward_shifts) == agent.members
        assert isinstance(agent.insert_bonus(torch.zeros(3), torch.zeros(3)), float)


def _tiny(name):
    return {"hidden": (8,)} if spec(name).kind == "online" else {"actor_hidden": (8,), "critic_hidden": (8,)}


def test_names_and_kinds():
    assert names() == tuple(s.name for s in registry.SPECS) and len(set(names())) == len(names())
    assert {"bcq", "cql"} <= set(names("offline"))  # a new algorithm adds its name, this test stays
    assert names("online") == ("td3", "ensemble-td3", "bootstrapped-td3", "rrs", "dqn", "rnd")
    assert names("online", "discrete") == ("dqn", "rnd")
    assert all(spec(n).kind == k for k in registry.KINDS for n in names(k))
    assert [s.name for s in registry.SPECS if s.ensemble] == ["ensemble-td3", "bootstrapped-td3", "rrs"]
    with pytest.raises(ConfigError, match="unknown algorithm 'sac'"):
        spec("sac")
    with pytest.raises(ConfigError, match="unknown algorithm 'dqn' here .*online"):
        spec("dqn", kind="offline")
    with pytest.raises(ValueError, match="kind"):
        AlgorithmSpec(name="x", kind="batch", action_space="continuous", module="x")


def test_one_config_builder_merges_preset_overrides_and_keywords():
    c = make_config("bcq", "small", {"tau": 0.01}, gamma=0.9)
    assert (c.actor_hidden, c.tau, c.gamma) == ((64, 64), 0.01, 0.9)
    with pytest.raises(ConfigError, match="disagrees"):
        make_config("bcq", "paper", {"tau": 0.01}, tau=0.02)
    with pytest.raises(ConfigError, match="no option"):
        make_config("bcq", no_such=1)
    with pytest.raises(ConfigError, match="unknown preset"):
        make_config("bcq", "huge")
    with pytest.raises(ConfigError, match="bcq.tau must be a finite number"):
        make_config("bcq", tau="fast")  # type-checked against the declared field type
    with pytest.raises(ConfigError, match="implies variant"):
        make_config("rrs", variant="td3")


def test_shifts_is_one_name_and_the_older_single_shift_spellings_map_onto_it():
    for name in ("td3", "dqn", "rnd"):
        assert make_config(name, shift=-1.0).shifts == make_config(name, reward_shift=-1.0).shifts == (-1.0,)
        assert make_config(name, shifts=[2]).shifts == (2.0,)
        with pytest.raises(ConfigError, match="give the shift once"):
            make_config(name, shift=-1.0, shifts=(0.0,))
    with pytest.raises(ConfigError, match="no option shift"):
        make_config("bcq", shift=1.0)  # offline shifts are the run's (OfflineRunConfig.shifts), not the algorithm's
    for name in names("online"):
        assert "shifts" in spec(name).config_fields
    for name in names():  # no Config keeps a second name for the shift
        assert not {"shift", "reward_shift"} & set(spec(name).config_fields)


def test_budget_fields_and_warmups_resolve_against_the_runs_steps():
    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Cfg:
        batch_size: int = 4
        gamma: float = 0.9
        decay_steps: int = 1_000_000

    fake = AlgorithmSpec(name="fake", kind="offline", action_space="continuous", budget_fields=("decay_steps",),
                         module=types.SimpleNamespace(Config=Cfg, PRESETS={"paper": {}}, make=None))
    assert "decay_steps" in fake.reads
    assert make_config(fake).decay_steps == 1_000_000  # no budget known: the default
    assert make_config(fake, steps=500).decay_steps == 500
    assert make_config(fake, "paper", {"decay_steps": 7}, steps=500).decay_steps == 7  # given: kept
    assert make_config("cql", "small", steps=1000).policy_eval_start == 80  # the warm-up fraction 0.08


def test_spec_checks_the_action_space():
    spec("td3").check_spaces(BOX, "Hopper-v5")
    with pytest.raises(ConfigError, match="needs a continuous"):
        spec("td3").check_spaces(DISCRETE, "CartPole-v1")
    with pytest.raises(ConfigError, match="needs a discrete"):
        spec("dqn").check_spaces(BOX, "Pendulum-v1")
    unbounded = dataclasses.replace(BOX, action_high=(float("inf"), 1.0))
    with pytest.raises(ConfigError, match="unbounded"):
        spec("rrs").check_spaces(unbounded, "X-v0")
