"""Furniture recipes: realistic sizes built from boxes, cylinders and blobs, labelled mpcat40.

Each recipe draws one item into a :class:`~.placement.Placement` (u along the item's width,
v from its back to its front, z up from the floor) with a :class:`~.primitives.MeshBuilder`.
Sizes are typical European furniture dimensions (metres). Labels are mpcat40 indices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..labels import MPCAT40_INDEX
from .placement import Placement
from .primitives import MeshBuilder

L = MPCAT40_INDEX
ON = ("-z",)  # skip the bottom of a box standing on something

#: base albedo per mpcat40 name (shaded RGB); every item gets a small random tint
PALETTE: dict[str, tuple[int, int, int]] = {
    "wall": (226, 221, 211), "floor": (150, 111, 76), "ceiling": (244, 244, 240),
    "door": (172, 124, 84), "window": (168, 199, 224), "bed": (124, 94, 72),
    "cushion": (196, 84, 82), "cabinet": (186, 151, 112), "lighting": (250, 236, 182),
    "chest_of_drawers": (138, 100, 70), "curtain": (112, 122, 170), "picture": (204, 162, 64),
    "plant": (62, 140, 62), "sofa": (92, 102, 132), "table": (162, 122, 82),
    "tv_monitor": (32, 32, 38), "chair": (128, 90, 60), "shelving": (202, 182, 150),
    "objects": (190, 72, 142), "counter": (212, 210, 200), "appliances": (222, 226, 232),
    "sink": (238, 240, 244), "stool": (102, 72, 52), "blinds": (236, 230, 214),
    "bathtub": (250, 250, 252), "toilet": (244, 245, 250), "mirror": (198, 214, 226),
    "towel": (62, 152, 192), "clothes": (82, 62, 112), "seating": (150, 112, 80),
    "fireplace": (132, 72, 62), "shower": (188, 220, 230), "gym_equipment": (60, 62, 72),
}


@dataclass
class Style:
    """Colours: the palette tinted per item by the scene's random generator."""

    rng: np.random.Generator
    jitter: float = 0.12

    def color(self, name: str, scale: float = 1.0) -> np.ndarray:
        base = np.asarray(PALETTE[name], float) * scale
        return np.clip(base * (1.0 + self.rng.uniform(-self.jitter, self.jitter, 3)), 0, 255)

    def random_color(self) -> np.ndarray:
        return self.rng.uniform(40, 230, 3)


# -- small things ------------------------------------------------------------------------------

def scatter_objects(pl: Placement, b: MeshBuilder, s: Style, u0: float, u1: float, v0: float,
                    v1: float, z: float, n: int, max_h: float = 0.3) -> None:
    """``n`` small objects (boxes, cups, bottles, vases) on the surface u0..u1 x v0..v1 at z."""
    if n <= 0 or u1 - u0 < 0.08 or v1 - v0 < 0.08:
        return
    slots = np.linspace(u0, u1, n + 1)
    for a, c in zip(slots[:-1], slots[1:], strict=True):
        room_u = c - a
        if room_u < 0.07:
            continue
        kind = s.rng.integers(3)
        h = float(s.rng.uniform(min(0.06, max_h / 2), max_h))
        col = s.random_color()
        vc = float(s.rng.uniform(v0 + 0.05, max(v0 + 0.05, v1 - 0.05)))
        uc = (a + c) / 2
        if kind == 0:  # a box / a stack of books
            w = min(room_u * 0.8, float(s.rng.uniform(0.08, 0.25)))
            d = min(v1 - v0, float(s.rng.uniform(0.06, 0.2)))
            pl.box(b, uc - w / 2, uc + w / 2, vc - d / 2, vc + d / 2, z, z + h, L["objects"], col,
                   skip=ON)
        elif kind == 1:  # a cup, a bottle, a vase
            r = min(room_u * 0.4, (v1 - v0) * 0.4, float(s.rng.uniform(0.03, 0.08)))
            pl.cylinder(b, uc, vc, r, z, z + h, L["objects"], col, sections=10, bottom=False)
        else:  # a bowl / a ball
            r = min(room_u * 0.4, (v1 - v0) * 0.4, float(s.rng.uniform(0.04, 0.1)))
            pl.blob(b, uc, vc, z + r * 0.6, (r, r, r * 0.6), L["objects"], col)


