"""Floor plans of the synthetic apartments: rooms, wall segments, doors and windows.

A plan is three rows of axis-aligned rectangular rooms along x: the south row, a hallway
row in the middle and the north row (a "double-loaded corridor", the most common apartment
plan). Every room touches the hallway, so each gets a door onto it; a few room pairs are
joined by an open passage; exterior walls get windows and the hallway an entrance door.

Walls are described on their centre lines (thickness ``WALL_T``); rooms carry both their
centre-line rectangle and their interior (between wall faces). Geometry is built elsewhere
(:mod:`.apartment`); this module is pure 2D bookkeeping.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

WALL_T = 0.12  # wall thickness (m)
DOOR_W = 0.95  # interior door width
DOOR_H = 2.05
PASSAGE_W = 1.4
PASSAGE_H = 2.2
ENTRANCE_W = 1.0

ROOM_NAMES = {
    "living": "living room", "kitchen": "kitchen", "bedroom": "bedroom",
    "bathroom": "bathroom", "hallway": "hallway", "office": "office", "studio": "studio room",
}
#: room kinds joined by an open passage when they share a wall
PASSAGES = {frozenset({"living", "kitchen"})}
#: window (width, sill, top) per room kind, None = no window
WINDOWS: dict[str, tuple[float, float, float] | None] = {
    "living": (1.6, 0.85, 2.15), "bedroom": (1.4, 0.85, 2.15), "kitchen": (1.2, 1.05, 2.15),
    "office": (1.2, 0.85, 2.15), "studio": (1.6, 0.85, 2.15), "bathroom": (0.6, 1.45, 2.05),
    "hallway": (0.8, 0.9, 2.1),
}


@dataclass
class Opening:
    """A hole in a wall: ``lo``..``hi`` along the wall, ``z0``..``z1`` in height."""

    kind: str  # "door" | "passage" | "entrance" | "window"
    lo: float
    hi: float
    z0: float
    z1: float
    rooms: tuple[int, int]  # rooms on the negative / positive side of the wall (-1 outside)


@dataclass
class WallSegment:
    """A straight wall on the centre line ``line`` (y = line if ``along`` == 0, else x),
    from ``lo`` to ``hi`` along it, between ``rooms[0]`` (negative side) and ``rooms[1]``."""

    along: int  # 0: runs along x, 1: runs along y
    line: float
    lo: float
    hi: float
    rooms: tuple[int, int]
    openings: list[Opening] = field(default_factory=list)

    @property
    def length(self) -> float:
        return self.hi - self.lo

    @property
    def exterior(self) -> bool:
        return -1 in self.rooms

    def side_of(self, room_id: int) -> int:
        """-1 if ``room_id`` is on the negative side of the wall, +1 if positive."""
        return -1 if self.rooms[0] == room_id else 1


@dataclass
class Room:
    id: int
    kind: str
    name: str
    lo: np.ndarray  # (2,) centre-line rectangle
    hi: np.ndarray

    @property
    def interior_lo(self) -> np.ndarray:
        return self.lo + WALL_T / 2

    @property
    def interior_hi(self) -> np.ndarray:
        return self.hi - WALL_T / 2

    @property
    def center(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    def contains(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)
        return np.all((xy >= self.interior_lo) & (xy <= self.interior_hi), axis=1)


@dataclass(frozen=True)
class LayoutSpec:
    """Three rows of (room kind, width) from west to east; kind "void" leaves a gap (outside).

    All rows must have the same total width. ``depths`` are the row depths (south, hallway
    row, north) on wall centre lines; ``height`` is the ceiling height.
    """

    rows: tuple[tuple[tuple[str, float], ...], ...]
    depths: tuple[float, float, float]
    height: float = 2.6


@dataclass
class FloorPlan:
    spec: LayoutSpec
    rooms: list[Room]
    walls: list[WallSegment]
    height: float

    def room(self, kind: str) -> Room:
        return next(r for r in self.rooms if r.kind == kind)

    @property
    def bounds(self) -> np.ndarray:
        lo = np.min([r.lo for r in self.rooms], axis=0)
        hi = np.max([r.hi for r in self.rooms], axis=0)
        return np.stack([lo, hi])

    def walls_of(self, room_id: int) -> list[WallSegment]:
        return [w for w in self.walls if room_id in w.rooms]

    def openings_of(self, room_id: int) -> list[tuple[WallSegment, Opening]]:
        return [(w, o) for w in self.walls_of(room_id) for o in w.openings]


def _rooms_from_spec(spec: LayoutSpec) -> list[Room]:
    widths = [sum(w for _, w in row) for row in spec.rows]
    if len(spec.rows) != 3 or len(spec.depths) != 3:
        raise ValueError("a layout has exactly three rows (south, hallway, north)")
    if max(widths) - min(widths) > 1e-6:
        raise ValueError(f"layout rows differ in total width: {widths}")
    rooms: list[Room] = []
    counts: dict[str, int] = {}
    y = 0.0
    for row, depth in zip(spec.rows, spec.depths, strict=True):
        x = 0.0
        for kind, width in row:
            if kind != "void":
                if kind not in ROOM_NAMES:
                    raise ValueError(f"unknown room kind {kind!r}")
                counts[kind] = counts.get(kind, 0) + 1
                name = ROOM_NAMES[kind] + ("" if counts[kind] == 1 else f" {counts[kind]}")
                rooms.append(Room(len(rooms), kind, name, np.array([x, y]),
                                  np.array([x + width, y + depth])))
            x += width
        y += depth
    return rooms


def _neighbour_at(rooms: list[Room], point: np.ndarray) -> int:
    for r in rooms:
        if np.all(point > r.lo) and np.all(point < r.hi):
            return r.id
    return -1


def _wall_segments(rooms: list[Room]) -> list[WallSegment]:
    """Split every room side at the corners of its neighbours; one segment per neighbour."""
    eps = 1e-3
    segments: list[WallSegment] = []
    for r in rooms:
        for along in (0, 1):  # sides running along x (south/north) and along y (west/east)
            across = 1 - along
            for sign in (-1, 1):
                line = r.lo[across] if sign < 0 else r.hi[across]
                lo, hi = r.lo[along], r.hi[along]
                cuts = {lo, hi}
                for o in rooms:
                    if o.id == r.id:
                        continue
                    for c in (o.lo[along], o.hi[along]):
                        if lo < c < hi:
                            cuts.add(float(c))
                cuts_sorted = sorted(cuts)
                pieces: list[tuple[float, float, int]] = []
                for a, b in zip(cuts_sorted[:-1], cuts_sorted[1:], strict=True):
                    probe = np.zeros(2)
                    probe[along] = (a + b) / 2
                    probe[across] = line + sign * eps
                    nb = _neighbour_at(rooms, probe)
                    if pieces and pieces[-1][2] == nb:
                        pieces[-1] = (pieces[-1][0], b, nb)
                    else:
                        pieces.append((a, b, nb))
                for a, b, nb in pieces:
                    if nb != -1 and nb < r.id:
                        continue  # emitted from the other room
                    pair = (nb, r.id) if sign < 0 else (r.id, nb)
                    segments.append(WallSegment(along, float(line), float(a), float(b), pair))
    return segments


def _place_opening(seg: WallSegment, width: float, rng: np.random.Generator,
                   center: bool = False, margin: float = 0.3) -> tuple[float, float] | None:
    margin = margin + WALL_T / 2
    lo, hi = seg.lo + margin, seg.hi - margin - width
    if hi < lo:
        return None
    taken = [(o.lo - 0.3, o.hi + 0.3) for o in seg.openings]
    starts = [(lo + hi) / 2] if center else list(rng.uniform(lo, hi, 16))
    for s in starts:
        if all(s + width <= a or s >= b for a, b in taken):
            return float(s), float(s + width)
    return None


def build_floor_plan(spec: LayoutSpec, rng: np.random.Generator) -> FloorPlan:
    """Rooms, wall segments and their openings (doors, passages, entrance, windows)."""
    rooms = _rooms_from_spec(spec)
    walls = _wall_segments(rooms)
    halls = [r.id for r in rooms if r.kind == "hallway"]
    kind = {r.id: r.kind for r in rooms}
    # a door from every room onto the hallway (on the longest shared wall)
    for r in rooms:
        if r.kind == "hallway":
            continue
        shared = [w for w in walls if r.id in w.rooms and any(h in w.rooms for h in halls)]
        if not shared:
            continue
        seg = max(shared, key=lambda w: w.length)
        span = _place_opening(seg, DOOR_W, rng)
        if span is not None:
            seg.openings.append(Opening("door", *span, 0.0, DOOR_H, seg.rooms))
    # open passages between room pairs that belong together
    for w in walls:
        if -1 in w.rooms:
            continue
        if frozenset({kind[w.rooms[0]], kind[w.rooms[1]]}) in PASSAGES:
            span = _place_opening(w, PASSAGE_W, rng, center=True)
            if span is not None:
                w.openings.append(Opening("passage", *span, 0.0, PASSAGE_H, w.rooms))
    # the entrance: the hallway's west-most exterior wall
    for h in halls:
        ext = [w for w in walls if h in w.rooms and w.exterior]
        if ext:
            seg = min(ext, key=lambda w: (w.along != 1, w.line if w.along == 1 else w.lo))
            span = _place_opening(seg, ENTRANCE_W, rng, center=True, margin=0.15)
            if span is not None:
                seg.openings.append(Opening("entrance", *span, 0.0, DOOR_H, seg.rooms))
    # windows on exterior walls (two on long walls of large rooms): rooms look out of the
    # long facade (walls along x); a room's end wall only gets one if it has no facade, the
    # hallway only on its end walls
    facade = {w.rooms[0] if w.rooms[0] != -1 else w.rooms[1] for w in walls
              if w.exterior and w.along == 0 and w.length >= 1.5}
    for w in walls:
        if not w.exterior:
            continue
        rid = w.rooms[0] if w.rooms[0] != -1 else w.rooms[1]
        win = WINDOWS.get(kind[rid])
        if win is None or any(o.kind == "entrance" for o in w.openings):
            continue
        if kind[rid] == "hallway":
            if w.along == 0:
                continue
        elif w.along == 1 and rid in facade:
            continue
        width, sill, top = win
        n = 2 if (w.length > 4.8 and kind[rid] != "hallway") else 1
        for k in range(n):
            centre = w.lo + w.length * (k + 0.5) / n
            lo, hi = centre - width / 2, centre + width / 2
            if lo < w.lo + 0.35 + WALL_T / 2 or hi > w.hi - 0.35 - WALL_T / 2:
                continue
            w.openings.append(Opening("window", lo, hi, sill, top, w.rooms))
    for w in walls:
        w.openings.sort(key=lambda o: o.lo)
    return FloorPlan(spec, rooms, walls, spec.height)
