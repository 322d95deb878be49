"""Ground truth restricted to what the frames observe.

A synthetic mesh has surfaces no camera can see (the outer faces of exterior walls, the
undersides of beds and sofas, the backs of cabinets against a wall). Scanned datasets such as
Matterport3D, which the paper evaluates on, contain only surfaces that were observed. A GT
point counts as observed when some frame sees it: it projects into the image, in front of
the camera and within ``max_depth``, and the depth at its pixel agrees with its own depth
within ``tol`` metres (it is not hidden behind something else).

:func:`restrict_gt_to_observed` writes a copy of a prepared dataset whose GT holds only the
observed points (frames, labels and everything else unchanged), and records what it did in
``extra["gt_observed"]``; ``lilmaps prepare --gt-region observed`` applies the same rule
while the frames are written.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..geometry import project
from ..progress import ProgressCallback, report
from .store import Dataset, DatasetWriter, Frame


def frame_observes(points: np.ndarray, frame: Frame, intrinsics: np.ndarray, width: int,
                   height: int, *, tol: float = 0.05, max_depth: float = 10.0,
                   chunk: int = 1 << 20) -> np.ndarray:
    """(N,) bool: which ``points`` the frame sees (in the image, in front of the camera within
    ``max_depth``, and not hidden: the depth at the pixel agrees within ``tol`` metres)."""
    seen = np.zeros(len(points), dtype=bool)
    for s in range(0, len(points), chunk):
        uv, z = project(points[s:s + chunk], intrinsics, frame.pose)
        with np.errstate(invalid="ignore"):
            u = np.floor(uv[:, 0])
            v = np.floor(uv[:, 1])
            ok = (z > 0) & (z <= max_depth) & (u >= 0) & (v >= 0) & (u < width) & (v < height)
        idx = np.flatnonzero(ok)
        d = frame.depth[v[idx].astype(np.int64), u[idx].astype(np.int64)]
        vis = (d > 0) & (np.abs(d - z[idx]) < tol)
        seen[s + idx[vis]] = True
    return seen


def observed_mask(ds: Dataset, frames: Sequence[int] | None = None, *, tol: float = 0.05,
                  max_depth: float = 10.0) -> np.ndarray:
    """(N,) bool over ``ds.gt_points``: seen by at least one of ``frames`` (default all)."""
    pts = ds.gt_points
    seen = np.zeros(len(pts), dtype=bool)
    for i in (range(ds.n_frames) if frames is None else frames):
        seen |= frame_observes(pts, ds.frame(int(i)), ds.intrinsics, ds.width, ds.height,
                               tol=tol, max_depth=max_depth)
    return seen


def restrict_gt_to_observed(src: str | Path, dst: str | Path, *, tol: float = 0.05,
                            max_depth: float = 10.0,
                            on_progress: ProgressCallback | None = None) -> tuple[int, int]:
    """Copy the dataset ``src`` to ``dst`` (atomically) keeping only the GT points its frames
    observe. Returns ``(kept, total)`` GT points."""
    with Dataset(src) as ds:
        keep = observed_mask(ds, tol=tol, max_depth=max_depth)
        header = ds.header()
        total = len(keep)
        header.gt_points = header.gt_points[keep]
        header.gt_labels = header.gt_labels[keep]
        header.extra = dict(header.extra)
        header.extra["gt_observed"] = {"source_file": str(Path(src).resolve()), "tol": tol,
                                       "max_depth": max_depth, "kept": int(keep.sum()),
                                       "total": int(total)}
        with DatasetWriter(dst, header, ds.n_frames, with_semantic=ds.has_semantic,
                           with_rgb=ds.has_rgb) as w:
            for k, frame in enumerate(ds.frames()):
                w.add_frame(frame)
                report(on_progress, k + 1, ds.n_frames)
    return int(keep.sum()), int(total)
