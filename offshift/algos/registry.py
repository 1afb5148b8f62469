"""One declared spec per algorithm name; the one config builder.

Every algorithm is a module (imported lazily, so that ``offshift --help`` stays fast) that offers:

* ``Config`` -- a frozen, kw-only dataclass whose defaults are the original authors'
  hyper-parameters (source of each in a comment), validated in ``__post_init__``;
* ``PRESETS: dict[str, dict]`` -- named overrides (``paper``, and ``small`` = a documented
  reduced scale that runs in minutes on two cores);
* ``make(config, spaces, *, members=None, seed=0, device="cpu", init_offsets=None, dtype=None) -> Agent``.

and one :class:`AlgorithmSpec` line in :data:`SPECS`: whether it trains offline or online,
on which action space, which Config fields its name implies and which Config fields the
runners read beyond those every Config has (:data:`RUNNER_FIELDS`). Adding an algorithm is
its module plus its line here; the runners (``offshift train``, ``online``, ``sweep``,
``quickstart``) read nothing else.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np

from offshift.errors import ConfigError

KINDS = ("offline", "online")
ACTION_SPACES = ("continuous", "discrete")

RUNNER_FIELDS: dict[str, tuple[str, ...]] = {
    # Offline: the Trainer samples batch_size rows; gamma is the discount of the absorbing
    # relabel and of the init offset -b/(1-gamma). The run's shifts are OfflineRunConfig.shifts.
    "offline": ("batch_size", "gamma"),
    # Online: the collector relabels each reward column with shifts (one per member), acts at
    # random for start_steps, steps train_frequency env steps per update into buffer_size rows.
    "online": ("batch_size", "gamma", "shifts", "start_steps", "train_frequency", "buffer_size"),
}
"""Config fields every algorithm of a kind has, because its runner reads them."""

LEGACY_SHIFT_FIELDS = ("shift", "reward_shift")
"""Older spellings of a single shift (DQN/RND ``shift``, TD3 ``reward_shift``, in committed
sweep specs and records' overrides): ``make_config`` reads ``shift=b`` as ``shifts=(b,)``."""


@dataclass(frozen=True, kw_only=True)
class AlgorithmSpec:
    """What the runners know about an algorithm: its declaration, not its module's attributes."""

    name: str
    """Registry name (``--algo``, ``algorithms`` in sweep specs, the records' ``algorithm``)."""
    kind: str
    """``offline`` (``offshift train``: a dataset relabeled once into the buffer) or ``online``
    (``offshift online``: a collector relabels each transition at insert)."""
    action_space: str
    """``continuous`` (a bounded Box) or ``discrete``."""
    module: str | Any
    """Import path of the module with ``Config``, ``PRESETS`` and ``make`` (or the module object
    itself: tests and plug-ins)."""
    implied: Mapping[str, Any] = field(default_factory=dict)
    """Config fields the name implies (one module may serve several names: td3.py's variants)."""
    warmups: Mapping[str, str | None] = field(default_factory=dict)
    """Warm-ups counted in updates: count field -> its budget-fraction field (or None). The
    offline runner resolves a fraction against ``--steps`` and refuses a budget that ends
    inside the warm-up (every shift would then train the same thing)."""
    budget_fields: tuple[str, ...] = ()
    """Fields that count the run's own budget (a schedule's length): set to ``--steps`` unless
    given in the overrides."""
    collector_fields: tuple[str, ...] = ()
    """Online: Config fields handed to the collector by name (``mask_prob``, ``minigrid_obs``)."""
    ensemble: bool = False
    """The members are one agent's critics (rrs, ensemble-td3, bootstrapped-td3): its run record
    has no single ``shift`` (None), only ``shifts``. Otherwise each member is a run of its own
    shift (record ``shift`` = that member's)."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"{self.name}: kind must be one of {KINDS}, got {self.kind!r}")
        if self.action_space not in ACTION_SPACES:
            raise ValueError(f"{self.name}: action_space must be one of {ACTION_SPACES}, got {self.action_space!r}")
        if self.collector_fields and self.kind != "online":
            raise ValueError(f"{self.name}: collector_fields are for online algorithms")

    @property
    def discrete(self) -> bool:
        return self.action_space == "discrete"

    @property
    def reads(self) -> tuple[str, ...]:
        """Every Config field a runner reads (a test checks each spec's Config has them)."""
        extra = [*self.warmups, *(f for f in self.warmups.values() if f), *self.budget_fields, *self.collector_fields]
        return tuple(dict.fromkeys([*RUNNER_FIELDS[self.kind], *extra]))

    def load(self) -> ModuleType:
        """The algorithm's module (``Config``, ``PRESETS``, ``make``)."""
        module = importlib.import_module(self.module) if isinstance(self.module, str) else self.module
        missing = [a for a in ("Config", "PRESETS", "make") if not hasattr(module, a)]
        if missing:
            raise ConfigError(f"algorithm '{self.name}': its module lacks {', '.join(missing)}")
        return module

    @property
    def config_fields(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self.load().Config))

    def check_spaces(self, spaces: Spaces, where: str) -> None:
        """The env's action space must be the one this algorithm trains on, with finite bounds."""
        if self.discrete and not spaces.discrete:
            raise ConfigError(
                f"algorithm '{self.name}' needs a discrete action space but '{where}' has a continuous "
                f"{spaces.action_dim}-dimensional one; use one of {', '.join(names(self.kind, 'continuous'))}"
            )
        if not self.discrete and spaces.discrete:
            raise ConfigError(
                f"algorithm '{self.name}' needs a continuous (Box) action space but '{where}' has "
                f"{spaces.action_dim} discrete actions; use one of {', '.join(names(self.kind, 'discrete'))}"
            )
        if not spaces.discrete:
            assert spaces.action_low is not None and spaces.action_high is not None
            if not all(math.isfinite(x) for x in (*spaces.action_low, *spaces.action_high)):
                raise ConfigError(f"'{where}' has an unbounded action space; '{self.name}' needs finite action bounds")


# One line per algorithm name.
SPECS: tuple[AlgorithmSpec, ...] = (
    AlgorithmSpec(name="bcq", kind="offline", action_space="continuous", module="offshift.algos.bcq"),
    AlgorithmSpec(name="cql", kind="offline", action_space="continuous", module="offshift.algos.cql",
                  warmups={"policy_eval_start": "policy_eval_fraction"}),
    AlgorithmSpec(name="iql", kind="offline", action_space="continuous", module="offshift.algos.iql",
                  budget_fields=("actor_lr_decay_steps",)),
    AlgorithmSpec(name="td3", kind="online", action_space="continuous", module="offshift.algos.td3",
                  implied={"variant": "td3"}, collector_fields=("mask_prob",)),
    AlgorithmSpec(name="ensemble-td3", kind="online", action_space="continuous", module="offshift.algos.td3",
                  implied={"variant": "ensemble-td3"}, collector_fields=("mask_prob",), ensemble=True),
    AlgorithmSpec(name="bootstrapped-td3", kind="online", action_space="continuous", module="offshift.algos.td3",
                  implied={"variant": "bootstrapped-td3"}, collector_fields=("mask_prob",), ensemble=True),
    AlgorithmSpec(name="rrs", kind="online", action_space="continuous", module="offshift.algos.td3",
                  implied={"variant": "rrs"}, collector_fields=("mask_prob",), ensemble=True),
    AlgorithmSpec(name="dqn", kind="online", action_space="discrete", module="offshift.algos.dqn",
                  implied={"rnd": False}, collector_fields=("minigrid_obs",)),
    AlgorithmSpec(name="rnd", kind="online", action_space="discrete", module="offshift.algos.dqn",
                  implied={"rnd": True}, collector_fields=("minigrid_obs",)),
)

_BY_NAME: dict[str, AlgorithmSpec] = {s.name: s for s in SPECS}
assert len(_BY_NAME) == len(SPECS), "two specs share a name"


def names(kind: str | None = None, action_space: str | None = None) -> tuple[str, ...]:
    """Registered names, in :data:`SPECS` order, optionally of one kind and/or action space."""
    return tuple(s.name for s in SPECS if kind in (None, s.kind) and action_space in (None, s.action_space))


def spec(name: str | AlgorithmSpec, *, kind: str | None = None) -> AlgorithmSpec:
    """The spec of ``name`` (a spec is returned as it is); :class:`ConfigError` for an unknown
    name or one of another ``kind``."""
    if isinstance(name, AlgorithmSpec):
        found: AlgorithmSpec | None = name
    else:
        found = _BY_NAME.get(name)
    if found is None or (kind is not None and found.kind != kind):
        other = (f" here (it trains {found.kind}: offshift {'train' if found.kind == 'offline' else 'online'})"
                 if found else "")
        raise ConfigError(f"unknown algorithm '{name}'{other}; choose one of {', '.join(names(kind))}")
    return found


def make_config(
    name: str | AlgorithmSpec,
    preset: str = "paper",
    overrides: Mapping[str, Any] | None = None,
    *,
    steps: int | None = None,
    **fields: Any,
) -> Any:
    """The algorithm's ``Config``: the name's implied fields, then the preset, then the overrides
    (``overrides`` and keyword ``fields`` together; the two may not disagree).

    The one config builder of every runner. ``steps`` (the run's budget, when the caller
    knows it) resolves the spec's budget-derived fields: a warm-up's fraction field becomes
    its count ``round(fraction * steps)`` (an explicit count in the overrides replaces a
    preset's fraction), and each ``budget_fields`` field is set to ``steps`` unless given.
    A legacy single shift (``shift=b`` or ``reward_shift=b``) is read as ``shifts=(b,)``.
    Overrides are type-checked against the declared field types (:func:`check_overrides`).
    """
    s = spec(name)
    module = s.load()
    given = dict(overrides or {})
    for k, v in fields.items():
        if k in given and given[k] != v:
            raise ConfigError(f"{k}={v!r} disagrees with {k}={given[k]!r} in the overrides")
        given[k] = v
    config_fields = set(s.config_fields)
    if "shifts" in config_fields:
        given = _legacy_shift(s.name, given)
    presets = module.PRESETS
    if preset not in presets:
        raise ConfigError(f"unknown preset '{preset}' for '{s.name}'; choose one of {', '.join(sorted(presets))}")
    unknown = sorted(set(given) - config_fields)
    if unknown:
        raise ConfigError(f"'{s.name}' has no option {', '.join(unknown)}; its options are "
                          f"{', '.join(sorted(config_fields))}")
    for k, v in s.implied.items():
        if k in given and given[k] != v:
            raise ConfigError(f"'{s.name}' implies {k}={v!r}; got {k}={given[k]!r} (choose the algorithm by its name)")
    check_overrides(s, given, flag="")
    values = {**s.implied, **presets[preset], **given}
    for count, fraction in s.warmups.items():
        if fraction is None:
            continue
        if count in given:
            if given.get(fraction) is not None:
                raise ConfigError(f"{count}={given[count]} and {fraction}={given[fraction]} both set; give one")
            values[fraction] = None  # the explicit count is the warm-up
        if values.get(fraction) is not None and steps is not None:
            values[count] = round(float(values[fraction]) * steps)
    if steps is not None:
        for budget in s.budget_fields:
            if budget not in given:
                values[budget] = int(steps)
    return module.Config(**values)


def _legacy_shift(name: str, given: dict[str, Any]) -> dict[str, Any]:
    legacy = [k for k in LEGACY_SHIFT_FIELDS if k in given]
    if not legacy:
        return given
    if len(legacy) > 1 or "shifts" in given:
        named = sorted(k for k in (*LEGACY_SHIFT_FIELDS, "shifts") if k in given)
        raise ConfigError(f"'{name}': give the shift once, as shifts (got {', '.join(named)})")
    value = given.pop(legacy[0])
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{legacy[0]}={value!r}: one number (the older spelling of shifts=[b])")
    given["shifts"] = (float(value),)
    return given


def check_overrides(algo: str | AlgorithmSpec, overrides: Mapping[str, Any], flag: str = "--set") -> None:
    """Each override has the type its Config field declares, and numbers are finite.

    ``--set actor_lr=abc`` (a string) or ``=nan`` would otherwise reach torch as a learning rate;
    raise :class:`ConfigError` naming the field, the value and the expected type. Unknown
    fields are left to :func:`make_config`.
    """
    s = spec(algo)
    types = {f.name: str(f.type) for f in dataclasses.fields(s.load().Config)}
    for key, value in overrides.items():
        declared = types.get(key)
        if declared is None:
            continue
        optional = "None" in declared
        base = declared.replace("| None", "").replace("None |", "").strip()
        if value is None:
            if optional:
                continue
            ok = False
        elif base == "bool":
            ok = isinstance(value, bool)
        elif base == "int":
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif base == "float":
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        elif base == "str":
            ok = isinstance(value, str)
        elif base.startswith("tuple[int"):
            ok = isinstance(value, (tuple, list)) and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        elif base.startswith("tuple[float"):
            ok = isinstance(value, (tuple, list)) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
        else:
            continue
        if not ok:
            want = {"bool": "true or false", "int": "an integer", "float": "a finite number", "str": "a string"}.get(
                base, "a list of integers" if base.startswith("tuple[int") else
                "a list of finite numbers" if base.startswith("tuple[float") else base)
            raise ConfigError(f"{flag + ' ' if flag else ''}{key}={_shown(value)}: {s.name}.{key} must be {want}"
                              + (" or null" if optional else ""))


def _shown(value: Any) -> str:
    import json

    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return json.dumps(value) if isinstance(value, (str, list, tuple, bool)) or value is None else str(value)


@dataclass(frozen=True, kw_only=True)
class Spaces:
    """The parts of an env's spaces an algorithm needs to build its networks."""

    obs_shape: tuple[int, ...]
    discrete: bool
    action_dim: int
    """Continuous: number of action dimensions. Discrete: number of actions."""
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None

    @property
    def obs_dim(self) -> int:
        return int(np.prod(self.obs_shape))

    @property
    def max_action(self) -> float:
        """Symmetric bound for tanh-squashed actors (MuJoCo tasks are [-1, 1] or [-k, k])."""
        assert self.action_high is not None
        return float(max(abs(x) for x in self.action_high))

    @classmethod
    def from_gym(cls, observation_space: Any, action_space: Any) -> Spaces:
        from gymnasium import spaces as gs

        if not isinstance(observation_space, gs.Box):
            raise ConfigError(f"observation space must be a Box, got {type(observation_space).__name__}")
        if isinstance(action_space, gs.Discrete):
            return cls(obs_shape=tuple(observation_space.shape), discrete=True, action_dim=int(action_space.n))
        if isinstance(action_space, gs.Box) and len(action_space.shape) == 1:
            return cls(
                obs_shape=tuple(observation_space.shape),
                discrete=False,
                action_dim=int(action_space.shape[0]),
                action_low=tuple(float(x) for x in action_space.low),
                action_high=tuple(float(x) for x in action_space.high),
            )
        raise ConfigError(f"unsupported action space {action_space}")
