"""VLMaps / Habitat sequences of Matterport3D scenes (``vlmaps:DIR``).

Two layouts are read (frame order = numeric order of the index at the end of each name):

* master branch: ``rgb/000000.png``, ``depth/000000.npy`` (float32 metres),
  ``semantic/000000.npy`` (mpcat40 class ids) and ``poses.txt`` (line k = the k-th frame);
* demo branch: ``rgb/<scene>_<i>.png``, ``depth/<scene>_<i>.npy``, ``semantic/<scene>_<i>.npy``
  (Habitat instance ids) with ``obj2cls_dict.txt`` (lines ``instance_id: mpcat40_id, name``)
  and one pose per file in ``pose/<scene>_<i>.txt``.

Semantic ids are taken as instance ids in the demo layout when ``obj2cls_dict.txt`` exists,
as mpcat40 class ids otherwise; the source options (:class:`~.source_options.VlmapsOptions`)
``semantic_ids`` (``"class"`` / ``"instance"``) override, ``obj2cls`` names another mapping
file and ``semantic=false`` ignores the semantic folder.

A pose is ``px py pz qx qy qz qw`` (16 numbers = a row-major 4x4 also accepted): the agent
BASE in Habitat's world (y up, -z forward, x right), the camera ``camera_height`` (1.5 m)
above the base along the base's y axis, with the base's orientation (VLMaps ``base2cam_tf``).

Coordinate conventions (the reason for every constant below):

* Habitat loads a Matterport3D scene (z up) rotated so that gravity is -y:
  ``p_habitat = (x, z, -y)`` of ``p_mp3d = (x, y, z)`` (habitat-sim issue #524: the inverse
  is ``quat_from_two_vectors(geo.GRAVITY, [0, 0, -1])``, a +90 deg rotation about x).
* lilmaps' world for these scenes IS the Matterport3D house frame of
  ``house_segmentations/<scene>.ply`` (z up), so the GT mesh is used unchanged and Habitat
  poses are rotated into it: ``p_world = HABITAT_TO_WORLD @ p_habitat``, i.e.
  ``x_w = x_h, y_w = -z_h, z_w = y_h``.
* A Habitat camera has x right, y up, looks along -z; OpenCV's has y down, looks along +z:
  ``R_cam_opencv = R_cam_habitat @ diag(1, -1, -1)`` (VLMaps ``base2cam_rot``).

So ``T_world_cam = H @ T_hab_base @ Translate(0, h, 0) @ diag(1, -1, -1, 1)`` with
``H = [[HABITAT_TO_WORLD, 0], [0, 1]]``.

Intrinsics: square pixels, principal point at the image centre, 90 deg horizontal FOV
(VLMaps' ``cam_calib_mat`` for 1080x720: fx = fy = 540, cx = 540, cy = 360); ``--hfov`` or
``--intrinsics fx,fy,cx,cy`` (``opts.intrinsics``) override.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import PrepareOptions
from ..errors import InputFormatError
from ..fileio import read_text
from ..geometry import Y_UP_TO_Z_UP, camera_matrix, is_rigid
from ..validate.core import shown
from .imageio import (
    check_depth,
    check_same_indices,
    check_shape,
    image_size,
    indexed_files,
    npy_shape,
    read_npy,
    read_rgb,
)
from .matterport import N_MPCAT40, MatterportMesh, load_house_segmentation
from .source import SceneSource
from .source_options import CAMERA_HEIGHT, VlmapsOptions
from .store import Frame

HABITAT_TO_WORLD = Y_UP_TO_Z_UP
"""Rotation taking Habitat world coordinates (y up) to the Matterport3D / lilmaps world (z up)."""

HABITAT_CAMERA_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
"""Rotation from the OpenCV camera axes to the Habitat camera axes (its own inverse)."""

QUATERNION_NORM_TOL = 1e-3


# -- pose and camera conventions ---------------------------------------------------------

def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions ``x y z w`` (scalar last, Habitat's order) -> (N, 3, 3) rotation
    matrices; each quaternion is normalised first."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, np.float64).reshape(-1, 4)
    if len(q) == 0:
        return np.zeros((0, 3, 3))
    return Rotation.from_quat(q, scalar_first=False).as_matrix()


def habitat_base_to_camera_poses(base: np.ndarray, camera_height: float = CAMERA_HEIGHT
                                 ) -> np.ndarray:
    """(N, 4, 4) Habitat agent-base poses -> (N, 4, 4) OpenCV camera-to-world in lilmaps'
    world (the Matterport3D frame, z up). See the module docstring for the derivation."""
    h = np.eye(4)
    h[:3, :3] = HABITAT_TO_WORLD
    base_to_cam = np.eye(4)
    base_to_cam[:3, :3] = HABITAT_CAMERA_TO_OPENCV
    base_to_cam[1, 3] = camera_height
    return h @ np.asarray(base, np.float64) @ base_to_cam


def pose_vectors_to_matrices(rows: np.ndarray) -> np.ndarray:
    """(N, 7) ``px py pz qx qy qz qw`` or (N, 16) row-major matrices -> (N, 4, 4)."""
    rows = np.asarray(rows, np.float64)
    if rows.shape[1] == 16:
        return rows.reshape(-1, 4, 4)
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :3] = quaternion_to_matrix(rows[:, 3:7])
    out[:, :3, 3] = rows[:, :3]
    return out


# -- the folder ----------------------------------------------------------------------------

@dataclass
class VlmapsSequence:
    """What the folder holds, checked (counts, indices, shapes, poses) but not yet loaded."""

    root: Path
    layout: str  # "master" | "demo"
    scene: str
    indices: list[int]
    rgb: list[Path] | None
    depth: list[Path]
    semantic: list[Path] | None
    base_poses: np.ndarray  # (N, 4, 4) Habitat world
    pose_files: list[Path]  # per frame: the file its pose came from (poses.txt or pose/*.txt)
    obj2cls: dict[int, tuple[int, str]] | None
    width: int
    height: int


def read_obj2cls(path: Path) -> dict[int, tuple[int, str]]:
    """VLMaps ``obj2cls_dict.txt``: lines ``instance_id: class_id, class_name``."""
    out: dict[int, tuple[int, str]] = {}
    for lineno, line in enumerate(read_text(path, field="obj2cls").splitlines(), start=1):
        if not line.strip():
            continue
        head, sep, rest = line.partition(":")
        cls, sep2, name = rest.partition(",")
        try:
            if not sep or not sep2:
                raise ValueError
            out[int(head)] = (int(cls), name.strip())
        except ValueError:
            raise InputFormatError(f"line {lineno}: expected 'instance_id: class_id, name', got "
                                   f"{shown(line.strip())}", path=path, field="obj2cls"
                                   ) from None
    return out


def _parse_pose_rows(rows: list[list[str]], where: list[tuple[Path, int]], opts_rot: str | None
                     ) -> np.ndarray:
    widths = {len(r) for r in rows}
    for r, (path, frame) in zip(rows, where, strict=True):
        if len(r) not in (7, 16) or (opts_rot == "quat" and len(r) != 7):
            raise InputFormatError(f"a pose needs 7 numbers (px py pz qx qy qz qw) or 16 (4x4), "
                                   f"got {len(r)}", path=path, frame=frame, field="pose")
    if len(widths) > 1:
        raise InputFormatError("poses mix 7-number and 16-number lines", path=where[0][0],
                               field="pose")
    try:
        arr = np.array(rows, dtype=np.float64)
    except ValueError:
        for r, (path, frame) in zip(rows, where, strict=True):
            try:
                [float(x) for x in r]
            except ValueError:
                raise InputFormatError(f"not a number in pose {' '.join(r)!r}", path=path,
                                       frame=frame, field="pose") from None
        raise
    for k in np.flatnonzero(~np.all(np.isfinite(arr), axis=1)):
        path, frame = where[k]
        raise InputFormatError("pose is not finite (nan/inf)", path=path, frame=frame,
                               field="pose")
    if arr.shape[1] == 7:
        norms = np.linalg.norm(arr[:, 3:7], axis=1)
        for k in np.flatnonzero(np.abs(norms - 1.0) > QUATERNION_NORM_TOL):
            path, frame = where[k]
            raise InputFormatError(f"non-rigid pose: quaternion norm {norms[k]:.4f} (must be 1)",
                                   path=path, frame=frame, field="pose")
    mats = pose_vectors_to_matrices(arr)
    for k, m in enumerate(mats):
        if not is_rigid(m, atol=1e-3):
            path, frame = where[k]
            raise InputFormatError("non-rigid pose (rotation not orthonormal or last row not "
                                   "0 0 0 1)", path=path, frame=frame, field="pose")
    return mats


def scan_vlmaps_dir(root: str | Path, opts: PrepareOptions) -> VlmapsSequence:
    """Find and check a VLMaps sequence: folders, frame counts/indices, image shapes, poses."""
    root = Path(root)
    if not root.is_dir():
        raise InputFormatError("no such folder", path=root)
    if (root / "poses.txt").is_file():
        layout = "master"
    elif (root / "pose").is_dir():
        layout = "demo"
    else:
        raise InputFormatError("not a VLMaps sequence: no poses.txt (master layout) and no pose/ "
                               "folder (demo layout)", path=root, field="poses")
    with_rgb = opts.with_rgb
    lists: dict[str, tuple[Path, list[tuple[int, Path]]]] = {}
    lists["depth"] = (root / "depth", indexed_files(root / "depth", (".npy",), "depth"))
    if with_rgb:
        lists["rgb"] = (root / "rgb", indexed_files(root / "rgb", (".png", ".jpg", ".jpeg"),
                                                    "rgb"))
    vo = opts.source_options(VlmapsOptions)
    has_sem = (root / "semantic").is_dir() and vo.semantic
    if has_sem:
        lists["semantic"] = (root / "semantic",
                             indexed_files(root / "semantic", (".npy",), "semantic"))
    if layout == "demo":
        lists["pose"] = (root / "pose", indexed_files(root / "pose", (".txt",), "pose"))
    check_same_indices(lists)
    depth_files = lists["depth"][1]
    if opts.frames is not None:
        depth_files = depth_files[:max(int(opts.frames), 0)]
    n = len(depth_files)
    if n == 0:
        raise InputFormatError("no frames selected", path=root, field="frames")
    indices = [i for i, _ in depth_files]

    def pick(key: str) -> list[Path] | None:
        return [p for _, p in lists[key][1][:n]] if key in lists else None

    rot = vo.rot_type
    if layout == "master":
        pose_path = root / "poses.txt"
        lines = [ln.split() for ln in read_text(pose_path, field="poses").splitlines()
                 if ln.strip()]
        total = len(lists["depth"][1])
        if len(lines) != total:
            raise InputFormatError(f"frame counts disagree: {len(lines)} poses, {total} frames in "
                                   f"depth/", path=pose_path, field="poses")
        where = [(pose_path, i) for i in indices]
        base = _parse_pose_rows(lines[:n], where, rot)
        pose_files = [pose_path] * n
        scene = root.name.split("_")[0]
    else:
        pose_files = pick("pose") or []
        rows = []
        for i, p in zip(indices, pose_files, strict=True):
            vals = read_text(p, field="pose", frame=i).split()
            if not vals:
                raise InputFormatError("empty pose file", path=p, frame=i, field="pose")
            rows.append(vals)
        base = _parse_pose_rows(rows, list(zip(pose_files, indices, strict=True)), rot)
        stem = depth_files[0][1].stem
        scene = stem.rsplit("_", 1)[0] if "_" in stem else root.name.split("_")[0]

    obj2cls = None
    sem_ids = vo.semantic_ids
    if sem_ids not in (None, "class", "instance"):
        raise InputFormatError(f"semantic_ids must be 'class' or 'instance', got {sem_ids!r}",
                               field="semantic_ids")
    obj_path = Path(vo.obj2cls) if vo.obj2cls else root / "obj2cls_dict.txt"
    instance = sem_ids == "instance" or (sem_ids is None and layout == "demo")
    if has_sem and instance and obj_path.is_file():
        obj2cls = read_obj2cls(obj_path)
    elif has_sem and sem_ids == "instance":
        raise InputFormatError("semantic ids are instance ids but there is no obj2cls_dict.txt",
                               path=obj_path, field="obj2cls")

    # shapes (headers only): every frame of a sequence has the same size
    h, w = _npy_hw(depth_files[0][1], indices[0], "depth")
    rgb = pick("rgb")
    if rgb is not None:
        w, h = image_size(rgb[0], indices[0], "rgb")
    sem = pick("semantic")
    for k, i in enumerate(indices):
        if _npy_hw(depth_files[k][1], i, "depth") != (h, w):
            raise _size_error(depth_files[k][1], i, "depth", w, h)
        if rgb is not None and image_size(rgb[k], i, "rgb") != (w, h):
            raise _size_error(rgb[k], i, "rgb", w, h)
        if sem is not None and _npy_hw(sem[k], i, "semantic") != (h, w):
            raise _size_error(sem[k], i, "semantic", w, h)
    return VlmapsSequence(root, layout, scene, indices, rgb, [p for _, p in depth_files], sem,
                          base, pose_files, obj2cls, w, h)


def _npy_hw(path: Path, frame: int, field: str) -> tuple[int, int]:
    shape = npy_shape(path, frame, field)
    if len(shape) == 3 and shape[2] == 1:
        shape = shape[:2]
    if len(shape) != 2:
        raise InputFormatError(f"expected an (H, W) array, got shape {shape}", path=path,
                               frame=frame, field=field)
    return int(shape[0]), int(shape[1])


def _size_error(path: Path, frame: int, field: str, w: int, h: int) -> InputFormatError:
    return InputFormatError(f"image size differs from the sequence's {w}x{h}", path=path,
                            frame=frame, field=field)


# -- the ground-truth mesh -----------------------------------------------------------------

def find_mesh(seq: VlmapsSequence, opts: PrepareOptions) -> tuple[Path, Path]:
    """The house segmentation PLY and ``category_mapping.tsv`` for a sequence."""
    root, scene = seq.root, seq.scene
    vo = opts.source_options(VlmapsOptions)
    if vo.mesh:
        mesh = Path(vo.mesh)
        if not mesh.is_file():
            raise InputFormatError("no such mesh file", path=mesh, field="mesh")
    else:
        cands = [root / f"{scene}.ply", root / "house_segmentations" / f"{scene}.ply",
                 root / scene / "house_segmentations" / f"{scene}.ply"]
        mesh = next((c for c in cands if c.is_file()), None)
        if mesh is None:
            raise InputFormatError(
                f"no ground-truth mesh for scene {scene}: pass --mesh "
                f"<matterport>/{scene}/house_segmentations/{scene}.ply", path=root, field="mesh")
    if vo.category_mapping:
        mapping = Path(vo.category_mapping)
        if not mapping.is_file():
            raise InputFormatError("no such category mapping file", path=mapping,
                                   field="category_mapping")
    else:
        cands = [root / "category_mapping.tsv", mesh.parent / "category_mapping.tsv",
                 mesh.parent.parent / "category_mapping.tsv"]
        mapping = next((c for c in cands if c.is_file()), None)
        if mapping is None:
            raise InputFormatError(
                "no category_mapping.tsv: pass --category-mapping <Matterport>/metadata/"
                "category_mapping.tsv", path=root, field="category_mapping")
    return mesh, mapping


# -- frames --------------------------------------------------------------------------------

def semantic_to_labels(sem: np.ndarray, gt: MatterportMesh,
                       obj2cls: dict[int, tuple[int, str]] | None, path: Path, frame: int
                       ) -> np.ndarray:
    """A semantic frame (mpcat40 ids, or instance ids with ``obj2cls``) -> label indices.

    mpcat40 classes absent from the mesh, void (0), unlabeled (41) and -1 become -1; ids that
    are no mpcat40 index (or instances missing from ``obj2cls``) are an error.
    """
    if sem.dtype.kind not in "iu":
        if sem.dtype.kind == "f" and np.all(np.isfinite(sem)) and np.all(sem == np.round(sem)):
            sem = sem.astype(np.int64)
        else:
            raise InputFormatError(f"semantic ids must be integers, got {sem.dtype}", path=path,
                                   frame=frame, field="semantic")
    ids = sem.astype(np.int64)
    if obj2cls is not None:
        uniq, inv = np.unique(ids, return_inverse=True)
        missing = [int(u) for u in uniq if int(u) not in obj2cls]
        if missing:
            raise InputFormatError(f"instance ids not in obj2cls_dict.txt: "
                                   f"{', '.join(map(str, missing[:10]))}", path=path,
                                   frame=frame, field="semantic")
        ids = np.array([obj2cls[int(u)][0] for u in uniq], np.int64)[inv].reshape(sem.shape)
    bad = (ids < -1) | (ids >= N_MPCAT40)
    if bad.any():
        vals = np.unique(ids[bad])
        raise InputFormatError(f"unknown label ids (not mpcat40 0..41): "
                               f"{', '.join(map(str, vals[:10]))}", path=path, frame=frame,
                               field="semantic")
    out = np.full(ids.shape, -1, np.int32)
    ok = ids >= 0
    out[ok] = gt.mpcat40_to_label[ids[ok]]
    return out


def load_vlmaps_source(dir: str | Path, opts: PrepareOptions) -> SceneSource:
    """A VLMaps/Habitat sequence + its Matterport3D GT mesh as a :class:`SceneSource`.

    Everything cheap is checked before returning (folders, frame counts and indices, image
    sizes, poses, the mesh and its labels); depth values and semantic ids are checked per
    frame while ``frames()`` streams them.
    """
    from ..scenes.sampling import sample_surface_points

    seq = scan_vlmaps_dir(dir, opts)
    mesh_path, mapping_path = find_mesh(seq, opts)
    gt = load_house_segmentation(mesh_path, mapping_path)
    camera_height = float(opts.source_options(VlmapsOptions).camera_height)
    poses = habitat_base_to_camera_poses(seq.base_poses, camera_height)
    intr = camera_matrix(seq.width, seq.height, opts.hfov_deg, opts.intrinsics)
    points, labels = sample_surface_points(gt.mesh, opts.density, opts.seed)

    def frames() -> Iterator[Frame]:
        for k, i in enumerate(seq.indices):
            dpath = seq.depth[k]
            depth = check_depth(read_npy(dpath, i, "depth"), dpath, i)
            check_shape(depth, seq.width, seq.height, dpath, i, "depth")
            sem = None
            if seq.semantic is not None:
                spath = seq.semantic[k]
                raw = read_npy(spath, i, "semantic")
                check_shape(raw, seq.width, seq.height, spath, i, "semantic")
                sem = semantic_to_labels(raw, gt, seq.obj2cls, spath, i)
            rgb = None
            if seq.rgb is not None:
                rgb = read_rgb(seq.rgb[k], i, "rgb")
                check_shape(rgb, seq.width, seq.height, seq.rgb[k], i, "rgb")
            yield Frame(index=k, pose=poses[k], depth=depth, semantic=sem, rgb=rgb)

    extra = {
        "reader": "vlmaps", "layout": seq.layout, "scene": seq.scene, "dir": str(seq.root),
        "mesh": str(mesh_path), "category_mapping": str(mapping_path),
        "camera_height": camera_height, "habitat_to_world": HABITAT_TO_WORLD.tolist(),
        "semantic_ids": None if seq.semantic is None else
        ("instance" if seq.obj2cls is not None else "class"),
        "frame_indices": [int(seq.indices[0]), int(seq.indices[-1])],
    }
    return SceneSource(
        spec=f"vlmaps:{seq.root}", label_names=list(gt.mesh.label_names),
        gt_points=np.asarray(points, np.float32), gt_labels=np.asarray(labels, np.int32),
        intrinsics=intr, width=seq.width, height=seq.height, n_frames=len(seq.indices),
        frames=frames, has_semantic=seq.semantic is not None, has_rgb=seq.rgb is not None,
        extra=extra)
