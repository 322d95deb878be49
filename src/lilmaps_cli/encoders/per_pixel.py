"""Per-pixel vision-language encoders behind one small interface (``lilmaps map --input
encoder --encoder SPEC``): a frame in, an ``(h, w, D)`` feature grid out at the encoder's
own resolution, all-zero cells meaning "no feature here" (the ``encoder`` input variant
scales the rows to unit length).

Specs (the registry :data:`PIXEL_ENCODERS`; adding an encoder is a module with a
``from_spec(rest, spec, dataset, seed)`` builder and one ``register`` call here):

- ``simulated[:key=value,...]``: an honest simulation of an LSeg-like encoder built from the
  scene's ground truth, for machines without a real model (:mod:`.simulated`, where the
  keys are documented);
- ``maskclip:ARCH:WEIGHTS[,key=value,...]``: dense CLIP features of the RGB image with an
  open_clip ViT (:mod:`.maskclip`);
- ``features:PATH``: per-pixel features computed elsewhere, read from a lilmaps features
  file (:mod:`.features`; ``lilmaps encode`` writes one from the specs above).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from ..errors import LilmapsError
from ..registry import Ref, Registry, load_ref

if TYPE_CHECKING:  # this module stays light: the CLI reads the registry's names
    import numpy as np

    from ..datasets.store import Dataset, Frame


class PixelEncoder(Protocol):
    name: str
    dim: int

    def encode(self, frame: Frame) -> np.ndarray:
        """(h, w, dim) float32 features of ``frame``; all-zero rows carry no feature."""
        ...


@dataclass(frozen=True)
class PixelEncoderSpec:
    name: str  # the scheme: what comes before the first ':' of a spec
    usage: str  # e.g. "maskclip:ARCH:WEIGHTS[,key=value,...]" (help texts, errors)
    summary: str
    #: ``build(rest: str, spec: str, dataset: Dataset | None, seed: int) -> PixelEncoder``;
    #: ``rest`` is the spec after ``"NAME:"``, ``spec`` the whole spec (for messages)
    build: Ref
    #: ``check(rest, spec, dataset) -> None``: cheap checks run by ``lilmaps map`` before any
    #: work (None: the spec is checked when the encoder is built)
    check: Ref | None = None
    #: the spec after ``"NAME:"`` is a file of features computed elsewhere: ``lilmaps map``
    #: checks it as an input, the ablation computes no features for this encoder
    reads_file: bool = False
    #: raised whenever the encoder's features for the same spec change, so the ablation's
    #: encode cell of an earlier revision (and the ENC cells on it) is computed again, not
    #: reused from an earlier run's folder
    revision: int = 1


PIXEL_ENCODERS: Registry[PixelEncoderSpec] = Registry("per-pixel encoder")
PIXEL_ENCODERS.register(PixelEncoderSpec(
    "simulated", "simulated[:key=value,...]",
    "an LSeg-like encoder simulated from the scene's ground truth",
    build="lilmaps_cli.encoders.simulated:from_spec",
    check="lilmaps_cli.encoders.simulated:check_spec",
    revision=2))  # 2: the default cell follows the image size (80 cells across)
PIXEL_ENCODERS.register(PixelEncoderSpec(
    "maskclip", "maskclip:ARCH:WEIGHTS[,key=value,...]",
    "dense CLIP features of the RGB image (open_clip ViT)",
    build="lilmaps_cli.encoders.maskclip:from_spec"))
PIXEL_ENCODERS.register(PixelEncoderSpec(
    "features", "features:PATH",
    "per-pixel features computed elsewhere (a lilmaps features file, e.g. `lilmaps encode`)",
    build="lilmaps_cli.encoders.features:from_spec",
    check="lilmaps_cli.encoders.features:check_spec", reads_file=True))


def pixel_usages() -> str:
    """Every registered spec form, for help texts: ``"simulated[:key=value,...], ..."``."""
    return ", ".join(e.usage for e in PIXEL_ENCODERS)


def _entry(spec: str) -> tuple[PixelEncoderSpec, str, str]:
    spec = spec.strip()
    scheme, _, rest = spec.partition(":")
    if scheme not in PIXEL_ENCODERS:
        raise LilmapsError(f"unknown per-pixel encoder {spec!r} (expected {pixel_usages()})")
    return PIXEL_ENCODERS.get(scheme), rest, spec


def make_pixel_encoder(spec: str, dataset: Dataset | None, seed: int = 0) -> PixelEncoder:
    """The per-pixel encoder named by ``spec`` for frames of ``dataset``."""
    entry, rest, spec = _entry(spec)
    return load_ref(entry.build)(rest, spec, dataset, seed)


def features_file(spec: str) -> str | None:
    """The file a ``reads_file`` encoder spec reads (``features:PATH`` -> ``"PATH"``, ``""``
    when it names none); None for an encoder that computes its features or an unknown one."""
    scheme, _, rest = spec.strip().partition(":")
    if scheme not in PIXEL_ENCODERS or not PIXEL_ENCODERS.get(scheme).reads_file:
        return None
    return rest.strip()


def encoder_revision(spec: str) -> int:
    """The registered encoder's :attr:`PixelEncoderSpec.revision` (1 for an unknown one)."""
    scheme = spec.strip().partition(":")[0]
    return PIXEL_ENCODERS.get(scheme).revision if scheme in PIXEL_ENCODERS else 1


def check_pixel_encoder(spec: str, dataset: Dataset) -> None:
    """Cheap checks of ``spec`` against ``dataset`` before any work (unknown scheme, and
    the entry's own ``check``)."""
    entry, rest, spec = _entry(spec)
    if entry.check is not None:
        load_ref(entry.check)(rest, spec, dataset)
