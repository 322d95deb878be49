"""The building shell of a synthetic scene: walls with their door, passage, entrance and
window openings (and what fills them), floors, ceilings and each room's surface colours."""

from __future__ import annotations

import numpy as np

from .furniture import L, Style
from .layout import WALL_T, FloorPlan, Opening, Room, WallSegment
from .primitives import MeshBuilder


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


def build_wall(b: MeshBuilder, w: WallSegment, height: float, colors: dict[int, np.ndarray],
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


def build_floor_ceiling(b: MeshBuilder, room: Room, height: float, floor: np.ndarray,
                         ceiling: np.ndarray) -> None:
    lo, hi = room.interior_lo, room.interior_hi
    b.box([lo[0], lo[1], -0.02], [hi[0], hi[1], 0.0], L["floor"], floor,
          skip=["-x", "+x", "-y", "+y", "-z"])
    b.box([lo[0], lo[1], height], [hi[0], hi[1], height + 0.02], L["ceiling"], ceiling,
          skip=["-x", "+x", "-y", "+y", "+z"])


def room_colors(plan: FloorPlan, style: Style) -> tuple[dict, dict, dict]:
    walls, floors, ceilings = {}, {}, {}
    for r in plan.rooms:
        walls[r.id] = style.color("wall")
        tile = r.kind in ("bathroom", "kitchen")
        floors[r.id] = style.color("floor", 1.45 if tile else 1.0)
        ceilings[r.id] = style.color("ceiling")
    return walls, floors, ceilings
