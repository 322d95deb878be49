"""Named registries: the one place each kind of extension is listed (decoders, dataset
sources, per-pixel encoders, baselines). CLI choices, config validation, map loading and
the ablation's labels all read the registry, so adding one is a new module plus one
``register`` call.

Registry modules stay light (``lilmaps --help`` must not import torch): an entry names its
heavy code as a reference ``"package.module:attribute"``, imported on first use by
:func:`load_ref`; a test or a plugin may hand the callable itself instead.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from typing import Any, Generic, Protocol, TypeVar

from .errors import LilmapsError

#: a callable, or where to import it from: ``"package.module:attribute"``
Ref = str | Callable[..., Any]


class Named(Protocol):
    @property
    def name(self) -> str: ...


E = TypeVar("E", bound=Named)


def load_ref(ref: Ref) -> Callable[..., Any]:
    """The callable ``ref`` names (imported on demand) or ``ref`` itself."""
    if callable(ref):
        return ref
    module, sep, attr = ref.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"reference {ref!r} is not 'package.module:attribute'")
    return getattr(importlib.import_module(module), attr)


class Registry(Generic[E]):
    """Entries of one kind by name, in registration order."""

    def __init__(self, kind: str) -> None:
        self.kind = kind  # "decoder", "source", ...: used in error messages
        self._entries: dict[str, E] = {}

    def register(self, entry: E) -> E:
        """Add ``entry``; a name already taken is an error (no silent override)."""
        if entry.name in self._entries:
            raise ValueError(f"{self.kind} {entry.name!r} is already registered")
        self._entries[entry.name] = entry
        return entry

    def unregister(self, name: str) -> None:
        """Remove ``name`` (tests that register a temporary entry)."""
        del self._entries[name]

    def get(self, name: str) -> E:
        """The entry ``name``; unknown -> ``LilmapsError("unknown decoder 'x' (full, simple)")``."""
        try:
            return self._entries[name]
        except KeyError:
            raise LilmapsError(f"unknown {self.kind} {name!r} ({self.choices()})") from None

    def names(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def choices(self, sep: str = ", ") -> str:
        """The names joined for help texts and messages: ``"full, simple"``."""
        return sep.join(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[E]:
        return iter(list(self._entries.values()))

    def __len__(self) -> int:
        return len(self._entries)
