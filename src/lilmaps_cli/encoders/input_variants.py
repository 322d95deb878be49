"""Per-pixel input variants: how a frame becomes a language point cloud.

- ``gt``: each back-projected pixel takes the embedding of the nearest ground-truth point
  (k-d tree), none beyond ``gt_cutoff`` (the paper's LiLMaps_GT).
- ``sem``: the label of the frame's semantic image (LiLMaps_SEM). Simulated semantic errors
  are baked into the images by ``prepare`` (``--sem-noise``).
- ``encoder``: a per-pixel vision-language encoder (LiLMaps_ENC), see
  :mod:`lilmaps_cli.encoders.per_pixel`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..config import InputConfig
from ..datasets.store import Dataset, Frame
from ..errors import InputFormatError
from ..geometry import backproject
from .pointcloud import InputSource, LanguagePointCloud


def _backproject_frame(frame: Frame, dataset: Dataset, cfg: InputConfig
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points, rows and cols of the frame's valid pixels up to ``cfg.max_depth``,
    sampled with ``cfg.pixel_stride``."""
    depth = frame.depth
    if cfg.max_depth and cfg.max_depth > 0:
        depth = np.where(depth <= cfg.max_depth, depth, 0.0).astype(np.float32)
    return backproject(depth, dataset.intrinsics, frame.pose, cfg.pixel_stride)


@dataclass
class GTInput:
    """LiLMaps_GT: label of the nearest GT point within ``cutoff`` metres."""

    dataset: Dataset
    cfg: InputConfig
    name: str = "gt"

    def __post_init__(self) -> None:
        self.dataset.require_gt("--input gt")
        labelled = self.dataset.gt_labels >= 0
        self._tree = cKDTree(self.dataset.gt_points[labelled])
        self._labels = self.dataset.gt_labels[labelled].astype(np.int64)
        self._palette = self.dataset.label_embeddings

    def __call__(self, frame: Frame) -> LanguagePointCloud:
        pts, _, _ = _backproject_frame(frame, self.dataset, self.cfg)
        dist, nn = self._tree.query(pts, k=1, distance_upper_bound=self.cfg.gt_cutoff, workers=-1)
        ok = np.isfinite(dist)
        return LanguagePointCloud(pts[ok], self._labels[nn[ok]], self._palette)


@dataclass
class SemanticInput:
    """LiLMaps_SEM: the label of the semantic image at each pixel."""

    dataset: Dataset
    cfg: InputConfig
    name: str = "sem"

    def __post_init__(self) -> None:
        self.dataset.require_gt("--input sem")
        if not self.dataset.has_semantic:
            raise InputFormatError("dataset has no semantic images; --input sem needs them",
                                   path=self.dataset.path, field="frames/semantic")

    def __call__(self, frame: Frame) -> LanguagePointCloud:
        assert frame.semantic is not None
        pts, rows, cols = _backproject_frame(frame, self.dataset, self.cfg)
        lab = frame.semantic[rows, cols].astype(np.int64)
        if lab.size and lab.max() >= len(self.dataset.label_names):
            raise InputFormatError(f"semantic label {int(lab.max())} out of range",
                                   path=self.dataset.path, frame=frame.index,
                                   field="frames/semantic")
        ok = lab >= 0
        return LanguagePointCloud(pts[ok], lab[ok], self.dataset.label_embeddings)


@dataclass
class EncoderInput:
    """LiLMaps_ENC: features of a per-pixel encoder, looked up at each back-projected pixel
    (nearest cell of the encoder's feature grid)."""

    dataset: Dataset
    cfg: InputConfig
    seed: int = 0
    name: str = "encoder"

    def __post_init__(self) -> None:
        from .per_pixel import make_pixel_encoder

        self._encoder = make_pixel_encoder(self.cfg.encoder, self.dataset, seed=self.seed)

    def __call__(self, frame: Frame) -> LanguagePointCloud:
        feats = self._encoder.encode(frame)  # (h, w, D) at the encoder's resolution
        gh, gw, d = feats.shape
        pts, rows, cols = _backproject_frame(frame, self.dataset, self.cfg)
        r = np.minimum((rows * gh) // self.dataset.height, gh - 1)
        c = np.minimum((cols * gw) // self.dataset.width, gw - 1)
        # the palette holds the cells the frame's pixels use, in cell order (so Algorithm 1
        # sees its candidates in the same order as with the whole grid)
        used, cell = np.unique((r * gw + c).astype(np.int64), return_inverse=True)
        palette = np.asarray(feats.reshape(-1, d)[used], dtype=np.float32)
        norms = np.linalg.norm(palette, axis=1)
        ok = norms[cell] > 1e-8  # cells the encoder left empty carry no feature
        palette = palette / np.maximum(norms, 1e-12)[:, None]
        return LanguagePointCloud(pts[ok], cell[ok].astype(np.int64), palette)


def make_input_source(dataset: Dataset, cfg: InputConfig, seed: int = 0) -> InputSource:
    if cfg.variant == "gt":
        return GTInput(dataset, cfg)
    if cfg.variant == "sem":
        return SemanticInput(dataset, cfg)
    if cfg.variant == "encoder":
        return EncoderInput(dataset, cfg, seed=seed)
    raise ValueError(f"unknown input variant {cfg.variant!r} (gt, sem, encoder)")
