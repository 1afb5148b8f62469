"""Keep glibc's malloc from handing an update's buffers back to the kernel between updates.

An update allocates and frees the same activation buffers every step (hundreds of KiB to MiB
each). Under glibc's defaults (a *dynamic* mmap threshold, and a trim threshold of twice it) the
buffers above the threshold are mmapped and unmapped again on free, and the free memory at the
top of the heap is trimmed back to the kernel, so the next update faults those pages in again,
zeroed. Fixing only one of the two thresholds does not help: BCQ small at M = 6 (fresh
processes, 2026-12-21) had 1,544-1,656 minor page faults per update under the defaults,
2,022 with only the mmap threshold fixed, 2,226 with only the trim threshold, and 4-24 with
both. Measured on the AMD family-26 host beside a two-worker sweep (fresh processes
alternated, updates per CPU-second): BCQ small M = 6 76 -> 103-109 (+35-42 %), M = 12 24 -> 33,
CQL small M = 6 7.7-8.0 -> 9.1-9.8; CQL small M = 1 and M = 12 within the noise (the README's
benchmark section has the quiet figures).

:func:`tune_malloc` fixes both thresholds with ``mallopt`` (glibc's own knob, the same as
``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` in the environment, but settable after
the process started): buffers below 32 MiB come from the heap and up to 128 MiB of freed heap is
kept for reuse. It changes no number, only where memory comes from; the cost is that a process
keeps up to 128 MiB it freed. offshift's own processes call it: the command line (every
subcommand) and a sweep's pool workers. A Python program that imports offshift is left as it is
(no side effects on import or in a library call) unless it calls ``tune_malloc()``.
``OFFSHIFT_MALLOC=default`` leaves glibc as it is. Elsewhere (macOS, musl, or another allocator
preloaded, such as tcmalloc or jemalloc) it does nothing and says why.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys

ENV = "OFFSHIFT_MALLOC"
"""``default``: leave glibc's thresholds alone; unset or ``tuned``: fix them (:func:`tune_malloc`)."""

M_TRIM_THRESHOLD = -1  # glibc malloc.h
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20
"""glibc's largest mmap threshold on 64-bit systems (``DEFAULT_MMAP_THRESHOLD_MAX``, man mallopt(3))."""
TRIM_THRESHOLD = 128 << 20

_state: str | None = None
OTHER_ALLOCATORS = ("tcmalloc", "jemalloc", "mimalloc")


def tune_malloc() -> str:
    """Fix glibc's mmap and trim thresholds for this process (once); returns what was done.

    Idempotent. Never raises: where it cannot apply, the returned line says why.
    """
    global _state
    if _state is not None:
        return _state
    choice = os.environ.get(ENV, "tuned").strip().lower()
    preload = os.environ.get("LD_PRELOAD", "")
    if choice == "default":
        _state = f"malloc: glibc defaults ({ENV}=default)"
    elif choice not in ("", "tuned"):
        _state = f"malloc: unchanged ({ENV}={choice!r} is neither 'tuned' nor 'default')"
    elif not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        _state = "malloc: unchanged (not glibc)"
    elif any(name in preload for name in OTHER_ALLOCATORS):
        _state = f"malloc: unchanged (LD_PRELOAD={preload})"
    else:
        try:
            libc = ctypes.CDLL("libc.so.6")
            ok = libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
            ok = libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1 and ok
        except (OSError, AttributeError) as exc:
            _state = f"malloc: unchanged ({exc})"
        else:
            _state = (f"malloc: glibc mmap threshold {MMAP_THRESHOLD >> 20} MiB, trim threshold "
                      f"{TRIM_THRESHOLD >> 20} MiB" if ok else "malloc: unchanged (mallopt refused)")
    return _state
