"""eq. (1)'s cosines through the frozen decoder's last layer, in its Gram form.

During eq. (1) the decoder is frozen, and its last layer ``y = W z + b`` (``W``: D x L,
from the L-dim input ``z`` to the D-dim language feature) reaches the loss only through
``cos(y, t) = y . t / |y|`` with the point's unit target ``t``. Both terms are functions
of ``z`` in L dimensions::

    y . t = z . (W^T t) + b . t
    |y|^2 = z . (G z + 2 W^T b) + |b|^2,     G = W^T W  (L x L)

    d cos / dz = (W^T t - cos * (G z + W^T b) / |y|) / |y|

So with each target given once per frame as ``(W^T t, b . t)`` (:class:`FrozenHead`'s
:meth:`~FrozenHead.project`), an iteration needs one L x L product (``G z``) for the value
and the gradient together, where the D-dim form needs two L x D products (``W z`` forward,
``d cos / dy`` times ``W`` backward). With the paper's L = D = 512 that halves the last
layer's work, which is nine tenths of the decoder's; the same function to rounding.

The targets mix each point's measurement with the map's prediction ``W z0 + b``
(:mod:`.update`), so their projections follow from the prediction's ``G z0 + W^T b`` and
the projected measurements: :func:`projected_update_targets`. ``|y|^2`` as a quadratic
form loses relative precision only where ``|y|`` is far below ``|W z|`` and ``|b|``
(``W z`` nearly ``-b``), which a trained decoder's outputs are not: they are language
features of unit-scale norm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import nn

from .decoders.common import cast_buffer, cast_into
from .update import unit_update_coefficients


@dataclass(frozen=True)
class FrozenHead:
    """A frozen last layer ``y = W z + b`` in its Gram form (module docstring).

    ``weight`` (D, L) and ``bias`` (D,) are float32 (the targets' projections);
    ``gram`` = W^T W (L, L) and ``wb`` = W^T b (L,) are in the products' dtype
    (``z``'s), ``wb_sums`` and ``bb`` = |b|^2 in the sums' dtype, float32 (:meth:`of`; a
    float64 head computes in float64 throughout)."""

    weight: torch.Tensor
    bias: torch.Tensor
    gram: torch.Tensor
    wb: torch.Tensor
    wb_sums: torch.Tensor
    bb: torch.Tensor

    @classmethod
    def of(cls, layer: nn.Linear, dtype: torch.dtype = torch.float32) -> FrozenHead:
        """The Gram form of ``layer`` (its weights in float32, as the mapper keeps them),
        the products in ``dtype``: ``G`` and ``W^T b`` are formed in float32, then cast."""
        w = layer.weight.detach().float()
        b = layer.bias.detach().float()
        gram = w.t() @ w
        gram = (gram + gram.t()) * 0.5  # symmetric to the last bit: G z is z G
        wb = w.t() @ b
        return cls(w, b, gram.to(dtype).contiguous(), wb.to(dtype), wb, b @ b)

    @property
    def in_features(self) -> int:
        return int(self.weight.shape[1])

    def project(self, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(rows @ W, rows @ b)``: D-dim rows (targets or measurements) as the layer's
        input sees them, (N, L) and (N,), in ``weight``'s dtype."""
        rows = rows.to(self.weight.dtype)
        return rows @ self.weight, torch.mv(rows, self.bias)

    def buffers(self, rows: int, z_dtype: torch.dtype) -> HeadBuffers:
        """Where :meth:`output_stats` and :meth:`cosines_and_grad` write for ``rows`` inputs
        of ``z_dtype`` (a loop over batches of one size: eq. (1)'s iterations)."""
        sums, dev, L = self.bb.dtype, self.gram.device, self.in_features

        def vec() -> torch.Tensor:
            return torch.empty(rows, dtype=sums, device=dev)

        return HeadBuffers(torch.empty((rows, L), dtype=self.gram.dtype, device=dev),
                           cast_buffer((rows, L), self.gram.dtype, sums, dev),
                           cast_buffer((rows, L), z_dtype, sums, dev), vec(), vec(), vec(),
                           vec(), vec(), torch.empty((rows, L), dtype=sums, device=dev))

    def output_stats(self, z: torch.Tensor, out: HeadBuffers | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """For inputs ``z`` (N, L): ``(z, q, z . W^T b, |y|^2)`` with ``z`` itself and
        ``q = G z + W^T b`` = ``W^T y`` in the sums' dtype (the product in ``z``'s; ``z``
        cast once for every later row sum) and ``y = W z + b``; into ``out``
        (:meth:`buffers`) when given (the same operations, so the same values)."""
        buf = _NO_BUFFERS if out is None else out
        sums = self.bb.dtype
        q = cast_into(torch.addmm(self.wb, z, self.gram, out=buf.q), sums, buf.q_cast)
        zf = cast_into(z, sums, buf.z_cast)
        z_wb = torch.mv(zf, self.wb_sums, out=buf.z_wb)
        return zf, q, z_wb, torch.linalg.vecdot(zf, q, out=buf.sq).add_(z_wb).add_(self.bb)

    def cosines_and_grad(self, z: torch.Tensor, v: torch.Tensor, c: torch.Tensor,
                         out: HeadBuffers | None = None
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """``cos(y_k, t_k)`` for ``y = W z + b`` and unit targets given as their
        projections ``v`` = t W (N, L) and ``c`` = t . b (N,), and ``d cos / dz`` (N, L),
        both in the sums' dtype; ``|y|`` is clamped at 1e-8 as ``F.cosine_similarity``
        clamps it. Into ``out`` (:meth:`buffers`) when given."""
        buf = _NO_BUFFERS if out is None else out
        zf, q, _, sq = self.output_stats(z, out)
        norm = sq.clamp_min_(0.0).sqrt_().clamp_min_(1e-8)
        cos = torch.linalg.vecdot(zf, v, out=buf.cos).add_(c).div_(norm)
        a = torch.reciprocal(norm, out=buf.inv)  # 1 / |y|
        scale = torch.neg(a, out=buf.scale).mul_(cos).div_(norm)  # -cos / |y|^2
        grad = torch.mul(v, a[:, None], out=buf.grad)
        return cos, torch.addcmul(grad, q, scale[:, None], out=buf.grad)


class HeadBuffers(NamedTuple):
    """Where :meth:`FrozenHead.output_stats` and :meth:`FrozenHead.cosines_and_grad`
    write (N rows): ``G z + W^T b`` in the products' dtype and its cast to the sums' (None
    where they agree), ``z``'s cast, then (N,) ``z . W^T b``, ``|y|^2``, the cosines,
    ``1 / |y|`` and ``-cos / |y|^2``, and (N, L) the gradient."""

    q: torch.Tensor | None
    q_cast: torch.Tensor | None
    z_cast: torch.Tensor | None
    z_wb: torch.Tensor | None
    sq: torch.Tensor | None
    cos: torch.Tensor | None
    inv: torch.Tensor | None
    scale: torch.Tensor | None
    grad: torch.Tensor | None


_NO_BUFFERS = HeadBuffers(*[None] * len(HeadBuffers._fields))


def projected_update_targets(rule: str, head: FrozenHead, meas_v: torch.Tensor,
                             meas_c: torch.Tensor, meas_sq: torch.Tensor,
                             n_obs: torch.Tensor, z_pred: torch.Tensor | None
                             ) -> tuple[torch.Tensor, torch.Tensor]:
    """eq. (1)'s unit targets (:func:`.update.unit_update_targets`) as ``head`` sees
    them, ``(t W, t . b)``, from the projected measurements ``meas_v`` (N, L), ``meas_c``
    (N,), their squared norms ``meas_sq`` (N,), the observation numbers ``n_obs`` and the
    prediction's layer inputs ``z_pred`` (N, L; None: no prediction). The prediction
    ``y = W z + b`` is never formed: ``W^T y``, ``|y|^2``, ``meas . y`` and ``b . y`` come
    from :meth:`FrozenHead.output_stats` and the projections."""
    if z_pred is None or rule == "none":
        _, inv_m = unit_update_coefficients(rule, None, None, meas_sq, n_obs)
        return meas_v * inv_m[:, None], meas_c * inv_m
    zf, q, z_wb, p_sq = head.output_stats(z_pred)
    dot = torch.linalg.vecdot(zf, meas_v).add_(meas_c)  # meas . y
    ca, cb = unit_update_coefficients(rule, dot, p_sq, meas_sq, n_obs)
    v = torch.addcmul(meas_v * cb[:, None], q, ca[:, None])
    return v, ca * (z_wb + head.bb) + cb * meas_c  # b . y = z . W^T b + |b|^2


def frozen_cosine_grads(decoder: nn.Module, head: FrozenHead, e: torch.Tensor,
                        f: torch.Tensor | None, v: torch.Tensor, c: torch.Tensor,
                        grad_scale: torch.Tensor, body_out: Any = None,
                        head_out: HeadBuffers | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One eq. (1) batch through a frozen decoder that exposes its body
    (``frozen_body`` / ``frozen_body_grads``: both built-in decoders) and its last layer in
    the Gram form ``head``: ``(sum_k cos(decoder(e_k, f_k), t_k), d/de, d/df)`` for the
    unit targets projected as ``v``, ``c`` (:meth:`FrozenHead.project`), the gradients
    those of ``grad_scale`` times the sum (the scale applied before the body's backward
    products). No autograd. ``body_out`` (the decoder's ``body_buffers``) and ``head_out``
    (:meth:`FrozenHead.buffers`): the pass writes there instead of allocating."""
    z, saved = decoder.frozen_body(e, f, out=body_out)
    cos, gz = head.cosines_and_grad(z, v, c, head_out)
    ge, gf = decoder.frozen_body_grads(saved, gz.mul_(grad_scale))
    return cos.sum(), ge, gf


def has_body(decoder: nn.Module) -> bool:
    """Whether eq. (1) can run ``decoder`` through :func:`frozen_cosine_grads`."""
    return all(hasattr(decoder, a) for a in ("head", "frozen_body", "frozen_body_grads"))
