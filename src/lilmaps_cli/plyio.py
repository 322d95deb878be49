"""PLY files, read and written through ``plyfile``: labelled meshes and coloured point clouds.

Real dataset meshes carry their labels as custom PLY properties (Matterport3D
``house_segmentations/<house>.ply``: face ``category_id``; ScanNet
``*_vh_clean_2.labels.ply``: vertex ``label``). ``plyfile`` keeps every property of every
element, with its file type, in ``ascii``, ``binary_little_endian`` and
``binary_big_endian``. :func:`read_ply` turns that into arrays: vertices, triangles (polygons
fan-triangulated, their face properties repeated per triangle) and the property columns.

Triangle meshes are memory-mapped in one step (their face lists all have 3 entries); other
polygon meshes take plyfile's record-by-record path. Every parse error becomes an
:class:`InputFormatError` naming the file and the header line or the element.

The query's output is a point cloud: ``x y z`` (float32), ``red green blue`` (uint8) and
extra float32 scalars (e.g. ``score``), readable by MeshLab, CloudCompare, Open3D and
Blender (:func:`write_points`, :func:`read_vertices`). Every writer here is atomic.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputFormatError
from .fileio import atomic_path

FACE_LISTS = ("vertex_indices", "vertex_index")
"""Names of a face element's list of vertex indices (the first present is used)."""


@dataclass
class PlyMesh:
    """What a PLY file holds, as arrays.

    ``faces`` are triangles (polygons fan-triangulated); ``face_properties`` has one entry
    per triangle. Property arrays keep their file type (in native byte order).
    ``elements`` holds every element of the file as read (structured arrays; list
    properties as object arrays, or a fixed-length sub-array for triangle lists).
    """

    path: Path
    format: str  # "ascii" | "binary_little_endian" | "binary_big_endian"
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    vertex_properties: dict[str, np.ndarray]
    face_properties: dict[str, np.ndarray]
    elements: dict[str, np.ndarray] = field(default_factory=dict)
    comments: list[str] = field(default_factory=list)

    def vertex_colors(self) -> np.ndarray | None:
        """(V, 3) uint8 from ``red/green/blue`` (or ``r/g/b``) if present."""
        for keys in (("red", "green", "blue"), ("r", "g", "b")):
            if all(k in self.vertex_properties for k in keys):
                cols = np.stack([self.vertex_properties[k] for k in keys], axis=1)
                if cols.dtype.kind == "f":
                    cols = np.clip(cols * 255.0 if cols.max(initial=0) <= 1.0 else cols, 0, 255)
                return cols.astype(np.uint8)
        return None

    def face_colors(self) -> np.ndarray | None:
        """(F, 3) uint8: the mean of each face's vertex colours, if the vertices have any."""
        cols = self.vertex_colors()
        if cols is None:
            return None
        return cols[self.faces].astype(np.float32).mean(axis=1).astype(np.uint8)


# -- reading ------------------------------------------------------------------------------

def _native(arr: np.ndarray) -> np.ndarray:
    """A copy in memory (not a map of the file) with every field in native byte order."""
    if arr.dtype.names is None:
        return np.array(arr, dtype=arr.dtype.newbyteorder("="))
    out = np.empty(arr.shape, dtype=[
        (n, arr.dtype[n].newbyteorder("=") if arr.dtype[n].kind != "O" else arr.dtype[n])
        for n in arr.dtype.names])
    for n in arr.dtype.names:
        out[n] = arr[n]
    return out


