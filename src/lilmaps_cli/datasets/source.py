"""What a scene source hands to ``prepare``: labels, ground truth, camera and frames.

Each source (synthetic, vlmaps, scannet, mesh) returns a :class:`SceneSource`; ``prepare``
embeds the labels with the chosen text encoder and streams the frames into the store.
Frame ``semantic`` images are already indices into ``label_names`` (-1 = none).

A recording without ground truth (``has_gt`` false: TUM, Replica, ScanNet without its labels
ply) has empty ``gt_points`` / ``gt_labels`` and no ``label_names``: ``prepare`` gives it a
vocabulary (:func:`.label_sets.recording_vocabulary`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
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
    has_gt: bool = True  # False: an unlabelled recording (gt_points, gt_labels empty)
    #: rows of the prepare summary ("skipped": "3 without colour within 20 ms", ...)
    notes: dict[str, str] = field(default_factory=dict)
    cautions: list[str] = field(default_factory=list)  # one line each, shown by `prepare`



def no_gt() -> tuple[np.ndarray, np.ndarray]:
    """The empty ``gt_points``, ``gt_labels`` of a recording without ground truth."""
    return np.zeros((0, 3), np.float32), np.zeros(0, np.int32)


def moved_world(src: SceneSource, offset: Any) -> SceneSource:
    """``src`` in a world frame moved by ``offset`` (metres, x y z): every pose's
    translation and every GT point plus ``offset``; depth, semantic and RGB images are
    unchanged (a camera's view does not depend on where the world's origin is). The offset
    is added to ``extra["world_offset"]`` (the source's own, when it moved its world too)
    and to the synthetic rooms' ``lo`` / ``hi`` in ``extra["rooms"]``.

    What it is for: a scene whose large planes lie on a voxel face (a CAD floor at z = 0)
    makes a map's coverage follow the last bits of the depth's rounding
    (:func:`lilmaps_cli.geometry.share_on_voxel_faces`); a few millimetres off the grid,
    it does not. Zero returns ``src`` itself."""
    d = np.asarray(offset, np.float64).reshape(3)
    if not d.any():
        return src
    points = (np.asarray(src.gt_points, np.float64) + d).astype(src.gt_points.dtype)
    extra = dict(src.extra)
    extra["world_offset"] = (np.asarray(extra.get("world_offset", (0.0, 0.0, 0.0)),
                                        np.float64) + d).tolist()
    if "rooms" in extra:
        extra["rooms"] = [{**r, "lo": (np.asarray(r["lo"]) + d[:2]).round(4).tolist(),
                           "hi": (np.asarray(r["hi"]) + d[:2]).round(4).tolist()}
                          for r in extra["rooms"]]
    frames = src.frames

    def moved_frames() -> Iterator[Frame]:
        for frame in frames():
            pose = np.array(frame.pose, np.float64)
            pose[:3, 3] += d
            yield replace(frame, pose=pose)

    return replace(src, gt_points=points, frames=moved_frames, extra=extra)
