"""The evaluation protocol: what a number was computed on, stated with the number.

A :class:`Protocol` names the classes evaluated, those excluded from the class means, the
ignored label, the region, how predictions meet GT points and the seeds (docs/protocol.md
defines every term). ``eval --json`` writes :meth:`Protocol.to_dict` under ``"protocol"``;
the printed tables carry :meth:`Protocol.describe` in their title or caption.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

#: how a lilmaps map (or a baseline's) is scored: decoded at every GT point
DECODED = "decoded at GT points"
#: how an external prediction is scored: each GT point takes its nearest predicted point
NEAREST = "nearest predicted point within d"

#: the default association distance of external predictions (metres): the GT cutoff
DEFAULT_MAX_DISTANCE = 0.05


@dataclass(frozen=True)
class Protocol:
    """One evaluation's protocol (docs/protocol.md).

    ``classes``: the label set predictions are classified over and GT points are scored in;
    ``excluded``: classes left out of every class mean (their GT points still count in A);
    ``ignore_label``: GT points of this label are dropped entirely, like unlabelled ones;
    ``region``: what counts as inside a map (``support`` | ``fine``); ``association``:
    :data:`DECODED` or :data:`NEAREST`; ``max_distance``: metres, for :data:`NEAREST`;
    ``seeds``: the seeds a number averages (the ablation fills it; empty: one run)."""

    classes: tuple[str, ...]
    excluded: tuple[str, ...] = ()
    ignore_label: str | None = None
    region: str = "support"
    association: str = DECODED
    max_distance: float | None = None
    seeds: tuple[int, ...] = field(default_factory=tuple)

    def describe(self) -> str:
        """One line, e.g. ``20 classes (means excl. wall, floor), region support, decoded
        at GT points``."""
        parts = [f"{len(self.classes)} classes"
                 + (f" (means excl. {', '.join(self.excluded)})" if self.excluded else "")]
        if self.ignore_label is not None:
            parts.append(f"ignoring {self.ignore_label}")
        if self.association == NEAREST:
            d = self.max_distance if self.max_distance is not None else DEFAULT_MAX_DISTANCE
            parts.append(f"nearest predicted point within {100 * d:g} cm")
        else:
            parts.append(f"region {self.region}, {self.association}")
        if self.seeds:
            parts.append(f"seeds {','.join(str(s) for s in self.seeds)}")
        return ", ".join(parts)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Protocol:
        """The protocol of a :meth:`to_dict` (e.g. a cell's or an eval JSON's)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
                      if k in cls.__dataclass_fields__})

    def to_dict(self) -> dict[str, Any]:
        return {"classes": list(self.classes), "excluded": list(self.excluded),
                "ignore_label": self.ignore_label, "region": self.region,
                "association": self.association, "max_distance": self.max_distance,
                "seeds": list(self.seeds),
                "means": "over the classes present in the GT, less the excluded; *_all: "
                         "over the label set less the excluded, absent-and-never-predicted "
                         "classes left out"}


def parse_class_list(text: str | None) -> tuple[str, ...]:
    """``"wall, floor,ceiling"`` -> ``("wall", "floor", "ceiling")`` (empty: none)."""
    if not text:
        return ()
    return tuple(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))


def resolve_label(names: Sequence[str], value: str, what: str) -> str:
    """A label given by name or by index into ``names`` -> its name; a :class:`LilmapsError`
    (exit 2) naming ``what`` when it is neither."""
    from ..errors import LilmapsError

    if value in names:
        return value
    if value.strip().lstrip("-").isdigit():
        i = int(value)
        if 0 <= i < len(names):
            return names[i]
        raise LilmapsError(f"{what} {value}: label index out of range 0..{len(names) - 1}")
    raise LilmapsError(f"{what} {value!r} is not a label of the dataset "
                       f"({', '.join(names[:8])}{', ...' if len(names) > 8 else ''})")
