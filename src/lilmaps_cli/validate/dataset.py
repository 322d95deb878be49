"""The prepared dataset's rules (layout: :mod:`lilmaps_cli.datasets.store`).

On open (:func:`validate_dataset`): the ``format`` and ``version`` attributes; every
required array present with the right dtype and shape; counts that agree (poses = depth
frames = semantic frames = RGB frames; names = embeddings; GT labels = GT points); image
size = the intrinsics' ``width`` x ``height``; JSON attributes that parse. The small arrays
(names, embeddings, intrinsics, poses) are read and checked on open: embeddings finite and
non-zero, intrinsics positive, every pose rigid. GT points (finite) and labels (in range)
are checked when first read; each frame's depth (finite, >= 0) and semantic labels (in
range) when that frame is read, so no frame is read twice.

A dataset without ground truth (an unlabelled recording: ``attrs["has_gt"]`` false) holds
no ``gt/`` arrays; :func:`require_gt` is the one check that the commands needing GT
(``eval``, ``map --input gt`` / ``sem``, the ablation) make before any work.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..errors import LilmapsError
from . import rules as r
from .core import Array, Attr, Checked, Spec

VERSION = 1

DATASET = Spec(
    what="dataset",
    format="lilmaps-dataset",
    attrs=(
        Attr("version", "int", optional=True, rules=(r.version_at_most(VERSION),)),
        Attr("source", "str"),
        Attr("text_encoder", "str", optional=True),
        Attr("prompt", "str", optional=True),
        Attr("label_set", "str", optional=True),
        Attr("extra", "json", optional=True),
        Attr("has_gt", "bool", optional=True),  # absent = true
        Attr("width", "int", on="camera/intrinsics", dim="W", rules=(r.at_least(1),)),
        Attr("height", "int", on="camera/intrinsics", dim="H", rules=(r.at_least(1),)),
    ),
    arrays=(
        Array("labels/names", ("K",), "str", rules=(r.names(),)),
        Array("labels/embeddings", ("K", "D"), "float",
              rules=(r.finite("label embedding"), r.nonzero_rows("label embedding"))),
        Array("camera/intrinsics", (3, 3), "float", rules=(r.camera_matrix(),)),
        Array("frames/pose", ("T", 4, 4), "float", frames=True, rules=(r.rigid_pose(),)),
        Array("frames/depth", ("T", "H", "W"), "float", frames=True,
              rules=(r.finite("depth"), r.non_negative("depth"))),
        Array("frames/semantic", ("T", "H", "W"), "int", optional=True, frames=True,
              rules=(r.index_range("K", "semantic label", low=-1),)),
        Array("frames/rgb", ("T", "H", "W", 3), "uint8", optional=True, frames=True),
        Array("gt/points", ("N", 3), "float", optional=True,
              rules=(r.finite("GT point coordinate"),)),
        Array("gt/labels", ("N",), "int", optional=True,
              rules=(r.index_range("K", "GT label", low=-1),)),
    ),
)

#: arrays small enough to read and check on open
HEADER_ARRAYS = ("labels/names", "labels/embeddings", "camera/intrinsics", "frames/pose")


def validate_dataset(f: Any, path: str | Path) -> Checked:
    """Check an open prepared dataset (cheap checks; see the module docstring). Returns the
    :class:`Checked` file whose :meth:`~Checked.read` applies the per-array rules."""
    chk = Checked(f, path, DATASET)
    if chk.dims["T"] == 0:
        chk.fail("the dataset has no frames", field="frames/pose")
    if chk.dims["K"] == 0:
        chk.fail("the dataset has no labels", field="labels/names")
    if chk.dims["D"] == 0:
        chk.fail("label embeddings have no dimensions", field="labels/embeddings")
    has_gt = bool(chk.value("has_gt", default=True))
    for key in GT_ARRAYS:
        if has_gt and not chk.has(key):
            chk.fail("missing dataset array", field=key)
        if not has_gt and chk.has(key):
            chk.fail("attrs[has_gt] is false, yet the array is present", field=key)
    return chk


#: the ground truth's arrays: both present, or both absent with ``attrs["has_gt"]`` false
GT_ARRAYS = ("gt/points", "gt/labels")


def require_gt(has_gt: bool, path: str | Path, needed_by: str) -> None:
    """A one-line error (exit 2) when the dataset at ``path`` has no ground truth and
    ``needed_by`` (``"eval"``, ``"--input gt"``, ...) needs it."""
    if not has_gt:
        raise LilmapsError(f"the dataset has no ground truth (an unlabelled recording): "
                           f"{needed_by} needs GT points and labels; map it with --input "
                           "encoder and query it instead", path=path, field="gt")


#: a share of a dataset's GT points on the voxel faces of one axis worth a caution
ON_FACE_CAUTION = 0.01


def voxel_face_caution(points: Any, where: str | Path, *, what: str = "the GT points",
                       cell: float | None = None) -> str | None:
    """A caution, not an error, when more than :data:`ON_FACE_CAUTION` of ``points`` (the
    GT points, or a frame's depth points: ``what``) lie on the faces of the map's finest
    voxels (``cell``, default: the octree's 5 cm) along an axis
    (:func:`lilmaps_cli.geometry.share_on_voxel_faces`): a plane on the grid, like a CAD
    floor at z = 0. The depth seen there falls on either side of the face by its rounding,
    so a map's coverage of those points, and every metric on them, follows the last bits of
    the arithmetic and can differ from machine to machine. ``where`` (the file, or the file
    and frame) opens the line. None when the points are off the grid."""
    from ..config import OctreeConfig
    from ..geometry import share_on_voxel_faces

    cell = OctreeConfig().leaf_size if cell is None else float(cell)
    return face_share_caution(share_on_voxel_faces(points, cell), where, what=what,
                              cell=cell)


def face_share_caution(faces: Sequence[float], where: str | Path, *,
                       what: str = "the GT points", cell: float | None = None) -> str | None:
    """:func:`voxel_face_caution` from shares already measured (per axis, on ``cell``)."""
    from ..config import OctreeConfig
    from ..geometry import OFF_GRID_OFFSET

    cell = OctreeConfig().leaf_size if cell is None else float(cell)
    worst = [f"{ax} {100 * v:.1f} %" for ax, v in zip("xyz", faces, strict=True)
             if v > ON_FACE_CAUTION]
    if not worst:
        return None
    hint = ",".join(f"{v:g}" for v in OFF_GRID_OFFSET)
    return (f"{where}: {', '.join(worst)} of {what} lie on {100 * cell:g} cm voxel faces (a "
            "plane on the grid), so a map's coverage there follows the depth's rounding; "
            f"prepare the scene again with --world-offset {hint} to move it off the grid")
