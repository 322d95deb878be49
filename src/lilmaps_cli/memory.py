"""Give the C allocator's free memory back to the operating system.

Each mapped frame allocates and frees hundreds of MB of short-lived arrays (the frame's
tables, targets, gradients, Adam's state over them) of sizes that change from frame to
frame. glibc's allocator keeps most of what is freed in its arenas, fragmented, so a
process's resident memory grows frame by frame far beyond what it uses (one ``malloc_trim``
returns it).
:func:`release_free_memory` returns it. Elsewhere (macOS, Windows, musl) it does nothing.

Trimming is not free: every page it returns faults back in (zeroed by the kernel) when
the next frame allocates there, so trimming after every frame costs more page faults and
trim time than the memory it saves. :class:`MemoryCap` trims only when the resident
memory has grown by ``margin_mib`` since the last trim, which bounds the growth without
most of the faults.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any


@cache
def _malloc_trim() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def release_free_memory() -> bool:
    """Return the allocator's free pages to the system; True where that was possible."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True


def resident_mib() -> float | None:
    """This process's resident memory in MiB (Linux ``/proc``), None where unknown."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


@dataclass
class MemoryCap:
    """Between frames: give the allocator's free pages back once the resident memory has
    grown by ``margin_mib`` since the last time (or since the start)."""

    margin_mib: float = 128.0
    _base: float | None = None

    def after_frame(self) -> bool:
        """Trim if the memory grew past the margin; True when it trimmed."""
        if _malloc_trim() is None:
            return False
        rss = resident_mib()
        if rss is None:
            return False
        if self._base is None:
            self._base = rss
            return False
        if rss - self._base < self.margin_mib:
            return False
        release_free_memory()
        self._base = resident_mib() or rss
        return True
