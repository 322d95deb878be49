"""The language point cloud: what every input variant makes of a frame.

Features are stored as a *palette*: ``palette`` holds the distinct feature vectors of the
frame (label embeddings for ``gt``/``sem``, encoder cells for ``encoder``) and ``index``
says which one each point carries. This keeps a 640x480 frame small (a dense (N, 512)
float32 array would be ~150 MB) and gives Algorithm 1 its candidate features directly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..datasets.store import Frame


@dataclass
class LanguagePointCloud:
    points: np.ndarray  # (N, 3) float32 world
    index: np.ndarray  # (N,) int64 into palette
    palette: np.ndarray  # (P, D) float32, L2-normalised rows

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def features(self) -> np.ndarray:
        """Dense (N, D) features. Allocates: use on subsets."""
        return self.palette[self.index]

    def subset(self, mask_or_idx: np.ndarray) -> LanguagePointCloud:
        return LanguagePointCloud(self.points[mask_or_idx], self.index[mask_or_idx],
                                  self.palette)


class InputSource(Protocol):
    """Turns a frame into a language point cloud (``lilmaps map --input``)."""

    name: str

    def __call__(self, frame: Frame) -> LanguagePointCloud: ...
