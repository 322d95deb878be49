"""``key=value,...`` option text -> a typed dataclass: the option syntax of spec strings
such as ``simulated:noise=0.2,seed=3`` (per-pixel encoders) and of source options.

A key that is not a field of the dataclass, or a value that does not convert to the
field's type (bool, int, float or str), is a one-line :class:`LilmapsError` naming the spec.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, TypeVar

from .errors import LilmapsError

C = TypeVar("C")


def parse_options(text: str, spec: str, what: str = "encoder") -> dict[str, str]:
    """``"a=1,b=x"`` -> ``{"a": "1", "b": "x"}`` (empty text -> ``{}``); errors name
    ``what`` and ``spec``."""
    out: dict[str, str] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, eq, value = part.partition("=")
        if not eq or not key.strip() or not value.strip():
            raise LilmapsError(f"{what} {spec!r}: option {part!r} is not key=value")
        out[key.strip()] = value.strip()
    return out


def options_to_config(cls: type[C], opts: dict[str, str], spec: str, what: str = "encoder"
                      ) -> C:
    """Build the dataclass ``cls`` from string options, converting each to its field's type;
    an unknown key or a value that does not convert is a clear error."""
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(opts) - set(fields))
    if unknown:
        raise LilmapsError(f"{what} {spec!r}: unknown option(s) {unknown} "
                           f"(known: {', '.join(fields)})")
    kwargs: dict[str, Any] = {}
    for key, raw in opts.items():
        kind = hints[key]
        try:
            if kind is bool:
                if raw.lower() not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                    raise ValueError(raw)
                kwargs[key] = raw.lower() in ("1", "true", "yes", "on")
            elif kind is int:
                kwargs[key] = int(raw)
            elif kind is float:
                kwargs[key] = float(raw)
            else:
                kwargs[key] = raw
        except ValueError:
            raise LilmapsError(f"{what} {spec!r}: option {key}={raw!r} is not "
                               f"{getattr(kind, '__name__', kind)}") from None
    return cls(**kwargs)
