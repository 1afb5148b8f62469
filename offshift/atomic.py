"""Write-then-rename, so that no reader ever sees a half-written file or folder."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from offshift.errors import OffshiftError

# errnos that mean "this folder cannot take the output": no write, whatever is retried.
UNWRITABLE = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM)


class OutputError(OffshiftError):
    """An output folder cannot be written (full, read-only, no permission); raised ``from`` the OSError."""


def unwritable(exc: BaseException) -> OSError | None:
    """The OSError in ``exc``'s chain of causes that says the output cannot be written, if any."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in UNWRITABLE:
            return e
        e = e.__cause__ or e.__context__
    return None


def check_writable(folder: str | os.PathLike[str], what: str = "output folder") -> None:
    """Create ``folder`` and write (then remove) a probe file in it; :class:`OutputError` if that fails.

    A probe, not ``os.access``: root ignores permission bits, and a read-only or full
    filesystem is only found by writing.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: {what} is a file, expected a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".probe-{socket.gethostname()}-{os.getpid()}"
        with open(probe, "w") as f:
            f.write("ok")
        probe.unlink()
    except OSError as exc:
        raise OutputError(f"{exc.filename or folder}: cannot write the {what} ({exc.strerror or exc})") from exc


def _stale_temporaries(dest: Path) -> None:
    """Remove temporaries beside ``dest`` left by a process on this host that is gone (a killed write).

    Names carry host and pid (``.NAME.<host>-<pid>.XXXX.tmp``, ``.NAME.old-<host>-<pid>``), so a
    live writer's temporary is never touched, whichever file it is writing.
    """
    host = socket.gethostname()
    pattern = re.compile(rf"^\..+\.(?:old-)?{re.escape(host)}-(\d+)(?:\..*\.tmp)?$")
    try:
        siblings = list(dest.parent.iterdir())
    except OSError:
        return
    for p in siblings:
        m = pattern.match(p.name)
        if m is None or _alive(int(m.group(1))):
            continue
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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
    _stale_temporaries(dest)
    tag = f"{socket.gethostname()}-{os.getpid()}"
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.{tag}.", suffix=".tmp", dir=parent))
    target = tmp if is_dir else tmp / dest.name
    try:
        yield target
        if dest.exists():
            if not overwrite:
                raise FileExistsError(f"{dest} already exists")
            old = parent / f".{dest.name}.old-{tag}"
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
