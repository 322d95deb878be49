"""ScanNet scenes (``scannet:DIR``): the labelled mesh and, where exported, the RGB-D frames.

``DIR`` holds ``<scene>_vh_clean_2.labels.ply`` (binary PLY; vertices ``x y z red green blue
alpha label`` with ``label`` the nyu40 id, 0 = unannotated) and optionally the frames that
ScanNet's SensReader exports:

* ``color/<i>.jpg`` (resized here to the depth resolution), ``depth/<i>.png`` (uint16 mm,
  0 = invalid), ``pose/<i>.txt`` (4x4 camera-to-world; ScanNet's world is z up and its camera
  is OpenCV's, so no conversion), ``intrinsic/intrinsic_depth.txt`` (4x4; its 3x3 is used).

Poses with ``-inf``/``nan`` (tracking lost) are skipped; their count is recorded in the
source's ``extra["skipped_invalid_poses"]``. A finite pose that is not rigid is an error.

Labels: the nyu40 classes that occur, by name (:mod:`.nyu40`); ``prepare --label-set
scannet20`` (alias ``--scannet20``) maps them onto the ScanNet benchmark's 20 classes
(:mod:`.label_sets`). Vertex labels become face labels by majority of the three corners
(the first corner's when all three differ).

Without the labels ply (and without ``--mesh``), exported frames still make a dataset: one
without ground truth (``has_gt`` false, no semantic images), noted in the prepare summary.

Semantic images of real frames are rendered from the labelled mesh at each pose
(:class:`~lilmaps_cli.scenes.render.MeshRenderer`) unless the ``render_semantic`` option
(:class:`~.source_options.ScannetOptions`) is false. Without exported frames, ``opts.render`` (``--render``) renders a generated
trajectory from the mesh instead.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..config import PrepareOptions
from ..errors import InputFormatError
from ..geometry import is_rigid
from ..plyio import read_ply
from ..scenes.mesh import LabelledMesh
from ..validate.mesh import check_mesh_geometry
from . import nyu40
from .imageio import (
    check_same_indices,
    check_shape,
    image_size,
    indexed_files,
    read_depth_png_mm,
    read_numbers,
    read_rgb,
)
from .meshsource import rendered_source, vertex_to_face_labels
from .source import SceneSource, no_gt
from .source_options import ScannetOptions
from .store import Frame

MESH_SUFFIX = "_vh_clean_2.labels.ply"


def find_scannet_mesh(root: Path, opts: PrepareOptions) -> Path | None:
    """The labelled mesh: ``--mesh``, else the folder's one ``*_vh_clean_2.labels.ply``, else
    None (a scene exported without its labels)."""
    given = opts.source_options(ScannetOptions).mesh
    if given:
        mesh = Path(given)
        if not mesh.is_file():
            raise InputFormatError("no such mesh file", path=mesh, field="mesh")
        return mesh
    if not root.is_dir():
        raise InputFormatError("no such folder", path=root)
    found = sorted(root.glob(f"*{MESH_SUFFIX}"))
    if not found:
        return None
    if len(found) > 1:
        raise InputFormatError(f"several *{MESH_SUFFIX}: {', '.join(p.name for p in found)}; "
                               "pass --mesh", path=root, field="mesh")
    return found[0]


def load_scannet_mesh(path: Path) -> LabelledMesh:
    """The ScanNet labelled mesh (the nyu40 names that occur) in ScanNet's z-up world."""
    ply = read_ply(path)
    if len(ply.faces) == 0:
        raise InputFormatError("empty mesh (no faces)", path=path, field="face")
    if "label" not in ply.vertex_properties:
        raise InputFormatError(f"vertices have no 'label' property (vertex properties: "
                               f"{', '.join(ply.vertex_properties)})", path=path,
                               field="vertex.label")
    vlab = ply.vertex_properties["label"].astype(np.int64)
    bad = (vlab < 0) | (vlab > nyu40.MAX_ID)
    if bad.any():
        vals = np.unique(vlab[bad])
        raise InputFormatError(f"unknown label ids (nyu40 ids are 0..40): "
                               f"{', '.join(map(str, vals[:10]))} ({int(bad.sum())} vertices)",
                               path=path, field="vertex.label")
    check_mesh_geometry(ply.vertices, ply.faces, path)  # its few no-area faces are harmless
    flab = vertex_to_face_labels(vlab, ply.faces)
    names, lut = nyu40.label_set(flab)
    if not names:
        raise InputFormatError("no face carries an nyu40 label (all 0 = unannotated)",
                               path=path, field="vertex.label")
    return LabelledMesh(ply.vertices, ply.faces, lut[flab], names, ply.face_colors())


