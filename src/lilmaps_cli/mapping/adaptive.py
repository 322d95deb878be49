"""Adaptive language decoder optimisation: the paper's Algorithm 1 (Section 3.2).

The decoder is only ever trained on a small *memory*: the distinct language features seen
so far (``kFeatures``), one learnable encoding per feature (``Encodings``) and the F vectors
(``FVectors``; the features of one step share one F). When a frame brings features that are
not yet known, new encodings and one new F are initialised and optimised together with the
decoder on *all* known + new features (old encodings and F vectors are replayed, not
optimised), which adds the new features without forgetting the old ones.

``tau`` is a cosine DISTANCE: two features are the same when ``1 - cos < tau``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..vectors import normalize_rows
from .adam import make_adam

# Initial scale of the random encodings of new features (Algorithm 1 line "Random(n, m)").
ENCODING_INIT_STD = 1.0

#: fewest replayed features (known + new) for which ``bf16`` runs Algorithm 1's products in
#: bfloat16. Below it the step stays in float32: a few dozen rows make products too small to
#: gain from bfloat16, and casting the decoder's weights every iteration costs more than they
#: save (the break-even row count on an AVX512-BF16 CPU with the full decoder).
BF16_MIN_ROWS = 64


def _unit_rows(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Rows scaled to unit length (:func:`~lilmaps_cli.vectors.normalize_rows`) as a float32
    CPU tensor (cosines to ~1e-7, far below any useful tau)."""
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else x
    return torch.from_numpy(normalize_rows(a))


#: rows per block of the cosine matrices of Unknown (a 4096 x 4096 block is 64 MB)
_BLOCK = 4096
#: candidates per block of Unique's greedy scan: later candidates are pruned against each
#: block's kept features, so the work is about candidates x (kept + block) products
_UNIQUE_BLOCK = 256
#: odd 64-bit multipliers of the row hash of :func:`_first_of_equal_rows`
_HASH = np.random.default_rng(20250101).integers(1, 2**63, size=4096, dtype=np.uint64) | 1


def _first_of_equal_rows(x: np.ndarray) -> np.ndarray:
    """Indices (ascending) of the first of each group of bitwise-equal rows of ``x``: a
    64-bit hash of each row's bits sorted once (as ``np.unique(x, axis=0)``, which sorts
    whole rows, but much faster), every row then checked equal to its group's first (a
    hash collision falls back to the row sort)."""
    bits = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32)
    if bits.shape[1] > len(_HASH):
        _, first = np.unique(x, axis=0, return_index=True)
        return np.sort(first)
    with np.errstate(over="ignore"):
        key = (bits.astype(np.uint64) * _HASH[:bits.shape[1]]).sum(axis=1, dtype=np.uint64)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    if not np.array_equal(bits, bits[first[inverse.reshape(-1)]]):
        _, first = np.unique(x, axis=0, return_index=True)
    return np.sort(first)


def _greedy_keep(near: np.ndarray) -> list[int]:
    """The greedy scan over one block: row ``i`` is kept unless an earlier kept row ``j``
    has ``near[j, i]``; the loop runs over the kept rows only."""
    alive = np.ones(len(near), bool)
    kept: list[int] = []
    i = 0
    while True:
        rest = np.flatnonzero(alive[i:])
        if not len(rest):
            return kept
        i += int(rest[0])
        kept.append(i)
        alive[i + 1:] &= ~near[i, i + 1:]
        i += 1


def unique_features(features: np.ndarray, tau: float) -> np.ndarray:
    """Algorithm 1 ``Unique``: indices of a greedy subset in which every pair is at cosine
    distance >= ``tau``, scanning the features in order (a feature is kept unless an
    already-kept one lies closer than ``tau``).

    Exact duplicates are removed first (one vectorised pass). The scan then runs over one
    block of candidates at a time: their cosine matrix is one matrix product, the greedy
    pass over it visits the kept rows only, and the candidates of later blocks are pruned
    against each block's kept features in one more product.
    """
    if len(features) == 0:
        return np.zeros(0, np.int64)
    x = _unit_rows(features)
    cand = _first_of_equal_rows(x.numpy())
    kept: list[int] = []
    while len(cand):
        block, cand = cand[:_UNIQUE_BLOCK], cand[_UNIQUE_BLOCK:]
        xb = x[torch.from_numpy(block)]
        near = ((1.0 - xb @ xb.T).clamp_min(0.0) < tau).numpy()  # near[i, j]: j within tau of i
        block_kept = _greedy_keep(near)
        kept.extend(int(block[i]) for i in block_kept)
        if len(cand):
            cand = cand[unknown_mask(x[torch.from_numpy(cand)], xb[block_kept], tau)]
    return np.asarray(kept, np.int64)


