"""Ground-truth points: uniform by area on a labelled mesh, each with its face's label.

The number of points per face follows its area exactly up to rounding (systematic sampling
over the cumulative area with one random offset), so the total is ``round(area * density)``
and the density is uniform even on faces much smaller than one point's share; positions
inside each triangle are uniform (square-root barycentric trick). Vectorised, seeded.
"""

from __future__ import annotations

import numpy as np

from .mesh import LabelledMesh

DEFAULT_DENSITY = 2500.0  # points per m^2 = one per 2 cm x 2 cm


def points_per_face(areas: np.ndarray, density: float, rng: np.random.Generator) -> np.ndarray:
    """Integer counts per face with sum ``round(sum(areas) * density)`` and each count within
    one of ``area * density`` (systematic sampling)."""
    expected = np.cumsum(np.asarray(areas, np.float64) * density)
    offset = rng.random()
    edges = np.floor(expected + offset).astype(np.int64)
    return np.diff(np.concatenate([[np.int64(np.floor(offset))], edges]))


def sample_triangles(tri: np.ndarray, counts: np.ndarray, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``counts[i]`` uniform points in triangle ``tri[i]`` ((F, 3, 3)); returns (points, face)."""
    face = np.repeat(np.arange(len(tri)), counts)
    r1 = np.sqrt(rng.random(len(face)))
    r2 = rng.random(len(face))
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    pts = (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c
    return pts, face


def sample_surface_points(mesh: LabelledMesh, density: float = DEFAULT_DENSITY, seed: int = 0
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Points uniformly by area (``density`` per m^2) and their labels.

    Returns ``(points (N, 3) float32, labels (N,) int32)``; labels index
    ``mesh.label_names`` (-1 = unlabelled face).
    """
    if density <= 0:
        raise ValueError(f"density must be positive, got {density}")
    rng = np.random.default_rng([seed, 0x53414D50])
    counts = points_per_face(mesh.face_areas(), density, rng)
    pts, face = sample_triangles(mesh.vertices[mesh.faces], counts, rng)
    return pts.astype(np.float32), mesh.face_labels[face].astype(np.int32)
