"""Explicit 3D fusion: the multi-view fusion of OpenScene's 2D fusion and ConceptFusion.

A sparse voxel grid (0.05 m by default) stores, per observed voxel, the running mean of
the full-dimensional features of every input point that fell into it over all frames
(``sum / count``, exact). A GT point is decoded through the voxel that contains it; it is
inside the mapped region iff that voxel was observed. Memory is D float32 per voxel plus
its int64 key and count (:meth:`SparseGridMap.nbytes`), reported next to the LiLMaps map's.
"""

from __future__ import annotations

from ..config import BaselineConfig
from ..datasets.store import Dataset
from ..progress import ProgressCallback
from .common import FusionRun, fuse_frames


def fuse_fusion3d(dataset: Dataset, cfg: BaselineConfig, *, seed: int = 0,
                  on_progress: ProgressCallback | None = None) -> FusionRun:
    """Fuse the chosen frames of ``dataset`` into 3D voxels (no point filter)."""
    return fuse_frames(dataset, cfg, ndim=3, seed=seed, on_progress=on_progress)