def unknown_mask(features: np.ndarray | torch.Tensor, known: np.ndarray | torch.Tensor,
                 tau: float) -> np.ndarray:
    """Algorithm 1 ``Unknown``: (n,) bool, True for features at cosine distance >= ``tau``
    from every known feature (blockwise: memory stays at one block of cosines)."""
    if len(known) == 0 or len(features) == 0:
        return np.ones(len(features), bool)
    x, k = _unit_rows(features), _unit_rows(known)
    best = torch.empty(len(x), dtype=torch.float32)
    for s in range(0, len(x), _BLOCK):
        best[s:s + _BLOCK] = (x[s:s + _BLOCK] @ k.T).amax(dim=1)
    return ((1.0 - best).clamp_min(0.0) >= tau).numpy()  # rounding: never below 0


@dataclass
class AdaptiveMemory:
    """The replay memory of Algorithm 1 (part of the map).

    ``fvectors`` is (J, L) and ``f_index`` (K,) says which F each known feature was learned
    with; both are empty (L = 0) for the simple decoder, which has no F.
    """

    features: torch.Tensor  # (K, D) known language features
    encodings: torch.Tensor  # (K, m)
    fvectors: torch.Tensor  # (J, L)
    f_index: torch.Tensor  # (K,) int64 into fvectors

    @classmethod
    def empty(cls, dim: int, feature_size: int, f_size: int,
              device: torch.device | str = "cpu") -> AdaptiveMemory:
        return cls(torch.zeros((0, dim), device=device),
                   torch.zeros((0, feature_size), device=device),
                   torch.zeros((0, f_size), device=device),
                   torch.zeros(0, dtype=torch.int64, device=device))

    def __len__(self) -> int:
        return int(self.features.shape[0])

    def mean_f(self) -> torch.Tensor | None:
        """Mean of the stored F vectors, (L,), or None when there are none."""
        if self.fvectors.shape[0] == 0:
            return None
        return self.fvectors.mean(dim=0)


@dataclass
class StepResult:
    new_features: int  # features added to the memory (0: no optimisation ran)
    loss: float | None  # final reconstruction loss (negative mean cosine), None if no step
    loss_f: float | None = None  # final F regulariser


def new_features(memory: AdaptiveMemory, in_features: np.ndarray, tau: float) -> np.ndarray:
    """Algorithm 1 lines 1-2: the unique, unknown rows of ``in_features``."""
    feats = np.asarray(in_features, np.float32)
    uniq = feats[unique_features(feats, tau)]
    return uniq[unknown_mask(uniq, memory.features, tau)]


