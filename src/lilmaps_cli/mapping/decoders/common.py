"""What every language decoder shares: seeded initialisation, construction by kind
(:func:`make_decoder`), freezing, its weights as plain arrays (:func:`decoder_arrays`,
never pickled) for the map file, and the cosine loss's first gradient
(:func:`cosines_and_grad`) for the decoders' written-out backward passes. The decoders themselves are :mod:`.full` and :mod:`.simple`,
listed in :data:`lilmaps_cli.mapping.decoders.DECODERS`.

Weights are initialised from an explicit ``torch.Generator`` (PyTorch's default
Kaiming-uniform bounds) so that a seeded run is reproducible."""

from __future__ import annotations

import math
from typing import NamedTuple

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


class CosineBuffers(NamedTuple):
    """Where :func:`cosines_and_grad` writes, for a caller that runs it on rows of one
    shape many times (Algorithm 1's iterations): ``(B,)`` norms, cosines and two scale
    factors, ``(B, D)`` the targets' scaled rows and the gradient, all in the sums' dtype."""

    norm: torch.Tensor
    cos: torch.Tensor
    inv: torch.Tensor
    scale: torch.Tensor
    unit_scaled: torch.Tensor
    grad: torch.Tensor

    @classmethod
    def empty(cls, rows: int, dim: int, dtype: torch.dtype, device: torch.device | str
              ) -> CosineBuffers:
        """Buffers for ``rows`` rows of ``dim`` values."""
        def vec() -> torch.Tensor:
            return torch.empty(rows, dtype=dtype, device=device)

        def mat() -> torch.Tensor:
            return torch.empty((rows, dim), dtype=dtype, device=device)
        return cls(vec(), vec(), vec(), vec(), mat(), mat())


def cast_into(x: torch.Tensor, dtype: torch.dtype, buf: torch.Tensor | None) -> torch.Tensor:
    """``x.to(dtype)``: ``x`` itself when it has ``dtype``, else written into ``buf`` when
    given (``copy_`` rounds as ``to`` does), else a new tensor."""
    if x.dtype == dtype:
        return x
    return x.to(dtype) if buf is None else buf.copy_(x)


def cast_buffer(shape: tuple[int, ...], have: torch.dtype, want: torch.dtype,
                device: torch.device | str) -> torch.Tensor | None:
    """A ``want``-typed buffer for :func:`cast_into` of a ``have``-typed array, None where
    the cast is none."""
    return None if have == want else torch.empty(shape, dtype=want, device=device)


def relu_backward(grad: torch.Tensor, h: torch.Tensor, out: torch.Tensor | None = None
                  ) -> torch.Tensor:
    """``grad`` through ``h = relu(.)``: zero where ``h`` is (autograd's
    ``threshold_backward``), into ``out`` when given."""
    if out is None:
        return torch.ops.aten.threshold_backward(grad, h, 0)
    return torch.ops.aten.threshold_backward.grad_input(grad, h, 0, grad_input=out)


def cosines_and_grad(p: torch.Tensor, unit: torch.Tensor, out: CosineBuffers | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """``cos(p_k, unit_k)`` for decoder outputs ``p`` (B, D) and unit rows ``unit``, and
    ``d cos / d p = (unit - cos * p / |p|) / |p|``, both in float32 (or ``unit``'s wider
    dtype); ``|p|`` is clamped at 1e-8 as ``F.cosine_similarity`` does. ``out``: computed
    into these buffers (the same operations, so the same values, without allocating)."""
    f32 = torch.promote_types(unit.dtype, torch.float32)
    p = p.to(f32)
    if out is None:
        out = CosineBuffers.empty(p.shape[0], p.shape[1], f32, p.device)
    norm = torch.linalg.vector_norm(p, dim=1, out=out.norm).clamp_min_(1e-8)
    cos = torch.linalg.vecdot(p, unit, out=out.cos).div_(norm)
    inv = torch.reciprocal(norm, out=out.inv)  # 1 / |p|
    scale = torch.neg(inv, out=out.scale).mul_(cos).div_(norm)  # -cos / |p|^2
    grad = torch.addcmul(torch.mul(unit, inv[:, None], out=out.unit_scaled), p, scale[:, None],
                         out=out.grad)
    return cos, grad
