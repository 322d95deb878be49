"""Work arrays that outlive a frame.

A frame's largest arrays have the same shape from frame to frame: eq. (1)'s targets are
(sample, D) floats, tens of MB at the paper's settings. An array that
large is mapped fresh from the operating system on every allocation (glibc serves anything
above 32 MB with its own ``mmap``), and touching its new pages costs far more than the work
done on it, many times what refilling one that stays mapped costs. :class:`Scratch` keeps such arrays from one frame to the next;
a frame overwrites what it uses, so nothing carries over but the memory.
"""

from __future__ import annotations

import torch


class Scratch:
    """Named work arrays, reused while the shape fits (rows may shrink)."""

    def __init__(self) -> None:
        self._arrays: dict[str, torch.Tensor] = {}

    def rows(self, name: str, n: int, width: int, device: torch.device | str,
             dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """An uninitialised (n, width) array, the same memory as the last call of ``name``
        when that was at least as long (and of the same width, dtype and device)."""
        buf = self._arrays.get(name)
        if (buf is None or buf.shape[0] < n or buf.shape[1] != width or buf.dtype != dtype
                or not _same_device(buf.device, torch.device(device))):
            buf = torch.empty((n, width), dtype=dtype, device=device)
            self._arrays[name] = buf
        return buf[:n]


def _same_device(have: torch.device, want: torch.device) -> bool:
    """Whether an array on ``have`` serves ``want``; ``want`` without an index ("cuda")
    takes any of its type (a run keeps its arrays on one device)."""
    return have.type == want.type and (want.index is None or have.index == want.index)
