"""Building a baseline map (any entry of :data:`~lilmaps_cli.baselines.BASELINES`) in memory
or into a map file."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import BaselineConfig, to_dict
from ..datasets.store import Dataset
from ..errors import InputFormatError
from ..progress import ProgressCallback
from ..registry import load_ref
from ..validate.options import check_baseline_config
from . import BASELINES
from .common import SparseGridMap, baseline_header, peak_rss_mb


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
    spec = BASELINES.get(kind)
    check_baseline_config(cfg)
    run = load_ref(spec.fuse)(dataset, cfg, seed=seed, on_progress=on_progress)
    keys, counts, feats, heights = run.accumulator.finalize()
    if cfg.storage == "fp16":  # stored, decoded and counted at half precision
        feats = feats.astype(np.float16)
    if keys.shape[0] == 0:
        raise InputFormatError(f"no frame of the {run.frames} used gave a point (every depth "
                               "pixel 0 or too far, or no label for any): nothing to map",
                               path=dataset.path, field="frames/depth")
    ndim = spec.ndim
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
    """Build the registered baseline ``kind`` from the dataset's frames
    (``cfg.frame_step``, ``cfg.max_frames``, ``cfg.inputs``) and write it to ``out_path``
    atomically. ``peak_rss_mb`` is this process's peak resident memory so far."""
    BASELINES.get(kind)  # an unknown kind fails before the dataset is opened
    t0 = time.perf_counter()
    with Dataset(dataset_path) as ds:
        m = build_baseline_map(kind, ds, cfg, seed=seed, on_progress=on_progress)
    m.save(out_path)
    frames = int(m.header.stats["frames"])
    seconds = time.perf_counter() - t0
    return BaselineSummary(frames=frames, seconds=seconds,
                           fps=frames / seconds if seconds > 0 else 0.0,
                           map_bytes=m.nbytes(), peak_rss_mb=peak_rss_mb(), cells=len(m))
