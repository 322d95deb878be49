"""Writers of small fixtures in the REAL on-disk formats the dataset readers consume.

* Matterport3D ``house_segmentations/<house>.ply``: binary little endian, vertices ``x y z nx
  ny nz tx ty red green blue`` (float / uchar), faces ``list uchar int vertex_indices``, ``int
  material_id``, ``int segment_id``, ``int category_id`` — the schema of the released files.
* Matterport3D ``metadata/category_mapping.tsv`` with its real 18 column headers.
* ScanNet ``<scene>_vh_clean_2.labels.ply``: vertices ``x y z`` float, ``red green blue alpha``
  uchar, ``label`` ushort; faces ``list uchar int vertex_indices``.
* ScanNet SensReader exports: ``color/<i>.jpg``, ``depth/<i>.png`` (uint16 mm), ``pose/<i>.txt``
  (4x4), ``intrinsic/intrinsic_depth.txt`` (4x4).
* VLMaps sequences: ``rgb/*.png``, ``depth/*.npy``, ``semantic/*.npy``, ``poses.txt`` (master)
  or ``pose/<scene>_<i>.txt`` + ``obj2cls_dict.txt`` (demo).

Also axis-aligned rectangle "rooms" whose exact point-to-surface distance is easy to compute.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lilmaps_cli.labels import MPCAT40

CATEGORY_MAPPING_COLUMNS = (
    "index", "raw_category", "category", "count", "nyuId", "nyu40id", "eigen13id", "nyuClass",
    "nyu40class", "eigen13class", "ModelNet40", "ModelNet10", "ShapeNetCore55", "synsetoffset",
    "wnsynsetid", "wnsynsetkey", "mpcat40index", "mpcat40",
)


# -- rectangles --------------------------------------------------------------------------

@dataclass
class Rect:
    """A rectangle ``origin + s * u + t * v`` (s, t in [0, 1]) with a raw category index."""

    origin: tuple[float, float, float]
    u: tuple[float, float, float]
    v: tuple[float, float, float]
    category: int


def box_rects(lo, hi, category: int, skip: tuple[str, ...] = ()) -> list[Rect]:
    """The six faces of an axis-aligned box (names: x0 x1 y0 y1 z0 z1)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
    faces = {
        "z0": Rect((x0, y0, z0), (dx, 0, 0), (0, dy, 0), category),
        "z1": Rect((x0, y0, z1), (dx, 0, 0), (0, dy, 0), category),
        "x0": Rect((x0, y0, z0), (0, dy, 0), (0, 0, dz), category),
        "x1": Rect((x1, y0, z0), (0, dy, 0), (0, 0, dz), category),
        "y0": Rect((x0, y0, z0), (dx, 0, 0), (0, 0, dz), category),
        "y1": Rect((x0, y1, z0), (dx, 0, 0), (0, 0, dz), category),
    }
    return [r for k, r in faces.items() if k not in skip]


def rects_to_mesh(rects: list[Rect], subdiv: int = 2):
    """Triangulate rectangles (``subdiv`` x ``subdiv`` quads each): vertices, faces, category."""
    verts, faces, cats = [], [], []
    g = np.linspace(0.0, 1.0, subdiv + 1)
    s, t = np.meshgrid(g, g, indexing="ij")
    s, t = s.ravel(), t.ravel()
    idx = np.arange((subdiv + 1) ** 2).reshape(subdiv + 1, subdiv + 1)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    quad_tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    off = 0
    for r in rects:
        o, u, v = (np.asarray(x, float) for x in (r.origin, r.u, r.v))
        verts.append(o + s[:, None] * u + t[:, None] * v)
        faces.append(quad_tris + off)
        cats.append(np.full(len(quad_tris), r.category))
        off += len(s)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(cats)


