"""Shared test set-up: one torch thread, a private Minari root per test."""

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
