"""Furnishing one room of a synthetic scene: :class:`Furnisher` places each piece through
the room's :class:`~.placement.RoomPlacer` (against walls, clear of doors, windows and each
other, keeping a free passage), :func:`furnish` is the program of each room kind."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import furniture as fu
from .furniture import L, Style
from .layout import DOOR_W
from .placement import Obstacle, Placement, RoomPlacer
from .primitives import MeshBuilder

CURTAIN_ROOMS = {"living", "bedroom", "office", "studio"}
BLIND_ROOMS = {"kitchen", "bathroom", "hallway"}
OPPOSITE = {"S": "N", "N": "S", "E": "W", "W": "E"}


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
