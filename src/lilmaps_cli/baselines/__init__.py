"""Explicit baselines built from the same frames and input variants as LiLMaps.

- ``fusion3d``: 3D voxel fusion of full-dimensional features (OpenScene 2D fusion /
  ConceptFusion), :mod:`.fusion3d`.
- ``vlmaps2d``: VLMaps' 2D grid of mean features, :mod:`.vlmaps2d`.

Both write a map file (``attrs["kind"]`` = the baseline) that :func:`lilmaps_cli.maps.load_map`
opens behind the SemanticMap interface, so ``eval`` and ``query`` work on them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from ..config import BaselineConfig, to_dict
from ..datasets.store import Dataset
from ..progress import ProgressCallback
from .common import SparseGridMap, baseline_header, peak_rss_mb

BASELINES = ("fusion3d", "vlmaps2d")


@dataclass
class BaselineSummary:
    frames: int
    seconds: float
    fps: float
    map_bytes: int
    peak_rss_mb: float
    cells: int = 0  # observed voxels (fusion3d) or ground cells (vlmaps2d)


def build_baseline_map(kind: str, dataset: Dataset, cfg: BaselineConfig, *, seed: int = 0,
                       on_progress: ProgressCallback | None = None) -> SparseGridMap:
    """Build a baseline map in memory (no file). ``seed`` seeds the input variant (the
    simulated encoder), as ``MappingConfig.seed`` does for LiLMaps."""
    if kind == "fusion3d":
        from .fusion3d import fuse_fusion3d as fuse
    elif kind == "vlmaps2d":
        from .vlmaps2d import fuse_vlmaps2d as fuse
    else:
        raise ValueError(f"unknown baseline {kind!r} (one of {', '.join(BASELINES)})")
    run = fuse(dataset, cfg, seed=seed, on_progress=on_progress)
    keys, counts, feats, heights = run.accumulator.finalize()
    ndim = 3 if kind == "fusion3d" else 2
    stats = {"frames": run.frames, "seconds": run.seconds,
             "fps": run.frames / run.seconds if run.seconds > 0 else 0.0,
             "cells": int(keys.shape[0]), "fused_points": int(counts.sum()),
             "seed": int(seed)}
    # the config stays exactly a BaselineConfig (from_dict round-trips it); seed in stats
    header = baseline_header(kind, dataset, to_dict(cfg), stats)
    m = SparseGridMap(header=header, cell_size=float(cfg.cell_size), ndim=ndim, keys=keys,
                      counts=counts, features=feats, heights=heights)
    header.stats["map_bytes"] = m.nbytes()
    return m


def build_baseline(kind: str, dataset_path: str | Path, out_path: str | Path,
                   cfg: BaselineConfig, *, on_progress: ProgressCallback | None = None,
                   seed: int = 0) -> BaselineSummary:
    """Build the ``kind`` baseline (``fusion3d`` | ``vlmaps2d``) from the dataset's frames
    (``cfg.frame_step``, ``cfg.max_frames``, ``cfg.inputs``) and write it to ``out_path``
    atomically. ``peak_rss_mb`` is this process's peak resident memory so far."""
    if kind not in BASELINES:
        raise ValueError(f"unknown baseline {kind!r} (one of {', '.join(BASELINES)})")
    t0 = time.perf_counter()
    with Dataset(dataset_path) as ds:
        m = build_baseline_map(kind, ds, cfg, seed=seed, on_progress=on_progress)
    m.save(out_path)
    frames = int(m.header.stats["frames"])
    seconds = time.perf_counter() - t0
    return BaselineSummary(frames=frames, seconds=seconds,
                           fps=frames / seconds if seconds > 0 else 0.0,
                           map_bytes=m.nbytes(), peak_rss_mb=peak_rss_mb(), cells=len(m))
