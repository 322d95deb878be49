"""Trilinear interpolation of corner features as one sparse product.

A point's encoding is ``sum_k weights[k] * table[rows[k]]`` over its corners (8 per level,
every level stacked). Written as a gather (``index_select``, multiply, sum over k) it moves
K copies of every picked row through memory; as the product ``W @ table`` of a CSR matrix
``W`` (N x R, the K weights of row n at columns ``rows[n]``) it reads each weight and row
once, several times faster on a CPU core for the map's shapes (m = 16 and 96, K = 24), and
cuSPARSE on a GPU. The sum runs over each point's corners in the same order either way;
only float rounding differs from the gather's.

The backward (the gradient for ``table``) stays the scatter ``index_add`` of autograd's
gather backward (deterministic on CPU; the transposed product would write a dense R x m
result for a 384-point batch): :func:`scatter_weighted` is shared with eq. (1)'s
written-out loop, so both paths give the same gradients bit for bit.
"""

from __future__ import annotations

import warnings

import torch

# the CSR layout is labelled beta by torch; the product used here is long-standing
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")


def csr_row_offsets(n: int, k: int, device: torch.device | str) -> torch.Tensor:
    """The CSR row offsets of ``n`` rows of ``k`` entries each (``0, k, 2k, ... nk``): the
    same for every batch of one size, so a loop makes them once."""
    return torch.arange(0, n * k + 1, k, device=device, dtype=torch.int64)


def _csr(rows: torch.Tensor, weights: torch.Tensor, n_cols: int,
         crow: torch.Tensor | None = None) -> torch.Tensor:
    n, k = rows.shape
    if crow is None:
        crow = csr_row_offsets(n, k, rows.device)
    return torch.sparse_csr_tensor(crow, rows.reshape(-1), weights.reshape(-1),
                                   size=(n, n_cols), check_invariants=False)


def weighted_rows_value(table: torch.Tensor, rows: torch.Tensor, weights: torch.Tensor,
                        out: torch.Tensor | None = None, crow: torch.Tensor | None = None
                        ) -> torch.Tensor:
    """(N, m): ``sum_k weights[:, k, None] * table[rows[:, k]]``, no gradient recorded.
    ``rows`` (N, K) int64 in [0, len(table)), ``weights`` (N, K) in ``table``'s dtype.
    ``out`` (N, m) in ``table``'s dtype and ``crow`` (:func:`csr_row_offsets`): written
    there and built from those (a loop over batches of one size)."""
    if rows.shape[0] == 0 or table.shape[0] == 0:
        return torch.zeros((rows.shape[0], table.shape[1]), dtype=table.dtype,
                           device=table.device)
    if table.dtype in (torch.float16, torch.bfloat16):  # no half-precision CSR product:
        return weighted_rows_value(table.float(), rows, weights).to(table.dtype)  # in fp32
    w = weights if weights.dtype == table.dtype else weights.to(table.dtype)
    csr = _csr(rows, w, table.shape[0], crow)
    if out is None:
        return torch.sparse.mm(csr, table.detach())
    return torch.mm(csr, table.detach(), out=out)


def scatter_weighted(grad_out: torch.Tensor, rows: torch.Tensor, weights: torch.Tensor,
                     into: torch.Tensor, work: torch.Tensor | None = None) -> torch.Tensor:
    """The backward of :func:`weighted_rows`: ``into`` (R, m) zeroed, then row
    ``rows[n, k]`` += ``weights[n, k] * grad_out[n]`` (index_add, in order); ``work``
    (N, K, m): where the weighted rows are formed. Returns ``into``."""
    g = torch.mul(grad_out[:, None, :], weights[..., None], out=work)
    return into.zero_().index_add_(0, rows.reshape(-1), g.reshape(-1, grad_out.shape[1]))


class _WeightedRows(torch.autograd.Function):
    @staticmethod
    def forward(ctx, table, rows, weights):  # type: ignore[no-untyped-def]
        ctx.save_for_backward(rows, weights)
        ctx.table_shape = table.shape
        return weighted_rows_value(table, rows, weights)

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[no-untyped-def]
        rows, weights = ctx.saved_tensors
        into = grad_out.new_empty(ctx.table_shape)
        return scatter_weighted(grad_out.contiguous(), rows, weights, into), None, None


def weighted_rows(table: torch.Tensor, rows: torch.Tensor, weights: torch.Tensor,
                  out: torch.Tensor | None = None, crow: torch.Tensor | None = None
                  ) -> torch.Tensor:
    """(N, m): ``sum_k weights[:, k, None] * table[rows[:, k]]`` (trilinear interpolation
    summed over the levels), differentiable in ``table``. Where no gradient is recorded,
    ``out`` and ``crow`` serve as in :func:`weighted_rows_value` (autograd's result is a
    new tensor)."""
    if table.requires_grad and torch.is_grad_enabled():
        return _WeightedRows.apply(table, rows, weights)
    return weighted_rows_value(table, rows, weights, out, crow)
