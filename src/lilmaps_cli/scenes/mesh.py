"""A triangle mesh whose faces carry semantic labels: what every scene source produces."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class LabelledMesh:
    vertices: np.ndarray  # (V, 3) float64 world (z up, metres)
    faces: np.ndarray  # (F, 3) int64
    face_labels: np.ndarray  # (F,) int32 index into label_names, -1 = unlabelled
    label_names: list[str]
    face_colors: np.ndarray | None = None  # (F, 3) uint8 albedo for shaded RGB
    cautions: list[str] = field(default_factory=list)  # what reading it dropped, one line each

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, np.float64)
        self.faces = np.asarray(self.faces, np.int64)
        self.face_labels = np.asarray(self.face_labels, np.int32)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError("faces must be (F, 3)")
        if self.face_labels.shape != (self.faces.shape[0],):
            raise ValueError("face_labels must have one entry per face")

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def face_areas(self) -> np.ndarray:
        tri = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                    axis=1)

    def bounds(self) -> np.ndarray:
        return np.stack([self.vertices.min(0), self.vertices.max(0)])
