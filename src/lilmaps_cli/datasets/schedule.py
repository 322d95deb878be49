"""Which frames of a dataset a run uses: the one frame schedule of LiLMaps mapping and of
the baselines."""

from __future__ import annotations


def frame_schedule(n_frames: int, frame_step: int = 1, max_frames: int | None = None
                   ) -> list[int]:
    """Every ``frame_step``-th frame index (a step below 1 counts as 1), at most
    ``max_frames`` of them (``None``: all)."""
    idx = list(range(0, n_frames, max(1, int(frame_step))))
    return idx[:max_frames] if max_frames is not None else idx
