"""The Matterport3D ``mpcat40`` label vocabulary and the natural text given to text encoders.

``MPCAT40[i]`` is the name of mpcat40 index ``i`` as in Matterport3D's ``mpcat40.tsv``
(index 0 is ``void``, 41 is ``unlabeled``; the 40 object/stuff classes are 1..40). Names in
the file use underscores (``tv_monitor``); text encoders get the natural form
(``"tv monitor"``), which is also what prepared datasets store as ``labels/names`` so that a
query by name ("tv monitor") finds the class.
"""

from __future__ import annotations

MPCAT40: tuple[str, ...] = (
    "void", "wall", "floor", "chair", "door", "table", "picture", "cabinet", "cushion",
    "window", "sofa", "bed", "curtain", "chest_of_drawers", "plant", "sink", "stairs",
    "ceiling", "toilet", "stool", "towel", "mirror", "tv_monitor", "shower", "column",
    "bathtub", "counter", "fireplace", "lighting", "beam", "railing", "shelving", "blinds",
    "gym_equipment", "seating", "board_panel", "furniture", "appliances", "clothes",
    "objects", "misc", "unlabeled",
)
"""mpcat40 names by index (0 = void, 1..40 the classes, 41 = unlabeled)."""

MPCAT40_INDEX: dict[str, int] = {name: i for i, name in enumerate(MPCAT40)}

#: mpcat40 indices that mean "no label" (never a class of a prepared dataset)
MPCAT40_UNLABELLED: frozenset[int] = frozenset({0, 41})


def natural_name(name: str) -> str:
    """The text a label is given to a text encoder as: ``"tv_monitor"`` -> ``"tv monitor"``.

    Underscores and hyphens become spaces, runs of spaces collapse, case is kept.
    """
    return " ".join(name.replace("_", " ").replace("-", " ").split())


def natural_names(names: list[str] | tuple[str, ...]) -> list[str]:
    return [natural_name(n) for n in names]


def mpcat40_index(name: str) -> int:
    """mpcat40 index of a name given in either form (``"tv_monitor"`` or ``"tv monitor"``)."""
    key = "_".join(natural_name(name).split(" ")).lower()
    try:
        return MPCAT40_INDEX[key]
    except KeyError:
        raise KeyError(f"{name!r} is not an mpcat40 category") from None
