"""Labelled triangle primitives (boxes, cylinders, blobs) and a builder that collects them.

Scene generators describe geometry as axis-aligned boxes, vertical cylinders and ellipsoid
"blobs"; :class:`MeshBuilder` turns each into triangles that carry one label (an mpcat40
index while building) and one albedo colour, and finally into a :class:`LabelledMesh`.
Faces of a box that can never be seen (a wall's top under the ceiling, a cabinet's bottom
on the floor, an exterior wall's outside) can be skipped so that the ground truth sampled
from the mesh holds only surfaces a camera inside the scene can observe.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .mesh import LabelledMesh

#: box sides by name: axis and sign of the outward normal
BOX_SIDES: dict[str, tuple[int, int]] = {
    "-x": (0, -1), "+x": (0, 1), "-y": (1, -1), "+y": (1, 1), "-z": (2, -1), "+z": (2, 1),
}

# corners of the unit cube, index bit 0 = x, bit 1 = y, bit 2 = z
_CORNERS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], np.float64)


def _side_quads() -> dict[str, np.ndarray]:
    """Corner indices of each side as two triangles wound counter-clockwise from outside."""
    quads: dict[str, np.ndarray] = {}
    for name, (axis, sign) in BOX_SIDES.items():
        on = np.flatnonzero(_CORNERS[:, axis] == (1 if sign > 0 else 0))
        a, b = [ax for ax in range(3) if ax != axis]
        # order the four corners around the face centre
        ang = np.arctan2(_CORNERS[on, b] - 0.5, _CORNERS[on, a] - 0.5)
        ring = on[np.argsort(ang)]
        tris = np.array([[ring[0], ring[1], ring[2]], [ring[0], ring[2], ring[3]]])
        p = _CORNERS[tris[0]]
        normal = np.cross(p[1] - p[0], p[2] - p[0])
        if normal[axis] * sign < 0:
            tris = tris[:, ::-1]
        quads[name] = tris
    return quads


_SIDE_TRIS = _side_quads()


@dataclass
class Box:
    """An axis-aligned box ``lo``..``hi`` (world, metres)."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        self.lo = np.asarray(self.lo, np.float64)
        self.hi = np.asarray(self.hi, np.float64)


