"""What every language decoder shares: seeded initialisation, construction by kind
(:func:`make_decoder`), freezing, its weights as plain arrays (:func:`decoder_arrays`,
never pickled) for the map file, and the cosine loss's first gradient
(:func:`cosines_and_grad`) for the decoders' written-out backward passes. The decoders themselves are :mod:`.full` and :mod:`.simple`,
listed in :data:`lilmaps_cli.mapping.decoders.DECODERS`.

Weights are initialised from an explicit ``torch.Generator`` (PyTorch's default
Kaiming-uniform bounds) so that a seeded run is reproducible."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ...config import DecoderConfig
from ...registry import load_ref
from . import DECODERS


def init_linear(layer: nn.Linear, generator: torch.Generator) -> None:
    bound = 1.0 / math.sqrt(layer.in_features)
    with torch.no_grad():
        w = torch.rand(layer.weight.shape, generator=generator) * 2 * bound - bound
        b = torch.rand(layer.bias.shape, generator=generator) * 2 * bound - bound
        layer.weight.copy_(w)
        layer.bias.copy_(b)


#: every decoder is an ``nn.Module`` whose ``forward(e, f=None)`` maps point encodings
#: (N, m) -- and, when its spec ``uses_f``, the coarse voxels' F vectors (N, L) -- to
#: language features (N, D); :func:`make_decoder` sets its ``uses_f`` from the spec
Decoder = nn.Module


def make_decoder(cfg: DecoderConfig, feature_size: int, out_dim: int,
                 generator: torch.Generator) -> Decoder:
    """A freshly initialised decoder of kind ``cfg.kind`` (looked up in
    :data:`~lilmaps_cli.mapping.decoders.DECODERS`) for encodings of size ``feature_size``
    and language features of size ``out_dim``. Every ``nn.Linear`` is initialised from
    ``generator`` in module order."""
    spec = DECODERS.get(cfg.kind)
    dec = load_ref(spec.build)(cfg, feature_size, out_dim)
    dec.uses_f = spec.uses_f
    for layer in dec.modules():
        if isinstance(layer, nn.Linear):
            init_linear(layer, generator)
    return dec


def set_trainable(dec: nn.Module, trainable: bool) -> None:
    for p in dec.parameters():
        p.requires_grad_(trainable)


def decoder_arrays(dec: nn.Module) -> dict[str, np.ndarray]:
    """The decoder's weights as plain float32 arrays (for the map file)."""
    return {k: v.detach().cpu().numpy().astype(np.float32) for k, v in dec.state_dict().items()}


def load_decoder_arrays(dec: nn.Module, arrays: dict[str, np.ndarray]) -> None:
    """Load weights written by :func:`decoder_arrays`; shapes must match exactly."""
    own = dec.state_dict()
    if set(own) != set(arrays):
        raise ValueError(f"decoder weights {sorted(arrays)} do not match {sorted(own)}")
    for k, v in own.items():
        if tuple(v.shape) != tuple(arrays[k].shape):
            raise ValueError(f"decoder weight {k} has shape {arrays[k].shape}, "
                             f"expected {tuple(v.shape)}")
    dec.load_state_dict({k: torch.from_numpy(np.asarray(a, np.float32)) for k, a in arrays.items()})


def decoder_nbytes(dec: nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in dec.parameters())


def cosines_and_grad(p: torch.Tensor, unit: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """``cos(p_k, unit_k)`` for decoder outputs ``p`` (B, D) and unit rows ``unit``, and
    ``d cos / d p = (unit - cos * p / |p|) / |p|``, both in float32 (or ``unit``'s wider
    dtype); ``|p|`` is clamped at 1e-8 as ``F.cosine_similarity`` does."""
    p = p.to(torch.promote_types(unit.dtype, torch.float32))
    norm = torch.linalg.vector_norm(p, dim=1).clamp_min_(1e-8)
    cos = torch.linalg.vecdot(p, unit) / norm
    a = 1.0 / norm
    return cos, torch.addcmul(unit * a[:, None], p, (-a * cos / norm)[:, None])
