"""Minari datasets <-> :class:`Transitions`: the public names, wherever they live.

offshift reads and writes Minari's storage directly (Minari's per-episode API decodes every
episode through Python objects; here each array is read once per episode from a memory map,
or a few arrays at once from a read cache). The work is split by concern:

=====================================  ===================================================
:mod:`offshift.data.minari_layout`     the storage layout: file names, dataset ids and the
                                       local root, episodes (T+1 observations) <-> flat arrays
:mod:`offshift.data.minari_read`       :func:`load_minari`, :func:`load_minari_folder`
:mod:`offshift.data.minari_write`      :func:`save_minari` (atomic, either backend)
:mod:`offshift.data.minari_arrow`      the Arrow backend, both directions
:mod:`offshift.data.minari_cache`      the in-folder flat index and the user-level read cache
:mod:`offshift.data._minari_compat`    every Minari name beyond its public API, each with a
                                       fallback; reading through ``minari`` for unknown layouts
=====================================  ===================================================

Import from here (or from the module that defines a name); the split is free to change.
"""

from __future__ import annotations

from offshift.data.minari_cache import CACHE_ENV, cache_dir, cache_file
from offshift.data.minari_layout import (
    DATA_FORMATS,
    FLAT_FILE,
    check_dataset_id,
    data_path_of,
    episode_observations,
    flatten_episodes,
    is_dataset_id,
    minari_root,
)
from offshift.data.minari_read import load_minari, load_minari_folder
from offshift.data.minari_write import save_minari, written_size_estimate

__all__ = [
    "CACHE_ENV",
    "DATA_FORMATS",
    "FLAT_FILE",
    "cache_dir",
    "cache_file",
    "check_dataset_id",
    "data_path_of",
    "episode_observations",
    "flatten_episodes",
    "is_dataset_id",
    "load_minari",
    "load_minari_folder",
    "minari_root",
    "save_minari",
    "written_size_estimate",
]
