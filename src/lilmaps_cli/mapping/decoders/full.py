"""The paper's decoder (Section 3.1). Two layers expand the point encoding ``e`` (m) into
the element-wise scaling vector ``s`` (L) of the coarse voxel's F vector; the last layer
maps ``s * F`` to the language feature (D)::

    h = relu(FC1(e));  s = FC2(h);  out = FC3(s * F)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import nn

from ...config import DecoderConfig
from .common import CosineBuffers, cast_buffer, cast_into, cosines_and_grad, relu_backward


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

    def replay_pass(self, e: torch.Tensor, f: torch.Tensor, unit: torch.Tensor,
                    f_index: torch.Tensor | None, grad_from: int, dtype: torch.dtype,
                    grad_scale: torch.Tensor | None, grads: Sequence[torch.Tensor],
                    de: torch.Tensor | None, df: torch.Tensor | None,
                    df_index: torch.Tensor | None) -> ReplayPass:
        """What :meth:`replay_cosine_grads` computes, bound to its inputs and outputs for a
        caller that runs it many times on arrays it updates in place (Algorithm 1's
        iterations): a :class:`ReplayPass`."""
        return ReplayPass(self, e, f, unit, f_index, grad_from, dtype, grad_scale, grads,
                          de, df, df_index)

    @property
    def head(self) -> nn.Linear:
        """The last layer (FC3): frozen in eq. (1), it runs in its Gram form
        (:mod:`...gram`)."""
        return self.fc3

    def body_buffers(self, rows: int, in_dtype: torch.dtype, f_dtype: torch.dtype,
                     device: torch.device | str) -> BodyBuffers:
        """Where :meth:`frozen_body` and :meth:`frozen_body_grads` write for ``rows`` rows
        of ``in_dtype`` encodings and ``f_dtype`` F rows (a loop over batches of one size:
        eq. (1)'s iterations)."""
        dt = self.fc1.weight.dtype
        m, hid, L = self.feature_size, self.fc1.out_features, self.f_size

        def mat(width: int, dtype: torch.dtype = dt) -> torch.Tensor:
            return torch.empty((rows, width), dtype=dtype, device=device)

        return BodyBuffers(cast_buffer((rows, m), in_dtype, dt, device),
                           cast_buffer((rows, L), f_dtype, dt, device), mat(hid), mat(L),
                           mat(L), cast_buffer((rows, L), torch.float32, dt, device), mat(L),
                           mat(hid), mat(hid), mat(m),
                           cast_buffer((rows, m), dt, in_dtype, device),
                           cast_buffer((rows, L), dt, f_dtype, device))

    def frozen_body(self, e: torch.Tensor, f: torch.Tensor, out: BodyBuffers | None = None
                    ) -> tuple[torch.Tensor, tuple]:
        """The decoder up to its last layer with the weights constants (eq. (1)): ``z = s *
        F`` (B, L) in the weights' dtype (a bfloat16 copy computes in bfloat16), and what
        :meth:`frozen_body_grads` needs of the pass; with ``out``
        (:meth:`body_buffers`), the pass and its backward write there (the same
        operations, so the same values, without allocating)."""
        buf = _NO_BUFFERS if out is None else out
        w1, b1, w2, b2 = (t.detach() for t in (self.fc1.weight, self.fc1.bias,
                                               self.fc2.weight, self.fc2.bias))
        fc = cast_into(f.detach(), w1.dtype, buf.f_cast)
        h = torch.addmm(b1, cast_into(e.detach(), w1.dtype, buf.e_cast), w1.t(),
                        out=buf.h).relu_()  # (B, H)
        sv = torch.addmm(b2, h, w2.t(), out=buf.sv)  # (B, L): s
        return torch.mul(sv, fc, out=buf.z), (h, sv, fc, e.dtype, f.dtype, buf)

    def frozen_body_grads(self, saved: tuple, gz: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """The gradients for ``e`` and ``f`` (in their dtypes) of the pass
        :meth:`frozen_body` saved, given ``gz`` = d/dz (B, L; overwritten)."""
        h, sv, fc, e_dtype, f_dtype, buf = saved
        w1, w2 = self.fc1.weight.detach(), self.fc2.weight.detach()
        gzc = cast_into(gz, w1.dtype, buf.gz_cast)
        gf = torch.mul(gzc, sv, out=buf.gf)
        gh = relu_backward(torch.mm(gzc.mul_(fc), w2, out=buf.gh_in), h, buf.gh)  # d/d(FC1 out)
        return (cast_into(torch.mm(gh, w1, out=buf.ge), e_dtype, buf.ge_cast),
                cast_into(gf, f_dtype, buf.gf_cast))


class BodyBuffers(NamedTuple):
    """Where :meth:`FullDecoder.frozen_body` and its backward write (B rows): casts of
    their inputs and outputs to and from the weights' dtype (None where the dtypes agree),
    ``h`` (B, H), ``s`` and ``z = s * F`` (B, L), then d/dz's cast, d/dF, d/dh before and
    after the relu, d/de."""

    e_cast: torch.Tensor | None
    f_cast: torch.Tensor | None
    h: torch.Tensor | None
    sv: torch.Tensor | None
    z: torch.Tensor | None
    gz_cast: torch.Tensor | None
    gf: torch.Tensor | None
    gh_in: torch.Tensor | None
    gh: torch.Tensor | None
    ge: torch.Tensor | None
    ge_cast: torch.Tensor | None
    gf_cast: torch.Tensor | None


_NO_BUFFERS = BodyBuffers(*[None] * len(BodyBuffers._fields))


def build(cfg: DecoderConfig, feature_size: int, out_dim: int) -> FullDecoder:
    return FullDecoder(feature_size, cfg.hidden_size, cfg.f_size, out_dim)


#: rows per block of the replay: the block's (rows, L) arrays stay in the CPU's L2 cache
REPLAY_BLOCK = 512


class _LearningRows(NamedTuple):
    """A block's learning rows (Algorithm 1's new features): views of the block's working
    arrays from its first learning row on, and of the outputs their gradients go to."""

    gz: torch.Tensor  # d/d(s * F)
    sv: torch.Tensor  # s
    gh: torch.Tensor  # d/d(FC1 output)
    gf: torch.Tensor  # d/dF, before it is summed into its F's row
    df_index: torch.Tensor  # the rows of df their F gradients go to
    de: torch.Tensor  # d/de


class _Block(NamedTuple):
    """One block of a :class:`ReplayPass`'s rows: views of its inputs, outputs and working
    arrays, taken once. ``learn`` (the block's learning rows' views) is None when none of
    its rows learns."""

    first: bool
    e: torch.Tensor
    unit: torch.Tensor
    f: torch.Tensor | None  # the F rows themselves (no f_index), else gathered into fb
    f_index: torch.Tensor | None
    fb: torch.Tensor
    h: torch.Tensor
    sv: torch.Tensor
    z: torch.Tensor
    pred: torch.Tensor
    cosine: CosineBuffers
    gz: torch.Tensor
    gh_in: torch.Tensor
    gh: torch.Tensor
    learn: _LearningRows | None


class ReplayPass:
    """``sum_k cos(FC3(FC2(relu(FC1(e_k))) * F_k), unit_k)`` and its gradient, forward and
    backward written out, for inputs and outputs bound once: Algorithm 1 runs it every
    iteration on the same arrays (updated in place between runs), so every view, working
    array and cast copy is made once, not per iteration.

    The rows go one block of :data:`REPLAY_BLOCK` at a time (each block's arrays stay in
    cache). The products run in ``dtype`` (``e`` and ``f`` given in it); the decoder's
    weights are read through views of their storage taken here (update them in place),
    cast to ``dtype`` at each :meth:`run` where it is not theirs. The cosines and their
    first gradient are in the sums' dtype (float32, or ``unit``'s wider dtype), and so are
    the gradients, which accumulate over the blocks: the weights' into ``grads`` (six
    tensors shaped like the weights; overwritten), the learning rows' (``grad_from`` on)
    encoding gradients into ``de`` (one row each; overwritten) and their F gradients added
    into the rows ``df_index`` of ``df`` (zeroed first). With ``grad_scale`` (a scalar
    tensor) the gradients are those of ``grad_scale * total``, the scale applied to each
    row's first gradient; :meth:`total` stays the plain sum. ``f_index``: row ``k`` uses
    ``f[f_index[k]]`` (gathered block by block: the few distinct F vectors stay in cache),
    else ``f`` holds one row per row."""

    def __init__(self, decoder: FullDecoder, e: torch.Tensor, f: torch.Tensor,
                 unit: torch.Tensor, f_index: torch.Tensor | None, grad_from: int,
                 dtype: torch.dtype, grad_scale: torch.Tensor | None,
                 grads: Sequence[torch.Tensor], de: torch.Tensor | None = None,
                 df: torch.Tensor | None = None, df_index: torch.Tensor | None = None
                 ) -> None:
        rows, dev = e.shape[0], e.device
        self.sums_dtype = torch.promote_types(unit.dtype, torch.float32)
        own = [w.detach() for w in (decoder.fc1.weight, decoder.fc1.bias, decoder.fc2.weight,
                                    decoder.fc2.bias, decoder.fc3.weight, decoder.fc3.bias)]
        self._w: list[torch.Tensor] = []  # the weights as the products read them
        self._casts: list[tuple[torch.Tensor, torch.Tensor]] = []  # (cast, weight)
        for w in own:
            if w.dtype == dtype:
                self._w.append(w)
            else:
                cast = torch.empty_like(w, dtype=dtype)
                self._casts.append((cast, w))
                self._w.append(cast)
        self._wt = [w.t() for w in self._w[::2]]  # FC1, FC2, FC3 transposed
        self._f, self._scale, self._grads, self._df = f, grad_scale, list(grads), df
        self._product_dtype = dtype
        size = min(rows, REPLAY_BLOCK)
        hidden, f_size, out_dim = (decoder.fc1.out_features, decoder.f_size,
                                   decoder.out_dim)

        def work(cols: int, dt: torch.dtype = dtype) -> torch.Tensor:
            return torch.empty((size, cols), dtype=dt, device=dev)
        fb, h, sv, z, pred = (work(f_size), work(hidden), work(f_size), work(f_size),
                              work(out_dim))
        gz, gh_in, gh, gf = work(f_size), work(hidden), work(hidden), work(f_size,
                                                                           self.sums_dtype)
        self._cos = torch.empty(rows, dtype=self.sums_dtype, device=dev)
        cos_work = CosineBuffers.empty(size, out_dim, self.sums_dtype, dev)
        self._blocks = []
        for s in range(0, rows, REPLAY_BLOCK):
            n = min(REPLAY_BLOCK, rows - s)
            g0 = max(grad_from - s, 0)  # first row of the block that learns
            learn = None
            if g0 < n:
                r0, r1 = s + g0 - grad_from, s + n - grad_from  # into de, df_index
                learn = _LearningRows(gz[g0:n], sv[g0:n], gh[g0:n], gf[g0:n],
                                      df_index[r0:r1], de[r0:r1])
            self._blocks.append(_Block(
                s == 0, e[s:s + n], unit[s:s + n], f[s:s + n] if f_index is None else None,
                None if f_index is None else f_index[s:s + n], fb[:n], h[:n], sv[:n],
                z[:n], pred[:n],
                CosineBuffers(*(b[:n] for b in cos_work._replace(cos=self._cos[s:s + n]))),
                gz[:n], gh_in[:n], gh[:n], learn))

    def _mm(self, i: int, first: bool, a: torch.Tensor, b: torch.Tensor) -> None:
        """The weights' gradient ``i`` = (the first block) or += (a later one) ``a @ b``."""
        g = self._grads[i]
        if not first:
            g += a @ b
        elif a.dtype == g.dtype:
            torch.mm(a, b, out=g)
        else:
            g.copy_(a @ b)

    def _sum(self, i: int, first: bool, x: torch.Tensor) -> None:
        """The weights' gradient ``i`` = (first block) or += (a later one) ``x.sum(0)``."""
        g = self._grads[i]
        if first:
            torch.sum(x, 0, dtype=g.dtype, out=g)
        else:
            g += x.sum(0, dtype=g.dtype)

    def run(self) -> None:
        """One forward and backward pass over every row, into the bound outputs."""
        for cast, w in self._casts:
            cast.copy_(w)
        w1, b1, w2, b2, w3, b3 = self._w
        w1t, w2t, w3t = self._wt
        if not self._blocks:  # no rows: no gradient
            for g in self._grads:
                g.zero_()
        if self._df is not None:
            self._df.zero_()
        dtype = self._product_dtype
        for blk in self._blocks:
            fb = blk.f if blk.f_index is None else torch.index_select(self._f, 0, blk.f_index,
                                                                      out=blk.fb)
            h = torch.addmm(b1, blk.e, w1t, out=blk.h).relu_()  # (B, H)
            sv = torch.addmm(b2, h, w2t, out=blk.sv)  # (B, L): s
            z = torch.mul(sv, fb, out=blk.z)  # s * F
            _, gp = cosines_and_grad(torch.addmm(b3, z, w3t, out=blk.pred), blk.unit,
                                     blk.cosine)  # d cos / d FC3(z)
            if self._scale is not None:
                gp.mul_(self._scale)
            gpc = gp.to(dtype)
            self._mm(4, blk.first, gpc.t(), z)
            self._sum(5, blk.first, gp)
            gzs = torch.mm(gpc, w3, out=blk.gz)  # d/d(s * F)
            learn = blk.learn
            if learn is not None:  # d/dF of the learning rows, summed into their F's row
                if dtype == learn.gf.dtype:
                    torch.mul(learn.gz, learn.sv, out=learn.gf)
                else:
                    learn.gf.copy_(learn.gz * learn.sv)
                self._df.index_add_(0, learn.df_index, learn.gf)
            gz = gzs.mul_(fb)  # d/ds
            self._mm(2, blk.first, gz.t(), h)
            self._sum(3, blk.first, gz)
            gh = relu_backward(torch.mm(gz, w2, out=blk.gh_in), h, blk.gh)  # d/d(FC1 output)
            self._mm(0, blk.first, gh.t(), blk.e)
            self._sum(1, blk.first, gh)
            if learn is not None:
                if dtype == learn.de.dtype:
                    torch.mm(learn.gh, w1, out=learn.de)
                else:
                    learn.de.copy_(learn.gh @ w1)

    def total(self) -> torch.Tensor:
        """The last :meth:`run`'s ``sum_k cos``, summed block by block (a scalar)."""
        total = torch.zeros((), dtype=self.sums_dtype, device=self._cos.device)
        for blk in self._blocks:
            total += blk.cosine.cos.sum()
        return total


def replay_cosines_and_grads(decoder: FullDecoder, e: torch.Tensor, f: torch.Tensor,
                             unit: torch.Tensor, dtype: torch.dtype,
                             f_index: torch.Tensor | None, grad_from: int,
                             grad_scale: torch.Tensor | None = None,
                             grads_into: Sequence[torch.Tensor] | None = None
                             ) -> tuple[torch.Tensor, list[torch.Tensor],
                                        torch.Tensor | None, torch.Tensor | None]:
    """One :class:`ReplayPass` with fresh outputs: ``(total, [d/dw1, d/db1, d/dw2, d/db2,
    d/dw3, d/db3], d/de, d/df)``, the last two None when no row learns (``grad_from`` =
    rows) and else shaped like ``e`` and ``f``, nonzero only from row ``grad_from`` on
    (``f``'s rows: those the learning rows use). ``grads_into`` (six tensors shaped like
    the weights, in the sums' dtype; overwritten): the weights' gradients are computed into
    them and they are the returned list. Algorithm 1's loss over every known and new
    feature in one pass (:meth:`FullDecoder.cosine_sum`)."""
    f32 = torch.promote_types(unit.dtype, torch.float32)  # the sums' dtype
    rows, dev = e.shape[0], e.device
    grads = list(grads_into) if grads_into is not None else [
        torch.empty_like(p, dtype=f32) for p in decoder.parameters()]
    de = df = df_index = None
    if grad_from < rows:
        de = torch.zeros(e.shape, dtype=f32, device=dev)  # the replayed rows' stay 0
        df = torch.empty(f.shape, dtype=f32, device=dev)  # the pass zeroes it
        df_index = (f_index if f_index is not None else
                    torch.arange(rows, device=dev))[grad_from:]
    replay = ReplayPass(decoder, e, f, unit, f_index, grad_from, dtype, grad_scale, grads,
                        None if de is None else de[grad_from:], df, df_index)
    replay.run()
    return replay.total(), grads, de, df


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
