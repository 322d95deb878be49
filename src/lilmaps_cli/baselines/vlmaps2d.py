"""VLMaps' 2D grid: a top-down map of mean language features (VLMaps^mean_2D).

As in VLMaps' map builder, every back-projected point is dropped onto the ground plane
(x, y); its cell (0.05 m by default) keeps the running mean of the features of ALL the
points that fell into it, and the height of the highest one (VLMaps' top-down height
map, here only used to place the cell in 3D for ``query``). Like VLMaps, points near the
ceiling are removed first, so a cell shows what is under the ceiling:

- ``cfg.max_height`` unset (default): VLMaps' own rule -- a point more than
  :data:`CEILING_MARGIN` (0.5 m) above the camera that saw it is dropped (VLMaps skips
  points with camera-frame ``y < -0.5``, i.e. more than 0.5 m above a level camera; with
  its 1.5 m camera that is 2.0 m above the floor).
- ``cfg.max_height`` set: points higher than ``floor + max_height`` are dropped, with
  ``floor`` the 1st percentile of the z of the dataset's GT points (the scene surface).

A GT point is decoded through the cell under it (its own height is ignored: every point
of a column gets the same feature), and is inside the mapped region iff that cell was
observed.
"""

from __future__ import annotations

import numpy as np

from ..config import BaselineConfig
from ..datasets.store import Dataset, Frame
from ..encoders.pointcloud import LanguagePointCloud
from ..progress import ProgressCallback
from .common import FusionRun, PointFilter, fuse_frames

CEILING_MARGIN = 0.5  # metres above the camera (VLMaps' map builder)


def floor_height(dataset: Dataset) -> float:
    """The floor's z: the 1st percentile of the GT points' heights."""
    z = dataset.gt_points[:, 2]
    return float(np.percentile(z, 1.0)) if z.size else 0.0


def height_filter(cfg: BaselineConfig, floor_z: float | None) -> PointFilter:
    """The point filter for ``cfg``: see the module docstring."""

    def keep_below(lpc: LanguagePointCloud, frame: Frame) -> LanguagePointCloud:
        if cfg.max_height is None:
            ceiling = float(frame.pose[2, 3]) + CEILING_MARGIN
        else:
            ceiling = float(floor_z or 0.0) + float(cfg.max_height)
        return lpc.subset(lpc.points[:, 2] <= ceiling)

    return keep_below


def fuse_vlmaps2d(dataset: Dataset, cfg: BaselineConfig, *, seed: int = 0,
                  on_progress: ProgressCallback | None = None) -> FusionRun:
    """Fuse the chosen frames of ``dataset`` into the height-filtered 2D grid."""
    floor_z = floor_height(dataset) if cfg.max_height is not None else None
    return fuse_frames(dataset, cfg, ndim=2, seed=seed,
                       point_filter=height_filter(cfg, floor_z), on_progress=on_progress)
