"""Progress reporting from library code without printing.

Long-running library functions take ``on_progress: ProgressCallback | None``. They call it
with ``(done, total, stats)`` after each unit of work (a frame, a rendered view, ...), where
``stats`` holds named numbers to show (loss, known features, voxels, ...). The CLI turns the
calls into a rich progress bar; tests and other callers may ignore them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from .signals import raise_if_stopped

ProgressCallback = Callable[[int, int, Mapping[str, float]], None]


def report(cb: ProgressCallback | None, done: int, total: int, **stats: float) -> None:
    """Report one unit of work done; also the safe point where a swallowed stop request
    (:mod:`.signals`) is raised again."""
    raise_if_stopped()
    if cb is not None:
        cb(done, total, stats)
