"""The allocator's free memory goes back to the system between frames (glibc Linux)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from lilmaps_cli import memory


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(memory._malloc_trim() is None, reason="needs glibc's malloc_trim")
def test_freed_small_blocks_go_back_to_the_system():
    """200 MiB in 64 KiB blocks (below glibc's mmap threshold: they live in the heap) are
    freed except every 64th block, which pins the heap's top: glibc keeps the rest until
    ``malloc_trim`` returns the free pages."""
    blocks = [np.ones(8192) for _ in range(3200)]  # 64 KiB each
    keep = blocks[::64]
    del blocks
    before = _rss_mib()
    assert memory.release_free_memory() is True
    assert before - _rss_mib() > 100, (before, _rss_mib())
    assert len(keep) == 50


def test_elsewhere_it_does_nothing(monkeypatch):
    monkeypatch.setattr(sys, "platform", "darwin")
    memory._malloc_trim.cache_clear()
    try:
        assert memory.release_free_memory() is False
    finally:
        memory._malloc_trim.cache_clear()


@pytest.mark.skipif(memory._malloc_trim() is None, reason="needs glibc's malloc_trim")
def test_the_cap_trims_only_once_memory_grew_by_its_margin():
    """Between frames the mapper trims only when the resident memory grew by the margin
    since the last trim: small growth is left alone (its pages would only fault back in),
    a large one is returned."""
    cap = memory.MemoryCap(margin_mib=100.0)
    assert cap.after_frame() is False  # the first frame sets the base
    assert cap.after_frame() is False  # nothing grew
    blocks = [np.ones(8192) for _ in range(3200)]  # 200 MiB in 64 KiB heap blocks
    keep = blocks[::64]
    del blocks
    before = _rss_mib()
    assert cap.after_frame() is True
    assert before - _rss_mib() > 100, (before, _rss_mib())
    assert cap.after_frame() is False  # the base is now the trimmed size
    assert len(keep) == 50


def test_resident_memory_is_read_on_linux():
    rss = memory.resident_mib()
    if sys.platform.startswith("linux"):
        assert rss is not None and 10 < rss < 1e6
        assert abs(rss - _rss_mib()) < 16  # the same /proc figure the tests read
