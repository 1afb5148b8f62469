"""Not a module to import: the loop lives in :mod:`offshift.trainer`, the offline run in
:mod:`offshift.offline`, the CLI helpers in :mod:`offshift.commands._shared`.

Kept only because ``tests/test_eval_policy.py``, a reference test that must stay unchanged,
imports ``Trainer`` and ``TrainerConfig`` from here. It re-exports exactly those two names;
nothing in offshift imports it. Delete it when that test may change.
"""

from __future__ import annotations

from offshift.trainer import Trainer, TrainerConfig

__all__ = ["Trainer", "TrainerConfig"]
