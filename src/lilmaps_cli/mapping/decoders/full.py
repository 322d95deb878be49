"""The paper's decoder (Section 3.1). Two layers expand the point encoding ``e`` (m) into
the element-wise scaling vector ``s`` (L) of the coarse voxel's F vector; the last layer
maps ``s * F`` to the language feature (D)::

    h = relu(FC1(e));  s = FC2(h);  out = FC3(s * F)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from ...config import DecoderConfig
from .common import cosines_and_grad


class FullDecoder(nn.Module):
    """h = relu(FC1(e)); s = FC2(h); out = FC3(s * F)."""

    def __init__(self, feature_size: int, hidden_size: int, f_size: int, out_dim: int) -> None:
        super().__init__()
        self.feature_size, self.f_size, self.out_dim = feature_size, f_size, out_dim
        self.fc1 = nn.Linear(feature_size, hidden_size)
        self.fc2 = nn.Linear(hidden_size, f_size)
        self.fc3 = nn.Linear(f_size, out_dim)

    def forward(self, e: torch.Tensor, f: torch.Tensor | None = None) -> torch.Tensor:
        assert f is not None, "the full decoder needs F vectors"
        s = self.fc2(torch.relu(self.fc1(e)))
        return self.fc3(s * f)

    def cosine_sum(self, e: torch.Tensor, f: torch.Tensor, unit: torch.Tensor,
                   dtype: torch.dtype = torch.float32, f_index: torch.Tensor | None = None,
                   grad_from: int | None = None) -> torch.Tensor:
        """``cosine_similarity(self(e, f), unit).sum()`` for unit rows ``unit`` (constants),
        computed in ``dtype`` (``e`` and ``f`` given in it), with forward and backward
        written out (:class:`_CosineSumReplay`). With ``f_index``, ``f`` is a table of F
        vectors and row ``k`` uses ``f[f_index[k]]`` (gathered block by block: the few
        distinct F vectors stay in cache).

        The weights get their gradients. ``e`` and ``f`` get theirs only from the rows
        ``grad_from`` on, the rows that learn (Algorithm 1's new features): the rows
        before them are replayed constants. With ``grad_from=None``, ``e`` and ``f`` are
        constants."""
        return _CosineSumReplay.apply(self.fc1.weight, self.fc1.bias, self.fc2.weight,
                                      self.fc2.bias, self.fc3.weight, self.fc3.bias, e, f,
                                      unit, dtype, f_index,
                                      e.shape[0] if grad_from is None else grad_from, self)

    def replay_cosine_grads(self, e: torch.Tensor, f: torch.Tensor, unit: torch.Tensor,
                            dtype: torch.dtype, f_index: torch.Tensor | None, grad_from: int,
                            grad_scale: torch.Tensor | None = None,
                            grads_into: Sequence[torch.Tensor] | None = None
                            ) -> tuple[torch.Tensor, list[torch.Tensor],
                                       torch.Tensor | None, torch.Tensor | None]:
        """What :meth:`cosine_sum` computes, without autograd: ``(value, the weights'
        gradients in parameter order, d/de, d/df)``, those of ``grad_scale * value``
        when given, the weights' gradients written into ``grads_into`` when given
        (:func:`replay_cosines_and_grads`), for a caller that carries the gradients on
        itself (Algorithm 1's loop)."""
        return replay_cosines_and_grads(self, e, f, unit, dtype, f_index, grad_from,
                                        grad_scale, grads_into)

    @property
    def head(self) -> nn.Linear:
        """The last layer (FC3): frozen in eq. (1), it runs in its Gram form
        (:mod:`...gram`)."""
        return self.fc3

    def frozen_body(self, e: torch.Tensor, f: torch.Tensor
                    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """The decoder up to its last layer with the weights constants (eq. (1)): ``z = s *
        F`` (B, L) in the weights' dtype (a bfloat16 copy computes in bfloat16), and what
        :meth:`frozen_body_grads` needs of the pass."""
        w1, b1, w2, b2 = (t.detach() for t in (self.fc1.weight, self.fc1.bias,
                                               self.fc2.weight, self.fc2.bias))
        fc = f.detach().to(w1.dtype)
        h = torch.addmm(b1, e.detach().to(w1.dtype), w1.t()).relu_()  # (B, H)
        sv = torch.addmm(b2, h, w2.t())  # (B, L): s
        return sv * fc, (h, sv, fc, e.dtype, f.dtype)

    def frozen_body_grads(self, saved: tuple[torch.Tensor, ...], gz: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """The gradients for ``e`` and ``f`` (in their dtypes) of the pass
        :meth:`frozen_body` saved, given ``gz`` = d/dz (B, L)."""
        h, sv, fc, e_dtype, f_dtype = saved
        w1, w2 = self.fc1.weight.detach(), self.fc2.weight.detach()
        gzc = gz.to(w1.dtype)
        gf = gzc * sv
        gh = torch.ops.aten.threshold_backward(gzc.mul_(fc) @ w2, h, 0)  # d/d(FC1 output)
        return (gh @ w1).to(e_dtype), gf.to(f_dtype)


def build(cfg: DecoderConfig, feature_size: int, out_dim: int) -> FullDecoder:
    return FullDecoder(feature_size, cfg.hidden_size, cfg.f_size, out_dim)


#: rows per block of the replay: the block's (rows, L) arrays stay in the CPU's L2 cache
REPLAY_BLOCK = 512


def _block_cosines(w1, b1, w2, b2, w3, b3, e, f, unit, keep_s):  # type: ignore[no-untyped-def]
    """One block of rows through the decoder (weights and inputs in the products' dtype):
    ``h = relu(FC1(e))``, ``s = FC2(h)``, ``z = s * f``, the cosines of ``FC3(z)`` with
    the unit rows ``unit`` and their gradient ``d cos / d FC3(z)``, both in float32 (or
    ``unit``'s wider dtype). ``s`` is returned only with ``keep_s`` (else ``z`` is computed
    in its place)."""
    h = torch.addmm(b1, e, w1.t()).relu_()  # (B, H)
    sv = torch.addmm(b2, h, w2.t())  # (B, L): s
    z = sv * f if keep_s else sv.mul_(f)  # s * F
    cos, gp = cosines_and_grad(torch.addmm(b3, z, w3.t()), unit)
    return h, (sv if keep_s else None), z, cos, gp


def replay_cosines_and_grads(decoder: FullDecoder, e: torch.Tensor, f: torch.Tensor,
                             unit: torch.Tensor, dtype: torch.dtype,
                             f_index: torch.Tensor | None, grad_from: int,
                             grad_scale: torch.Tensor | None = None,
                             grads_into: Sequence[torch.Tensor] | None = None
                             ) -> tuple[torch.Tensor, list[torch.Tensor],
                                        torch.Tensor | None, torch.Tensor | None]:
    """``sum_k cos(FC3(FC2(relu(FC1(e_k))) * F_k), unit_k)`` and its gradient, written out:
    ``(total, [d/dw1, d/db1, d/dw2, d/db2, d/dw3, d/db3], d/de, d/df)``, the last two
    None when no row learns (``grad_from`` = rows) and else nonzero only from row
    ``grad_from`` on (``f``'s rows: those the learning rows use). With ``grad_scale`` (a
    scalar tensor) the gradients are those of ``grad_scale * total`` (the scale applied to
    each row's first gradient, before the products: no extra pass over the weights'
    gradients); ``total`` stays the plain sum. The rows go through
    forward and backward one block of :data:`REPLAY_BLOCK` at a time (each block's arrays
    stay in cache and are updated in place), the gradients accumulate in float32 (or
    ``unit``'s wider dtype) over the blocks, the products run in ``dtype``, the cosines
    and their first gradient in float32. Algorithm 1's loss over every known and new
    feature in one pass (:meth:`FullDecoder.cosine_sum`). ``grads_into`` (six tensors
    shaped like the weights, in the sums' dtype; overwritten): the weights' gradients are
    computed into them (the first block's products with ``out=``, the same values) and
    they are the returned list."""
    f32 = torch.promote_types(unit.dtype, torch.float32)  # the sums' dtype
    weights = (decoder.fc1.weight, decoder.fc1.bias, decoder.fc2.weight, decoder.fc2.bias,
               decoder.fc3.weight, decoder.fc3.bias)
    w1c, b1c, w2c, b2c, w3c, b3c = (w.detach().to(dtype) for w in weights)
    # the weights' gradients: the first block's products, then the later blocks' added
    grads: list[torch.Tensor | None] = [None] * 6

    def acc_mm(i: int, a: torch.Tensor, b: torch.Tensor) -> None:  # grads[i] (+)= a @ b
        g = grads[i]
        if g is not None:
            g += a @ b
        elif grads_into is None:
            grads[i] = (a @ b).to(f32)
        elif a.dtype == f32:
            grads[i] = torch.mm(a, b, out=grads_into[i])
        else:
            grads[i] = grads_into[i].copy_(a @ b)

    def acc_sum(i: int, x: torch.Tensor) -> None:  # grads[i] (+)= x.sum(0)
        g = grads[i]
        if g is not None:
            g += x.sum(0, dtype=f32)
        elif grads_into is None:
            grads[i] = x.sum(0, dtype=f32)
        else:
            grads[i] = torch.sum(x, 0, dtype=f32, out=grads_into[i])
    rows = e.shape[0]
    de = torch.zeros(e.shape, dtype=f32, device=e.device) if grad_from < rows else None
    df = torch.zeros(f.shape, dtype=f32, device=e.device) if grad_from < rows else None
    total = torch.zeros((), dtype=f32, device=e.device)
    for s in range(0, rows, REPLAY_BLOCK):
        eb, ub = e[s:s + REPLAY_BLOCK], unit[s:s + REPLAY_BLOCK]
        fb = f[s:s + REPLAY_BLOCK] if f_index is None else \
            f.index_select(0, f_index[s:s + REPLAY_BLOCK])
        g0 = max(grad_from - s, 0)  # first row of the block that learns
        learns = g0 < len(eb)
        h, sv, z, cos, gp = _block_cosines(w1c, b1c, w2c, b2c, w3c, b3c, eb, fb, ub,
                                           keep_s=learns)
        total += cos.sum()
        if grad_scale is not None:
            gp.mul_(grad_scale)
        gpc = gp.to(dtype)
        acc_mm(4, gpc.t(), z)
        acc_sum(5, gp)
        gzs = gpc @ w3c  # d/d(s * F)
        if learns:  # d/dF of the learning rows, summed into their F's row
            gf = (gzs[g0:] * sv[g0:]).to(f32)
            if f_index is None:
                df[s + g0:s + len(eb)] += gf
            else:
                df.index_add_(0, f_index[s + g0:s + len(eb)], gf)
        gz = gzs.mul_(fb)  # d/ds
        acc_mm(2, gz.t(), h)
        acc_sum(3, gz)
        gh = torch.ops.aten.threshold_backward(gz @ w2c, h, 0)  # d/d(FC1 output)
        acc_mm(0, gh.t(), eb)
        acc_sum(1, gh)
        if learns:
            de[s + g0:s + len(eb)] = gh[g0:] @ w1c
    if grads_into is not None:
        out = [gi.zero_() if g is None else g for gi, g in zip(grads_into, grads, strict=True)]
    else:
        out = [torch.zeros_like(t, dtype=f32) if g is None else g
               for t, g in zip(weights, grads, strict=True)]
    return total, out, de, df


class _CosineSumReplay(torch.autograd.Function):
    """:func:`replay_cosines_and_grads` as an autograd function: the gradient is computed
    with the value (the output is a scalar; backward only scales it). The same function as
    ``cosine_similarity(forward(e, f), unit).sum()``, where only the weights and the rows
    from ``grad_from`` on learn."""

    @staticmethod
    def forward(ctx, w1, b1, w2, b2, w3, b3, e, f, unit, dtype, f_index, grad_from,  # type: ignore[override]
                decoder):
        total, ctx.grads, de, df = replay_cosines_and_grads(decoder, e, f, unit, dtype,
                                                            f_index, grad_from)
        ctx.inputs = (de, df)
        return total

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        de, df = ctx.inputs
        return (*(g * grad for g in ctx.grads),
                None if de is None else de * grad, None if df is None else df * grad,
                None, None, None, None, None)
