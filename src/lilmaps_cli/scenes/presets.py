"""The synthetic scenes' floor plans: the fixed presets (``apartment``, ``studio``,
``large-house``, with fixed furnishing seeds) and the random plan of ``random`` /
``random-N`` (see :mod:`.apartment` for what each preset holds)."""

from __future__ import annotations

import numpy as np

from .layout import LayoutSpec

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
