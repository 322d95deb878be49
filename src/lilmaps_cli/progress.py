"""Progress reporting from library code without printing.

Long-running library functions take ``on_progress: ProgressCallback | None``. They call it
with ``(done, total, stats)`` after each unit of work (a frame, a rendered view, ...), where
``stats`` holds named numbers to show (loss, known features, voxels, ...). The CLI turns the
calls into a rich progress bar; tests and other callers may ignore them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

ProgressCallback = Callable[[int, int, Mapping[str, float]], None]


def report(cb: ProgressCallback | None, done: int, total: int, **stats: float) -> None:
    if cb is not None:
        cb(done, total, stats)
