"""Placing furniture in a room: local frames, collision checks and a free passage.

Every item is placed in a local frame (u along its width, v along its depth from its back,
z up). Wall items have their back against an interior wall face; free-standing items (a
dining table) get a frame of their own. :class:`RoomPlacer` accepts a placement only if the
item's 3D box stays inside the room, does not overlap earlier items or the reserved zones
(in front of doors, in front of windows between sill and top), and the room stays passable
for the robot: all door entry points connected through cells at least ``clearance`` (+ one
cell) from any obstacle, with a spot of ``view_clearance`` for looking around.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .layout import FloorPlan, Room
from .primitives import MeshBuilder

EPS = 1e-6


def world_side(vec: np.ndarray, sign: int) -> str:
    """Name of the world box side ("-x", "+y", ...) of the local direction ``sign * vec``."""
    d = np.asarray(vec, float) * sign
    axis = int(np.argmax(np.abs(d)))
    return ("+" if d[axis] > 0 else "-") + "xy"[axis]


@dataclass
class Placement:
    """A local frame: world xy = origin + u * U + v * V (U, V unit, right-handed)."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    width: float
    depth: float
    against_wall: bool = False

    def to_world(self, uu: float, vv: float) -> np.ndarray:
        return self.origin + uu * self.u + vv * self.v

    def rect(self, u0: float = 0.0, u1: float | None = None, v0: float = 0.0,
             v1: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        u1 = self.width if u1 is None else u1
        v1 = self.depth if v1 is None else v1
        pts = np.array([self.to_world(a, b) for a in (u0, u1) for b in (v0, v1)])
        return pts.min(0), pts.max(0)

    def aabb(self, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.rect()
        return np.array([lo[0], lo[1], z0]), np.array([hi[0], hi[1], z1])

    def child(self, u0: float, v0: float, width: float, depth: float, flip: bool = False,
              against_wall: bool | None = None) -> Placement:
        """A sub-frame at (u0, v0); ``flip`` turns it by 180 degrees (facing -v)."""
        if flip:
            return Placement(self.to_world(u0 + width, v0 + depth), -self.u, -self.v, width,
                             depth, False if against_wall is None else against_wall)
        return Placement(self.to_world(u0, v0), self.u.copy(), self.v.copy(), width, depth,
                         self.against_wall if against_wall is None else against_wall)

    def _skip(self, u0: float, v0: float, z0: float, skip: Iterable[str]) -> list[str]:
        out = []
        for s in skip:
            axis, sign = s[1], (1 if s[0] == "+" else -1)
            if axis == "u":
                out.append(world_side(self.u, sign))
            elif axis == "v":
                out.append(world_side(self.v, sign))
            else:
                out.append(s)
        if z0 <= EPS:
            out.append("-z")  # on the floor
        if self.against_wall and v0 <= EPS:
            out.append(world_side(self.v, -1))  # against the wall
        return sorted(set(out))

    def box(self, b: MeshBuilder, u0: float, u1: float, v0: float, v1: float, z0: float,
            z1: float, label: int, color: Iterable[float], skip: Iterable[str] = ()) -> None:
        lo, hi = self.rect(u0, u1, v0, v1)
        b.box([lo[0], lo[1], z0], [hi[0], hi[1], z1], label, color,
              self._skip(u0, v0, z0, skip))

    def cylinder(self, b: MeshBuilder, uc: float, vc: float, radius: float, z0: float,
                 z1: float, label: int, color: Iterable[float], sections: int = 16, *,
                 bottom: bool | None = None, top: bool = True) -> None:
        """A vertical cylinder; its bottom cap is left out on the floor (or when
        ``bottom=False``: standing on something), its top when ``top=False``."""
        b.cylinder(self.to_world(uc, vc), radius, z0, z1, label, color, sections,
                   caps=(z0 > EPS if bottom is None else bottom, top))

    def blob(self, b: MeshBuilder, uc: float, vc: float, zc: float, radii: Iterable[float],
             label: int, color: Iterable[float]) -> None:
        r = list(radii)
        c = self.to_world(uc, vc)
        # radii are given in (u, v, z); swap u/v when the frame is turned by 90 degrees
        if abs(self.u[0]) < 0.5:
            r = [r[1], r[0], r[2]]
        b.blob([c[0], c[1], zc], r, label, color)


def room_frames(room: Room) -> dict[str, Placement]:
    """The four interior wall faces of ``room`` as frames (v pointing into the room)."""
    (x0, y0), (x1, y1) = room.interior_lo, room.interior_hi
    w, d = x1 - x0, y1 - y0
    e = np.eye(2)
    return {
        "S": Placement(np.array([x0, y0]), e[0], e[1], w, 0.0, True),
        "N": Placement(np.array([x1, y1]), -e[0], -e[1], w, 0.0, True),
        "W": Placement(np.array([x0, y1]), -e[1], e[0], d, 0.0, True),
        "E": Placement(np.array([x1, y0]), e[1], -e[0], d, 0.0, True),
    }


def frame_u(frame: Placement, xy: np.ndarray) -> float:
    return float(np.dot(np.asarray(xy, float) - frame.origin, frame.u))


@dataclass
class Obstacle:
    lo: np.ndarray  # (3,)
    hi: np.ndarray
    name: str


@dataclass
class OpeningInRoom:
    """An opening of the room's walls seen from inside: wall side and u range on it."""

    side: str
    u0: float
    u1: float
    z0: float
    z1: float
    kind: str


@dataclass
class RoomPlacer:
    room: Room
    plan: FloorPlan
    rng: np.random.Generator
    clearance: float = 0.35
    view_clearance: float = 0.55
    cell: float = 0.05
    band: tuple[float, float] = (0.1, 1.8)
    items: list[Obstacle] = field(default_factory=list)
    reserved: list[Obstacle] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.frames = room_frames(self.room)
        self.height = self.plan.height
        self.openings: list[OpeningInRoom] = []
        self.entries: list[np.ndarray] = []
        for wall, op in self.plan.openings_of(self.room.id):
            side = self._side_of(wall)
            f = self.frames[side]
            a = np.zeros(2)
            b = np.zeros(2)
            a[wall.along], b[wall.along] = op.lo, op.hi
            a[1 - wall.along] = b[1 - wall.along] = wall.line
            ua, ub = sorted((frame_u(f, a), frame_u(f, b)))
            self.openings.append(OpeningInRoom(side, ua, ub, op.z0, op.z1, op.kind))
            if op.kind == "window":
                self.reserve(f.child(ua - 0.05, 0.0, ub - ua + 0.1, 0.35), op.z0, op.z1, "window")
            else:
                depth = 1.1 if op.kind == "entrance" else 1.0
                self.reserve(f.child(ua - 0.15, 0.0, ub - ua + 0.3, depth), 0.0, self.height,
                             op.kind)
                self.entries.append(f.to_world((ua + ub) / 2, 0.5))
        self._lo = self.room.interior_lo
        self._hi = self.room.interior_hi
        shape = np.ceil((self._hi - self._lo) / self.cell).astype(int)
        self._shape = (int(shape[0]), int(shape[1]))
        self._base = np.zeros(self._shape, bool)

    def _side_of(self, wall) -> str:
        positive = wall.rooms[1] == self.room.id
        if wall.along == 0:
            return "S" if positive else "N"
        return "W" if positive else "E"

    # -- bookkeeping --------------------------------------------------------------------
    def reserve(self, pl: Placement, z0: float, z1: float, name: str) -> None:
        lo, hi = pl.aabb(z0, z1)
        self.reserved.append(Obstacle(lo, hi, name))

    def add(self, pl: Placement, z0: float, z1: float, name: str) -> None:
        lo, hi = pl.aabb(z0, z1)
        self.items.append(Obstacle(lo, hi, name))

    def fits(self, lo: np.ndarray, hi: np.ndarray, margin: float = 0.02,
             ignore: Iterable[str] = ()) -> bool:
        """Inside the room and clear of items and reserved zones (3D boxes, ``margin``)."""
        if np.any(lo[:2] < self._lo - EPS) or np.any(hi[:2] > self._hi + EPS):
            return False
        if hi[2] > self.height - 0.02 + EPS:
            return False
        ignore = set(ignore)
        for ob in (*self.items, *self.reserved):
            if ob.name in ignore:
                continue
            if np.all(lo < ob.hi + margin) and np.all(hi > ob.lo - margin):
                return False
        return True

    def _grid_mask(self, obstacles: Iterable[Obstacle]) -> np.ndarray:
        mask = self._base.copy()
        for ob in obstacles:
            if ob.hi[2] < self.band[0] or ob.lo[2] > self.band[1]:
                continue
            i0, j0 = np.floor((ob.lo[:2] - self._lo) / self.cell).astype(int)
            i1, j1 = np.ceil((ob.hi[:2] - self._lo) / self.cell).astype(int)
            mask[max(i0, 0):max(i1, 0), max(j0, 0):max(j1, 0)] = True
        return mask

    def free_space(self, extra: Iterable[Obstacle] = ()) -> tuple[np.ndarray, np.ndarray]:
        """(clearance in metres per cell, free mask) of the room with its items (+ extra)."""
        occ = np.pad(self._grid_mask([*self.items, *extra]), 1, constant_values=True)
        dist = ndimage.distance_transform_edt(~occ)[1:-1, 1:-1] * self.cell
        return dist, dist >= self.clearance + self.cell

    def _cell_of(self, xy: np.ndarray) -> tuple[int, int]:
        ij = np.floor((np.asarray(xy) - self._lo) / self.cell).astype(int)
        ij = np.clip(ij, 0, np.array(self._shape) - 1)
        return int(ij[0]), int(ij[1])

    def passable(self, extra: Iterable[Obstacle] = ()) -> bool:
        """All entries connected through free cells, with a look-around spot among them."""
        dist, free = self.free_space(extra)
        labels, _ = ndimage.label(free, structure=np.ones((3, 3), bool))
        if self.entries:
            ids = {int(labels[self._cell_of(e)]) for e in self.entries}
            if 0 in ids or len(ids) != 1:
                return False
            comp = labels == ids.pop()
        else:
            comp = free
        return bool(comp.any() and dist[comp].max() >= self.view_clearance)

    def viewpoint(self) -> np.ndarray:
        """Where the robot looks around: the most open cell reachable from the doors, near
        the room centre when several are about as open."""
        dist, free = self.free_space()
        labels, _ = ndimage.label(free, structure=np.ones((3, 3), bool))
        ids = {int(labels[self._cell_of(e)]) for e in self.entries} - {0}
        comp = np.isin(labels, list(ids)) if ids else free
        if not comp.any():
            return self.room.center.copy()
        ii, jj = np.nonzero(comp)
        xy = self._lo + (np.stack([ii, jj], 1) + 0.5) * self.cell
        d_centre = np.linalg.norm(xy - self.room.center, axis=1)
        score = np.minimum(dist[ii, jj], 1.0) - 0.15 * d_centre
        return xy[int(np.argmax(score))]

    # -- placing ------------------------------------------------------------------------
    def _accept(self, pl: Placement, z0: float, z1: float, name: str, check_passage: bool,
                margin: float, ignore: Iterable[str]) -> bool:
        lo, hi = pl.aabb(z0, z1)
        if not self.fits(lo, hi, margin, ignore):
            return False
        ob = Obstacle(lo, hi, name)
        if check_passage and not self.passable([ob]):
            return False
        self.items.append(ob)
        return True

    def on_wall(self, width: float, depth: float, z0: float, z1: float, name: str, *,
                sides: Iterable[str] | None = None, tries: int = 14, corner: bool = False,
                check_passage: bool = True, margin: float = 0.02,
                ignore: Iterable[str] = ()) -> Placement | None:
        """Back against a wall (sides in order, default random), corners tried first."""
        order = list(sides) if sides is not None else list(self.rng.permutation(list("SENW")))
        for side in order:
            f = self.frames[side]
            span = f.width - width
            if span < 0:
                continue
            cands = [0.0, span] + ([] if corner else list(self.rng.uniform(0, span, tries)))
            for u0 in cands:
                pl = f.child(float(u0), 0.0, width, depth, against_wall=True)
                if self._accept(pl, z0, z1, name, check_passage, margin, ignore):
                    return pl
        return None

    def free_standing(self, width: float, depth: float, z0: float, z1: float, name: str, *,
                      near: np.ndarray | None = None, spread: float = 1.0, tries: int = 40,
                      margin: float = 0.05) -> Placement | None:
        """Anywhere in the room (turned by 0 or 90 degrees), around ``near`` if given."""
        e = np.eye(2)
        for _ in range(tries):
            turned = bool(self.rng.integers(2))
            u, v = (e[1], -e[0]) if turned else (e[0], e[1])
            ext = np.abs(u) * width + np.abs(v) * depth
            if near is None:
                lo = self._lo + ext / 2 + 0.3
                hi = self._hi - ext / 2 - 0.3
                if np.any(hi < lo):
                    continue
                centre = self.rng.uniform(lo, hi)
            else:
                centre = np.asarray(near, float) + self.rng.uniform(-spread, spread, 2)
            origin = centre - (u * width + v * depth) / 2
            pl = Placement(origin, u, v, width, depth, False)
            if self._accept(pl, z0, z1, name, True, margin, ()):
                return pl
        return None

    def at(self, pl: Placement, z0: float, z1: float, name: str, *, margin: float = 0.02,
           ignore: Iterable[str] = (), check_passage: bool = True) -> bool:
        """Accept ``pl`` exactly where it is (chairs around a table, a towel by the tub)."""
        return self._accept(pl, z0, z1, name, check_passage, margin, ignore)

    def wall_openings(self, side: str) -> list[OpeningInRoom]:
        return [o for o in self.openings if o.side == side]