def books(pl: Placement, b: MeshBuilder, s: Style, u0: float, u1: float, v0: float, v1: float,
          z: float, max_h: float) -> None:
    """Blocks of books (objects) along a shelf, with gaps."""
    u = u0 + float(s.rng.uniform(0.0, 0.08))
    while u < u1 - 0.1:
        w = min(float(s.rng.uniform(0.1, 0.32)), u1 - u)
        h = float(s.rng.uniform(0.5, 0.9)) * max_h
        d = float(s.rng.uniform(0.6, 0.95)) * (v1 - v0)
        pl.box(b, u, u + w, v0, v0 + d, z, z + h, L["objects"], s.random_color(), skip=ON)
        u += w + float(s.rng.uniform(0.04, 0.2))


# -- bedroom -------------------------------------------------------------------------------------

def bed(pl: Placement, b: MeshBuilder, s: Style) -> None:
    w, d = pl.width, pl.depth
    frame = s.color("bed")
    pl.box(b, 0.0, w, 0.0, 0.07, 0, 1.05, L["bed"], frame)  # headboard
    pl.box(b, 0.0, w, 0.07, d, 0, 0.3, L["bed"], frame, skip=("+z", "-v"))  # base
    pl.box(b, 0.0, w, 0.07, d, 0.3, 0.55, L["bed"], s.color("bed", 1.8), skip=("-z", "-v"))
    n = 2 if w > 1.2 else 1
    pw = (w - 0.2) / n - 0.06
    for i in range(n):
        a = 0.1 + i * (pw + 0.06)
        pl.box(b, a, a + pw, 0.12, 0.5, 0.55, 0.69, L["cushion"], s.color("cushion"), skip=ON)


def nightstand(pl: Placement, b: MeshBuilder, s: Style, lamp: bool = True) -> None:
    pl.box(b, 0, pl.width, 0, pl.depth - 0.01, 0, 0.55, L["cabinet"], s.color("cabinet"))
    pl.box(b, 0.04, pl.width - 0.04, pl.depth - 0.01, pl.depth, 0.3, 0.5, L["cabinet"],
           s.color("cabinet", 0.8))
    if lamp:
        uc, vc = pl.width / 2, pl.depth * 0.45
        pl.cylinder(b, uc, vc, 0.06, 0.55, 0.82, L["lighting"], s.color("lighting", 0.7), 10,
                    bottom=False, top=False)
        pl.cylinder(b, uc, vc, 0.15, 0.82, 1.02, L["lighting"], s.color("lighting"), 14)


def wardrobe(pl: Placement, b: MeshBuilder, s: Style, wardrobe_height: float = 2.1) -> None:
    height = wardrobe_height
    col = s.color("cabinet")
    pl.box(b, 0, pl.width, 0, pl.depth - 0.01, 0, height, L["cabinet"], col)
    n = max(2, int(round(pl.width / 0.5)))
    for i in range(n):
        a = pl.width * i / n
        pl.box(b, a + 0.02, a + pl.width / n - 0.02, pl.depth - 0.01, pl.depth, 0.1,
               height - 0.05, L["cabinet"], col * 0.92)


def chest_of_drawers(pl: Placement, b: MeshBuilder, s: Style) -> None:
    h = 0.85
    col = s.color("chest_of_drawers")
    pl.box(b, 0, pl.width, 0, pl.depth - 0.015, 0, h, L["chest_of_drawers"], col)
    for k in range(3):
        z0 = 0.08 + k * 0.255
        pl.box(b, 0.03, pl.width - 0.03, pl.depth - 0.015, pl.depth, z0, z0 + 0.22,
               L["chest_of_drawers"], col * 1.15)
    scatter_objects(pl, b, s, 0.05, pl.width - 0.05, 0.05, pl.depth - 0.05, h, 3)


