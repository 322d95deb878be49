"""What a scene source hands to ``prepare``: labels, ground truth, camera and frames.

Each source (synthetic, vlmaps, scannet, mesh) returns a :class:`SceneSource`; ``prepare``
embeds the labels with the chosen text encoder and streams the frames into the store.
Frame ``semantic`` images are already indices into ``label_names`` (-1 = none).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .store import Frame


@dataclass
class SceneSource:
    spec: str  # e.g. "synthetic:apartment", "vlmaps:/data/5LpN3gDmAk7_1"
    label_names: list[str]
    gt_points: np.ndarray  # (N, 3) float32
    gt_labels: np.ndarray  # (N,) int32 index into label_names, -1 = unlabelled
    intrinsics: np.ndarray  # (3, 3)
    width: int
    height: int
    n_frames: int
    frames: Callable[[], Iterator[Frame]]  # yields n_frames frames in order
    has_semantic: bool = True
    has_rgb: bool = True
    extra: dict[str, Any] = field(default_factory=dict)  # provenance stored in the dataset
