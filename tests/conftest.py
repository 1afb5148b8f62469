"""Shared test set-up: one torch thread, a private Minari root and offshift cache per test."""

from __future__ import annotations

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def minari_root(tmp_path_factory, monkeypatch):
    """Point MINARI_DATASETS_PATH at a fresh folder so no test sees or writes the user's datasets."""
    root = tmp_path_factory.mktemp("minari_root")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture(autouse=True)
def offshift_cache(tmp_path_factory, monkeypatch):
    """Point OFFSHIFT_CACHE_DIR at a fresh folder so no test reads or writes the user's ~/.cache."""
    root = tmp_path_factory.mktemp("offshift_cache")
    monkeypatch.setenv("OFFSHIFT_CACHE_DIR", str(root))
    return root


def pytest_collection_modifyitems(config, items):
    """Skip ``@pytest.mark.slow`` tests unless the ``-m`` expression names them (pyproject's promise)."""
    if "slow" in (config.getoption("-m") or ""):
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
