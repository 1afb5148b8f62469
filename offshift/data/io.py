"""One entry point for every dataset source: ``load(source)`` and ``save(data, dest)``.

``source`` is resolved in this order:

1. an existing file (``.hdf5`` / ``.h5`` or any other file) -> D4RL-style HDF5;
2. an existing folder holding a Minari dataset (``<root>/<id>`` or its ``data/``);
3. the name of a dataset card in ``datasets/`` -> the dataset built from it in the local
   Minari root (``offshift datasets build NAME``), else the card's shipped file;
4. a Minari id (``namespace/name-vN``) in the local Minari root (``MINARI_DATASETS_PATH``);
5. a Minari id that is not local -> Minari's download (offline: one clear error).

``dest`` is a file path ending in ``.hdf5``/``.h5`` (D4RL) or a Minari id (written into
the local Minari root).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from offshift.data.transitions import Transitions
from offshift.errors import ConfigError, DatasetError

D4RL_SUFFIXES = (".hdf5", ".h5")
FORMATS = ("minari", "d4rl")


@dataclass(frozen=True)
class Resolved:
    """Where a source string points."""

    kind: str
    """``d4rl`` (a file), ``minari`` (a folder or local id), ``card-shipped``, or ``remote``."""
    path: Path | None
    """File or dataset folder on disk (None for a remote id)."""
    dataset_id: str | None = None
    card: str | None = None

    @property
    def format(self) -> str:
        return "d4rl" if self.kind in ("d4rl", "card-shipped") else "minari"


def resolve(source: str) -> Resolved:
    """Decide what ``source`` names (see the module docstring); raises :class:`DatasetError`."""
    from offshift.data.cards import find_card
    from offshift.data.minari_layout import data_path_of, is_dataset_id, minari_root

    text = os.fspath(source)
    path = Path(text).expanduser()
    if path.is_file():
        return Resolved("d4rl", path)
    if path.is_dir():
        if data_path_of(path) is not None:
            return Resolved("minari", path)
        raise DatasetError(f"{path}: a folder, but not a Minari dataset (no metadata.json in it or in data/)")
    if text.endswith(D4RL_SUFFIXES) or text.startswith((".", "/", "~")):
        raise DatasetError(f"{text}: no such file")
    card = None
    try:
        card = find_card(text)
    except ConfigError:
        raise
    if card is not None:
        built = minari_root() / card.dataset_id
        if data_path_of(built) is not None:
            return Resolved("minari", built, card.dataset_id, card.name)
        shipped = card.shipped_path
        if shipped is not None and shipped.is_file():
            return Resolved("card-shipped", shipped, card.dataset_id, card.name)
        raise DatasetError(
            f"dataset card '{card.name}' is not built yet (no {built}); run `offshift datasets build {card.name}`"
        )
    if is_dataset_id(text):
        local = minari_root() / text
        if data_path_of(local) is not None:
            return Resolved("minari", local, text)
        return Resolved("remote", None, text)
    raise DatasetError(
        f"'{text}' is not a file, a Minari dataset folder, a dataset card (offshift datasets list) "
        "or a Minari id (namespace/name-v0)"
    )


def load(source: str | os.PathLike[str], *, allow_nonfinite: bool = False) -> Transitions:
    """Load any supported source as :class:`Transitions` (see the module docstring)."""
    from offshift.data.d4rl_io import load_d4rl
    from offshift.data.minari_read import load_minari, load_minari_folder

    r = resolve(os.fspath(source))
    if r.kind in ("d4rl", "card-shipped"):
        assert r.path is not None
        data = load_d4rl(r.path, allow_nonfinite=allow_nonfinite)
    elif r.kind == "minari":
        assert r.path is not None
        data = load_minari_folder(r.path, allow_nonfinite=allow_nonfinite)
    else:
        assert r.dataset_id is not None
        data = load_minari(r.dataset_id, allow_nonfinite=allow_nonfinite)
    if r.card is not None:
        _check_card_checksum(r, data)
    return data


def _check_card_checksum(r: Resolved, data: Transitions) -> None:
    from offshift.data.cards import get_card

    card = get_card(r.card or "")
    if card.checksum is not None and data.checksum() != card.checksum:
        raise DatasetError(
            f"{r.path}: data for card '{card.name}' has checksum {data.checksum()}, the card expects "
            f"{card.checksum} (modified or stale; rebuild with `offshift datasets build {card.name} --force`)"
        )


def dest_format(dest: str, format: str | None = None) -> str:
    """``d4rl`` for a ``.hdf5``/``.h5`` path, ``minari`` for an id; check an explicit ``format``."""
    if format is not None and format not in FORMATS:
        raise ConfigError(f"format must be one of {', '.join(FORMATS)}, got '{format}'")
    is_file = str(dest).endswith(D4RL_SUFFIXES)
    if format is None:
        return "d4rl" if is_file else "minari"
    if format == "d4rl" and not is_file:
        raise ConfigError(f"destination '{dest}' for format d4rl must be a file path ending in .hdf5")
    if format == "minari" and is_file:
        raise ConfigError(f"destination '{dest}' for format minari must be a Minari id (namespace/name-v0), not a file")
    return format


def dest_path(dest: str, format: str | None = None) -> Path:
    """Where ``save(data, dest)`` will write."""
    from offshift.data.minari_layout import check_dataset_id, minari_root

    fmt = dest_format(dest, format)
    if fmt == "d4rl":
        return Path(dest).expanduser()
    check_dataset_id(dest)
    return minari_root() / dest


def save(
    data: Transitions,
    dest: str | os.PathLike[str],
    *,
    format: str | None = None,
    force: bool = False,
    data_format: str = "hdf5",
) -> Path:
    """Write ``data`` to ``dest`` (a ``.hdf5`` path or a Minari id); returns the path written.

    Minari datasets get ``data.meta.dataset_id`` replaced by ``dest``; ``data_format``
    picks the Minari backend (``hdf5`` or ``arrow``).
    """
    from offshift.data.d4rl_io import save_d4rl
    from offshift.data.minari_write import save_minari

    dest = os.fspath(dest)
    fmt = dest_format(dest, format)
    if fmt == "d4rl":
        return save_d4rl(data, Path(dest).expanduser(), force=force)
    data = data.replace(meta=data.meta.replace(dataset_id=dest))
    return save_minari(data, dest, force=force, data_format=data_format)
