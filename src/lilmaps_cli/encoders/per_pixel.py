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

from typing import Protocol

import numpy as np

from ..datasets.store import Dataset, Frame
from ..errors import LilmapsError
from ..options import options_to_config, parse_options

PIXEL_SCHEMES = "simulated[:key=value,...], maskclip:ARCH:WEIGHTS"


class PixelEncoder(Protocol):
    name: str
    dim: int

    def encode(self, frame: Frame) -> np.ndarray:
        """(h, w, dim) float32 features of ``frame``; rows are unit length or all zero."""
        ...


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