def read_plydata(path: str | Path):  # -> plyfile.PlyData
    """The file as plyfile reads it (every element and property), with errors that say
    where. Triangle lists are memory-mapped; other lists are read record by record."""
    from plyfile import PlyData, PlyElementParseError, PlyHeaderParseError

    path = Path(path)
    if not path.is_file():
        raise InputFormatError("no such PLY file", path=path)
    triangles = {"face": {k: 3 for k in FACE_LISTS}}
    try:
        try:
            return PlyData.read(str(path), known_list_len=triangles)
        except PlyElementParseError as e:
            if e.message != "unexpected list length":
                raise
            # polygons other than triangles: faces record by record, the rest mapped
            return PlyData.read(str(path))
    except PlyHeaderParseError as e:
        if e.line == 1 and "ply" in e.message:
            msg = "not a PLY file (missing 'ply' magic)"
        elif e.message == "early end-of-file":
            msg = "PLY header has no 'end_header'"
        else:
            msg = f"bad PLY header line {e.line}: {e.message}"
        raise InputFormatError(msg, path=path, field="header") from e
    except PlyElementParseError as e:
        name = e.element.name if e.element is not None else "?"
        if "end-of-file" in e.message:
            msg = (f"PLY data ends inside element '{name}' "
                   f"({e.element.count if e.element is not None else '?'} declared, "
                   f"{e.row} read)")
        else:
            msg = f"bad data in element '{name}' (record {e.row}): {e.message}"
        where = name if e.prop is None else f"{name}.{e.prop.name}"
        raise InputFormatError(msg, path=path, field=where) from e
    except UnicodeDecodeError as e:
        raise InputFormatError(f"PLY header or ASCII data is not ASCII ({e.reason})",
                               path=path, field="header") from e
    except (ValueError, OSError) as e:
        raise InputFormatError(f"cannot read PLY ({e})", path=path) from e


def _format(data) -> str:
    if data.text:
        return "ascii"
    order = data.byte_order
    if order == "=":
        import sys

        order = "<" if sys.byteorder == "little" else ">"
    return "binary_little_endian" if order == "<" else "binary_big_endian"


def read_ply(path: str | Path) -> PlyMesh:
    """Read a PLY mesh or point cloud; raises :class:`InputFormatError` naming the file and
    the field."""
    path = Path(path)
    data = read_plydata(path)
    elements = {el.name: _native(el.data) for el in data.elements}
    if "vertex" not in elements:
        raise InputFormatError("PLY file has no 'vertex' element", path=path, field="vertex")
    vrec = elements["vertex"]
    vprops = {k: vrec[k] for k in vrec.dtype.names or ()}
    for k in ("x", "y", "z"):
        if k not in vprops:
            raise InputFormatError(f"vertex element has no property '{k}'", path=path,
                                   field=f"vertex.{k}")
    vertices = np.stack([vprops[k] for k in ("x", "y", "z")], axis=1).astype(np.float64)
    faces = np.zeros((0, 3), np.int64)
    fprops: dict[str, np.ndarray] = {}
    if "face" in elements:
        frec = elements["face"]
        names = frec.dtype.names or ()
        key = next((k for k in FACE_LISTS if k in names), None)
        if key is None:
            raise InputFormatError("face element has no 'vertex_indices' list", path=path,
                                   field="face.vertex_indices")
        scalars = {k: frec[k] for k in names
                   if k != key and frec.dtype[k].kind != "O" and frec.dtype[k].shape == ()}
        faces, owner = _triangulate(frec[key], path)
        fprops = {k: v[owner] for k, v in scalars.items()}
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            tri = int(np.argmax(((faces < 0) | (faces >= len(vertices))).any(axis=1)))
            raise InputFormatError(
                f"face {int(owner[tri])} has a vertex index out of range "
                f"({', '.join(str(int(x)) for x in faces[tri])}; the mesh has "
                f"{len(vertices)} vertices, 0..{len(vertices) - 1})", path=path,
                field="face.vertex_indices")
    return PlyMesh(path, _format(data), vertices, faces, vprops, fprops, elements,
                   list(data.comments))