# -- living room ---------------------------------------------------------------------------------

def sofa(pl: Placement, b: MeshBuilder, s: Style) -> None:
    w, d = pl.width, pl.depth
    col = s.color("sofa")
    pl.box(b, 0.2, w - 0.2, 0.2, d, 0.0, 0.42, L["sofa"], col,
           skip=("+z", "-u", "+u", "-v"))  # base, under the seat cushions
    pl.box(b, 0.0, w, 0.0, 0.2, 0.0, 0.85, L["sofa"], col * 0.92)  # back
    pl.box(b, 0.0, 0.2, 0.2, d, 0.0, 0.62, L["sofa"], col * 0.92, skip=("-v",))  # arms
    pl.box(b, w - 0.2, w, 0.2, d, 0.0, 0.62, L["sofa"], col * 0.92, skip=("-v",))
    seats = 3 if w > 1.8 else 2
    sw = (w - 0.4) / seats
    for i in range(seats):  # seat cushions belong to the sofa
        pl.box(b, 0.2 + i * sw + 0.01, 0.2 + (i + 1) * sw - 0.01, 0.22, d - 0.02, 0.42, 0.52,
               L["sofa"], col * 1.06, skip=ON)
    for a in (0.25, w - 0.25 - 0.42):  # throw pillows are cushions
        pl.box(b, a, a + 0.42, 0.2, 0.34, 0.52, 0.92, L["cushion"], s.color("cushion"),
               skip=("-z", "-v"))


def armchair(pl: Placement, b: MeshBuilder, s: Style) -> None:
    w, d = pl.width, pl.depth
    col = s.color("chair")
    pl.box(b, 0.15, w - 0.15, 0.18, d, 0.0, 0.45, L["chair"], col, skip=("-u", "+u", "-v"))
    pl.box(b, 0.0, w, 0.0, 0.18, 0.0, 0.9, L["chair"], col * 0.9)
    pl.box(b, 0.0, 0.15, 0.18, d, 0.0, 0.62, L["chair"], col * 0.9, skip=("-v",))
    pl.box(b, w - 0.15, w, 0.18, d, 0.0, 0.62, L["chair"], col * 0.9, skip=("-v",))
    pl.box(b, 0.2, w - 0.2, 0.2, 0.32, 0.45, 0.8, L["cushion"], s.color("cushion"), skip=ON)


def table(pl: Placement, b: MeshBuilder, s: Style, height: float = 0.75,
          objects: int = 2, label: str = "table") -> None:
    w, d = pl.width, pl.depth
    col = s.color(label)
    pl.box(b, 0, w, 0, d, height - 0.04, height, L[label], col)
    leg = 0.05
    for uu in (0.04, w - 0.04 - leg):
        for vv in (0.04, d - 0.04 - leg):
            pl.box(b, uu, uu + leg, vv, vv + leg, 0.0, height - 0.04, L[label], col * 0.85,
                   skip=("+z",))
    scatter_objects(pl, b, s, 0.1, w - 0.1, 0.1, d - 0.1, height, objects)


def tv_unit(pl: Placement, b: MeshBuilder, s: Style) -> None:
    w, d = pl.width, pl.depth
    pl.box(b, 0, w, 0, d, 0, 0.5, L["cabinet"], s.color("cabinet", 0.8))
    tw = min(1.25, w - 0.2)
    a = (w - tw) / 2
    pl.box(b, w / 2 - 0.15, w / 2 + 0.15, 0.1, 0.3, 0.5, 0.55, L["tv_monitor"],
           s.color("tv_monitor"), skip=ON)
    pl.box(b, a, a + tw, 0.17, 0.23, 0.55, 0.55 + tw * 9 / 16, L["tv_monitor"], s.color("tv_monitor"))
    scatter_objects(pl, b, s, 0.05, a - 0.02, 0.05, d - 0.05, 0.5, 1, 0.25)


