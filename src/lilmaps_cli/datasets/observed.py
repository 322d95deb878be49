"""Ground truth restricted to what the frames observe.

A synthetic mesh has surfaces no camera can see (the outer faces of exterior walls, the
undersides of beds and sofas, the backs of cabinets against a wall, the wall behind a
picture). Scanned datasets such as Matterport3D, which the paper evaluates on, contain only
surfaces that were observed. A GT point counts as observed when some frame sees it: it
projects into the image, in front of the camera and within ``max_depth``, and it lies on
the surface the frame's depth shows there, within ``tol`` metres.

The surface's depth is taken at the point's own sub-pixel position, not at the pixel's
centre: the pixel's depth, extrapolated along the surface's slope in u and v (each the
smaller of the one-sided differences to the neighbouring pixels, so that a depth edge next
to the pixel does not tilt the surface). A surface seen obliquely changes depth by
centimetres across one pixel; with the slope taken out, its points agree with the depth to
millimetres, and the tolerance can be tight enough to reject what hides behind a thin
object (a wall 2-3 cm behind a picture or a mirror, the back face of a door). ``tol`` is
0.01 m by default, for rendered depth; sensor depth (ScanNet) needs 0.03-0.05 m.

:func:`restrict_gt_to_observed` writes a copy of a prepared dataset whose GT holds only the
observed points (frames, labels and everything else unchanged), and records what it did in
``extra["gt_observed"]``; ``lilmaps prepare --gt-region observed`` applies the same rule
while the frames are written.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry import project
from ..progress import ProgressCallback, report
from .store import Dataset, DatasetWriter, Frame

#: metres: default agreement between a point's depth and the frame's surface (rendered depth)
OBSERVED_TOL = 0.01
#: the name of the visibility rule, stored with its tolerance in ``extra["gt_observed"]``
OBSERVED_TEST = "depth-plane"


def observed_record(kept: int, total: int, tol: float) -> dict[str, Any]:
    """``extra["gt_observed"]`` of a dataset restricted by :func:`frame_observes`."""
    return {"kept": int(kept), "total": int(total), "tol": float(tol), "test": OBSERVED_TEST}


def _slope(before: np.ndarray, at: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Per pixel, the depth change per pixel step: the smaller in magnitude of the two
    one-sided differences whose neighbour has a depth (0 = none; 0 when neither has)."""
    ahead = np.where(after > 0, after - at, np.inf)
    behind = np.where(before > 0, at - before, np.inf)
    g = np.where(np.abs(ahead) < np.abs(behind), ahead, behind)
    return np.where(np.isfinite(g), g, 0.0)


def frame_observes(points: np.ndarray, frame: Frame, intrinsics: np.ndarray, width: int,
                   height: int, *, tol: float = OBSERVED_TOL, max_depth: float = 10.0,
                   chunk: int = 1 << 20) -> np.ndarray:
    """(N,) bool: which ``points`` the frame sees (in the image, in front of the camera within
    ``max_depth``, and on the surface its depth shows at the point's sub-pixel position,
    within ``tol`` metres; module docstring)."""
    seen = np.zeros(len(points), dtype=bool)
    depth = np.pad(np.asarray(frame.depth, np.float32), 1)  # a border without depth
    for s in range(0, len(points), chunk):
        uv, z = project(points[s:s + chunk], intrinsics, frame.pose)
        with np.errstate(invalid="ignore"):
            u = np.floor(uv[:, 0])
            v = np.floor(uv[:, 1])
            ok = (z > 0) & (z <= max_depth) & (u >= 0) & (v >= 0) & (u < width) & (v < height)
        idx = np.flatnonzero(ok)
        c, r = u[idx].astype(np.int64) + 1, v[idx].astype(np.int64) + 1  # padded pixel
        d = depth[r, c]
        # pixel (r, c) shows the surface at its centre (c + 0.5, r + 0.5)
        du, dv = uv[idx, 0] - (u[idx] + 0.5), uv[idx, 1] - (v[idx] + 0.5)
        surface = (d + du * _slope(depth[r, c - 1], d, depth[r, c + 1])
                   + dv * _slope(depth[r - 1, c], d, depth[r + 1, c]))
        vis = (d > 0) & (np.abs(surface - z[idx]) < tol)
        seen[s + idx[vis]] = True
    return seen


def observed_mask(ds: Dataset, frames: Sequence[int] | None = None, *,
                  tol: float = OBSERVED_TOL, max_depth: float = 10.0) -> np.ndarray:
    """(N,) bool over ``ds.gt_points``: seen by at least one of ``frames`` (default all)."""
    pts = ds.gt_points
    seen = np.zeros(len(pts), dtype=bool)
    for i in (range(ds.n_frames) if frames is None else frames):
        seen |= frame_observes(pts, ds.frame(int(i)), ds.intrinsics, ds.width, ds.height,
                               tol=tol, max_depth=max_depth)
    return seen


def restrict_gt_to_observed(src: str | Path, dst: str | Path, *, tol: float = OBSERVED_TOL,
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
        header.extra["gt_observed"] = {"source_file": str(Path(src).resolve()),
                                       "max_depth": max_depth,
                                       **observed_record(int(keep.sum()), total, tol)}
        with DatasetWriter(dst, header, ds.n_frames, with_semantic=ds.has_semantic,
                           with_rgb=ds.has_rgb) as w:
            for k, frame in enumerate(ds.frames()):
                w.add_frame(frame)
                report(on_progress, k + 1, ds.n_frames)
    return int(keep.sum()), int(total)