def cosine_loss(target: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """Negative mean cosine similarity (the paper's Loss)."""
    return -F.cosine_similarity(pred, target, dim=-1, eps=1e-8).mean()


class _CosineSum(torch.autograd.Function):
    """``sum_k cos(pred_k, unit_k)`` for unit rows ``unit`` (constants), with its gradient
    written out: ``(unit - cos * pred / |pred|) / |pred|`` per row, two passes over
    ``pred`` instead of the dozen elementwise kernels autograd strings together for
    :func:`torch.nn.functional.cosine_similarity` (the same function for unit targets)."""

    @staticmethod
    def forward(ctx: Any, pred: torch.Tensor, unit: torch.Tensor) -> torch.Tensor:
        norm = torch.linalg.vector_norm(pred, dim=1).clamp_min_(1e-8)
        cos = torch.linalg.vecdot(pred, unit) / norm
        ctx.save_for_backward(pred, unit, norm, cos)
        return cos.sum()

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        pred, unit, norm, cos = ctx.saved_tensors
        a = grad / norm
        return torch.addcmul(unit * a[:, None], pred, (-a * cos / norm)[:, None]), None


def cosine_sum(pred: torch.Tensor, unit: torch.Tensor) -> torch.Tensor:
    """``sum_k cos(pred_k, unit_k)`` for constant unit rows ``unit``, with its gradient
    written out (:class:`_CosineSum`)."""
    return _CosineSum.apply(pred, unit)


def f_regulariser(old_unit: torch.Tensor, fvec: torch.Tensor, perm: torch.Tensor,
                  value: bool = True) -> tuple[torch.Tensor | None, torch.Tensor]:
    """Algorithm 1's ``loss_F`` and its gradient for the step's new F vector, written out:
    ``cosine_loss(all_f, all_f[perm])`` over ``all_f`` = the stored F vectors (their unit
    rows ``old_unit``, (J, L), constants) and ``fvec`` (L,) as the last row, i.e.
    ``-mean_j cos(all_f[perm[j]], all_f[j])``. Only two terms involve ``fvec``: row J's
    own (paired with ``all_f[perm[J]]``) and the row ``j*`` with ``perm[j*] = J``; with
    ``d cos(x, y) / dx = (y / |y| - cos(x, y) x / |x|) / |x|`` the gradient is
    ``-(d_J + d_j*) / (J + 1)``. The same function autograd differentiates through
    :func:`cosine_loss` (to rounding). ``perm`` is a CPU tensor (Algorithm 1 draws it
    there), so the two rows are picked without a pass over the others; the loss itself,
    a pass over every row, only with ``value`` (else None: Algorithm 1 reports the last
    iteration's)."""
    n = old_unit.shape[0] + 1
    order = perm.tolist()
    j_star, partner = order.index(n - 1), order[n - 1]  # perm[j*] = J; perm[J]
    norm = torch.linalg.vector_norm(fvec).clamp_min_(1e-8)
    u_new = fvec / norm
    pair = torch.stack([u_new if j == n - 1 else old_unit[j] for j in (j_star, partner)])
    cos_pair = torch.linalg.vecdot(pair, u_new)  # cos_j*, cos_J
    grad = pair.sub_(cos_pair[:, None] * u_new).sum(0).mul_(-1.0 / n).div_(norm)
    loss = None
    if value:
        u = torch.cat([old_unit, u_new[None]])
        loss = -torch.linalg.vecdot(u.index_select(0, perm.to(u.device)), u).mean()
    return loss, grad


def _replay_rows(decoder: torch.nn.Module, enc: torch.Tensor, f_rows: torch.Tensor | None,
                 bf16: bool) -> torch.Tensor:
    """Decoder output (float32) for encodings ``enc`` with F rows ``f_rows`` (None: the
    simple decoder); with ``bf16`` the decoder's products run in bfloat16 (autocast)."""
    if not bf16:
        return decoder(enc, f_rows)
    with torch.autocast(enc.device.type, dtype=torch.bfloat16):
        out = decoder(enc, f_rows)
    return out.float()


def _fused_iterations(decoder: Any, lr: float, encodings: torch.Tensor,
                      fvec: torch.Tensor, old_enc: torch.Tensor, old_f: torch.Tensor,
                      unit: torch.Tensor, f_index: torch.Tensor, dtype: torch.dtype,
                      iters: int, generator: torch.Generator
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Algorithm 1's iterations with a decoder that computes its replay's gradients itself
    (the full decoder's ``replay_pass``): every known and new feature in one batch (the old
    encodings ``old_enc`` and F vectors ``old_f`` replayed constants), ``loss_F``'s
    gradient written out (:func:`f_regulariser`), every gradient put into the parameters'
    ``.grad``, then Adam's step. No autograd graph is recorded. The values are those of
    autograd's backward of ``loss + loss_F`` to rounding: the loss's scale ``-1 / K``
    multiplies each row's first gradient inside the replay instead of the weights'
    gradients after it, and the encodings' and F's gradients are rounded to ``dtype`` as
    autograd's were (it carried them back through the cast of the inputs). The same random
    draws: one permutation of the F vectors per iteration. Returns the last iteration's
    ``(loss, loss_F)``.

    During the iterations every array lives in place, so an iteration allocates and copies
    nothing of its own: the encodings, old then new, are one (K, m) array, and the F
    vectors, old then new, followed by the decoder's weights, one flat buffer; the
    parameters (the new encodings, F and the weights) are views of these, their gradients
    views of two more buffers, which the replay pass (bound once to them all) computes
    into. Adam (rate ``lr``) steps the two learning tails in one kernel call (Adam is
    elementwise: the same values as per tensor)."""
    k_old, k_all, j_old, f_size = len(old_enc), unit.shape[0], len(old_f), fvec.shape[1]
    weights = list(decoder.parameters())
    enc_all = torch.cat([old_enc, encodings.detach()])
    flat = torch.cat([old_f.reshape(-1), fvec.detach().reshape(-1),
                      *(w.detach().reshape(-1) for w in weights)])
    enc_grad, flat_grad = torch.zeros_like(enc_all), torch.zeros_like(flat)
    encodings.data, encodings.grad = enc_all[k_old:], enc_grad[k_old:]
    offsets = np.cumsum([j_old * f_size, f_size, *(w.numel() for w in weights)]).tolist()
    for p, lo, hi in zip([fvec, *weights], offsets[:-1], offsets[1:], strict=True):
        p.data, p.grad = flat[lo:hi].view_as(p), flat_grad[lo:hi].view_as(p)
    learning = [enc_all.view(-1)[k_old * enc_all.shape[1]:], flat[j_old * f_size:]]
    for p, g in zip(learning, [enc_grad.view(-1)[k_old * enc_all.shape[1]:],
                               flat_grad[j_old * f_size:]], strict=True):
        p.grad = g
    optimizer = make_adam(learning, lr)
    f_all = flat[:(j_old + 1) * f_size].view(j_old + 1, f_size)
    # the replay's inputs: the arrays themselves, or (bfloat16 products) their casts,
    # whose learning rows are refreshed every iteration; then the gradients are rounded
    rounds = dtype != enc_all.dtype
    e_in, f_in = (enc_all.to(dtype), f_all.to(dtype)) if rounds else (enc_all, f_all)
    de = torch.empty_like(encodings) if rounds else encodings.grad
    df = torch.empty_like(fvec) if rounds else fvec.grad
    scale = -(torch.ones((), device=unit.device) / k_all)  # d loss / d cosine sum
    replay = decoder.replay_pass(e_in, f_in, unit, f_index, k_old, dtype, scale,
                                 [w.grad for w in weights], de, df,
                                 torch.zeros(k_all - k_old, dtype=torch.int64,
                                             device=unit.device))  # all use the new F
    old_unit = old_f / torch.linalg.vector_norm(old_f, dim=1, keepdim=True).clamp_min(1e-8)
    f_new = fvec.detach()[0]
    loss_f_v = torch.zeros(())
    try:
        # inference mode: no autograd bookkeeping (version counters, view tracking) on the
        # hundreds of small operations an iteration runs; the same arithmetic
        with torch.inference_mode():
            for it in range(iters):
                if rounds:
                    e_in[k_old:].copy_(encodings)
                    f_in[j_old:].copy_(fvec)
                replay.run()
                if rounds:
                    encodings.grad.copy_(de.to(dtype))
                    fvec.grad.copy_(df.to(dtype))
                perm = torch.randperm(j_old + 1, generator=generator)
                value, g_f = f_regulariser(old_unit, f_new, perm, value=it == iters - 1)
                if value is not None:
                    loss_f_v = value
                fvec.grad.add_(g_f)
                optimizer.step()
            loss_v = -replay.total() / k_all if iters else torch.zeros(())
    finally:
        for p in [encodings, fvec, *weights]:  # each its own storage again
            p.data = p.data.clone()
            p.grad = None
    return loss_v, loss_f_v


def optimize(decoder: torch.nn.Module, memory: AdaptiveMemory, in_features: np.ndarray, *,
             tau: float, iters: int, lr: float, generator: torch.Generator,
             encoding_std: float = ENCODING_INIT_STD, bf16: bool = False) -> StepResult:
    """Algorithm 1 ``Optimize(inFeatures)``: updates ``decoder`` and ``memory`` in place.

    Every iteration replays every known feature: the loss is the negative mean cosine over
    all known + new features (old encodings and F vectors replayed, not optimised) plus the
    F regulariser. What does not change during the step is built once before its
    iterations: the unit targets and the old features' encodings and F vectors (in bfloat16
    with ``bf16``). Where the decoder computes the cosines itself (the full decoder's
    ``cosine_sum``: forward and backward written out, :mod:`.decoders.full`), every known
    and new feature goes through it as one batch per iteration, the old rows as constants
    (no gradient computed for them) and the F rows gathered block by block from the table
    of F vectors; elsewhere the old and the new features go through the decoder as two
    batches and :class:`_CosineSum` sums the cosines. With ``bf16`` the decoder's products
    run in bfloat16 (weights, Adam and the loss stay float32) once the step replays at least
    :data:`BF16_MIN_ROWS` features; a smaller step runs in float32, where it is faster.

    Random numbers (new encodings, first F, the shuffles) come from ``generator`` (CPU), so
    the step is reproducible and resumable.
    """
    new = new_features(memory, in_features, tau)
    if len(new) == 0:
        return StepResult(0, None)  # no optimisation if no new features
    device = memory.features.device
    uses_f = bool(decoder.uses_f)  # set from the decoder's spec by make_decoder
    m = memory.encodings.shape[1]
    n_new = len(new)

    encodings = (torch.randn((n_new, m), generator=generator) * encoding_std).to(device)
    encodings.requires_grad_(True)
    params: list[torch.Tensor] = [encodings]
    if uses_f:
        mean_f = memory.mean_f()
        if mean_f is None:
            fvec = torch.randn((1, memory.fvectors.shape[1]), generator=generator).to(device)
        else:
            fvec = mean_f.reshape(1, -1).clone()
        fvec.requires_grad_(True)
        params.append(fvec)
    dec_params = list(decoder.parameters())
    trainable = [p.requires_grad for p in dec_params]
    for p in dec_params:
        p.requires_grad_(True)

    all_features = torch.cat([memory.features, torch.from_numpy(new).to(device)])
    old_enc = memory.encodings.detach()
    k_old, k_all = len(old_enc), len(all_features)
    j_old = memory.fvectors.shape[0]
    f_index = torch.cat([memory.f_index, torch.full((n_new,), j_old if uses_f else -1,
                                                    dtype=torch.int64, device=device)])
    # constant during the step: unit targets, the old features' F rows
    unit = all_features / torch.linalg.vector_norm(all_features, dim=1,
                                                   keepdim=True).clamp_min(1e-12)
    bf16 = bf16 and k_all >= BF16_MIN_ROWS
    dtype = torch.bfloat16 if bf16 else torch.float32
    # a decoder may compute the cosines itself, forward and backward written out: then the
    # old and the new features go through it as ONE batch (the old rows constants)
    fused = getattr(decoder, "replay_pass", None) if uses_f else None
    unit_old, unit_new = unit[:k_old], unit[k_old:]
    f_old_rows = None
    if fused is None and uses_f and k_old:
        f_old_rows = memory.fvectors.detach().index_select(0, memory.f_index).to(dtype)
    loss_v = loss_f_v = torch.zeros(())
    if fused is not None:  # the full decoder (uses_f): gradients computed, not recorded
        loss_v, loss_f_v = _fused_iterations(decoder, lr, encodings, fvec, old_enc,
                                             memory.fvectors.detach(), unit, f_index, dtype,
                                             iters, generator)
    else:
        optimizer = make_adam(params + dec_params, lr)
        for _ in range(iters):
            f_new = fvec.expand(n_new, -1) if uses_f else None
            cos_sum = _CosineSum.apply(_replay_rows(decoder, encodings, f_new, bf16),
                                       unit_new)
            if k_old:
                cos_sum = cos_sum + _CosineSum.apply(
                    _replay_rows(decoder, old_enc, f_old_rows, bf16), unit_old)
            loss_v = -cos_sum / k_all
            if uses_f:
                all_f = torch.cat([memory.fvectors.detach(), fvec])
                perm = torch.randperm(all_f.shape[0], generator=generator).to(device)
                loss_f_v = cosine_loss(all_f, all_f.index_select(0, perm))
            else:
                loss_f_v = torch.zeros((), device=device)
            optimizer.zero_grad(set_to_none=True)
            (loss_v + loss_f_v).backward()
            optimizer.step()
    for p, t in zip(dec_params, trainable, strict=True):
        p.requires_grad_(t)
        p.grad = None

    memory.features = all_features.detach()
    memory.encodings = torch.cat([old_enc, encodings.detach()])
    if uses_f:
        memory.fvectors = torch.cat([memory.fvectors.detach(), fvec.detach()])
    memory.f_index = f_index
    return StepResult(n_new, float(loss_v.detach()), float(loss_f_v.detach()))