def _triangulate(polys: np.ndarray, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons; returns triangles and, per triangle, its polygon index."""
    if polys.dtype != object:
        k = polys.shape[1] if polys.ndim == 2 else 0
        if len(polys) and k < 3:
            raise InputFormatError(f"faces with {k} vertices", path=path,
                                   field="face.vertex_indices")
        if k == 3 or len(polys) == 0:
            return polys.reshape(-1, 3).astype(np.int64), np.arange(len(polys))
        tri = np.stack([np.repeat(polys[:, :1], k - 2, 1), polys[:, 1:-1], polys[:, 2:]], axis=2)
        owner = np.repeat(np.arange(len(polys)), k - 2)
        return tri.reshape(-1, 3).astype(np.int64), owner
    lengths = np.fromiter((len(p) for p in polys), np.int64, len(polys))
    if len(polys) and lengths.min() < 3:
        i = int(np.argmax(lengths < 3))
        raise InputFormatError(f"face {i} has {lengths[i]} vertices", path=path,
                               field="face.vertex_indices")
    if len(polys) == 0:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    flat = np.concatenate([np.asarray(p, np.int64) for p in polys])
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    owner = np.repeat(np.arange(len(polys)), lengths - 2)
    # triangle j of polygon i: (first, first + 1 + j, first + 2 + j)
    j = np.arange(len(owner)) - np.repeat(np.cumsum(lengths - 2) - (lengths - 2), lengths - 2)
    first = starts[owner]
    tris = np.stack([flat[first], flat[first + 1 + j], flat[first + 2 + j]], axis=1)
    return tris, owner


def read_vertices(path: str | Path) -> np.ndarray:
    """The vertices of a PLY file (e.g. what :func:`write_points` writes) as a structured
    array with the file's property names and types."""
    data = read_plydata(path)
    if "vertex" not in data:
        raise InputFormatError("PLY file has no 'vertex' element", path=path, field="vertex")
    return _native(data["vertex"].data)


# -- writing ------------------------------------------------------------------------------

def _record(columns: Mapping[str, np.ndarray], n: int) -> np.ndarray:
    """One structured array of ``n`` records from named columns (scalars or (n, k) lists)."""
    cols = {k: np.asarray(v) for k, v in columns.items()}
    rec = np.empty(n, dtype=[(k, v.dtype.newbyteorder("<"), v.shape[1:]) for k, v in cols.items()])
    for k, v in cols.items():
        if len(v) != n:
            raise ValueError(f"property {k!r} has {len(v)} values for {n} records")
        rec[k] = v
    return rec


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray | None, *,
              vertex_properties: Mapping[str, np.ndarray] | None = None,
              face_properties: Mapping[str, np.ndarray] | None = None,
              binary: bool = True, comments: tuple[str, ...] = ()) -> None:
    """Write a triangle mesh (``faces`` None: a point cloud, no face element) with extra
    scalar vertex/face properties, atomically.

    Vertices are stored as float32, vertex indices as ``list uchar int``; every other
    property keeps its array's type (e.g. ``np.int32`` -> ``int``). plyfile writes list
    properties record by record (slow for millions of faces): meant for fixtures and
    small exports; point clouds (no lists) are written in one step."""
    from plyfile import PlyData, PlyElement

    vertices = np.asarray(vertices).reshape(-1, 3)
    vcols: dict[str, np.ndarray] = {k: vertices[:, i].astype(np.float32)
                                    for i, k in enumerate("xyz")}
    vcols.update(vertex_properties or {})
    elements = [PlyElement.describe(_record(vcols, len(vertices)), "vertex")]
    if faces is not None:
        faces = np.asarray(faces).reshape(-1, 3)
        fcols: dict[str, np.ndarray] = {"vertex_indices": faces.astype(np.int32)}
        fcols.update(face_properties or {})
        elements.append(PlyElement.describe(_record(fcols, len(faces)), "face",
                                            len_types={"vertex_indices": "u1"}))
    data = PlyData(elements, text=not binary, byte_order="<", comments=list(comments))
    with atomic_path(path) as tmp:
        data.write(str(tmp))


def write_points(path: str | Path, points: np.ndarray, colors: np.ndarray,
                 scalars: Mapping[str, np.ndarray] | None = None) -> None:
    """Write ``points`` (N, 3) with ``colors`` (N, 3) uint8 and float32 ``scalars`` as a
    binary little-endian point cloud, atomically."""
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
    write_ply(path, pts, None, vertex_properties=props, comments=("written by lilmaps",))
