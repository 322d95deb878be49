"""Give the C allocator's free memory back to the operating system.

Each mapped frame allocates and frees hundreds of MB of short-lived arrays (the frame's
tables, targets, gradients, Adam's state over them) of sizes that change from frame to
frame. glibc's allocator keeps most of what is freed in its arenas, fragmented, so a
process's resident memory grows frame by frame far beyond what it uses (measured: about
300 MiB held after 40 frames at 640x480, returned by one ``malloc_trim``). Calling
:func:`release_free_memory` between frames caps that at one frame's working set.
Elsewhere (macOS, Windows, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from functools import cache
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
