"""Explicit baselines built from the same frames and input variants as LiLMaps, and their
registry :data:`BASELINES`.

- ``fusion3d``: 3D voxel fusion of full-dimensional features (OpenScene 2D fusion /
  ConceptFusion), :mod:`.fusion3d`.
- ``vlmaps2d``: VLMaps' 2D grid of mean features, :mod:`.vlmaps2d`.

Each writes a map file (``attrs["kind"]`` = its name) that :func:`lilmaps_cli.maps.load_map`
opens behind the SemanticMap interface, so ``eval`` and ``query`` work on them; the
ablation builds every registered baseline and names its rows with the spec's ``label``.
Building is :mod:`.build`; the shared cells, accumulation and frame loop :mod:`.common`.

Adding a baseline: a module with ``fuse(dataset, cfg, *, seed, on_progress) -> FusionRun``
(usually :func:`.common.fuse_frames` with a point filter) and one
``BASELINES.register(BaselineSpec(...))`` here. This module stays light (no numpy work).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..registry import Ref, Registry


@dataclass(frozen=True)
class BaselineSpec:
    name: str  # the map kind and the ablation's method name
    label: str  # table name, e.g. "Fusion3D" (rows read Fusion3D_GT, ...)
    summary: str
    ndim: int  # 3: voxels; 2: ground-plane cells (decoded through the cell under a point)
    #: ``fuse(dataset, cfg: BaselineConfig, *, seed, on_progress) -> common.FusionRun``
    fuse: Ref
    #: ``load(path, kind) -> SemanticMap``: how its map file opens
    load: Ref = "lilmaps_cli.baselines.common:load_grid_map"
    #: ``validate(checked)``: the file's rules (:mod:`lilmaps_cli.validate.mapfile`);
    #: None: the grid map's rules for ``ndim``
    validate: Ref | None = None


BASELINES: Registry[BaselineSpec] = Registry("baseline")
BASELINES.register(BaselineSpec(
    "fusion3d", "Fusion3D", "3D voxel fusion of the input features (OpenScene / "
    "ConceptFusion)", ndim=3, fuse="lilmaps_cli.baselines.fusion3d:fuse_fusion3d"))
BASELINES.register(BaselineSpec(
    "vlmaps2d", "VLMaps2D", "VLMaps' top-down 2D grid of mean features", ndim=2,
    fuse="lilmaps_cli.baselines.vlmaps2d:fuse_vlmaps2d"))