def _read_intrinsics(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InputFormatError("missing depth intrinsics file", path=path, field="intrinsic")
    vals = read_numbers(path, None, "intrinsic")
    if vals.size not in (9, 16):
        raise InputFormatError(f"intrinsics need a 4x4 (or 3x3) matrix, got {vals.size} numbers",
                               path=path, field="intrinsic")
    m = vals.reshape(4, 4)[:3, :3] if vals.size == 16 else vals.reshape(3, 3)
    if not np.all(np.isfinite(m)) or m[0, 0] <= 0 or m[1, 1] <= 0:
        raise InputFormatError("intrinsics must be finite with fx, fy > 0", path=path,
                               field="intrinsic")
    return m.astype(np.float64)


def load_scannet_source(dir: str | Path, opts: PrepareOptions) -> SceneSource:
    """A ScanNet scene as a :class:`SceneSource` (see the module docstring)."""
    from ..scenes.sampling import sample_surface_points

    root = Path(dir)
    mesh_path = find_scannet_mesh(root, opts)
    frame_dirs = [root / d for d in ("color", "depth", "pose")]
    exported = any(d.is_dir() for d in frame_dirs)
    if mesh_path is None:
        if not exported or opts.render:
            raise InputFormatError(f"no *{MESH_SUFFIX} in the scene folder"
                                   + (" (--render renders from it)" if exported else
                                      " and no exported frames (color/, depth/, pose/)"),
                                   path=root, field="mesh")
        extra: dict = {"reader": "scannet", "scene": root.name, "mesh": None,
                       "label_source": None}
    else:
        mesh = load_scannet_mesh(mesh_path)
        extra = {"reader": "scannet", "scene": mesh_path.name[:-len(MESH_SUFFIX)]
                 if mesh_path.name.endswith(MESH_SUFFIX) else mesh_path.stem,
                 "mesh": str(mesh_path), "label_source": "nyu40"}
    if not exported:
        if not opts.render:
            raise InputFormatError("no exported frames (color/, depth/, pose/): export them with "
                                   "ScanNet's SensReader or pass --render to render a "
                                   "trajectory from the mesh", path=root, field="frames")
        return rendered_source(f"scannet:{root}", mesh, opts, extra,
                               opts.source_options(ScannetOptions).camera_height)

    lists = {"depth": (root / "depth", indexed_files(root / "depth", (".png",), "depth")),
             "pose": (root / "pose", indexed_files(root / "pose", (".txt",), "pose"))}
    if opts.with_rgb:
        lists["color"] = (root / "color", indexed_files(root / "color", (".jpg", ".jpeg",
                                                                          ".png"), "color"))
    check_same_indices(lists)
    intr = _read_intrinsics(root / "intrinsic" / "intrinsic_depth.txt")

    indices, depth_files, color_files, poses, skipped = [], [], [], [], 0
    colors = lists["color"][1] if "color" in lists else None
    for k, ((i, dpath), (_, ppath)) in enumerate(zip(lists["depth"][1], lists["pose"][1],
                                                     strict=True)):
        vals = read_numbers(ppath, i, "pose")
        if vals.size != 16:
            raise InputFormatError(f"a pose needs 16 numbers (4x4), got {vals.size}", path=ppath,
                                   frame=i, field="pose")
        pose = vals.reshape(4, 4)
        if not np.all(np.isfinite(pose)):
            skipped += 1
            continue
        if not is_rigid(pose, atol=1e-3):
            raise InputFormatError("non-rigid pose (rotation not orthonormal or last row not "
                                   "0 0 0 1)", path=ppath, frame=i, field="pose")
        indices.append(i)
        depth_files.append(dpath)
        if colors is not None:
            color_files.append(colors[k][1])
        poses.append(pose)
        if opts.frames is not None and len(indices) >= int(opts.frames):
            break
    if not indices:
        raise InputFormatError(f"no frame with a valid pose ({skipped} invalid)",
                               path=root / "pose", field="pose")
    width, height = image_size(depth_files[0], indices[0], "depth")
    for i, p in zip(indices, depth_files, strict=True):
        if image_size(p, i, "depth") != (width, height):
            raise InputFormatError(f"depth image size differs from the first frame's "
                                   f"{width}x{height}", path=p, frame=i, field="depth")
    pose_arr = np.stack(poses)
    has_gt = mesh_path is not None
    render_sem = has_gt and opts.source_options(ScannetOptions).render_semantic
    with_rgb = colors is not None

    def frames() -> Iterator[Frame]:
        renderer = None
        if render_sem:
            from ..scenes.render import MeshRenderer

            renderer = MeshRenderer(mesh)
        for k, i in enumerate(indices):
            depth = read_depth_png_mm(depth_files[k], i)
            check_shape(depth, width, height, depth_files[k], i, "depth")
            rgb = read_rgb(color_files[k], i, "color", size=(width, height)) if with_rgb else None
            sem = None
            if renderer is not None:
                sem = np.asarray(renderer.render(pose_arr[k], intr, width, height).semantic,
                                 np.int32)
            yield Frame(index=k, pose=pose_arr[k], depth=depth, semantic=sem, rgb=rgb)

    points, labels = (sample_surface_points(mesh, opts.density, opts.seed) if has_gt
                      else no_gt())
    extra.update({"skipped_invalid_poses": skipped, "semantic": "rendered from the mesh"
                  if render_sem else "none", "frame_indices": [int(indices[0]), int(indices[-1])]})
    notes = {} if has_gt else {"ground truth": f"none: no *{MESH_SUFFIX} in the folder"}
    if skipped:
        notes["skipped"] = f"{skipped} with an invalid pose (tracking lost)"
    return SceneSource(
        spec=f"scannet:{root}", label_names=list(mesh.label_names) if has_gt else [],
        gt_points=np.asarray(points, np.float32), gt_labels=np.asarray(labels, np.int32),
        intrinsics=intr, width=width, height=height, n_frames=len(indices), frames=frames,
        has_semantic=render_sem, has_rgb=with_rgb, extra=extra, has_gt=has_gt, notes=notes)
