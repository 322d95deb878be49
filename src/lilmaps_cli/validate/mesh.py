"""A mesh's geometry (``prepare mesh:PATH``, ScanNet meshes): every vertex finite, every face
index a vertex. Both are errors (exit 3) naming the first vertex or face: a NaN vertex
would place its faces nowhere, and an index past the vertex list points at nothing.

Degenerate faces (a vertex repeated, or three vertices on one line: no area) are not
errors: they are common in exported meshes and cannot be seen, sampled or hit by a ray,
so they are dropped, with a caution that counts them and names the first.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputFormatError

#: a face whose area is below this share of its longest edge squared carries no area
DEGENERATE_AREA = 1e-12


def check_mesh_geometry(vertices: np.ndarray, faces: np.ndarray, path: str | Path
                        ) -> tuple[np.ndarray, str | None]:
    """``(keep, caution)``: the (F,) mask of faces with an area, and a caution when some
    are dropped (None otherwise). Raises :class:`InputFormatError` for a non-finite vertex,
    a face index out of range, or a mesh left with no face."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    bad_vertex = ~np.isfinite(v).all(axis=1)
    if bad_vertex.any():
        i = int(np.argmax(bad_vertex))
        raise InputFormatError(f"vertex {i} is not finite ({_xyz(v[i])}; "
                               f"{int(bad_vertex.sum())} such vertices)", path=path,
                               field="vertex")
    out_of_range = ((f < 0) | (f >= len(v))).any(axis=1)
    if out_of_range.any():
        i = int(np.argmax(out_of_range))
        raise InputFormatError(f"face {i} has a vertex index out of range "
                               f"({', '.join(str(int(x)) for x in f[i])}; the mesh has "
                               f"{len(v)} vertices, 0..{len(v) - 1})", path=path,
                               field="face.vertex_indices")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    edge2 = np.max([np.sum((b - a) ** 2, 1), np.sum((c - b) ** 2, 1),
                    np.sum((a - c) ** 2, 1)], axis=0)
    keep = area2 > DEGENERATE_AREA * np.maximum(edge2, np.finfo(np.float64).tiny)
    if not keep.any():
        raise InputFormatError(f"none of the {len(f)} faces has an area (every face repeats "
                               "a vertex or lies on a line)", path=path, field="face")
    if keep.all():
        return keep, None
    first = int(np.argmax(~keep))
    n = int((~keep).sum())
    return keep, (f"{path}: {n} degenerate face{'s' if n != 1 else ''} (no area: a vertex "
                  f"repeated or on one line) dropped, the first face {first}")


def _xyz(p: np.ndarray) -> str:
    return ", ".join(f"{x:g}" for x in p)
