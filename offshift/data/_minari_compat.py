"""The one place that reaches into Minari beyond its public API, each time with a fallback.

offshift reads and writes Minari's storage itself (much faster than Minari's per-episode
objects), so it depends on things Minari does not promise to keep:

* ``minari.dataset.minari_dataset.DATASET_ID_RE`` -- the dataset id rule; fallback: a copy
  of Minari 0.5.4's pattern.
* ``minari.storage.datasets_root_dir.get_dataset_path`` -- the local root; fallback: the
  rule Minari documents (``MINARI_DATASETS_PATH``, else ``~/.minari/datasets``, created).
* ``minari.dataset.minari_storage.is_image_space`` -- which Box spaces Minari JPEG-encodes;
  fallback: a copy of Minari 0.5.4's test.
* the on-disk layout itself (``main_data.hdf5`` episode groups, Arrow episode folders), which
  offshift's readers mirror for the storage versions in :data:`KNOWN_LAYOUTS`. A dataset
  written by another Minari (its ``metadata.json`` names a ``minari_version`` outside them)
  or in a ``data_format`` offshift does not read is read through Minari's public API
  instead -- :func:`read_with_minari`, the ``MinariDataset`` that ``minari.load_dataset``
  returns -- slower, but whatever that Minari can read.

``minari.serialization`` (space (de)serialization, which Minari's docs name for custom
spaces) has no fallback; it is imported here too so that this module lists every Minari
module offshift's data layer touches apart from the public ``minari`` namespace.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

_DATASET_ID_RE = re.compile(
    r"^(?:(?P<namespace>[-_\w][-_\w/]*[-_\w]+)\/)?(?:(?P<dataset>[-_\w]+?))(?:-v(?P<version>\d+))?$"
)
"""Minari 0.5.4's ``DATASET_ID_RE`` (minari/dataset/minari_dataset.py), for a Minari without it."""

KNOWN_LAYOUTS = ("0.4.", "0.5.")
"""``minari_version`` prefixes whose storage layout offshift's own readers mirror."""
WRITTEN_LAYOUT = "minari-0.5"
"""The layout offshift's writers produce, recorded as ``offshift.layout`` in ``metadata.json``
(its ``minari_version`` is the installed Minari's, whatever layout that Minari uses)."""
DIRECT_FORMATS = ("hdf5", "arrow", "parquet")


def dataset_id_re() -> re.Pattern[str]:
    """Minari's dataset id pattern (groups ``namespace``, ``dataset``, ``version``)."""
    try:
        from minari.dataset.minari_dataset import DATASET_ID_RE
    except ImportError:
        return _DATASET_ID_RE
    return DATASET_ID_RE


def datasets_root() -> Path:
    """The local Minari root, created if missing (``OSError`` if it cannot be)."""
    try:
        from minari.storage.datasets_root_dir import get_dataset_path
    except ImportError:
        root = Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")
        os.makedirs(root, exist_ok=True)
        return root
    return Path(get_dataset_path())


def is_image_space(space: Any) -> bool:
    """Whether Minari stores ``space`` as JPEG images (when ``jpeg_encoding`` is on)."""
    try:
        from minari.dataset.minari_storage import is_image_space as minari_is_image_space
    except ImportError:
        from gymnasium import spaces

        return (isinstance(space, spaces.Box) and len(space.shape) in {2, 3} and space.shape[0] >= 32
                and space.shape[1] >= 32 and space.dtype == np.uint8 and bool(np.all(space.low == 0))
                and bool(np.all(space.high == 255)))
    return bool(minari_is_image_space(space))


def serialize_space(space: Any) -> str:
    from minari.serialization import serialize_space as serialize

    return serialize(space)


def deserialize_space(text: str) -> Any:
    from minari.serialization import deserialize_space as deserialize

    return deserialize(text)


def direct_layout(raw: Mapping[str, Any]) -> bool:
    """Whether offshift's own readers know the layout of the dataset whose ``metadata.json`` is ``raw``.

    Known: a dataset offshift wrote (``offshift.layout``), or one whose ``minari_version`` starts
    with one of :data:`KNOWN_LAYOUTS` or that has none (hand-made folders).
    """
    version = raw.get("minari_version")
    blob = raw.get("offshift")
    known = (isinstance(blob, dict) and blob.get("layout") == WRITTEN_LAYOUT) or version is None or (
        isinstance(version, str) and version.startswith(KNOWN_LAYOUTS))
    return known and raw.get("data_format", "hdf5") in DIRECT_FORMATS


def read_with_minari(data_path: Path) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    """Each episode of the dataset in ``data_path`` through Minari's public API, in order:
    ``(arrays, metadata)``, arrays ``observations`` (T+1 rows), ``actions``, ``rewards``,
    ``terminations``, ``truncations`` and ``infos`` (a nested dict), metadata the episode's
    stored attributes (seed, options, ...) without ``id`` and ``total_steps``."""
    import minari

    dataset = minari.MinariDataset(data_path)  # what minari.load_dataset(id) returns for <root>/<id>/data
    indices = [int(i) for i in dataset.episode_indices]
    metadata = list(dataset.storage.get_episode_metadata(indices))
    for episode, meta in zip(dataset.iterate_episodes(indices), metadata):
        arrays = {key: getattr(episode, key)
                  for key in ("observations", "actions", "rewards", "terminations", "truncations", "infos")}
        yield arrays, {k: v for k, v in dict(meta).items() if k not in ("id", "total_steps")}