def box_triangles(lo: Iterable[float], hi: Iterable[float], skip: Iterable[str] = ()
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (8, 3) and triangles (<= 12, 3) of the box ``lo``..``hi`` minus ``skip`` sides."""
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    if np.any(hi - lo <= 0):
        raise ValueError(f"degenerate box {lo} .. {hi}")
    verts = lo + _CORNERS * (hi - lo)
    skip = set(skip)
    unknown = skip - set(BOX_SIDES)
    if unknown:
        raise ValueError(f"unknown box sides {sorted(unknown)}")
    tris = [_SIDE_TRIS[s] for s in BOX_SIDES if s not in skip]
    faces = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
    return verts, faces.astype(np.int64)


def cylinder_triangles(center: Iterable[float], radius: float, z0: float, z1: float,
                       sections: int = 16, caps: tuple[bool, bool] = (True, True)
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A vertical cylinder (axis along world z) around ``center`` (x, y) from ``z0`` to ``z1``."""
    cx, cy = (float(c) for c in list(center)[:2])
    ang = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    ring = np.stack([cx + radius * np.cos(ang), cy + radius * np.sin(ang)], axis=1)
    bottom = np.column_stack([ring, np.full(sections, z0)])
    top = np.column_stack([ring, np.full(sections, z1)])
    centres = np.array([[cx, cy, z0], [cx, cy, z1]])
    verts = np.concatenate([bottom, top, centres])
    i = np.arange(sections)
    j = (i + 1) % sections
    side = np.concatenate([np.stack([i, j, j + sections], 1), np.stack([i, j + sections, i + sections], 1)])
    faces = [side]
    cb, ct = 2 * sections, 2 * sections + 1
    if caps[0]:
        faces.append(np.stack([np.full(sections, cb), j, i], 1))
    if caps[1]:
        faces.append(np.stack([np.full(sections, ct), i + sections, j + sections], 1))
    return verts, np.concatenate(faces).astype(np.int64)


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere with one subdivision (42 vertices, 80 faces)."""
    t = (1.0 + 5 ** 0.5) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
                 np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]], np.int64)
    # one subdivision: split every edge at its midpoint
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    mids = v[uniq].mean(axis=1)
    verts = np.concatenate([v, mids])
    verts /= np.linalg.norm(verts, axis=1, keepdims=True)
    m = inv.reshape(3, -1).T + len(v)  # midpoints of edges (01, 12, 20) per face
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
    faces = np.concatenate([np.stack([a, m01, m20], 1), np.stack([b, m12, m01], 1),
                            np.stack([c, m20, m12], 1), np.stack([m01, m12, m20], 1)])
    return verts, faces


_ICO_V, _ICO_F = _icosphere()


def blob_triangles(center: Iterable[float], radii: Iterable[float]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """An ellipsoid (80 triangles) centred at ``center`` with semi-axes ``radii``."""
    return np.asarray(center, np.float64) + _ICO_V * np.asarray(radii, np.float64), _ICO_F.copy()


class MeshBuilder:
    """Collects labelled primitives and builds one :class:`LabelledMesh`.

    Labels are integers chosen by the caller (the synthetic generator uses mpcat40 indices);
    :meth:`build` maps them to indices into the ``label_names`` it is given.
    """

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._faces: list[np.ndarray] = []
        self._labels: list[np.ndarray] = []
        self._colors: list[np.ndarray] = []
        self._n_vertices = 0

    def add(self, vertices: np.ndarray, faces: np.ndarray, label: int,
            color: Iterable[float]) -> None:
        if len(faces) == 0:
            return
        self._vertices.append(np.asarray(vertices, np.float64))
        self._faces.append(np.asarray(faces, np.int64) + self._n_vertices)
        self._labels.append(np.full(len(faces), int(label), np.int32))
        rgb = np.clip(np.asarray(color, np.float64), 0, 255).astype(np.uint8)
        self._colors.append(np.broadcast_to(rgb, (len(faces), 3)))
        self._n_vertices += len(vertices)

    def box(self, lo: Iterable[float], hi: Iterable[float], label: int, color: Iterable[float],
            skip: Iterable[str] = ()) -> None:
        v, f = box_triangles(lo, hi, skip)
        self.add(v, f, label, color)

    def cylinder(self, center: Iterable[float], radius: float, z0: float, z1: float,
                 label: int, color: Iterable[float], sections: int = 16,
                 caps: tuple[bool, bool] = (True, True)) -> None:
        v, f = cylinder_triangles(center, radius, z0, z1, sections, caps)
        self.add(v, f, label, color)

    def blob(self, center: Iterable[float], radii: Iterable[float], label: int,
             color: Iterable[float]) -> None:
        v, f = blob_triangles(center, radii)
        self.add(v, f, label, color)

    @property
    def n_faces(self) -> int:
        return int(sum(len(f) for f in self._faces))

    def raw_labels(self) -> np.ndarray:
        return np.concatenate(self._labels) if self._labels else np.zeros(0, np.int32)

    def build(self, label_ids: list[int], label_names: list[str]) -> LabelledMesh:
        """The mesh with labels renumbered: raw label ``label_ids[i]`` becomes index ``i``
        (raw labels not in ``label_ids`` become -1)."""
        raw = self.raw_labels()
        lut = np.full(max([*label_ids, int(raw.max(initial=0))]) + 1, -1, np.int32)
        lut[np.asarray(label_ids, np.int64)] = np.arange(len(label_ids), dtype=np.int32)
        return LabelledMesh(
            vertices=np.concatenate(self._vertices), faces=np.concatenate(self._faces),
            face_labels=lut[raw], label_names=list(label_names),
            face_colors=np.concatenate(self._colors))
