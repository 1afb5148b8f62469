"""offshift.allocator: the fixed malloc thresholds keep an update's freed buffers in the heap, and
offshift's own processes (the command line, a sweep's workers) set them, while an importing
program is left alone.

The page-fault test trains BCQ (small preset, six members, Hopper-sized random data) in fresh
interpreters, so that neither this process's heap nor an earlier call's settings decide the
count. Simple allocate-and-free loops do not show the effect reliably (glibc's dynamic
thresholds adapt to them); a real update does: 1,544-1,656 minor page faults per update under
glibc's defaults, 4-24 with the tuned thresholds (three fresh pairs, 2026-12-21).
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

import offshift.allocator as A

GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"

PROBE = """
import resource, sys
import torch
torch.set_num_threads(1)
{setup}
from offshift.algos import bcq
from offshift.algos.registry import Spaces
from offshift.buffer import Batch
g = torch.Generator().manual_seed(0)
cfg = bcq.Config(**bcq.PRESETS["small"])
agent = bcq.make(cfg, Spaces(obs_shape=(11,), discrete=False, action_dim=3, action_low=(-1.0,) * 3,
                             action_high=(1.0,) * 3), members=6, seed=0)
b = cfg.batch_size
batch = Batch(observations=torch.randn(b, 11, generator=g), actions=torch.rand(b, 3, generator=g) * 2 - 1,
              rewards=torch.randn(b, 6, generator=g), next_observations=torch.randn(b, 11, generator=g),
              terminations=torch.zeros(b))
for _ in range(3):
    agent.update(batch)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(6):
    agent.update(batch)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 6)
"""


def _probe(setup: str, env: dict[str, str] | None = None) -> float:
    out = subprocess.run([sys.executable, "-c", PROBE.format(setup=setup)], capture_output=True, text=True,
                         check=True, env={**os.environ, **(env or {})})
    return float(out.stdout.strip().splitlines()[-1])


@pytest.fixture
def fresh_state(monkeypatch):
    monkeypatch.setattr(A, "_state", None)
    for name in (A.ENV, "LD_PRELOAD"):
        monkeypatch.delenv(name, raising=False)


@pytest.mark.skipif(not GLIBC, reason="the thresholds are glibc's")
def test_tuned_thresholds_stop_the_page_faults():
    untouched = _probe("")
    tuned = _probe("from offshift.allocator import tune_malloc; tune_malloc()")
    opted_out = _probe("from offshift.allocator import tune_malloc; tune_malloc()", {A.ENV: "default"})
    assert untouched > 500, f"BCQ's update no longer faults under glibc's defaults ({untouched} per update)"
    assert tuned < 100, f"{tuned} page faults per update with the tuned thresholds"
    assert opted_out > 500, f"{A.ENV}=default still tuned malloc ({opted_out} page faults per update)"


@pytest.mark.skipif(not GLIBC, reason="the thresholds are glibc's")
def test_tune_malloc_reports_and_is_idempotent(fresh_state):
    first = A.tune_malloc()
    assert first == "malloc: glibc mmap threshold 32 MiB, trim threshold 128 MiB"
    assert A.tune_malloc() is first


@pytest.mark.parametrize(("env", "expect"), [
    ({A.ENV: "default"}, "glibc defaults"),
    ({A.ENV: "fast"}, "neither 'tuned' nor 'default'"),
    ({"LD_PRELOAD": "/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4"}, "unchanged (LD_PRELOAD="),
])
def test_tune_malloc_leaves_malloc_alone(env, expect, fresh_state, monkeypatch):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    calls = []
    monkeypatch.setattr(A.ctypes, "CDLL", lambda *a, **k: calls.append(a))
    assert expect in A.tune_malloc()
    assert calls == [], "mallopt was reached"


def test_offshifts_own_processes_tune_and_importers_do_not(monkeypatch, minari_root):
    import offshift.cli as cli

    calls = []
    monkeypatch.setattr(cli, "tune_malloc", lambda: calls.append("cli") or "")
    assert cli.main(["datasets", "list"]) == 0
    assert calls == ["cli"]
    # a sweep's pool worker, run as its initializer runs in a fresh process
    worker = ("import os, offshift.sweep as s, offshift.allocator as A; s._worker_init(os.getppid()); "
              "print(A._state)")
    importer = "import offshift, offshift.allocator as A, offshift.trainer, offshift.sweep; print(A._state)"
    states = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={k: v for k, v in os.environ.items() if k != A.ENV}).stdout.strip()
              for code in (worker, importer)]
    assert states[0].startswith("malloc: "), states[0]
    assert states[1] == "None", "importing offshift changed malloc"
