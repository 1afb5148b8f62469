"""Write-then-rename, so that no reader ever sees a half-written file or folder."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator


@contextlib.contextmanager
def atomic_path(dest: str | os.PathLike[str], *, overwrite: bool = False, is_dir: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling of ``dest``; on success rename it onto ``dest``.

    On any exception the temporary is removed and ``dest`` is left as it was. With
    ``overwrite`` an existing ``dest`` is replaced only after the new one is complete.
    """
    dest = Path(dest)
    if not is_dir and dest.is_dir():  # overwrite replaces a file, never a folder and all it holds
        raise IsADirectoryError(f"{dest} is a folder; refusing to replace it with a file")
    parent = dest.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=parent))
    target = tmp if is_dir else tmp / dest.name
    try:
        yield target
        if dest.exists():
            if not overwrite:
                raise FileExistsError(f"{dest} already exists")
            old = parent / f".{dest.name}.old-{os.getpid()}"
            os.replace(dest, old)
            os.replace(target, dest)
            shutil.rmtree(old) if old.is_dir() else old.unlink()
        else:
            os.replace(target, dest)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_json_atomic(dest: str | os.PathLike[str], obj: Any, *, overwrite: bool = True) -> None:
    with atomic_path(dest, overwrite=overwrite) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def write_text_atomic(dest: str | os.PathLike[str], text: str, *, overwrite: bool = True) -> None:
    with atomic_path(dest, overwrite=overwrite) as tmp:
        tmp.write_text(text)
