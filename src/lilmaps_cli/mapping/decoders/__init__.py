"""The language decoders (paper Section 3.1 and Table 2) and their registry.

:data:`DECODERS` lists every decoder by name (``lilmaps map --decoder NAME``); each
:class:`DecoderSpec` says whether the decoder reads the coarse voxel's F vector and where
its builder lives. This module is light (no torch): the CLI reads the names from it.
The torch side (construction, freezing, weights as arrays) is :mod:`.common`.

Adding a decoder: a module with ``build(cfg: DecoderConfig, feature_size, out_dim) ->
nn.Module`` (``forward(e, f=None)``) and one ``DECODERS.register(DecoderSpec(...))`` here.
"""

from __future__ import annotations

from dataclasses import dataclass

from ...config import DecoderConfig
from ...registry import Ref, Registry


@dataclass(frozen=True)
class DecoderSpec:
    name: str
    summary: str
    #: the decoder multiplies by the coarse voxel's F vector (L = ``DecoderConfig.f_size``);
    #: the octree then stores one F per coarse voxel and Algorithm 1 learns new ones
    uses_f: bool
    #: ``build(cfg: DecoderConfig, feature_size: int, out_dim: int) -> nn.Module``
    build: Ref
    #: the point encoding has the decoder's own size ``DecoderConfig.simple_feature_size``
    #: instead of the octree's corner feature size
    own_encoding: bool = False


DECODERS: Registry[DecoderSpec] = Registry("decoder")
DECODERS.register(DecoderSpec(
    "full", "the paper's decoder: out = FC3(FC2(relu(FC1(e))) * F)", uses_f=True,
    build="lilmaps_cli.mapping.decoders.full:build"))
DECODERS.register(DecoderSpec(
    "simple", "OpenScene's head on the point encoding only: out = FC2(relu(FC1(e)))",
    uses_f=False, build="lilmaps_cli.mapping.decoders.simple:build", own_encoding=True))


def decoder_spec(cfg: DecoderConfig) -> DecoderSpec:
    """The spec of ``cfg.kind`` (an unknown kind is a one-line :class:`LilmapsError`)."""
    return DECODERS.get(cfg.kind)


def encoding_size(cfg: DecoderConfig, octree_feature_size: int) -> int:
    """m: the octree's corner feature size, or the decoder's own (``simple_feature_size``)."""
    return cfg.simple_feature_size if decoder_spec(cfg).own_encoding else octree_feature_size


def f_size(cfg: DecoderConfig) -> int:
    """L of the F vectors the octree stores: ``cfg.f_size``, or 0 for a decoder without F."""
    return cfg.f_size if decoder_spec(cfg).uses_f else 0
