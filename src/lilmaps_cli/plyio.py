"""Coloured point clouds as PLY (binary little endian), written atomically.

Vertices carry ``x y z`` (float32), ``red green blue`` (uint8) and any extra float32
scalar properties (e.g. ``score``), readable by MeshLab, CloudCompare, Open3D and Blender.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .datasets import ply
from .fileio import atomic_path


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray,
              scalars: Mapping[str, np.ndarray] | None = None) -> None:
    """Write ``points`` (N, 3) with ``colors`` (N, 3) uint8 and float32 ``scalars``."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    rgb = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    n = pts.shape[0]
    if rgb.shape[0] != n:
        raise ValueError("points and colors differ in length")
    props = {"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]}
    for k, v in (scalars or {}).items():
        props[k] = np.asarray(v, dtype=np.float32).reshape(-1)
        if props[k].shape[0] != n:
            raise ValueError(f"scalar {k!r} differs in length from the points")
    with atomic_path(path) as tmp:
        ply.write_ply(tmp, pts, None, vertex_properties=props, comments=("written by lilmaps",))


def read_ply(path: str | Path) -> np.ndarray:
    """The vertices of a PLY file (e.g. what :func:`write_ply` writes) as a structured
    array with the file's property names and types."""
    mesh = ply.read_ply(path)
    vertex = next(el for el in mesh.elements if el.name == "vertex")
    names = [prop.name for prop in vertex.properties]
    values = [mesh.vertex_properties[k] for k in names]
    rec = np.empty(len(mesh.vertices), dtype=[(k, v.dtype) for k, v in zip(names, values, strict=True)])
    for k, v in zip(names, values, strict=True):
        rec[k] = v
    return rec