def bookshelf(pl: Placement, b: MeshBuilder, s: Style, height: float = 1.9) -> None:
    w, d = pl.width, pl.depth
    col = s.color("shelving")
    lab = L["shelving"]
    pl.box(b, 0, 0.03, 0, d, 0, height, lab, col)
    pl.box(b, w - 0.03, w, 0, d, 0, height, lab, col)
    pl.box(b, 0.03, w - 0.03, 0, 0.02, 0, height, lab, col * 0.9)
    levels = np.linspace(0.0, height - 0.03, 5)
    for z in levels:
        pl.box(b, 0.03, w - 0.03, 0.02, d, z, z + 0.03, lab, col, skip=("-u", "+u", "-v"))
    for z0, z1 in zip(levels[:-1], levels[1:], strict=True):
        books(pl, b, s, 0.04, w - 0.04, 0.03, d - 0.02, z0 + 0.03, z1 - z0 - 0.06)


def floor_lamp(pl: Placement, b: MeshBuilder, s: Style) -> None:
    uc, vc = pl.width / 2, pl.depth / 2
    col = s.color("lighting")
    pl.cylinder(b, uc, vc, 0.15, 0.0, 0.03, L["lighting"], col * 0.5, 14)
    pl.cylinder(b, uc, vc, 0.015, 0.03, 1.45, L["lighting"], col * 0.5, 8, bottom=False,
                top=False)
    pl.cylinder(b, uc, vc, 0.2, 1.45, 1.75, L["lighting"], col, 16)


def plant(pl: Placement, b: MeshBuilder, s: Style, scale: float = 1.0, z: float = 0.0) -> None:
    uc, vc = pl.width / 2, pl.depth / 2
    r = 0.17 * scale
    pl.cylinder(b, uc, vc, r, z, z + 0.35 * scale, L["plant"], s.color("plant", 1.0) * [2.2, 0.9, 0.8], 12)
    pl.blob(b, uc, vc, z + 0.75 * scale, (0.26 * scale, 0.26 * scale, 0.42 * scale), L["plant"],
            s.color("plant"))


def fireplace(pl: Placement, b: MeshBuilder, s: Style) -> None:
    w, d = pl.width, pl.depth
    col = s.color("fireplace")
    pl.box(b, 0.05, w - 0.05, 0, d - 0.05, 0, 1.0, L["fireplace"], col, skip=("+z",))
    pl.box(b, 0, w, 0, d, 1.0, 1.06, L["fireplace"], col * 1.2)
    pl.box(b, 0.35, w - 0.35, d - 0.05, d - 0.04, 0.1, 0.7, L["fireplace"], col * 0.3)


# -- kitchen -------------------------------------------------------------------------------------

