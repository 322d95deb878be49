"""Per-pixel vision-language encoders behind one small interface (``lilmaps map --input
encoder --encoder SPEC``): a frame in, an ``(h, w, D)`` feature grid out at the encoder's
own resolution, all-zero cells meaning "no feature here".

Specs:

- ``simulated[:key=value,...]``: an honest simulation of an LSeg-like encoder built from the
  scene's ground truth, for machines without a real model (:mod:`.simulated`, where the
  keys are documented);
- ``maskclip:ARCH:WEIGHTS[,key=value,...]``: dense CLIP features of the RGB image with an
  open_clip ViT (:mod:`.maskclip`).
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Protocol, TypeVar

import numpy as np

from ..datasets.store import Dataset, Frame
from ..errors import LilmapsError

PIXEL_SCHEMES = "simulated[:key=value,...], maskclip:ARCH:WEIGHTS"


class PixelEncoder(Protocol):
    name: str
    dim: int

    def encode(self, frame: Frame) -> np.ndarray:
        """(h, w, dim) float32 features of ``frame``; rows are unit length or all zero."""
        ...


def parse_options(text: str, spec: str) -> dict[str, str]:
    """``"a=1,b=x"`` -> ``{"a": "1", "b": "x"}`` (empty text -> ``{}``)."""
    out: dict[str, str] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, eq, value = part.partition("=")
        if not eq or not key.strip() or not value.strip():
            raise LilmapsError(f"encoder {spec!r}: option {part!r} is not key=value")
        out[key.strip()] = value.strip()
    return out


C = TypeVar("C")


def options_to_config(cls: type[C], opts: dict[str, str], spec: str) -> C:
    """Build the dataclass ``cls`` from string options, converting each to its field's type;
    an unknown key or a value that does not convert is a clear error."""
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(opts) - set(fields))
    if unknown:
        raise LilmapsError(f"encoder {spec!r}: unknown option(s) {unknown} "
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
            raise LilmapsError(f"encoder {spec!r}: option {key}={raw!r} is not "
                               f"{getattr(kind, '__name__', kind)}") from None
    return cls(**kwargs)


def make_pixel_encoder(spec: str, dataset: Dataset, seed: int = 0) -> PixelEncoder:
    """The per-pixel encoder named by ``spec`` for frames of ``dataset``."""
    spec = spec.strip()
    scheme, _, rest = spec.partition(":")
    if scheme == "simulated":
        from .simulated import SimulatedConfig, SimulatedEncoder

        cfg = options_to_config(SimulatedConfig, parse_options(rest, spec), spec)
        return SimulatedEncoder(dataset, cfg, seed=seed)
    if scheme == "maskclip":
        from .maskclip import MaskClipConfig, make_maskclip_encoder

        arch, _, weights_opts = rest.partition(":")
        weights, _, opts = weights_opts.partition(",")
        if not arch or not weights:
            raise LilmapsError(f"encoder {spec!r}: expected maskclip:ARCH:WEIGHTS, "
                               "e.g. maskclip:ViT-B-16:openai")
        cfg = options_to_config(MaskClipConfig, parse_options(opts, spec), spec)
        return make_maskclip_encoder(arch, weights, dataset, cfg)
    raise LilmapsError(f"unknown per-pixel encoder {spec!r} (expected {PIXEL_SCHEMES})")
