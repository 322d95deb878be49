"""Matterport3D ground truth: ``house_segmentations/<house>.ply`` + ``category_mapping.tsv``.

The house segmentation PLY (binary little endian) has vertices ``x y z nx ny nz tx ty red
green blue`` and faces ``vertex_indices material_id segment_id category_id``. ``category_id``
is the 1-based ``index`` column of Matterport3D's ``metadata/category_mapping.tsv`` (-1 or 0 =
unlabelled); that table's ``mpcat40index`` column gives the mpcat40 class (0 void, 41
unlabeled, 1..40 classes; :mod:`lilmaps_cli.labels`).

Coordinates: the PLY is in the Matterport3D house frame, z up, metres. lilmaps uses this
frame as its world frame for Matterport3D scenes, unchanged (see :mod:`.vlmaps` for how
Habitat's y-up frame maps onto it).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputFormatError
from ..fileio import read_text
from ..labels import MPCAT40, MPCAT40_UNLABELLED, natural_name
from ..plyio import read_ply
from ..scenes.mesh import LabelledMesh
from ..validate.mesh import check_mesh_geometry

N_MPCAT40 = len(MPCAT40)  # 42: indices 0..41


@dataclass
class MatterportMesh:
    """The labelled GT mesh and the table that turns mpcat40 ids into its label indices."""

    mesh: LabelledMesh
    mpcat40_to_label: np.ndarray  # (42,) int32: mpcat40 index -> index into label_names or -1
    face_mpcat40: np.ndarray  # (F,) int32 mpcat40 index of every face (0 = none)


def read_category_mapping(path: str | Path) -> np.ndarray:
    """``category_mapping.tsv`` -> lookup table raw category index -> mpcat40 index.

    Needs the columns ``index`` and ``mpcat40index`` (tab-separated, header row). Entry 0 and
    indices missing from the file map to -1 (unknown); an empty ``mpcat40index`` cell maps
    to 0 (void).
    """
    path = Path(path)
    if not path.is_file():
        raise InputFormatError("no such category mapping file", path=path)
    with io.StringIO(read_text(path, field="category_mapping"), newline="") as fh:
        reader = csv.reader(fh, delimiter="\t")
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise InputFormatError("empty file", path=path) from None
        for col in ("index", "mpcat40index"):
            if col not in header:
                raise InputFormatError(f"no '{col}' column (columns: {', '.join(header)})",
                                       path=path, field=col)
        ci, cm = header.index("index"), header.index("mpcat40index")
        pairs = []
        for lineno, row in enumerate(reader, start=2):
            if not row or not any(c.strip() for c in row):
                continue
            try:
                idx = int(row[ci])
            except (IndexError, ValueError):
                raise InputFormatError(f"line {lineno}: bad index {row[ci:ci + 1]}", path=path,
                                       field="index") from None
            cell = row[cm].strip() if cm < len(row) else ""
            try:
                mp = int(float(cell)) if cell else 0
            except ValueError:
                raise InputFormatError(f"line {lineno}: bad mpcat40index {cell!r}", path=path,
                                       field="mpcat40index") from None
            if not 0 <= mp < N_MPCAT40:
                raise InputFormatError(f"line {lineno}: mpcat40index {mp} outside 0..41",
                                       path=path, field="mpcat40index")
            if idx < 1:
                raise InputFormatError(f"line {lineno}: index {idx} < 1", path=path,
                                       field="index")
            pairs.append((idx, mp))
    if not pairs:
        raise InputFormatError("no rows", path=path)
    lut = np.full(max(i for i, _ in pairs) + 1, -1, np.int32)
    idx_arr, mp_arr = np.array(pairs, np.int64).T
    lut[idx_arr] = mp_arr
    return lut


def mpcat40_label_set(present: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Names (natural text, mpcat40 order) of the classes in ``present`` and the lookup
    mpcat40 index -> label index (-1 for void/unlabeled/absent)."""
    ids = [int(i) for i in np.unique(present) if 0 <= i < N_MPCAT40
           and int(i) not in MPCAT40_UNLABELLED]
    lut = np.full(N_MPCAT40, -1, np.int32)
    lut[ids] = np.arange(len(ids), dtype=np.int32)
    return [natural_name(MPCAT40[i]) for i in ids], lut


def load_house_segmentation(ply_path: str | Path, mapping_path: str | Path) -> MatterportMesh:
    """Read a Matterport3D house segmentation PLY as a :class:`LabelledMesh` (z up, metres).

    Face labels: ``category_id`` -> ``mpcat40index`` -> index into the mpcat40 names that
    occur (void/unlabeled -> -1). A ``category_id`` missing from the mapping is an error.
    """
    ply_path = Path(ply_path)
    lut = read_category_mapping(mapping_path)
    ply = read_ply(ply_path)
    if ply.faces.shape[0] == 0:
        raise InputFormatError("empty mesh (no faces)", path=ply_path, field="face")
    if "category_id" not in ply.face_properties:
        raise InputFormatError(
            f"faces have no 'category_id' property (face properties: "
            f"{', '.join(ply.face_properties) or 'none'})", path=ply_path,
            field="face.category_id")
    check_mesh_geometry(ply.vertices, ply.faces, ply_path)  # no-area faces kept: harmless
    cat = ply.face_properties["category_id"].astype(np.int64)
    unlabelled = cat <= 0
    known = np.zeros_like(unlabelled)
    inside = (cat > 0) & (cat < len(lut))
    known[inside] = lut[cat[inside]] >= 0
    unknown = ~unlabelled & ~known
    if unknown.any():
        bad = np.unique(cat[unknown])
        raise InputFormatError(
            f"category ids not in {Path(mapping_path).name}: {', '.join(map(str, bad[:10]))}"
            f"{' ...' if len(bad) > 10 else ''} ({int(unknown.sum())} faces)", path=ply_path,
            field="face.category_id")
    face_mp = np.zeros(len(cat), np.int32)
    face_mp[~unlabelled] = lut[cat[~unlabelled]]
    names, mp_to_label = mpcat40_label_set(face_mp)
    if not names:
        raise InputFormatError("no face carries an mpcat40 class (all void/unlabeled)",
                               path=ply_path, field="face.category_id")
    mesh = LabelledMesh(ply.vertices, ply.faces, mp_to_label[face_mp], names, ply.face_colors())
    return MatterportMesh(mesh, mp_to_label, face_mp)