def kitchen_run(pl: Placement, b: MeshBuilder, s: Style, upper: list[tuple[float, float]],
                height: float) -> list[tuple[float, float, float, float, float, float]]:
    """Base cabinets with an oven and a sink, the worktop (counter), a hob, a hood and
    upper cabinets over ``upper`` u ranges (the wall parts without a window).

    Returns the wall-hung boxes (u0, u1, v0, v1, z0, z1) so the caller can register them.
    """
    hung: list[tuple[float, float, float, float, float, float]] = []
    w, d = pl.width, pl.depth
    n = max(3, int(w // 0.6))
    uw = w / n
    oven_i = int(s.rng.integers(0, n))
    sink_i = (oven_i + max(2, n // 2)) % n
    if sink_i == oven_i:
        sink_i = (oven_i + 1) % n
    cab = s.color("cabinet")
    app = s.color("appliances")
    for i in range(n):
        a = i * uw
        if i == oven_i:
            pl.box(b, a, a + uw, 0, d - 0.04, 0, 0.86, L["appliances"], app * 0.75,
                   skip=("+z",))
            pl.box(b, a + 0.05, a + uw - 0.05, d - 0.04, d - 0.02, 0.15, 0.7, L["appliances"], app * 0.35)
        else:
            pl.box(b, a, a + uw, 0, d - 0.04, 0, 0.86, L["cabinet"], cab, skip=("+z",))
            pl.box(b, a + 0.02, a + uw - 0.02, d - 0.04, d - 0.02, 0.1, 0.84, L["cabinet"], cab * 1.08)
    pl.box(b, 0, w, 0, d, 0.86, 0.9, L["counter"], s.color("counter"), skip=("-z",))
    a = sink_i * uw
    pl.box(b, a + 0.08, a + uw - 0.08, 0.12, d - 0.1, 0.9, 0.93, L["sink"], s.color("sink"),
           skip=ON)
    pl.cylinder(b, a + uw / 2, 0.07, 0.018, 0.9, 1.15, L["sink"], s.color("sink", 0.7), 8,
                bottom=False)
    a = oven_i * uw
    pl.box(b, a + 0.03, a + uw - 0.03, 0.05, d - 0.05, 0.9, 0.91, L["appliances"], app * 0.2,
           skip=ON)
    hood = (a, a + uw)
    for u0, u1 in upper:
        # upper cabinets (0.35 deep, 1.45..2.15 m) beside the hood
        for c0, c1 in ((u0, min(u1, hood[0])), (max(u0, hood[1]), u1)):
            if c1 - c0 >= 0.3:
                top = min(2.15, height - 0.1)
                pl.box(b, c0, c1, 0, 0.35, 1.45, top, L["cabinet"], cab)
                hung.append((c0, c1, 0.0, 0.35, 1.45, top))
        if u0 <= hood[0] and hood[1] <= u1:
            pl.box(b, hood[0], hood[1], 0, 0.5, 1.6, 1.85, L["appliances"], app)
            hung.append((hood[0], hood[1], 0.0, 0.5, 1.6, 1.85))
    # a microwave / kettle and small things on the worktop
    free = [i for i in range(n) if i not in (oven_i, sink_i)]
    if free:
        a = free[0] * uw
        pl.box(b, a + 0.05, a + 0.05 + min(0.48, uw - 0.1), 0.05, 0.4, 0.9, 1.18,
               L["appliances"], app, skip=ON)
        for i in free[1:]:
            scatter_objects(pl, b, s, i * uw + 0.05, (i + 1) * uw - 0.05, 0.05, d - 0.15, 0.9, 2)
    return hung


def fridge(pl: Placement, b: MeshBuilder, s: Style) -> None:
    app = s.color("appliances")
    pl.box(b, 0, pl.width, 0, pl.depth - 0.04, 0, 1.85, L["appliances"], app)
    pl.box(b, pl.width - 0.08, pl.width - 0.05, pl.depth - 0.04, pl.depth, 0.95, 1.5,
           L["appliances"], app * 0.5)


def breakfast_bar(pl: Placement, b: MeshBuilder, s: Style) -> None:
    col = s.color("counter")
    pl.box(b, 0, pl.width, 0, pl.depth, 1.0, 1.05, L["counter"], col)
    pl.box(b, 0.05, pl.width - 0.05, 0, 0.06, 0, 1.0, L["counter"], col * 0.85, skip=("+z",))
    scatter_objects(pl, b, s, 0.1, pl.width - 0.1, 0.05, pl.depth - 0.05, 1.05, 2, 0.2)


def stool(pl: Placement, b: MeshBuilder, s: Style, stool_height: float = 0.7) -> None:
    height = stool_height
    uc, vc = pl.width / 2, pl.depth / 2
    col = s.color("stool")
    r = min(pl.width, pl.depth) / 2
    pl.cylinder(b, uc, vc, min(0.19, r), 0.0, 0.04, L["stool"], col * 0.6, 14)
    pl.cylinder(b, uc, vc, 0.025, 0.04, height - 0.05, L["stool"], col * 0.6, 8, bottom=False,
                top=False)
    pl.cylinder(b, uc, vc, min(0.17, r), height - 0.05, height, L["stool"], col, 14)


def chair(pl: Placement, b: MeshBuilder, s: Style) -> None:
    """A dining/office chair: seat 0.44..0.48 m, back at v = 0..0.05 up to 0.92 m."""
    w, d = pl.width, pl.depth
    col = s.color("chair")
    pl.box(b, 0, w, 0, d, 0.44, 0.48, L["chair"], col)
    leg = 0.04
    for uu in (0.02, w - 0.02 - leg):
        for vv in (0.02, d - 0.02 - leg):
            pl.box(b, uu, uu + leg, vv, vv + leg, 0, 0.44, L["chair"], col * 0.8, skip=("+z",))
    pl.box(b, 0.02, w - 0.02, 0.0, 0.05, 0.48, 0.92, L["chair"], col, skip=ON)


def dining_set(placer, pl: Placement, b: MeshBuilder, s: Style, chairs_per_side: int) -> int:
    """Chairs around the table ``pl`` (both long sides), each placed only where it fits."""
    n = 0
    cw, cd = 0.45, 0.45
    table_name = "table"
    for k in range(chairs_per_side):
        uc = pl.width * (k + 0.5) / chairs_per_side
        for flip in (False, True):
            if flip:
                c = Placement(pl.to_world(uc + cw / 2, pl.depth + 0.05 + cd), -pl.u, -pl.v, cw, cd)
            else:
                c = Placement(pl.to_world(uc - cw / 2, -0.05 - cd), pl.u.copy(), pl.v.copy(), cw, cd)
            if placer.at(c, 0.0, 0.92, "chair", ignore=(table_name,), margin=0.01):
                chair(c, b, s)
                n += 1
    return n


# -- bathroom ------------------------------------------------------------------------------------

def bathtub(pl: Placement, b: MeshBuilder, s: Style) -> None:
    w, d = pl.width, pl.depth
    col = s.color("bathtub")
    lab = L["bathtub"]
    rim = 0.08
    pl.box(b, 0, w, 0, d, 0, 0.12, lab, col * 0.97)
    pl.box(b, 0, rim, 0, d, 0.12, 0.56, lab, col, skip=ON)
    pl.box(b, w - rim, w, 0, d, 0.12, 0.56, lab, col, skip=ON)
    pl.box(b, rim, w - rim, 0, rim, 0.12, 0.56, lab, col, skip=("-z", "-u", "+u"))
    pl.box(b, rim, w - rim, d - rim, d, 0.12, 0.56, lab, col, skip=("-z", "-u", "+u"))


def toilet(pl: Placement, b: MeshBuilder, s: Style) -> None:
    col = s.color("toilet")
    lab = L["toilet"]
    w = pl.width
    pl.box(b, 0.02, w - 0.02, 0.0, 0.18, 0.38, 0.8, lab, col)
    pl.box(b, 0.09, w - 0.09, 0.18, 0.6, 0.0, 0.38, lab, col * 0.96, skip=("+z", "-v"))
    pl.box(b, 0.03, w - 0.03, 0.18, pl.depth, 0.38, 0.43, lab, col)


def vanity(pl: Placement, b: MeshBuilder, s: Style) -> None:
    w, d = pl.width, pl.depth
    pl.box(b, 0, w, 0, d, 0, 0.8, L["cabinet"], s.color("cabinet", 1.1))
    pl.box(b, 0.1, w - 0.1, 0.1, d - 0.04, 0.8, 0.95, L["sink"], s.color("sink"), skip=ON)
    pl.cylinder(b, w / 2, 0.05, 0.018, 0.8, 1.05, L["sink"], s.color("sink", 0.7), 8,
                bottom=False)
    scatter_objects(pl, b, s, 0.01, 0.09, 0.1, d - 0.1, 0.8, 1, 0.2)


def washing_machine(pl: Placement, b: MeshBuilder, s: Style) -> None:
    app = s.color("appliances")
    pl.box(b, 0, pl.width, 0, pl.depth - 0.02, 0, 0.85, L["appliances"], app)
    pl.box(b, 0.12, pl.width - 0.12, pl.depth - 0.02, pl.depth, 0.2, 0.56, L["appliances"],
           app * 0.45)


def shower(pl: Placement, b: MeshBuilder, s: Style) -> None:
    w, d = pl.width, pl.depth
    col = s.color("shower")
    pl.box(b, 0, w, 0, d, 0, 0.06, L["shower"], col * 1.1)
    pl.box(b, 0, 0.01, 0.0, d, 0.06, 2.0, L["shower"], col, skip=ON)
    pl.box(b, 0.01, w, d - 0.01, d, 0.06, 2.0, L["shower"], col, skip=("-z", "-u"))
    pl.cylinder(b, w / 2, 0.05, 0.05, 1.9, 1.95, L["shower"], col * 0.6, 10)


# -- wall-mounted --------------------------------------------------------------------------------

def picture(pl: Placement, b: MeshBuilder, s: Style, z0: float, z1: float) -> None:
    pl.box(b, 0, pl.width, 0, pl.depth - 0.005, z0, z1, L["picture"], s.color("picture", 0.6))
    pl.box(b, 0.04, pl.width - 0.04, pl.depth - 0.005, pl.depth, z0 + 0.04, z1 - 0.04,
           L["picture"], s.random_color())


def mirror(pl: Placement, b: MeshBuilder, s: Style, z0: float, z1: float) -> None:
    pl.box(b, 0, pl.width, 0, pl.depth, z0, z1, L["mirror"], s.color("mirror"))


def towels(pl: Placement, b: MeshBuilder, s: Style, n: int) -> None:
    tw = (pl.width - 0.05 * (n + 1)) / n
    for i in range(n):
        a = 0.05 + i * (tw + 0.05)
        pl.box(b, a, a + tw, 0.02, pl.depth, 0.85, 1.45, L["towel"], s.color("towel"))


def coats(pl: Placement, b: MeshBuilder, s: Style, n: int) -> None:
    cw = (pl.width - 0.06 * (n + 1)) / n
    for i in range(n):
        a = 0.06 + i * (cw + 0.06)
        pl.box(b, a, a + cw, 0.03, pl.depth, 0.85, 1.7, L["clothes"], s.color("clothes"))


def bench(pl: Placement, b: MeshBuilder, s: Style) -> None:
    col = s.color("seating")
    w, d = pl.width, pl.depth
    pl.box(b, 0, w, 0, d, 0.4, 0.46, L["seating"], col)
    pl.box(b, 0.03, 0.08, 0.03, d - 0.03, 0, 0.4, L["seating"], col * 0.8, skip=("+z",))
    pl.box(b, w - 0.08, w - 0.03, 0.03, d - 0.03, 0, 0.4, L["seating"], col * 0.8, skip=("+z",))


def treadmill(pl: Placement, b: MeshBuilder, s: Style) -> None:
    col = s.color("gym_equipment")
    w, d = pl.width, pl.depth
    lab = L["gym_equipment"]
    pl.box(b, 0, w, 0.25, d, 0, 0.2, lab, col)
    pl.box(b, 0.05, w - 0.05, 0.3, d - 0.05, 0.2, 0.22, lab, col * 0.5)
    pl.box(b, 0.0, 0.05, 0.1, 0.25, 0, 1.2, lab, col)
    pl.box(b, w - 0.05, w, 0.1, 0.25, 0, 1.2, lab, col)
    pl.box(b, 0.0, w, 0.0, 0.3, 1.2, 1.3, lab, col * 1.3)


def ceiling_light(b: MeshBuilder, s: Style, xy: np.ndarray, height: float) -> None:
    col = s.color("lighting")
    b.cylinder(xy, 0.012, height - 0.12, height, L["lighting"], col * 0.5, 6, caps=(True, False))
    b.cylinder(xy, 0.22, height - 0.27, height - 0.12, L["lighting"], col, 18)
