"""Procedural, seeded multi-room apartments labelled with the mpcat40 vocabulary.

``build_apartment(name, seed)`` returns a :class:`SyntheticScene`: a floor plan (rooms,
walls with door and window openings), its labelled triangle mesh (walls, floors, ceilings,
doors, windows and furniture built from primitives with realistic sizes, placed against
walls without overlapping each other, the doors or the windows, leaving the robot a free
passage through every room) and per-room viewpoints for the camera trajectory.

The floor plans are :mod:`.presets`, the walls, floors and ceilings :mod:`.shell`, the
furniture :mod:`.furnish`.

Presets (fixed layouts: ``seed`` does not change them):

- ``apartment`` (default): living room + kitchen (open passage), hallway, bedroom,
  bathroom, office; about 100 m^2.
- ``studio``: one studio room (bed, sofa, kitchen corner), hallway, bathroom.
- ``large-house``: living room with fireplace, kitchen, office with a treadmill, two
  bedrooms, two bathrooms (one with a shower), a long hallway; 2.8 m ceilings.
- ``random``: a random plan and furnishing drawn from ``seed``.

Labels: the mesh's ``label_names`` are the natural text form (``"tv monitor"``) of the
mpcat40 classes that occur, in mpcat40 order; ``SyntheticScene.mpcat40_ids`` holds their
mpcat40 indices.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..labels import MPCAT40, natural_name
from .furnish import Furnisher, furnish
from .furniture import Style
from .layout import FloorPlan, build_floor_plan
from .mesh import LabelledMesh
from .placement import RoomPlacer
from .presets import resolve_name
from .primitives import MeshBuilder
from .shell import build_floor_ceiling, build_wall, room_colors


@dataclass
class PlacedItem:
    room: str
    name: str
    lo: np.ndarray  # (3,) world AABB of the item
    hi: np.ndarray


@dataclass
class RoomInfo:
    name: str
    kind: str
    lo: np.ndarray  # (2,) interior (between wall faces)
    hi: np.ndarray
    viewpoint: np.ndarray  # (2,) where the robot looks around


@dataclass
class SyntheticScene:
    name: str
    layout_seed: int
    plan: FloorPlan
    mesh: LabelledMesh
    mpcat40_ids: list[int]
    rooms: list[RoomInfo]
    items: list[PlacedItem]
    start: np.ndarray  # (2,) just inside the entrance
    height: float
    extra: dict = field(default_factory=dict)

    @property
    def mpcat40_names(self) -> list[str]:
        return [MPCAT40[i] for i in self.mpcat40_ids]

    def room_of(self, xy: np.ndarray) -> np.ndarray:
        """Index into ``rooms`` of the room containing each point (-1 = none)."""
        xy = np.atleast_2d(xy)
        out = np.full(len(xy), -1)
        for k, r in enumerate(self.rooms):
            inside = np.all((xy >= r.lo) & (xy <= r.hi), axis=1)
            out[inside & (out < 0)] = k
        return out


def build_apartment(name: str | None = "apartment", seed: int = 0) -> SyntheticScene:
    """Build the synthetic scene ``name`` (a preset, ``random`` with ``seed``, or
    ``random-N``). Named presets are fixed layouts: ``seed`` does not change them."""
    resolved, spec, layout_seed = resolve_name(name, seed)
    rng = np.random.default_rng([layout_seed, 0x41505431])
    plan = build_floor_plan(spec, rng)
    style = Style(rng)
    b = MeshBuilder()
    walls, floors, ceilings = room_colors(plan, style)
    for w in plan.walls:
        build_wall(b, w, plan.height, walls, style)
    for r in plan.rooms:
        build_floor_ceiling(b, r, plan.height, floors[r.id], ceilings[r.id])
    large = resolved == "large-house"
    rooms: list[RoomInfo] = []
    items: list[PlacedItem] = []
    start = plan.rooms[0].center
    for r in plan.rooms:
        view = 0.45 if r.kind == "hallway" else 0.55
        placer = RoomPlacer(r, plan, rng, view_clearance=view)
        furnish(r.kind, Furnisher(placer, b, style, plan.height), large)
        rooms.append(RoomInfo(r.name, r.kind, r.interior_lo.copy(), r.interior_hi.copy(),
                              placer.viewpoint()))
        items += [PlacedItem(r.name, ob.name, ob.lo, ob.hi) for ob in placer.items]
        if r.kind == "hallway":
            entrances = [e for e, o in zip(placer.entries, [o for o in placer.openings
                                                              if o.kind != "window"],
                                           strict=True) if o.kind == "entrance"]
            if entrances:
                start = entrances[0]
    ids = sorted(int(i) for i in np.unique(b.raw_labels()))
    mesh = b.build(ids, [natural_name(MPCAT40[i]) for i in ids])
    return SyntheticScene(resolved, layout_seed, plan, mesh, ids, rooms, items,
                          np.asarray(start, float), plan.height)