def distance_to_rects(points: np.ndarray, rects: list[Rect]) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance of each point to the union of rectangles, and the nearest rect index."""
    p = np.asarray(points, np.float64)
    best = np.full(len(p), np.inf)
    arg = np.zeros(len(p), np.int64)
    for k, r in enumerate(rects):
        o, u, v = (np.asarray(x, float) for x in (r.origin, r.u, r.v))
        d = p - o
        s = np.clip(d @ u / (u @ u), 0, 1)
        t = np.clip(d @ v / (v @ v), 0, 1)
        dist = np.linalg.norm(p - (o + s[:, None] * u + t[:, None] * v), axis=1)
        better = dist < best
        best[better], arg[better] = dist[better], k
    return best, arg


# -- Matterport3D --------------------------------------------------------------------------

def write_category_mapping(path: Path, rows: list[tuple[int, str, int]]) -> Path:
    """``category_mapping.tsv`` with the real header; rows are (index, raw_category, mpcat40index)."""
    lines = ["\t".join(CATEGORY_MAPPING_COLUMNS)]
    for index, raw, mp in rows:
        cells = {c: "" for c in CATEGORY_MAPPING_COLUMNS}
        cells.update(index=str(index), raw_category=raw, category=raw, count="1",
                     mpcat40index=str(mp), mpcat40=MPCAT40[mp])
        lines.append("\t".join(cells[c] for c in CATEGORY_MAPPING_COLUMNS))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_house_segmentation_ply(path: Path, vertices: np.ndarray, faces: np.ndarray,
                                 category_id: np.ndarray, binary: bool = True) -> Path:
    """A Matterport3D house segmentation PLY (the released schema)."""
    vertices = np.asarray(vertices, np.float64)
    n_v, n_f = len(vertices), len(faces)
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              f"element vertex {n_v}"]
    header += [f"property float {k}" for k in ("x", "y", "z", "nx", "ny", "nz", "tx", "ty")]
    header += [f"property uchar {k}" for k in ("red", "green", "blue")]
    header += [f"element face {n_f}", "property list uchar int vertex_indices",
               "property int material_id", "property int segment_id", "property int category_id",
               "end_header"]
    vd = np.dtype([("xyz", "<f4", (3,)), ("nrm", "<f4", (3,)), ("uv", "<f4", (2,)),
                   ("rgb", "u1", (3,))])
    fd = np.dtype([("n", "u1"), ("idx", "<i4", (3,)), ("material_id", "<i4"),
                   ("segment_id", "<i4"), ("category_id", "<i4")])
    vrec = np.zeros(n_v, vd)
    vrec["xyz"] = vertices
    vrec["nrm"] = (0.0, 0.0, 1.0)
    vrec["rgb"] = (np.abs(vertices * 50) % 255).astype(np.uint8)
    frec = np.zeros(n_f, fd)
    frec["n"] = 3
    frec["idx"] = faces
    frec["material_id"] = 0
    frec["segment_id"] = np.arange(n_f) // 2
    frec["category_id"] = category_id
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            fh.write(vrec.tobytes())
            fh.write(frec.tobytes())
        else:
            for r in vrec:
                vals = [*r["xyz"], *r["nrm"], *r["uv"]]
                fh.write((" ".join(f"{x:.6f}" for x in vals) + " "
                          + " ".join(str(int(c)) for c in r["rgb"]) + "\n").encode())
            for r in frec:
                fh.write((f"3 {r['idx'][0]} {r['idx'][1]} {r['idx'][2]} {r['material_id']} "
                          f"{r['segment_id']} {r['category_id']}\n").encode())
    return path


# -- ScanNet -------------------------------------------------------------------------------

def write_scannet_labels_ply(path: Path, vertices: np.ndarray, faces: np.ndarray,
                             labels: np.ndarray, binary: bool = True) -> Path:
    """A ScanNet ``*_vh_clean_2.labels.ply`` (vertex nyu40 ``label``, ushort)."""
    n_v, n_f = len(vertices), len(faces)
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              "comment VCGLIB generated", f"element vertex {n_v}",
              "property float x", "property float y", "property float z",
              "property uchar red", "property uchar green", "property uchar blue",
              "property uchar alpha", "property ushort label", f"element face {n_f}",
              "property list uchar int vertex_indices", "end_header"]
    vd = np.dtype([("xyz", "<f4", (3,)), ("rgba", "u1", (4,)), ("label", "<u2")])
    fd = np.dtype([("n", "u1"), ("idx", "<i4", (3,))])
    vrec = np.zeros(n_v, vd)
    vrec["xyz"] = vertices
    vrec["rgba"] = (120, 130, 140, 255)
    vrec["label"] = labels
    frec = np.zeros(n_f, fd)
    frec["n"] = 3
    frec["idx"] = faces
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            fh.write(vrec.tobytes())
            fh.write(frec.tobytes())
        else:
            for r in vrec:
                fh.write((" ".join(f"{x:.6f}" for x in r["xyz"]) + " 120 130 140 255 "
                          + str(int(r["label"])) + "\n").encode())
            for r in frec:
                fh.write(f"3 {r['idx'][0]} {r['idx'][1]} {r['idx'][2]}\n".encode())
    return path


def write_scannet_frames(root: Path, depths_m: list[np.ndarray], poses: list[np.ndarray],
                         intrinsics: np.ndarray, colors: list[np.ndarray] | None = None,
                         color_scale: int = 2) -> None:
    """SensReader-style exports; colour images are ``color_scale`` x the depth resolution."""
    for d in ("color", "depth", "pose", "intrinsic"):
        (root / d).mkdir(parents=True, exist_ok=True)
    k4 = np.eye(4)
    k4[:3, :3] = intrinsics
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", k4, fmt="%f")
    np.savetxt(root / "intrinsic" / "extrinsic_depth.txt", np.eye(4), fmt="%f")
    kc = k4.copy()
    kc[:2] *= color_scale
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", kc, fmt="%f")
    for i, (depth, pose) in enumerate(zip(depths_m, poses, strict=True)):
        mm = np.round(np.nan_to_num(depth) * 1000).astype(np.uint16)
        assert cv2.imwrite(str(root / "depth" / f"{i}.png"), mm)
        np.savetxt(root / "pose" / f"{i}.txt", pose, fmt="%.9f")
        h, w = depth.shape
        if colors is not None:
            col = colors[i]
        else:
            col = np.full((h * color_scale, w * color_scale, 3), (i * 40) % 255, np.uint8)
        assert cv2.imwrite(str(root / "color" / f"{i}.jpg"), cv2.cvtColor(col, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, 95])


# -- VLMaps --------------------------------------------------------------------------------

def write_vlmaps_sequence(root: Path, depths: list[np.ndarray], pose_rows: np.ndarray, *,
                          rgbs: list[np.ndarray] | None = None,
                          semantics: list[np.ndarray] | None = None, layout: str = "master",
                          scene: str = "5LpN3gDmAk7",
                          obj2cls: dict[int, tuple[int, str]] | None = None) -> Path:
    """A VLMaps sequence folder. ``pose_rows`` (N, 7): ``px py pz qx qy qz qw`` (Habitat)."""
    root.mkdir(parents=True, exist_ok=True)
    for d in ("rgb", "depth") + (("semantic",) if semantics is not None else ()):
        (root / d).mkdir(exist_ok=True)

    def name(i: int) -> str:
        return f"{i:06d}" if layout == "master" else f"{scene}_{i}"

    for i, depth in enumerate(depths):
        np.save(root / "depth" / f"{name(i)}.npy", np.asarray(depth, np.float32))
        rgb = rgbs[i] if rgbs is not None else np.full((*depth.shape, 3), 90 + i, np.uint8)
        assert cv2.imwrite(str(root / "rgb" / f"{name(i)}.png"),
                           cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
        if semantics is not None:
            np.save(root / "semantic" / f"{name(i)}.npy", semantics[i])
    if layout == "master":
        lines = ["\t".join(repr(float(x)) for x in row) for row in pose_rows]
        (root / "poses.txt").write_text("\n".join(lines))
    else:
        (root / "pose").mkdir(exist_ok=True)
        for i, row in enumerate(pose_rows):
            (root / "pose" / f"{name(i)}.txt").write_text(
                "\t".join(repr(float(x)) for x in row))
    if obj2cls is not None:
        (root / "obj2cls_dict.txt").write_text(
            "".join(f"{k}: {c}, {n}\n" for k, (c, n) in obj2cls.items()))
    return root
