"""Any labelled mesh on disk (``mesh:PATH``), rendered along a generated trajectory.

Labels are integer ids per face or per vertex:

* PLY: a face or vertex property named by the ``label_property`` option or the first of
  ``label``, ``category_id``, ``class``, ``semantic``, ``semantic_id``, ``label_id``,
  ``object_id`` that exists (face properties win over vertex properties). Vertex labels
  become face labels by majority of the three corners (the first corner's when all differ).
* OBJ/GLB/other formats trimesh reads: the same property names in trimesh's
  ``face_attributes`` / ``vertex_attributes``; or, for a scene of several named parts, the
  part (geometry) names themselves are the label names.

The names file (``--label-names``) is one of

* one name per line: line i (0-based, blank lines count) names id i;
* ``id name`` per line (whitespace-separated; the name may contain spaces);
* a tab-separated table with a header holding an id column (``id``, ``index``,
  ``label_id``, ``class_id``) and a name column (``name``, ``label``, ``category``,
  ``class``, ``raw_category``).

Lines starting with ``#`` are comments in the last two forms. Ids with no name, negative ids
and the names ``void``, ``unlabeled``, ``unlabelled``, ``unknown``, ``none`` mean
"unlabelled" (-1). An id that the mesh uses but the file does not name is an error.
Underscores in names become spaces (natural text for the text encoder).

The mesh is taken as z up, metres; the ``y_up`` option (``--source-option y_up=true``)
rotates a y-up mesh (glTF, most game assets) by ``(x, y, z) -> (x, -z, y)``. The options are
:class:`~.source_options.MeshOptions`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from ..config import PrepareOptions
from ..errors import InputFormatError
from ..fileio import read_text
from ..geometry import Y_UP_TO_Z_UP, camera_matrix
from ..labels import natural_name
from ..plyio import read_ply
from ..scenes.mesh import LabelledMesh
from ..validate.mesh import check_mesh_geometry
from .source import SceneSource
from .source_options import CAMERA_HEIGHT, MeshOptions
from .store import Frame

LABEL_PROPERTIES = ("label", "category_id", "class", "semantic", "semantic_id", "label_id",
                    "object_id")
UNLABELLED_NAMES = frozenset({"", "void", "unlabeled", "unlabelled", "unknown", "none"})
DEFAULT_RENDER_FRAMES = 300


# -- names file ----------------------------------------------------------------------------

def read_label_names(path: str | Path) -> dict[int, str]:
    """A names file (see the module docstring) -> {id: natural-text name} ("" = unlabelled)."""
    path = Path(path)
    if not path.is_file():
        raise InputFormatError("no such label names file", path=path, field="label_names")
    lines = read_text(path, field="label_names").splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise InputFormatError("empty label names file", path=path, field="label_names")
    first = lines[0].split("\t")
    header = [h.strip().lower() for h in first]
    id_col = next((header.index(c) for c in ("id", "index", "label_id", "class_id")
                   if c in header), None)
    name_col = next((header.index(c) for c in ("name", "label", "category", "class",
                                                "raw_category") if c in header), None)
    out: dict[int, str] = {}
    if len(first) > 1 and id_col is not None and name_col is not None:
        for lineno, line in enumerate(lines[1:], start=2):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            cells = line.split("\t")
            try:
                i = int(cells[id_col])
            except (IndexError, ValueError):
                raise InputFormatError(f"line {lineno}: bad id", path=path,
                                       field="label_names") from None
            name = cells[name_col].strip() if name_col < len(cells) else ""
            _put(out, i, name, path, lineno)
        return out
    body = [(n, ln) for n, ln in enumerate(lines, start=1)
            if ln.strip() and not ln.lstrip().startswith("#")]
    if body and all(ln.split(None, 1)[0].lstrip("-").isdigit() for _, ln in body):
        for lineno, line in body:
            parts = line.split(None, 1)
            _put(out, int(parts[0]), parts[1].strip() if len(parts) > 1 else "", path, lineno)
        return out
    for i, line in enumerate(lines):
        out[i] = natural_name(line.strip())
    return out


def _put(out: dict[int, str], i: int, name: str, path: Path, lineno: int) -> None:
    if i in out:
        raise InputFormatError(f"line {lineno}: id {i} named twice", path=path,
                               field="label_names")
    out[i] = natural_name(name)


def ids_to_label_set(ids: np.ndarray, names: dict[int, str], path: Path, field: str
                     ) -> tuple[np.ndarray, list[str]]:
    """Integer ids -> (indices into the occurring names (id order; -1 = unlabelled), names).

    Ids naming the same text share one label.
    """
    ids = np.asarray(ids, np.int64)
    uniq = np.unique(ids[ids >= 0])
    unknown = [int(u) for u in uniq if int(u) not in names]
    if unknown:
        raise InputFormatError(f"unknown label ids (not in the names file): "
                               f"{', '.join(map(str, unknown[:10]))}", path=path, field=field)
    label_names: list[str] = []
    lut_ids, lut_vals = [], []
    for u in uniq:
        name = names[int(u)]
        if name.lower() in UNLABELLED_NAMES:
            continue
        if name not in label_names:
            label_names.append(name)
        lut_ids.append(int(u))
        lut_vals.append(label_names.index(name))
    out = np.full(ids.shape, -1, np.int32)
    if lut_ids:
        pos = np.searchsorted(np.array(lut_ids), ids)
        pos = np.clip(pos, 0, len(lut_ids) - 1)
        hit = np.array(lut_ids)[pos] == ids
        out[hit] = np.array(lut_vals, np.int32)[pos[hit]]
    return out, label_names


def vertex_to_face_labels(vertex_labels: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Majority label of each triangle's three corners; the first corner's if all differ."""
    v = np.asarray(vertex_labels)[faces]
    a, b, c = v[:, 0], v[:, 1], v[:, 2]
    return np.where((b == c) & (a != b), b, a)


