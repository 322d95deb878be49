"""Coloured point clouds as PLY (binary little endian), written atomically.

Vertices carry ``x y z`` (float32), ``red green blue`` (uint8) and any extra float32
scalar properties (e.g. ``score``), readable by MeshLab, CloudCompare, Open3D and Blender.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .errors import InputFormatError
from .fileio import atomic_path

_PLY_TYPES = {"float": "<f4", "uchar": "u1", "int": "<i4", "double": "<f8", "uint": "<u4",
              "float32": "<f4", "uint8": "u1", "int32": "<i4", "float64": "<f8"}


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray,
              scalars: Mapping[str, np.ndarray] | None = None) -> None:
    """Write ``points`` (N, 3) with ``colors`` (N, 3) uint8 and float32 ``scalars``."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    rgb = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    n = pts.shape[0]
    if rgb.shape[0] != n:
        raise ValueError("points and colors differ in length")
    extra = {k: np.asarray(v, dtype=np.float32).reshape(-1) for k, v in (scalars or {}).items()}
    for k, v in extra.items():
        if v.shape[0] != n:
            raise ValueError(f"scalar {k!r} differs in length from the points")
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
             ("red", "u1"), ("green", "u1"), ("blue", "u1")] + [(k, "<f4") for k in extra]
    rec = np.empty(n, dtype=dtype)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["red"], rec["green"], rec["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    for k, v in extra.items():
        rec[k] = v
    lines = ["ply", "format binary_little_endian 1.0", "comment written by lilmaps",
             f"element vertex {n}",
             "property float x", "property float y", "property float z",
             "property uchar red", "property uchar green", "property uchar blue"]
    lines += [f"property float {k}" for k in extra]
    lines.append("end_header")
    head = ("\n".join(lines) + "\n").encode("ascii")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(head)
        fh.write(rec.tobytes())


def read_ply(path: str | Path) -> np.ndarray:
    """Read the vertices of a binary little-endian PLY with only a vertex element (what
    :func:`write_ply` writes) as a structured array."""
    p = Path(path)
    data = p.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputFormatError("not a PLY file", path=p)
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise InputFormatError("only binary little-endian PLY is supported", path=p)
    n, fields = 0, []
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts[:1] == ["element"]:
            raise InputFormatError(f"unsupported PLY element {parts[1]!r}", path=p)
        elif parts[:1] == ["property"]:
            if parts[1] not in _PLY_TYPES:
                raise InputFormatError(f"unsupported PLY property type {parts[1]!r}", path=p)
            fields.append((parts[2], _PLY_TYPES[parts[1]]))
    body = data[end + len(b"end_header\n"):]
    return np.frombuffer(body, dtype=np.dtype(fields), count=n)
