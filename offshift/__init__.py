"""offshift: what a reward shift r' = k*r + b does to value-based agents.

Data flows one way: source -> Transitions -> relabel -> Buffer -> algorithm.update
-> Trainer -> evaluate -> RunRecord -> leaderboard.

The library's entry points, importable from here (the README's "Python API" runs them)::

    data = offshift.load("hopper-medium-10k")          # a card, Minari id, folder or .hdf5 file
    shifted = offshift.relabel(data, shift=8.0)        # k*r + b on the rewards, nothing else
    records = offshift.train_offline(offshift.OfflineRunConfig(...), "runs/x")
    result = offshift.evaluate(act_fn, "Hopper-v5", episodes=10)
    records = offshift.load_records(["runs/x"])

They are imported on first use: ``import offshift`` loads neither torch nor numpy.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import Any

__version__ = "0.1.0"

_API: dict[str, tuple[str, str]] = {
    # data
    "load": ("offshift.data.io", "load"),
    "save": ("offshift.data.io", "save"),
    "Transitions": ("offshift.data.transitions", "Transitions"),
    # training
    "TrainerConfig": ("offshift.trainer", "TrainerConfig"),
    "OfflineRunConfig": ("offshift.offline", "OfflineRunConfig"),
    "train_offline": ("offshift.offline", "train_offline"),
    "OnlineRunConfig": ("offshift.online", "OnlineRunConfig"),
    "train_online": ("offshift.online", "train_online"),
    # results
    "RunRecord": ("offshift.records", "RunRecord"),
    "load_records": ("offshift.records", "load_records"),
    # errors
    "OffshiftError": ("offshift.errors", "OffshiftError"),
    "ConfigError": ("offshift.errors", "ConfigError"),
    "DatasetError": ("offshift.errors", "DatasetError"),
}
"""Public name -> (module, attribute), resolved lazily by :func:`__getattr__`."""

_CALLABLE_SUBMODULES = ("relabel", "evaluate")
"""Submodules that share their name with their main function: ``offshift.relabel`` is the
module :mod:`offshift.relabel`, and calling it calls :func:`offshift.relabel.relabel`."""

__all__ = sorted([*_API, *_CALLABLE_SUBMODULES])


def __getattr__(name: str) -> Any:
    try:
        module, attribute = _API[name]
    except KeyError:
        raise AttributeError(f"module 'offshift' has no attribute '{name}'") from None
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


class _CallableModule(types.ModuleType):
    """A module that, called, calls its function of the same name."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return getattr(self, self.__name__.rpartition(".")[2])(*args, **kwargs)


def _callable_submodule(name: str) -> property:
    # Why a module and not the function: the import system sets ``offshift.<name>`` to the
    # submodule the first time anything imports it (offshift.offline imports offshift.relabel),
    # so a plain function attribute would be replaced by the module depending on import order;
    # and ``import offshift.evaluate as ev`` or ``mock.patch("offshift.evaluate.make_env")``
    # must keep reaching the module.
    qualified = f"offshift.{name}"

    def get(self: types.ModuleType) -> types.ModuleType:
        module = importlib.import_module(qualified)
        function = getattr(module, name, None)  # None while the module is still being imported
        if type(module) is types.ModuleType and function is not None:
            import inspect

            module.__class__ = _CallableModule
            module.__signature__ = inspect.signature(function)  # type: ignore[attr-defined]  # help(), IDEs
        return module

    def set(self: types.ModuleType, value: Any) -> None:
        if value is not sys.modules.get(qualified):
            raise AttributeError(f"offshift.{name} is the module {qualified}; set attributes on it instead")
        # the import system registering the submodule: get() always returns it

    return property(get, set, doc=f"The module :mod:`{qualified}`; calling it calls :func:`{qualified}.{name}`.")


class _Package(types.ModuleType):
    relabel = _callable_submodule("relabel")
    evaluate = _callable_submodule("evaluate")


sys.modules[__name__].__class__ = _Package
