"""The paper's decoder (Section 3.1). Two layers expand the point encoding ``e`` (m) into
the element-wise scaling vector ``s`` (L) of the coarse voxel's F vector; the last layer
maps ``s * F`` to the language feature (D)::

    h = relu(FC1(e));  s = FC2(h);  out = FC3(s * F)
"""

from __future__ import annotations

import torch
from torch import nn

from ...config import DecoderConfig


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
                   dtype: torch.dtype = torch.float32, f_index: torch.Tensor | None = None
                   ) -> torch.Tensor:
        """``cosine_similarity(self(e, f), unit).sum()`` for unit rows ``unit``, with
        gradients for the weights only (``e``, ``f``, ``unit`` are constants: Algorithm 1's
        replayed features), computed in ``dtype`` (``e`` and ``f`` given in it). With
        ``f_index``, ``f`` is a table of F vectors and row ``k`` uses ``f[f_index[k]]``
        (gathered block by block: the few distinct F vectors stay in cache)."""
        return _CosineSumReplay.apply(self.fc1.weight, self.fc1.bias, self.fc2.weight,
                                      self.fc2.bias, self.fc3.weight, self.fc3.bias, e, f,
                                      unit, dtype, f_index)


def build(cfg: DecoderConfig, feature_size: int, out_dim: int) -> FullDecoder:
    return FullDecoder(feature_size, cfg.hidden_size, cfg.f_size, out_dim)


#: rows per block of the replay: the block's (rows, L) arrays stay in the CPU's L2 cache
REPLAY_BLOCK = 512


class _CosineSumReplay(torch.autograd.Function):
    """``sum_k cos(FC3(FC2(relu(FC1(e_k))) * F_k), unit_k)`` and its gradient for the
    weights, written out: the rows go through forward and backward one block of
    :data:`REPLAY_BLOCK` at a time (each block's arrays stay in cache and are updated in
    place), the weight gradients accumulate in float32 over the blocks, the products run in
    ``dtype``, the cosines and their first gradient in float32. The gradient is computed with
    the value (the output is a scalar; backward only scales it). The same function as
    ``cosine_similarity(forward(e, f), unit).sum()``; the hot path of Algorithm 1's replay,
    where ``e``, ``f`` and ``unit`` are constants (replayed features) and only the weights
    learn."""

    @staticmethod
    def forward(ctx, w1, b1, w2, b2, w3, b3, e, f, unit, dtype, f_index):  # type: ignore[override]
        f32 = torch.float32
        w1c, w2c, w3c = (w.detach().to(dtype) for w in (w1, w2, w3))
        b1c, b2c, b3c = (b.detach().to(dtype) for b in (b1, b2, b3))
        grads = [torch.zeros_like(t, dtype=f32) for t in (w1, b1, w2, b2, w3, b3)]
        dw1, db1, dw2, db2, dw3, db3 = grads
        total = torch.zeros((), dtype=f32, device=e.device)
        for s in range(0, e.shape[0], REPLAY_BLOCK):
            eb, ub = e[s:s + REPLAY_BLOCK], unit[s:s + REPLAY_BLOCK]
            fb = f[s:s + REPLAY_BLOCK] if f_index is None else \
                f.index_select(0, f_index[s:s + REPLAY_BLOCK])
            h = torch.addmm(b1c, eb, w1c.t()).relu_()  # (B, H)
            z = torch.addmm(b2c, h, w2c.t()).mul_(fb)  # (B, L): s * F
            p = torch.addmm(b3c, z, w3c.t()).float()  # (B, D)
            norm = torch.linalg.vector_norm(p, dim=1).clamp_min_(1e-8)
            cos = torch.linalg.vecdot(p, ub) / norm
            total += cos.sum()
            a = 1.0 / norm  # d cos / d p = (unit - cos * p / |p|) / |p|
            gp = torch.addcmul(ub * a[:, None], p, (-a * cos / norm)[:, None])
            gpc = gp.to(dtype)
            dw3 += gpc.t() @ z
            db3 += gp.sum(0)
            gz = (gpc @ w3c).mul_(fb)  # d/ds
            dw2 += gz.t() @ h
            db2 += gz.sum(0, dtype=f32)
            gh = torch.ops.aten.threshold_backward(gz @ w2c, h, 0)  # d/d(FC1 output)
            dw1 += gh.t() @ eb
            db1 += gh.sum(0, dtype=f32)
        ctx.grads = grads
        return total

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        return (*(g * grad for g in ctx.grads), None, None, None, None, None)
