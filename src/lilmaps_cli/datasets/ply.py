"""A small, strict PLY reader that keeps every vertex and face property.

Real dataset meshes carry their labels as custom PLY properties (Matterport3D
``house_segmentations/<house>.ply``: face ``category_id``; ScanNet
``*_vh_clean_2.labels.ply``: vertex ``label``). Whether a generic mesh library keeps such
properties depends on its version, so the readers use this module instead.

Supported: ``ascii``, ``binary_little_endian`` and ``binary_big_endian``; any elements,
scalar properties of every PLY type and list properties. Elements whose list properties all
have the same length (triangle meshes) are decoded in one vectorised step; other elements
(mixed polygons) fall back to a record-by-record parse. Polygons are fan-triangulated (their
face properties repeated per triangle).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputFormatError

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_FACE_LISTS = ("vertex_indices", "vertex_index")


@dataclass
class PlyProperty:
    name: str
    dtype: str  # numpy type code without byte order, e.g. "f4"
    count_dtype: str | None = None  # list properties: the type of the length prefix


@dataclass
class PlyElement:
    name: str
    count: int
    properties: list[PlyProperty] = field(default_factory=list)


@dataclass
class PlyMesh:
    """What a PLY file holds, as arrays.

    ``faces`` are triangles (polygons fan-triangulated); ``face_properties`` has one entry
    per triangle. Property arrays keep their file dtype.
    """

    path: Path
    format: str
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    vertex_properties: dict[str, np.ndarray]
    face_properties: dict[str, np.ndarray]
    elements: list[PlyElement]

    def vertex_colors(self) -> np.ndarray | None:
        """(V, 3) uint8 from ``red/green/blue`` (or ``r/g/b``) if present."""
        for keys in (("red", "green", "blue"), ("r", "g", "b")):
            if all(k in self.vertex_properties for k in keys):
                cols = np.stack([self.vertex_properties[k] for k in keys], axis=1)
                if cols.dtype.kind == "f":
                    cols = np.clip(cols * 255.0 if cols.max(initial=0) <= 1.0 else cols, 0, 255)
                return cols.astype(np.uint8)
        return None


def read_ply(path: str | Path) -> PlyMesh:
    """Read a PLY file; raises :class:`InputFormatError` naming the file and the field."""
    path = Path(path)
    if not path.is_file():
        raise InputFormatError("no such PLY file", path=path)
    data = path.read_bytes()
    fmt, elements, body_start = _parse_header(data, path)
    if fmt == "ascii":
        arrays = _read_ascii(data[body_start:], elements, path)
    else:
        arrays = _read_binary(data, body_start, elements, _FORMATS[fmt], path)
    return _to_mesh(path, fmt, elements, arrays)


# -- header ----------------------------------------------------------------------------

def _parse_header(data: bytes, path: Path) -> tuple[str, list[PlyElement], int]:
    if not data.startswith(b"ply"):
        raise InputFormatError("not a PLY file (missing 'ply' magic)", path=path, field="header")
    end = data.find(b"end_header")
    if end < 0:
        raise InputFormatError("PLY header has no 'end_header'", path=path, field="header")
    nl = data.find(b"\n", end)
    body_start = len(data) if nl < 0 else nl + 1
    lines = data[:end].decode("ascii", errors="replace").replace("\r", "").split("\n")
    fmt: str | None = None
    elements: list[PlyElement] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        bad = InputFormatError(f"bad PLY header line {lineno}: {raw.strip()!r}", path=path,
                               field="header")
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in _FORMATS:
                raise bad
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise bad
            elements.append(PlyElement(tok[1], int(tok[2])))
        elif tok[0] == "property":
            if not elements:
                raise bad
            if len(tok) == 5 and tok[1] == "list" and tok[2] in _TYPES and tok[3] in _TYPES:
                elements[-1].properties.append(PlyProperty(tok[4], _TYPES[tok[3]], _TYPES[tok[2]]))
            elif len(tok) == 3 and tok[1] in _TYPES:
                elements[-1].properties.append(PlyProperty(tok[2], _TYPES[tok[1]]))
            else:
                raise bad
        else:
            raise bad
    if fmt is None:
        raise InputFormatError("PLY header has no 'format' line", path=path, field="header")
    return fmt, elements, body_start


# -- binary ----------------------------------------------------------------------------

def _read_binary(data: bytes, offset: int, elements: list[PlyElement], order: str,
                 path: Path) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    for el in elements:
        if el.count == 0:
            out[el.name] = {p.name: np.zeros((0, 3) if p.count_dtype else 0, order + p.dtype)
                            for p in el.properties}
            continue
        lengths = _peek_list_lengths_binary(data, offset, el, order, path)
        dtype = _record_dtype(el, order, lengths)
        size = dtype.itemsize * el.count
        uniform = True
        if offset + size <= len(data):
            rec = np.frombuffer(data, dtype=dtype, count=el.count, offset=offset)
            for p in el.properties:
                if p.count_dtype and np.any(rec[p.name + "__n"] != lengths[p.name]):
                    uniform = False
        else:
            uniform = False
        if uniform:
            out[el.name] = {p.name: np.array(rec[p.name]) for p in el.properties}
            offset += size
        else:
            out[el.name], offset = _read_binary_slow(data, offset, el, order, path)
    return out


def _peek_list_lengths_binary(data: bytes, offset: int, el: PlyElement, order: str,
                              path: Path) -> dict[str, int]:
    lengths: dict[str, int] = {}
    pos = offset
    for p in el.properties:
        if p.count_dtype:
            ct = np.dtype(order + p.count_dtype)
            if pos + ct.itemsize > len(data):
                raise _truncated(path, el)
            n = int(np.frombuffer(data, dtype=ct, count=1, offset=pos)[0])
            lengths[p.name] = n
            pos += ct.itemsize + n * np.dtype(p.dtype).itemsize
        else:
            pos += np.dtype(p.dtype).itemsize
    return lengths


def _record_dtype(el: PlyElement, order: str, lengths: dict[str, int]) -> np.dtype:
    fields = []
    for p in el.properties:
        if p.count_dtype:
            fields.append((p.name + "__n", order + p.count_dtype))
            fields.append((p.name, order + p.dtype, (lengths[p.name],)))
        else:
            fields.append((p.name, order + p.dtype))
    return np.dtype(fields)


def _read_binary_slow(data: bytes, offset: int, el: PlyElement, order: str, path: Path
                      ) -> tuple[dict[str, np.ndarray], int]:
    """Record-by-record parse of an element whose lists vary in length (mixed polygons)."""
    cols: dict[str, list] = {p.name: [] for p in el.properties}
    for _ in range(el.count):
        for p in el.properties:
            if p.count_dtype:
                ct = np.dtype(order + p.count_dtype)
                if offset + ct.itemsize > len(data):
                    raise _truncated(path, el)
                n = int(np.frombuffer(data, dtype=ct, count=1, offset=offset)[0])
                offset += ct.itemsize
                it = np.dtype(order + p.dtype)
                if offset + n * it.itemsize > len(data):
                    raise _truncated(path, el)
                cols[p.name].append(np.frombuffer(data, dtype=it, count=n, offset=offset))
                offset += n * it.itemsize
            else:
                it = np.dtype(order + p.dtype)
                if offset + it.itemsize > len(data):
                    raise _truncated(path, el)
                cols[p.name].append(np.frombuffer(data, dtype=it, count=1, offset=offset)[0])
                offset += it.itemsize
    return _column_arrays(el, cols), offset


def _column_arrays(el: PlyElement, cols: dict[str, list]) -> dict[str, np.ndarray]:
    """Per-record values gathered by the slow readers -> arrays (object arrays of lists for
    list properties, native-order arrays of the declared type otherwise)."""
    result: dict[str, np.ndarray] = {}
    for p in el.properties:
        if p.count_dtype:
            arr = np.empty(el.count, dtype=object)
            arr[:] = cols[p.name]
            result[p.name] = arr
        else:
            result[p.name] = np.array(cols[p.name]).astype(p.dtype)
    return result


def _truncated(path: Path, el: PlyElement) -> InputFormatError:
    return InputFormatError(f"PLY data ends inside element '{el.name}' ({el.count} declared)",
                            path=path, field=el.name)


# -- ascii -----------------------------------------------------------------------------

def _read_ascii(body: bytes, elements: list[PlyElement], path: Path
                ) -> dict[str, dict[str, np.ndarray]]:
    tokens = body.split()
    pos = 0
    out: dict[str, dict[str, np.ndarray]] = {}
    for el in elements:
        # record length from the first record (lists may make it vary)
        lengths: dict[str, int] = {}
        p_tok = pos
        for p in el.properties:
            if p.count_dtype:
                if p_tok >= len(tokens) and el.count:
                    raise _truncated(path, el)
                n = int(float(tokens[p_tok])) if el.count else 3
                lengths[p.name] = n
                p_tok += 1 + n
            else:
                p_tok += 1
        rec_len = p_tok - pos
        n_tok = rec_len * el.count
        if pos + n_tok > len(tokens):
            raise _truncated(path, el)
        try:
            block = np.array(tokens[pos:pos + n_tok], dtype=np.float64).reshape(el.count, rec_len)
        except ValueError as e:
            raise InputFormatError(f"non-numeric value in element '{el.name}'", path=path,
                                   field=el.name) from e
        cols: dict[str, np.ndarray] = {}
        col = 0
        uniform = True
        for p in el.properties:
            if p.count_dtype:
                if np.any(block[:, col] != lengths[p.name]):
                    uniform = False
                    break
                cols[p.name] = block[:, col + 1:col + 1 + lengths[p.name]].astype(p.dtype)
                col += 1 + lengths[p.name]
            else:
                cols[p.name] = block[:, col].astype(p.dtype)
                col += 1
        if uniform:
            out[el.name] = cols
            pos += n_tok
        else:
            out[el.name], pos = _read_ascii_slow(tokens, pos, el, path)
    return out


def _read_ascii_slow(tokens: list[bytes], pos: int, el: PlyElement, path: Path
                     ) -> tuple[dict[str, np.ndarray], int]:
    cols: dict[str, list] = {p.name: [] for p in el.properties}
    try:
        for _ in range(el.count):
            for p in el.properties:
                if p.count_dtype:
                    n = int(float(tokens[pos]))
                    cols[p.name].append(np.array(tokens[pos + 1:pos + 1 + n], np.float64)
                                        .astype(p.dtype))
                    pos += 1 + n
                else:
                    cols[p.name].append(float(tokens[pos]))
                    pos += 1
    except (IndexError, ValueError) as e:
        raise InputFormatError(f"bad or truncated data in element '{el.name}'", path=path,
                               field=el.name) from e
    return _column_arrays(el, cols), pos


# -- mesh ------------------------------------------------------------------------------

def _to_mesh(path: Path, fmt: str, elements: list[PlyElement],
             arrays: dict[str, dict[str, np.ndarray]]) -> PlyMesh:
    if "vertex" not in arrays:
        raise InputFormatError("PLY file has no 'vertex' element", path=path, field="vertex")
    vprops = arrays["vertex"]
    for k in ("x", "y", "z"):
        if k not in vprops:
            raise InputFormatError(f"vertex element has no property '{k}'", path=path,
                                   field=f"vertex.{k}")
    vertices = np.stack([vprops[k] for k in ("x", "y", "z")], axis=1).astype(np.float64)
    faces = np.zeros((0, 3), np.int64)
    fprops: dict[str, np.ndarray] = {}
    if "face" in arrays:
        raw = arrays["face"]
        key = next((k for k in _FACE_LISTS if k in raw), None)
        if key is None:
            raise InputFormatError("face element has no 'vertex_indices' list", path=path,
                                   field="face.vertex_indices")
        polys = raw[key]
        scalars = {k: v for k, v in raw.items() if k != key and v.dtype != object and v.ndim == 1}
        faces, owner = _triangulate(polys, path)
        fprops = {k: v[owner] for k, v in scalars.items()}
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise InputFormatError(
                f"face vertex index out of range (0..{len(vertices) - 1})", path=path,
                field="face.vertex_indices")
    return PlyMesh(path, fmt, vertices, faces, {k: v for k, v in vprops.items()}, fprops,
                   elements)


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
    tris, owner = [], []
    for i, poly in enumerate(polys):
        poly = np.asarray(poly, np.int64)
        if len(poly) < 3:
            raise InputFormatError(f"face {i} has {len(poly)} vertices", path=path,
                                   field="face.vertex_indices")
        n = len(poly) - 2
        tris.append(np.stack([np.full(n, poly[0]), poly[1:-1], poly[2:]], axis=1))
        owner.append(np.full(n, i))
    return np.concatenate(tris), np.concatenate(owner)


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray | None, *,
              vertex_properties: dict[str, np.ndarray] | None = None,
              face_properties: dict[str, np.ndarray] | None = None,
              binary: bool = True, comments: tuple[str, ...] = ()) -> None:
    """Write a triangle mesh (``faces`` None: a point cloud, no face element) with extra
    scalar vertex/face properties (for fixtures, export).

    Property dtypes are taken from the arrays (e.g. ``np.int32`` -> ``int``). The caller is
    responsible for atomicity (pass a temporary path from :func:`atomic_path`).
    """
    names = {v: k for k, v in _TYPES.items() if k in
             ("char", "uchar", "short", "ushort", "int", "uint", "float", "double")}
    vertex_properties = vertex_properties or {}
    face_properties = face_properties or {}
    vertices = np.asarray(vertices)
    faces = None if faces is None else np.asarray(faces)
    vfields = [(k, "<f4") for k in ("x", "y", "z")]
    vfields += [(k, "<" + np.asarray(v).dtype.str[1:]) for k, v in vertex_properties.items()]
    ffields = [("n", "u1"), ("vertex_indices", "<i4", (3,))]
    ffields += [(k, "<" + np.asarray(v).dtype.str[1:]) for k, v in face_properties.items()]
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    head += [f"comment {c}" for c in comments]
    head.append(f"element vertex {len(vertices)}")
    head += [f"property {names[np.dtype(t).str[1:]]} {k}" for k, t in vfields]
    if faces is not None:
        head.append(f"element face {len(faces)}")
        head.append("property list uchar int vertex_indices")
        head += [f"property {names[np.dtype(t).str[1:]]} {k}" for k, t, *_ in ffields[2:]]
    head.append("end_header")
    vrec = np.zeros(len(vertices), np.dtype(vfields))
    for i, k in enumerate(("x", "y", "z")):
        vrec[k] = vertices[:, i]
    for k, v in vertex_properties.items():
        vrec[k] = v
    frec = np.zeros(0 if faces is None else len(faces), np.dtype(ffields))
    if faces is not None:
        frec["n"] = 3
        frec["vertex_indices"] = faces
        for k, v in face_properties.items():
            frec[k] = v
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        if binary:
            fh.write(vrec.tobytes())
            fh.write(frec.tobytes())
        else:
            for r in vrec.tolist():
                fh.write((" ".join(_fmt(x) for x in r) + "\n").encode())
            for r in frec.tolist():
                n, idx, *rest = r
                fh.write((" ".join([str(n), *map(str, idx), *map(_fmt, rest)]) + "\n").encode())


def _fmt(x: object) -> str:
    return repr(float(x)) if isinstance(x, float) else str(x)