# -- reading meshes ------------------------------------------------------------------------

def _pick_property(props: dict[str, np.ndarray], wanted: str | None) -> str | None:
    if wanted is not None:
        return wanted if wanted in props else None
    return next((k for k in LABEL_PROPERTIES if k in props), None)


def _integer_ids(arr: np.ndarray, path: Path, field: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.ndim != 1:
        arr = arr.reshape(len(arr), -1)[:, 0]
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise InputFormatError("label property holds non-integer values", path=path,
                                   field=field)
    elif arr.dtype.kind not in "iu":
        raise InputFormatError(f"label property has type {arr.dtype}", path=path, field=field)
    return arr.astype(np.int64)


def load_labelled_mesh_file(path: str | Path, opts: PrepareOptions) -> LabelledMesh:
    """Read ``path`` as a :class:`LabelledMesh` in lilmaps' world (z up)."""
    path = Path(path)
    if not path.is_file():
        raise InputFormatError("no such mesh file", path=path)
    mo = opts.source_options(MeshOptions)
    wanted, names_path = mo.label_property, mo.label_names
    names = read_label_names(names_path) if names_path else None
    if path.suffix.lower() == ".ply":
        ply = read_ply(path)
        vertices, faces = ply.vertices, ply.faces
        if len(faces) == 0:
            raise InputFormatError("empty mesh (no faces)", path=path, field="face")
        key = _pick_property(ply.face_properties, wanted)
        if key is not None:
            ids = _integer_ids(ply.face_properties[key], path, f"face.{key}")
            field = f"face.{key}"
        else:
            key = _pick_property(ply.vertex_properties, wanted)
            if key is None:
                raise _no_labels(path, wanted, list(ply.face_properties),
                                 list(ply.vertex_properties))
            field = f"vertex.{key}"
            ids = vertex_to_face_labels(_integer_ids(ply.vertex_properties[key], path, field),
                                        faces)
        colors = ply.face_colors()
        part_names = None
    else:
        vertices, faces, ids, field, part_names, colors = _load_with_trimesh(path, wanted)
    if part_names is not None:
        names = names or {i: natural_name(n) for i, n in enumerate(part_names)}
    if names is None:
        raise InputFormatError("the mesh's labels need a names file: pass --label-names FILE",
                               path=path, field="label_names")
    vertices = np.asarray(vertices, np.float64)
    keep, caution = check_mesh_geometry(vertices, faces, path)
    labels, label_names = ids_to_label_set(ids, names, path, field)
    if not label_names:
        raise InputFormatError("no face carries a named label", path=path, field=field)
    if caution is not None:
        faces, labels = np.asarray(faces)[keep], labels[keep]
        colors = None if colors is None else np.asarray(colors)[keep]
    if mo.y_up:
        vertices = vertices @ Y_UP_TO_Z_UP.T
    return LabelledMesh(vertices, faces, labels, label_names, colors,
                        cautions=[caution] if caution else [])


def _no_labels(path: Path, wanted: str | None, fprops: list[str], vprops: list[str]
               ) -> InputFormatError:
    what = f"property '{wanted}'" if wanted else f"label property ({', '.join(LABEL_PROPERTIES)})"
    return InputFormatError(
        f"no {what} on faces or vertices (face: {', '.join(fprops) or 'none'}; vertex: "
        f"{', '.join(vprops) or 'none'}); name it with --label-property", path=path,
        field="label_property")


def _load_with_trimesh(path: Path, wanted: str | None):
    import trimesh

    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise InputFormatError(f"cannot read mesh ({e})", path=path) from e
    if isinstance(loaded, trimesh.Scene):
        geoms = [(name, g) for name, g in loaded.geometry.items()
                 if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not geoms:
            raise InputFormatError("empty mesh (no faces)", path=path, field="face")
        if len(geoms) == 1:
            loaded = loaded.to_geometry() if hasattr(loaded, "to_geometry") else loaded.dump(
                concatenate=True)
        else:
            # one part per label: each part's faces get the part's index
            dumped = []
            for node in loaded.graph.nodes_geometry:
                transform, gname = loaded.graph[node]
                g = loaded.geometry[gname]
                if isinstance(g, trimesh.Trimesh) and len(g.faces):
                    dumped.append((gname, g.copy().apply_transform(transform)))
            part_names = sorted({n for n, _ in dumped})
            verts, faces, ids, off = [], [], [], 0
            for gname, g in dumped:
                verts.append(g.vertices)
                faces.append(g.faces + off)
                ids.append(np.full(len(g.faces), part_names.index(gname)))
                off += len(g.vertices)
            return (np.concatenate(verts), np.concatenate(faces), np.concatenate(ids),
                    "geometry names", part_names, None)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputFormatError("empty mesh (no faces)", path=path, field="face")
    fa = dict(getattr(loaded, "face_attributes", {}) or {})
    va = dict(getattr(loaded, "vertex_attributes", {}) or {})
    fa = {k.lstrip("_").lower(): v for k, v in fa.items()}
    va = {k.lstrip("_").lower(): v for k, v in va.items()}
    key = _pick_property(fa, wanted)
    if key is not None:
        ids = _integer_ids(fa[key], path, f"face.{key}")
        field = f"face.{key}"
    else:
        key = _pick_property(va, wanted)
        if key is None:
            raise _no_labels(path, wanted, list(fa), list(va))
        field = f"vertex.{key}"
        ids = vertex_to_face_labels(_integer_ids(va[key], path, field), loaded.faces)
    return loaded.vertices, loaded.faces, ids, field, None, None


# -- rendering a trajectory ----------------------------------------------------------------

def rendered_frames(mesh: LabelledMesh, poses: np.ndarray, intrinsics: np.ndarray, width: int,
                    height: int, with_rgb: bool) -> Callable[[], Iterator[Frame]]:
    """A ``SceneSource.frames`` callable that ray-casts each pose when asked (lazy)."""

    def frames() -> Iterator[Frame]:
        from ..scenes.render import MeshRenderer

        renderer = MeshRenderer(mesh)
        for k, pose in enumerate(poses):
            view = renderer.render(pose, intrinsics, width, height)
            yield Frame(index=k, pose=np.asarray(pose, np.float64),
                        depth=np.asarray(view.depth, np.float32),
                        semantic=np.asarray(view.semantic, np.int32),
                        rgb=np.asarray(view.rgb, np.uint8) if with_rgb else None)

    return frames


def rendered_source(spec: str, mesh: LabelledMesh, opts: PrepareOptions, extra: dict,
                    camera_height: float = CAMERA_HEIGHT) -> SceneSource:
    """A SceneSource of ``mesh`` rendered along ``generate_trajectory`` (GT sampled on it)."""
    from ..scenes.sampling import sample_surface_points
    from ..scenes.trajectory import generate_trajectory

    n = int(opts.frames) if opts.frames is not None else DEFAULT_RENDER_FRAMES
    if n <= 0:
        raise InputFormatError("--frames must be positive", field="frames")
    height = float(camera_height)
    poses = np.asarray(generate_trajectory(mesh, n, opts.seed, camera_height=height), np.float64)
    intr = camera_matrix(opts.width, opts.height, opts.hfov_deg, opts.intrinsics)
    points, labels = sample_surface_points(mesh, opts.density, opts.seed)
    return SceneSource(
        spec=spec, label_names=list(mesh.label_names),
        gt_points=np.asarray(points, np.float32), gt_labels=np.asarray(labels, np.int32),
        intrinsics=intr, width=opts.width, height=opts.height, n_frames=len(poses),
        frames=rendered_frames(mesh, poses, intr, opts.width, opts.height, opts.with_rgb),
        has_semantic=True, has_rgb=opts.with_rgb,
        extra={**extra, "rendered": True, "camera_height": height},
        cautions=list(mesh.cautions))


def load_mesh_source(path: str | Path, opts: PrepareOptions) -> SceneSource:
    """``mesh:PATH``: a labelled mesh + names file, rendered along a generated trajectory."""
    path = Path(path)
    mesh = load_labelled_mesh_file(path, opts)
    mo = opts.source_options(MeshOptions)
    extra = {"reader": "mesh", "mesh": str(path), "y_up": bool(mo.y_up)}
    if mo.label_names:
        extra["label_names"] = str(mo.label_names)
    return rendered_source(f"mesh:{path}", mesh, opts, extra, mo.camera_height)
