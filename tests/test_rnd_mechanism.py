"""The mechanism "RND -1.0" rests on (Sun et al., arXiv 2209.07288, section 4.3.2): the clipped
RND bonus stays near +1, so a shift of -1.0 cancels it.

With the release's predictor optimizer -- gradients never zeroed, so every step follows the
sum of all gradients so far -- the bonus on states the agent has never visited stays high for
the first thousand updates on MiniGrid-FourRooms-7x7; with the corrected optimizer (zeroed
every step) the predictor generalises and the same states' bonus falls. This runs the same
code as ``scripts/rnd_mechanism.py`` (which draws the figure in leaderboards/rnd-mechanism/).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("minigrid")

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "rnd_mechanism.py"


def _mechanism():
    spec = importlib.util.spec_from_file_location("rnd_mechanism", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_release_optimizer_keeps_the_unseen_state_bonus_high_and_the_corrected_one_does_not():
    mech = _mechanism()
    overrides = {"rnd_hidden": (128, 128), "rnd_out": 128}  # discrete-small's RND width
    release = mech.trace("release", 1000, 0, overrides)
    corrected = mech.trace("corrected", 1000, 0, overrides)
    for tr in (release, corrected):
        assert tr["unseen_bonus"][0] > 0.95  # an untrained predictor: every state is novel (clipped at 1)
    r, c = release["unseen_bonus"][-1], corrected["unseen_bonus"][-1]
    assert r > 0.7, f"release optimizer: unseen-state bonus fell to {r:.3f} after 1000 updates"
    assert c < r - 0.2, f"corrected optimizer: unseen-state bonus {c:.3f} vs release {r:.3f} after 1000 updates"
