"""Procedural, seeded multi-room apartments labelled with the mpcat40 vocabulary.

``build_apartment(name, seed)`` returns a :class:`SyntheticScene`: a floor plan (rooms,
walls with door and window openings), its labelled triangle mesh (walls, floors, ceilings,
doors, windows and furniture built from primitives with realistic sizes, placed against
walls without overlapping each other, the doors or the windows, leaving the robot a free
passage through every room) and per-room viewpoints for the camera trajectory.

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
from . import furniture as fu
from .furniture import L, Style
from .layout import (
    DOOR_W,
    WALL_T,
    FloorPlan,
    LayoutSpec,
    Opening,
    Room,
    WallSegment,
    build_floor_plan,
)
from .mesh import LabelledMesh
from .placement import Obstacle, Placement, RoomPlacer
from .primitives import MeshBuilder

PRESETS: dict[str, LayoutSpec] = {
    "apartment": LayoutSpec(
        rows=((("living", 5.6), ("kitchen", 4.4)), (("hallway", 10.0),),
              (("bedroom", 4.2), ("bathroom", 2.6), ("office", 3.2))),
        depths=(4.6, 1.6, 3.8), height=2.6),
    "studio": LayoutSpec(
        rows=((("studio", 6.6),), (("hallway", 6.6),), (("bathroom", 2.6), ("void", 4.0))),
        depths=(5.2, 1.6, 2.5), height=2.6),
    "large-house": LayoutSpec(
        rows=((("living", 6.2), ("kitchen", 4.6), ("office", 3.8)), (("hallway", 14.6),),
              (("bedroom", 4.6), ("bathroom", 3.0), ("bedroom", 4.0), ("bathroom", 3.0))),
        depths=(5.2, 1.8, 4.2), height=2.8),
}
#: fixed furnishing seeds of the named presets
PRESET_SEEDS = {"apartment": 11, "studio": 5, "large-house": 3}
PRESET_NAMES = (*PRESETS, "random")

CURTAIN_ROOMS = {"living", "bedroom", "office", "studio"}
BLIND_ROOMS = {"kitchen", "bathroom", "hallway"}
OPPOSITE = {"S": "N", "N": "S", "E": "W", "W": "E"}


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


def random_layout(rng: np.random.Generator) -> LayoutSpec:
    """A random double-loaded-corridor plan: living room + kitchen (+ office) to the south,
    bedroom(s) + bathroom (+ office) to the north."""
    south = [("living", float(rng.uniform(4.6, 6.0))), ("kitchen", float(rng.uniform(3.4, 4.6)))]
    if rng.random() < 0.35:
        south.append(("office", float(rng.uniform(3.0, 3.8))))
    if rng.random() < 0.5:
        south.reverse()
    total = sum(w for _, w in south)
    bath = float(rng.uniform(2.3, 3.0))
    rest = total - bath
    north: list[tuple[str, float]] = []
    if rest >= 7.0:
        a = float(rng.uniform(3.4, rest - 3.4))
        north = [("bedroom", a), ("bedroom" if rng.random() < 0.6 else "office", rest - a)]
    else:
        north = [("bedroom", rest)]
    north.insert(int(rng.integers(0, len(north) + 1)), ("bathroom", bath))
    rows = (tuple((k, round(w, 3)) for k, w in south), (("hallway", 0.0),),
            tuple((k, round(w, 3)) for k, w in north))
    width = sum(w for _, w in rows[0])
    # make the row totals agree exactly after rounding
    fix = width - sum(w for _, w in rows[2])
    north_fixed = list(rows[2])
    k, w = north_fixed[-1]
    north_fixed[-1] = (k, round(w + fix, 6))
    rows = (rows[0], (("hallway", width),), tuple(north_fixed))
    depths = (float(rng.uniform(4.0, 5.2)), float(rng.uniform(1.5, 1.8)),
              float(rng.uniform(3.5, 4.4)))
    return LayoutSpec(rows=rows, depths=depths, height=float(rng.uniform(2.5, 2.8)))


# -- structure ---------------------------------------------------------------------------------

def _side_names(along: int) -> tuple[str, str, str, str]:
    """(negative-side face, positive-side face, start end face, finish end face) of a wall."""
    return ("-y", "+y", "-x", "+x") if along == 0 else ("-x", "+x", "-y", "+y")


def _wall_box(b: MeshBuilder, w: WallSegment, a0: float, a1: float, z0: float, z1: float,
              faces: dict[str, np.ndarray], across: tuple[float, float] | None = None,
              label: int = L["wall"]) -> None:
    if a1 - a0 <= 1e-6 or z1 - z0 <= 1e-6:
        return
    c0, c1 = across if across is not None else (w.line - WALL_T / 2, w.line + WALL_T / 2)
    lo, hi = np.zeros(3), np.zeros(3)
    lo[w.along], hi[w.along] = a0, a1
    lo[1 - w.along], hi[1 - w.along] = c0, c1
    lo[2], hi[2] = z0, z1
    for side, color in faces.items():
        b.box(lo, hi, label, color, skip=[s for s in ("-x", "+x", "-y", "+y", "-z", "+z")
                                          if s != side])


def _build_wall(b: MeshBuilder, w: WallSegment, height: float, colors: dict[int, np.ndarray],
                style: Style) -> None:
    neg, pos, start, finish = _side_names(w.along)
    faces = {}
    if w.rooms[0] != -1:
        faces[neg] = colors[w.rooms[0]]
    if w.rooms[1] != -1:
        faces[pos] = colors[w.rooms[1]]
    reveal = np.mean(list(faces.values()), axis=0)
    cursor = w.lo - WALL_T / 2
    for op in w.openings:
        _wall_box(b, w, cursor, op.lo, 0.0, height,
                  {**faces, **({start: reveal} if cursor > w.lo - WALL_T / 2 else {}),
                   finish: reveal})
        _wall_box(b, w, op.lo, op.hi, 0.0, op.z0, {**faces, "+z": reveal})
        _wall_box(b, w, op.lo, op.hi, op.z1, height, {**faces, "-z": reveal})
        _fill_opening(b, w, op, style)
        cursor = op.hi
    _wall_box(b, w, cursor, w.hi + WALL_T / 2, 0.0, height,
              {**faces, **({start: reveal} if w.openings else {})})


def _fill_opening(b: MeshBuilder, w: WallSegment, op: Opening, style: Style) -> None:
    neg, pos, start, finish = _side_names(w.along)
    inside = {}
    if w.rooms[0] != -1:
        inside[neg] = True
    if w.rooms[1] != -1:
        inside[pos] = True
    if op.kind == "window":
        pane = style.color("window")
        frame = style.color("window", 1.35)
        t = 0.01
        _wall_box(b, w, op.lo, op.hi, op.z0, op.z1, dict.fromkeys(inside, pane),
                  (w.line - t, w.line + t), L["window"])
        f = 0.05
        trims = [(op.lo, op.lo + f, op.z0, op.z1), (op.hi - f, op.hi, op.z0, op.z1),
                 (op.lo + f, op.hi - f, op.z0, op.z0 + f), (op.lo + f, op.hi - f, op.z1 - f, op.z1)]
        sides = {**dict.fromkeys(inside, frame), start: frame, finish: frame, "+z": frame,
                 "-z": frame}
        for a0, a1, z0, z1 in trims:
            _wall_box(b, w, a0, a1, z0, z1, sides, (w.line - 0.03, w.line + 0.03), L["window"])
    elif op.kind == "entrance":
        leaf = style.color("door")
        _wall_box(b, w, op.lo + 0.01, op.hi - 0.01, 0.01, op.z1 - 0.01,
                  dict.fromkeys(inside, leaf), (w.line - 0.025, w.line + 0.025), L["door"])
    if op.kind in ("door", "passage", "entrance"):
        lo, hi = np.zeros(3), np.zeros(3)
        lo[w.along], hi[w.along] = op.lo, op.hi
        lo[1 - w.along], hi[1 - w.along] = w.line - WALL_T / 2, w.line + WALL_T / 2
        lo[2], hi[2] = -0.02, 0.0
        b.box(lo, hi, L["floor"], style.color("floor"),
              skip=["-x", "+x", "-y", "+y", "-z"])


def _build_floor_ceiling(b: MeshBuilder, room: Room, height: float, floor: np.ndarray,
                         ceiling: np.ndarray) -> None:
    lo, hi = room.interior_lo, room.interior_hi
    b.box([lo[0], lo[1], -0.02], [hi[0], hi[1], 0.0], L["floor"], floor,
          skip=["-x", "+x", "-y", "+y", "-z"])
    b.box([lo[0], lo[1], height], [hi[0], hi[1], height + 0.02], L["ceiling"], ceiling,
          skip=["-x", "+x", "-y", "+y", "+z"])


# -- furnishing --------------------------------------------------------------------------------

@dataclass
class Furnisher:
    """Draws one room's furniture through its :class:`RoomPlacer`."""

    placer: RoomPlacer
    b: MeshBuilder
    s: Style
    height: float

    @property
    def rng(self) -> np.random.Generator:
        return self.placer.rng

    def _register(self, pl: Placement, boxes, name: str) -> None:
        for u0, u1, v0, v1, z0, z1 in boxes:
            lo, hi = pl.child(u0, v0, u1 - u0, v1 - v0).aabb(z0, z1)
            self.placer.items.append(Obstacle(lo, hi, name))

    def door_leaves(self) -> None:
        """Interior doors stand open by 90 degrees into the room, hinged at the side nearer
        the room corner (not in the hallway)."""
        if self.placer.room.kind == "hallway":
            return
        for op in self.placer.openings:
            if op.kind != "door":
                continue
            f = self.placer.frames[op.side]
            hinge_low = op.u0 < f.width - op.u1
            u0 = op.u0 - 0.045 if hinge_low else op.u1 + 0.005
            pl = f.child(u0, 0.0, 0.04, DOOR_W - 0.03, against_wall=True)
            self.placer.add(pl, 0.0, 2.03, "door")
            pl.box(self.b, 0, 0.04, 0, pl.depth, 0.01, 2.03, L["door"], self.s.color("door"))
            pl.box(self.b, -0.03, 0.07, pl.depth - 0.12, pl.depth - 0.06, 0.98, 1.02, L["door"],
                   self.s.color("door", 0.5))

    def window_dressing(self) -> None:
        kind = self.placer.room.kind
        for op in self.placer.openings:
            if op.kind != "window":
                continue
            f = self.placer.frames[op.side]
            if kind in CURTAIN_ROOMS:
                top = min(self.height - 0.05, op.z1 + 0.2)
                for u0 in (op.u0 - 0.25, op.u1 - 0.1):
                    u0 = float(np.clip(u0, 0.0, f.width - 0.35))
                    pl = f.child(u0, 0.03, 0.35, 0.07)
                    if self.placer.at(pl, 0.03, top, "curtain", ignore=("window",),
                                      check_passage=False):
                        col = self.s.color("curtain")
                        pl.box(self.b, 0, 0.35, 0, 0.07, 0.03, top, L["curtain"], col)
            elif kind in BLIND_ROOMS:
                z0 = op.z1 - min(0.5, (op.z1 - op.z0) * 0.45)
                pl = f.child(op.u0 - 0.03, 0.0, op.u1 - op.u0 + 0.06, 0.04)
                if self.placer.at(pl, z0, op.z1 + 0.04, "blinds", ignore=("window",),
                                  check_passage=False):
                    pl.box(self.b, 0, pl.width, 0, 0.04, z0, op.z1 + 0.04, L["blinds"],
                           self.s.color("blinds"))

    def ceiling_lights(self) -> None:
        room = self.placer.room
        lo, hi = room.interior_lo, room.interior_hi
        size = hi - lo
        long_axis = int(np.argmax(size))
        n = max(1, int(size[long_axis] // 3.2))
        for k in range(n):
            xy = (lo + hi) / 2
            xy[long_axis] = lo[long_axis] + size[long_axis] * (k + 0.5) / n
            fu.ceiling_light(self.b, self.s, xy, self.height)
            z0 = self.height - 0.27
            self.placer.items.append(Obstacle(np.r_[xy - 0.22, z0], np.r_[xy + 0.22, self.height],
                                              "lighting"))

    # wall decoration: pictures, mirrors
    def picture(self, n: int = 1) -> int:
        placed = 0
        for _ in range(n):
            w = float(self.rng.uniform(0.45, 1.0))
            h = float(np.clip(w * self.rng.uniform(0.6, 1.0), 0.35, 0.8))
            zc = float(self.rng.uniform(1.45, 1.6))
            pl = self.placer.on_wall(w, 0.03, zc - h / 2, zc + h / 2, "picture",
                                     check_passage=False, margin=0.05)
            if pl is not None:
                fu.picture(pl, self.b, self.s, zc - h / 2, zc + h / 2)
                placed += 1
        return placed

    def plant(self, scale: float = 1.0) -> bool:
        size = 0.56 * scale
        pl = self.placer.on_wall(size, size, 0.0, 1.2 * scale, "plant", corner=True)
        if pl is None:
            pl = self.placer.on_wall(size, size, 0.0, 1.2 * scale, "plant")
        if pl is not None:
            fu.plant(pl, self.b, self.s, scale)
        return pl is not None

    def simple(self, width: float, depth: float, height: float, name: str, recipe, *,
               corner: bool = False, sides=None, **kw) -> Placement | None:
        pl = self.placer.on_wall(width, depth, 0.0, height, name, corner=corner, sides=sides)
        if pl is None and corner:
            pl = self.placer.on_wall(width, depth, 0.0, height, name, sides=sides)
        if pl is not None:
            recipe(pl, self.b, self.s, **kw)
        return pl

    def door_free_sides(self) -> list[str]:
        """Wall sides ordered: no door first, then longest first."""
        frames = self.placer.frames
        doors = {o.side for o in self.placer.openings if o.kind != "window"}
        return sorted("SENW", key=lambda sd: (sd in doors, -frames[sd].width))

    # -- groups -----------------------------------------------------------------------------
    def bed_group(self) -> bool:
        lo, hi = self.placer.room.interior_lo, self.placer.room.interior_hi
        double = min(hi - lo) >= 3.0
        bw, bd = (1.6, 2.05) if double else (0.95, 2.0)
        ns = 0.45
        for with_stands in (2, 1, 0):
            gw = bw + with_stands * (ns + 0.05)
            pl = self.placer.on_wall(gw, bd, 0.0, 1.05, "bed", sides=self.door_free_sides())
            if pl is None:
                continue
            self.placer.items.pop()
            left = ns + 0.05 if with_stands >= 1 else 0.0
            bed_pl = pl.child(left, 0.0, bw, bd)
            self.placer.add(bed_pl, 0.0, 1.05, "bed")
            fu.bed(bed_pl, self.b, self.s)
            stands = [0.0, gw - ns][:with_stands]
            for u in stands:
                st = pl.child(u, 0.0, ns, 0.4)
                self.placer.add(st, 0.0, 1.02, "nightstand")
                fu.nightstand(st, self.b, self.s)
            return True
        return False

    def sofa_group(self) -> Placement | None:
        sw = 2.1 if self.placer.frames["S"].width > 4.5 else 1.8
        pl = None
        for width in (sw, 1.6):
            pl = self.placer.on_wall(width, 0.9, 0.0, 0.92, "sofa", sides=self.door_free_sides())
            if pl is not None:
                break
        tv_sides = list("SENW")
        if pl is not None:
            fu.sofa(pl, self.b, self.s)
            ct = pl.child(pl.width / 2 - 0.55, 0.9 + 0.4, 1.1, 0.55, against_wall=False)
            if self.placer.at(ct, 0.0, 0.72, "coffee table"):
                fu.table(ct, self.b, self.s, height=0.42, objects=3)
            tv_sides = [OPPOSITE[self._side_of(pl)], *tv_sides]
        tv = self.placer.on_wall(1.5, 0.42, 0.0, 1.3, "tv", sides=tv_sides)
        if tv is not None:
            fu.tv_unit(tv, self.b, self.s)
        return pl

    def _side_of(self, pl: Placement) -> str:
        for sd, f in self.placer.frames.items():
            if np.allclose(f.v, pl.v):
                return sd
        return "S"

    def dining(self, chairs_per_side: int = 2) -> bool:
        tw = 0.8 + 0.6 * chairs_per_side
        room = self.placer.room
        pl = self.placer.free_standing(tw, 0.85, 0.0, 0.95, "table", near=room.center,
                                       spread=0.9)
        if pl is None:
            pl = self.placer.free_standing(tw, 0.85, 0.0, 0.95, "table")
        if pl is None:
            return False
        fu.table(pl, self.b, self.s, height=0.75, objects=2)
        fu.dining_set(self.placer, pl, self.b, self.s, chairs_per_side)
        return True

    def kitchen(self) -> bool:
        frames = self.placer.frames
        for side in self.door_free_sides():
            f = frames[side]
            length = min(f.width - 0.1, 3.0)
            if length < 1.8:
                continue
            pl = self.placer.on_wall(length, 0.62, 0.0, 0.95, "counter", sides=[side])
            if pl is None:
                continue
            u_start = float(np.dot(pl.origin - f.origin, f.u))
            upper = [(0.0, length)]
            for op in self.placer.wall_openings(side):
                a, c = op.u0 - u_start - 0.1, op.u1 - u_start + 0.1
                upper = [piece for u0, u1 in upper for piece in ((u0, min(u1, a)), (max(u0, c), u1))
                         if piece[1] - piece[0] > 0.3]
            hung = fu.kitchen_run(pl, self.b, self.s, upper, self.height)
            self._register(pl, hung, "cabinet")
            fr = self.placer.on_wall(0.7, 0.7, 0.0, 1.85, "fridge", sides=[side, *"SENW"])
            if fr is not None:
                fu.fridge(fr, self.b, self.s)
            return True
        return False

    def bar_with_stools(self) -> int:
        pl = self.placer.on_wall(1.2, 0.4, 0.0, 1.05, "bar")
        stools = 0
        if pl is not None:
            fu.breakfast_bar(pl, self.b, self.s)
            for u in (0.1, 0.7):
                st = pl.child(u, 0.45, 0.4, 0.4, against_wall=False)
                if self.placer.at(st, 0.0, 0.7, "stool"):
                    fu.stool(st, self.b, self.s)
                    stools += 1
        if stools == 0:
            st = self.placer.on_wall(0.4, 0.4, 0.0, 0.7, "stool", corner=True)
            if st is not None:
                fu.stool(st, self.b, self.s)
                stools += 1
        return stools

    def desk(self) -> bool:
        pl = self.placer.on_wall(1.3, 0.65, 0.0, 1.25, "desk", sides=self.door_free_sides())
        if pl is None:
            return False
        fu.table(pl, self.b, self.s, height=0.75, objects=0)
        mon = pl.child(0.4, 0.1, 0.5, 0.2)
        mon.box(self.b, 0.2, 0.3, 0.05, 0.15, 0.75, 0.85, L["tv_monitor"], self.s.color("tv_monitor"))
        mon.box(self.b, 0.0, 0.5, 0.1, 0.13, 0.85, 1.2, L["tv_monitor"], self.s.color("tv_monitor"))
        fu.scatter_objects(pl, self.b, self.s, 0.95, 1.25, 0.1, 0.55, 0.75, 2, 0.2)
        pl.box(self.b, 0.45, 0.9, 0.36, 0.52, 0.75, 0.78, L["objects"], self.s.random_color())
        ch = Placement(pl.to_world(0.65 + 0.25, 0.65 + 0.08 + 0.5), -pl.u, -pl.v, 0.5, 0.5)
        if self.placer.at(ch, 0.0, 0.92, "chair", ignore=("desk",), margin=0.01):
            fu.chair(ch, self.b, self.s)
        return True

    def towels(self) -> bool:
        pl = self.placer.on_wall(0.9, 0.07, 0.85, 1.45, "towel", margin=0.03)
        if pl is not None:
            fu.towels(pl, self.b, self.s, 2)
        return pl is not None

    def vanity(self) -> bool:
        pl = self.placer.on_wall(0.75, 0.48, 0.0, 1.05, "vanity")
        if pl is None:
            return False
        fu.vanity(pl, self.b, self.s)
        mi = pl.child(0.075, 0.0, 0.6, 0.02)
        if self.placer.at(mi, 1.15, 1.95, "mirror", check_passage=False):
            fu.mirror(mi, self.b, self.s, 1.15, 1.95)
        return True

    def coats(self) -> bool:
        pl = self.placer.on_wall(0.9, 0.2, 0.85, 1.7, "clothes", margin=0.03)
        if pl is not None:
            fu.coats(pl, self.b, self.s, 3)
        return pl is not None

    def hall_mirror(self) -> bool:
        pl = self.placer.on_wall(0.5, 0.02, 1.0, 1.9, "mirror", check_passage=False, margin=0.05)
        if pl is not None:
            fu.mirror(pl, self.b, self.s, 1.0, 1.9)
        return pl is not None


def furnish(kind: str, fz: Furnisher, large: bool) -> None:
    """The furniture program of one room kind (big items first, optional ones after)."""
    fz.door_leaves()
    fz.window_dressing()
    fz.ceiling_lights()
    if kind == "bedroom":
        fz.bed_group()
        fz.simple(1.2, 0.6, 2.1, "wardrobe", fu.wardrobe)
        fz.simple(1.0, 0.5, 0.85, "chest of drawers", fu.chest_of_drawers)
        fz.picture(2)
        fz.plant()
    elif kind == "living":
        fz.sofa_group()
        if large:
            fz.simple(1.4, 0.45, 1.06, "fireplace", fu.fireplace)
        fz.simple(0.85, 0.85, 0.9, "armchair", fu.armchair, corner=True)
        fz.simple(0.9, 0.35, 1.9, "shelving", fu.bookshelf)
        fz.simple(0.4, 0.4, 1.75, "floor lamp", fu.floor_lamp, corner=True)
        fz.picture(2)
        fz.plant()
    elif kind == "kitchen":
        fz.kitchen()
        room = fz.placer.room
        area = float(np.prod(room.interior_hi - room.interior_lo))
        if area >= 14.0:
            fz.dining(2)
        elif area >= 10.0:
            fz.dining(1)
        fz.bar_with_stools()
        fz.picture(1)
        fz.plant(0.7)
    elif kind == "bathroom":
        fz.simple(1.7, 0.75, 0.56, "bathtub", fu.bathtub, corner=True) or fz.simple(
            1.5, 0.72, 0.56, "bathtub", fu.bathtub, corner=True)
        if large:
            fz.simple(0.9, 0.9, 2.0, "shower", fu.shower, corner=True)
        fz.simple(0.42, 0.7, 0.8, "toilet", fu.toilet)
        fz.vanity()
        fz.towels()
        fz.simple(0.6, 0.6, 0.85, "washing machine", fu.washing_machine)
        fz.simple(0.35, 0.35, 0.45, "stool", fu.stool, stool_height=0.45)
    elif kind == "hallway":
        fz.simple(1.0, 0.35, 0.9, "shoe cabinet", fu.nightstand, lamp=False)
        fz.coats()
        fz.simple(1.1, 0.4, 0.46, "bench", fu.bench)
        fz.hall_mirror()
        fz.picture(2)
        fz.plant(0.8)
    elif kind == "office":
        fz.desk()
        fz.simple(0.9, 0.35, 1.9, "shelving", fu.bookshelf)
        fz.simple(0.5, 0.6, 1.0, "cabinet", fu.wardrobe, wardrobe_height=1.0)
        if large:
            fz.simple(0.8, 1.7, 1.3, "treadmill", fu.treadmill)
        fz.picture(1)
        fz.plant()
    elif kind == "studio":
        fz.kitchen()
        fz.bed_group()
        fz.sofa_group()
        fz.simple(1.0, 0.6, 2.1, "wardrobe", fu.wardrobe)
        fz.dining(1)
        fz.simple(0.9, 0.35, 1.9, "shelving", fu.bookshelf)
        fz.simple(0.4, 0.4, 0.7, "stool", fu.stool)
        fz.picture(2)
        fz.plant()


# -- assembly ------------------------------------------------------------------------------------

def _room_colors(plan: FloorPlan, style: Style) -> tuple[dict, dict, dict]:
    walls, floors, ceilings = {}, {}, {}
    for r in plan.rooms:
        walls[r.id] = style.color("wall")
        tile = r.kind in ("bathroom", "kitchen")
        floors[r.id] = style.color("floor", 1.45 if tile else 1.0)
        ceilings[r.id] = style.color("ceiling")
    return walls, floors, ceilings


def resolve_name(name: str | None, seed: int) -> tuple[str, LayoutSpec, int]:
    """(preset name, layout, furnishing seed) of a scene name; ``random`` uses ``seed``,
    ``random-N`` uses N."""
    name = (name or "apartment").strip().lower()
    if name in PRESETS:
        return name, PRESETS[name], PRESET_SEEDS[name]
    if name == "random" or name.startswith("random-"):
        layout_seed = seed if name == "random" else int(name.split("-", 1)[1])
        rng = np.random.default_rng([layout_seed, 0x4C41])
        return f"random-{layout_seed}", random_layout(rng), layout_seed
    raise KeyError(name)


def build_apartment(name: str | None = "apartment", seed: int = 0) -> SyntheticScene:
    """Build the synthetic scene ``name`` (a preset, ``random`` with ``seed``, or
    ``random-N``). Named presets are fixed layouts: ``seed`` does not change them."""
    resolved, spec, layout_seed = resolve_name(name, seed)
    rng = np.random.default_rng([layout_seed, 0x41505431])
    plan = build_floor_plan(spec, rng)
    style = Style(rng)
    b = MeshBuilder()
    walls, floors, ceilings = _room_colors(plan, style)
    for w in plan.walls:
        _build_wall(b, w, plan.height, walls, style)
    for r in plan.rooms:
        _build_floor_ceiling(b, r, plan.height, floors[r.id], ceilings[r.id])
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
