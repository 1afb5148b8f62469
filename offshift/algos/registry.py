"""Algorithm names -> modules, imported lazily so that ``offshift --help`` stays fast.

Every algorithm module offers:

* ``Config`` -- a frozen, kw-only dataclass whose defaults are the original authors'
  hyper-parameters (source of each in a comment), validated in ``__post_init__``;
* ``PRESETS: dict[str, dict]`` -- named overrides (``paper`` = defaults, ``small`` = a
  documented reduced scale that runs in minutes on two cores);
* ``make(config, spaces, *, members, seed, device, init_offsets=None) -> Agent``.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from offshift.errors import ConfigError

OFFLINE = {"bcq": "offshift.algos.bcq", "cql": "offshift.algos.cql"}
ONLINE = {
    "td3": "offshift.algos.td3",
    "ensemble-td3": "offshift.algos.td3",
    "bootstrapped-td3": "offshift.algos.td3",
    "rrs": "offshift.algos.td3",
    "dqn": "offshift.algos.dqn",
    "rnd": "offshift.algos.dqn",
}


def algorithm_module(name: str, *, kind: str | None = None) -> ModuleType:
    table = {"offline": OFFLINE, "online": ONLINE}.get(kind or "", {**OFFLINE, **ONLINE})
    if name not in table:
        raise ConfigError(f"unknown algorithm '{name}'; choose one of {', '.join(sorted(table))}")
    return importlib.import_module(table[name])


def make_config(name: str, preset: str = "paper", **overrides: Any) -> Any:
    """``Config`` for algorithm ``name``: the name's implied fields, then a preset, then overrides.

    A module serving several names (td3.py: td3, ensemble-td3, bootstrapped-td3, rrs)
    lists each name's implied fields in ``NAME_DEFAULTS`` (e.g. ``{"variant": "rrs"}``).
    """
    module = algorithm_module(name)
    presets = getattr(module, "PRESETS", {"paper": {}})
    if preset not in presets:
        raise ConfigError(f"unknown preset '{preset}' for '{name}'; choose one of {', '.join(sorted(presets))}")
    implied = getattr(module, "NAME_DEFAULTS", {}).get(name, {})
    fields = {f.name for f in dataclasses.fields(module.Config)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ConfigError(f"'{name}' has no option {', '.join(unknown)}; its options are {', '.join(sorted(fields))}")
    return module.Config(**{**implied, **presets[preset], **overrides})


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
    def from_gym(cls, observation_space: Any, action_space: Any) -> "Spaces":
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
