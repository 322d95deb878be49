"""One frame into the LiLMaps map (paper Sections 3.1-3.3): Algorithm 1 on the frame's
candidate features, voxel allocation, the measurement update and the eq. (1) optimisation
of the corner features and F vectors the frame's sample touches (see :mod:`.mapper` for
the whole per-frame sequence and its determinism)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from ..device import resolve_precision
from ..encoders.pointcloud import LanguagePointCloud
from ..errors import InputFormatError, NumericalError
from . import adaptive, warmstart
from .adam import make_adam, step_rows
from .decoders.common import set_trainable
from .gram import FrozenHead, HeadBuffers, frozen_cosine_grads, has_body, projected_update_targets
from .interp import csr_row_offsets, scatter_weighted, weighted_rows
from .mapfile import MapState
from .update import unit_update_targets

if TYPE_CHECKING:
    from .track import DecoderStage


@dataclass
class FrameStats:
    points: int
    new_features: int
    decoder_seconds: float  # Algorithm 1
    map_seconds: float  # allocation, measurement update and optimisation
    opt_seconds: float  # the eq. (1) iterations alone
    iterations: int
    loss: float


def initial_f(state: MapState) -> torch.Tensor | None:
    """F vector of new coarse voxels: mean of the stored F vectors (the replay memory's; the
    map's when the memory has none), random before any exists."""
    if not state.octree.f_size:
        return None
    mean = state.memory.mean_f()
    if mean is None and len(state.octree.fvectors):
        mean = state.octree.fvectors.data.mean(dim=0)
    if mean is None:
        mean = torch.randn(state.octree.f_size, generator=state.torch_gen).to(state.device)
    return mean


def candidate_features(lpc: LanguagePointCloud, max_points: int, rng: np.random.Generator
                       ) -> np.ndarray:
    """The palette entries the frame's points use (Algorithm 1's inFeatures); when more than
    ``max_points`` are used, those of ``max_points`` randomly drawn points."""
    used = _used_entries(lpc.index, len(lpc.palette))
    if len(used) > max_points:
        pick = rng.choice(len(lpc), size=max_points, replace=False)
        used = _used_entries(lpc.index[pick], len(lpc.palette))
    return lpc.palette[used]


def _used_entries(index: np.ndarray, n: int) -> np.ndarray:
    """``np.unique(index)`` for indices into ``n`` entries, by counting (numpy's unique of
    a frame's 76800 indices takes ten times as long)."""
    return np.flatnonzero(np.bincount(index, minlength=n))


@dataclass
class FrameTables:
    """The frame's sample expressed in frame-local parameter rows.

    ``corners`` / ``fvectors`` are copies of the map rows the sample touches (all levels'
    corners in one table); ``local`` (S, n_levels * 8) indexes ``corners``, ``weights``
    holds the trilinear weights (0 where a level has no voxel), ``f_local`` (S,) indexes
    ``fvectors``. :func:`frame_tables` numbers both tables' rows in the order the sample
    first touches them (``corner_first`` / ``f_first``: the first sample row that touches
    each row, nondecreasing), so the rows that eq. (1)'s batches, taken in sample order,
    have touched so far are a prefix of each table (:func:`touched_rows`).
    """

    corners: torch.Tensor
    corner_rows: list[np.ndarray]  # per level: the map rows of its corners
    local: torch.Tensor
    weights: torch.Tensor
    fvectors: torch.Tensor | None
    f_rows: np.ndarray
    f_local: torch.Tensor | None
    corner_local: list[np.ndarray] = field(default_factory=list)  # per level: their rows here
    corner_first: np.ndarray | None = None
    f_first: np.ndarray | None = None


def _first_touch_order(first: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(order, rank)`` of rows by their first touching sample row ``first`` (ties in row
    order): new row ``j`` is old row ``order[j]``, old row ``i`` becomes ``rank[i]``."""
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return order, rank


def frame_tables(state: MapState, points: np.ndarray, vidx: np.ndarray) -> FrameTables:
    """Gather the corner features and F vectors that ``points`` (with voxel indices
    ``vidx``) touch, numbered by the sample row that first touches them
    (:class:`FrameTables`). Works on unique voxels first, so its cost follows the frame."""
    tree, dev = state.octree, state.device
    n, nl = len(points), len(tree.levels)
    local = np.zeros((n, nl, 8), np.int64)
    weights = np.zeros((n, nl, 8), np.float32)
    rows_per_level, parts, firsts, levels, base = [], [], [], [], 0
    for li, lv in enumerate(tree.levels):
        ok = vidx[:, li] >= 0
        at: slice | np.ndarray = slice(None) if ok.all() else ok  # a slice copies less
        uv, v_first, vinv = np.unique(vidx[at, li], return_index=True, return_inverse=True)
        if not isinstance(at, slice):
            v_first = np.flatnonzero(ok)[v_first]
        uc, cinv = np.unique(lv.voxel_corners.data[uv].reshape(-1), return_inverse=True)
        c_first = np.full(len(uc), n, np.int64)
        np.minimum.at(c_first, cinv, np.repeat(v_first, 8))  # a corner: its voxels' first
        levels.append((at, cinv.reshape(len(uv), 8) + base, vinv.reshape(-1),
                       slice(base, base + len(uc))))
        weights[at, li] = lv.trilinear_weights(points[at])
        rows_per_level.append(uc)
        firsts.append(c_first)
        parts.append(lv.features.data[torch.from_numpy(uc).to(dev)])
        base += len(uc)
    first = np.concatenate(firsts)
    order, rank = _first_touch_order(first)
    for li, (at, cinv, vinv, _) in enumerate(levels):
        local[at, li] = rank[cinv][vinv]
    corner_local = [rank[block] for *_, block in levels]
    corners = torch.cat(parts).index_select(0, torch.from_numpy(order).to(dev))
    fv = f_local = f_first = None
    f_rows = np.zeros(0, np.int64)
    if tree.f_size:
        f_rows, f_first, finv = np.unique(vidx[:, tree.coarse], return_index=True,
                                          return_inverse=True)
        f_order, f_rank = _first_touch_order(f_first)
        f_rows, f_first = f_rows[f_order], f_first[f_order]
        fv = tree.fvectors.data[torch.from_numpy(f_rows).to(dev)].clone()
        f_local = torch.from_numpy(f_rank[finv.reshape(-1)]).to(dev)
    return FrameTables(corners, rows_per_level,
                       torch.from_numpy(local.reshape(n, nl * 8)).to(dev),
                       torch.from_numpy(weights.reshape(n, nl * 8)).to(dev), fv, f_rows, f_local,
                       corner_local, first[order], f_first)


def touched_rows(first: np.ndarray | None, n_rows: int, batch: int, n_sample: int,
                 iters: int) -> list[int]:
    """Per eq. (1) iteration, how many leading rows of a table numbered by first touch
    (:class:`FrameTables`; ``first`` None: every row) its batches so far have touched,
    at least one: iteration ``it`` takes sample rows ``it * batch`` on, wrapping around the
    ``n_sample`` rows. The rows after them have had no gradient yet, so Adam leaves them
    unchanged (zero moments, zero gradient) and may skip them."""
    if first is None or n_rows == 0:
        return [n_rows] * iters
    ends = np.minimum((np.arange(iters) + 1) * batch, n_sample)
    return np.maximum(np.searchsorted(first, ends, side="left"), 1).tolist()


def bf16_copy(decoder: torch.nn.Module) -> torch.nn.Module:
    """A frozen bfloat16 copy of ``decoder`` (for :func:`decode_rows` with ``bf16``)."""
    import copy

    out = copy.deepcopy(decoder).to(torch.bfloat16)
    for p in out.parameters():
        p.requires_grad_(False)
    return out


class IterationBuffers(NamedTuple):
    """Where one eq. (1) iteration of a decoder with a body (:func:`.gram.has_body`)
    writes, made once per frame for its batch size (:meth:`empty`): the batch's CSR row
    offsets, its encodings (B, m) and F rows (B, L; None without F vectors), the
    decoder's body buffers, the head's (:class:`.gram.HeadBuffers`) and the weighted
    gradient rows of the scatter (B, K, m). Every iteration overwrites them all."""

    crow: torch.Tensor
    e: torch.Tensor
    f: torch.Tensor | None
    body: Any
    head: HeadBuffers
    scattered: torch.Tensor

    @classmethod
    def empty(cls, decoder: torch.nn.Module, head: FrozenHead, tables: FrameTables,
              rows: int) -> IterationBuffers:
        corners, fv = tables.corners, tables.fvectors
        dev, k, m = corners.device, tables.local.shape[1], corners.shape[1]
        f = None if fv is None else torch.empty((rows, fv.shape[1]), dtype=fv.dtype,
                                                device=dev)
        body = decoder.body_buffers(rows, corners.dtype,
                                    corners.dtype if fv is None else fv.dtype, dev)
        z_dtype = next(decoder.parameters()).dtype
        return cls(csr_row_offsets(rows, k, dev),
                   torch.empty((rows, m), dtype=corners.dtype, device=dev), f, body,
                   head.buffers(rows, z_dtype),
                   torch.empty((rows, k, m), dtype=corners.dtype, device=dev))


def sample_inputs(tables: FrameTables, corners: torch.Tensor, fvectors: torch.Tensor | None,
                  sl: slice | torch.Tensor, out: IterationBuffers | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The decoder's inputs for sample rows ``sl`` from frame-local parameters: the
    encodings (trilinear sums of the corner features over the levels) and the F rows (None
    without F vectors); into ``out`` when given (eq. (1)'s iterations, no autograd)."""
    # a sparse product; its backward is index_add (deterministic on CPU), as is
    # index_select's (advanced indexing's, index_put with accumulate, is not)
    e = weighted_rows(corners, _rows(tables.local, sl), _rows(tables.weights, sl),
                      None if out is None else out.e, None if out is None else out.crow)
    f_b = None
    if fvectors is not None and tables.f_local is not None:
        f_b = torch.index_select(fvectors, 0, _rows(tables.f_local, sl),
                                 out=None if out is None else out.f)
    return e, f_b


def _rows(t: torch.Tensor, sl: slice | torch.Tensor) -> torch.Tensor:
    """Rows ``sl`` of ``t``: a view for a slice, ``index_select`` for an index tensor (a
    third of advanced indexing's time)."""
    return t[sl] if isinstance(sl, slice) else t.index_select(0, sl)


def scatter_sample_grads(tables: FrameTables, sl: slice | torch.Tensor, ge: torch.Tensor,
                         gf: torch.Tensor | None, corners_grad: torch.Tensor,
                         f_grad: torch.Tensor | None, out: IterationBuffers | None = None
                         ) -> None:
    """The backward of :func:`sample_inputs`, written out: the gradients ``ge`` (B, m) of
    sample rows ``sl``'s encodings and ``gf`` (B, L) of their F rows carried back to the
    frame-local parameters they were gathered from, into ``corners_grad`` and ``f_grad``
    (overwritten, in place: the same buffers every iteration). The same operations, in the
    same order, as autograd's backward of the interpolation (:mod:`.interp`)."""
    scatter_weighted(ge, _rows(tables.local, sl), _rows(tables.weights, sl), corners_grad,
                     None if out is None else out.scattered)
    if f_grad is not None and gf is not None and tables.f_local is not None:
        f_grad.zero_().index_add_(0, _rows(tables.f_local, sl), gf)


def decode_rows(decoder: torch.nn.Module, tables: FrameTables, corners: torch.Tensor,
                fvectors: torch.Tensor | None, sl: slice | torch.Tensor, bf16: bool = False
                ) -> torch.Tensor:
    """Decoder output (float32) for sample rows ``sl`` from frame-local parameters; with
    ``bf16`` ``decoder`` is a :func:`bf16_copy` and runs on the encodings and F vectors cast
    to bfloat16 (``fvectors`` may be given in it; gradients flow back to float32
    parameters through the casts)."""
    e, f_b = sample_inputs(tables, corners, fvectors, sl)
    if not bf16:
        return decoder(e, f_b)
    return decoder(e.to(torch.bfloat16),
                   None if f_b is None else f_b.to(torch.bfloat16)).float()


def decode_body(decoder: torch.nn.Module, tables: FrameTables, corners: torch.Tensor,
                fvectors: torch.Tensor | None, sl: slice | torch.Tensor) -> torch.Tensor:
    """The frozen decoder's last-layer input ``z`` (in the decoder's dtype) for sample rows
    ``sl`` (a decoder with ``frozen_body``, :func:`.gram.has_body`): what the map
    predicts there, before its last layer (:class:`.gram.FrozenHead`)."""
    e, f_b = sample_inputs(tables, corners, fvectors, sl)
    return decoder.frozen_body(e, f_b)[0]


#: rows per block of the targets (a block's prediction and targets stay in cache)
_TARGET_CHUNK = 2048


def _target_blocks(n_obs: torch.Tensor, predicts: bool
                   ) -> list[tuple[torch.Tensor, bool]]:
    """The sample's rows in blocks of :data:`_TARGET_CHUNK`, first those whose voxel was
    observed before (``n_obs > 1``, with ``predicts``: they get a prediction), then the
    rest, each with whether it is asked for a prediction."""
    seen = n_obs > 1 if predicts else torch.zeros_like(n_obs, dtype=torch.bool)
    return [(rows[s:s + _TARGET_CHUNK], ask)
            for rows, ask in ((torch.nonzero(seen).reshape(-1), True),
                              (torch.nonzero(~seen).reshape(-1), False))
            for s in range(0, len(rows), _TARGET_CHUNK)]


def _target_block_inputs(palette_sq: torch.Tensor, pal_idx: torch.Tensor, n_obs: torch.Tensor,
                         predict: Callable[[torch.Tensor], torch.Tensor] | None
                         ) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None,
                                             torch.Tensor, torch.Tensor]]:
    """Per block of :func:`_target_blocks`: ``(rows, palette entries of the rows, the
    prediction at the rows or None, their observation numbers, the entries' |meas|^2)``,
    what :func:`unit_targets` and :func:`projected_targets` form a block's targets from."""
    for r, ask in _target_blocks(n_obs, predict is not None):
        idx = pal_idx.index_select(0, r)
        pred = predict(r) if ask and predict is not None else None
        yield r, idx, pred, n_obs.index_select(0, r), palette_sq.index_select(0, idx)


def unit_targets(rule: str, palette: torch.Tensor, pal_idx: torch.Tensor,
                 n_obs: torch.Tensor, predict: Callable[[torch.Tensor], torch.Tensor] | None,
                 out: torch.Tensor) -> torch.Tensor:
    """eq. (1)'s target of every sampled point, as unit rows (the loss is a cosine), into
    ``out`` (S, D): the measurement update of its measured feature ``palette[pal_idx]``
    and the map's prediction (:func:`.update.unit_update_targets`), for a decoder without
    a body (:func:`.gram.has_body`; the built-in ones get :func:`projected_targets`).
    ``predict(rows)`` gives the prediction (k, D) at the sample rows ``rows`` (an index
    tensor); it is asked for the rows whose voxel was observed before (``n_obs > 1``; the
    others have none and take their measurement) in blocks of :data:`_TARGET_CHUNK` rows,
    so the prediction never exists as one (S, D) array, each block's rows are still in
    cache when their targets are formed, and the products keep one shape (a new row count
    is a new matrix-product primitive that oneDNN keeps). ``predict`` None: no prediction
    (rule ``none``, or no point observed before). Constant during the frame's
    iterations, so computed once."""
    palette_sq = torch.linalg.vecdot(palette, palette)  # |meas|^2 once per palette entry
    for r, idx, pred, n_r, sq_r in _target_block_inputs(palette_sq, pal_idx, n_obs, predict):
        out[r] = unit_update_targets(rule, palette.index_select(0, idx), pred, n_r, sq_r)
    return out


def projected_targets(rule: str, head: FrozenHead, palette: torch.Tensor,
                      pal_idx: torch.Tensor, n_obs: torch.Tensor,
                      predict: Callable[[torch.Tensor], torch.Tensor] | None,
                      out_v: torch.Tensor, out_c: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`unit_targets` as the frozen decoder's last layer ``head`` sees them: each
    unit target ``t`` as ``(t W, t . b)`` into ``out_v`` (S, L) and ``out_c`` (S,)
    (:func:`.gram.projected_update_targets`). ``predict(rows)`` gives the prediction's
    last-layer inputs (k, L) (:func:`decode_body`), asked as :func:`unit_targets` asks;
    the palette is projected once (its entries the sample uses: pass those)."""
    meas_v, meas_c = head.project(palette)
    palette_sq = torch.linalg.vecdot(palette, palette)
    for r, idx, z, n_r, sq_r in _target_block_inputs(palette_sq, pal_idx, n_obs, predict):
        out_v[r], out_c[r] = projected_update_targets(
            rule, head, meas_v.index_select(0, idx), meas_c.index_select(0, idx), sq_r, n_r, z)
    return out_v, out_c


def sample_palette(index: np.ndarray, palette: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The palette entries a sample's points use and the points' indices into them: the
    targets are formed (and projected) for those entries only."""
    used = _used_entries(index, len(palette))
    lookup = np.zeros(len(palette), np.int64)
    lookup[used] = np.arange(len(used))
    return palette[used], lookup[index]


def require_finite(stage: str, what: str, *tensors: torch.Tensor) -> None:
    """One device sync: raise :class:`NumericalError` naming ``stage`` unless every value
    of ``tensors`` is finite (the run loop adds the frame). A NaN or inf makes its tensor's
    sum non-finite, so the sums are checked (memory-bound, no mask); only a sum that
    overflowed from finite values is looked at element by element."""
    sums = torch.stack([t.detach().sum(dtype=torch.float32) for t in tensors])
    if bool(torch.isfinite(sums).all()):
        return
    if not all(bool(torch.isfinite(t.detach()).all()) for t in tensors):
        raise NumericalError(f"{stage} produced a non-finite {what} (NaN or inf)")


def algorithm1(state: MapState, cands: np.ndarray, points: int, bf16: bool) -> int:
    """Algorithm 1 on a frame's candidate features (``points``: the frame's point count,
    unused here; :data:`.track.DecoderStage`): updates the decoder and the memory, returns
    the number of features added."""
    cfg = state.cfg
    res = adaptive.optimize(state.decoder, state.memory, cands, tau=cfg.tau,
                            iters=cfg.decoder_iters, lr=cfg.lr_decoder,
                            generator=state.torch_gen, encoding_std=cfg.encoding_std,
                            bf16=bf16)
    if res.new_features:
        require_finite("Algorithm 1 (decoder optimisation)", "decoder weight or F vector",
                       *state.decoder.parameters(), state.memory.encodings,
                       state.memory.fvectors)
    return res.new_features


def map_frame(state: MapState, lpc: LanguagePointCloud,
              decoder_stage: DecoderStage | None = None) -> FrameStats:
    """Add one language point cloud to the map (Algorithm 1, allocation, measurement
    update, eq. (1) optimisation). Updates ``state`` in place. ``decoder_stage`` stands in
    for :func:`algorithm1` (a :mod:`.track` that records or replays it)."""
    cfg, tree, dev = state.cfg, state.octree, state.device
    n = len(lpc)
    if n == 0:
        return FrameStats(0, 0, 0.0, 0.0, 0.0, 0, float("nan"))
    if lpc.palette.shape[1] != state.embedding_dim:
        raise InputFormatError(f"input features have dimension {lpc.palette.shape[1]}, the map "
                               f"{state.embedding_dim}", field="palette")
    if not np.isfinite(lpc.palette).all():
        raise InputFormatError("the input variant gave a non-finite feature (NaN or inf)",
                               field="input features")

    # 1. adaptive decoder optimisation (Algorithm 1), in the precision of eq. (1)
    bf16 = resolve_precision(cfg.precision, dev) == "bf16"
    t0 = time.perf_counter()
    new = 0
    if not state.decoder_frozen:
        cands = candidate_features(lpc, cfg.unique_samples, state.rng)
        new = (decoder_stage or algorithm1)(state, cands, n, bf16)
        if new:
            state.decoder_steps += 1
    t_dec = time.perf_counter() - t0

    # 2. allocation (every point) and the frame's sample
    t1 = time.perf_counter()
    first_new = [len(lv.features) for lv in tree.levels]  # corner rows before
    first_voxel = tree.voxels_per_level()
    vidx_all, _ = tree.allocate(lpc.points, initial_f(state))
    if cfg.corner_init == "replay":
        warmstart.warm_start(tree, state.memory, lpc.points, lpc.palette, lpc.index, vidx_all,
                             first_new, first_voxel)
    fine_all = vidx_all[:, tree.fine]
    state.counts.append(np.zeros(len(tree.levels[tree.fine].voxels) - len(state.counts),
                                 np.int64))
    n_sample = min(n, cfg.map_iters * cfg.batch_size)
    iters = cfg.map_iters if n_sample else 0
    sample = state.rng.permutation(n)[:n_sample]
    vidx = vidx_all[sample]
    n_obs_np = state.counts.data[vidx[:, tree.fine]] + 1  # observation number, this frame incl.
    tables = frame_tables(state, lpc.points[sample], vidx)
    # the decoder is frozen for the rest of the frame: one bfloat16 copy instead of
    # autocast's cast of every weight in every iteration (it caches casts only of weights
    # that require grad)
    frame_decoder = bf16_copy(state.decoder) if bf16 else state.decoder

    # 3. measurement update: eq. (1)'s targets from the measurements and the map's
    #    prediction before this frame's optimisation at the sampled points whose finest
    #    voxel was observed before (targets are mixed per batch). A decoder with a body
    #    (both built-in ones) gets them as its frozen last layer sees them (.gram): then
    #    an iteration's last layer is one L x L product, not two L x D ones
    head = None
    if has_body(frame_decoder):
        head = FrozenHead.of(state.decoder.head, next(frame_decoder.parameters()).dtype)
    pal_used, pal_local = sample_palette(lpc.index[sample], lpc.palette)
    palette = torch.from_numpy(np.ascontiguousarray(pal_used, np.float32)).to(dev)
    pal_idx = torch.from_numpy(pal_local).to(dev)
    n_obs = torch.from_numpy(n_obs_np).to(dev)
    predict = None
    if cfg.update != "none" and bool((n_obs_np > 1).any()):
        # the F table cast once for the whole prediction (it changes only in eq. (1))
        fv_pred = tables.fvectors
        if bf16 and fv_pred is not None:
            fv_pred = fv_pred.to(torch.bfloat16)
        predict = (partial(decode_body, frame_decoder, tables, tables.corners, fv_pred)
                   if head is not None else
                   partial(decode_rows, frame_decoder, tables, tables.corners, fv_pred,
                           bf16=bf16))
    unit = t_v = t_c = None
    if iters:
        with torch.no_grad():
            if head is not None:
                t_v, t_c = projected_targets(
                    cfg.update, head, palette, pal_idx, n_obs, predict,
                    state.scratch.rows("targets", n_sample, head.in_features, dev),
                    state.scratch.rows("target_bias", n_sample, 1, dev)[:, 0])
            else:
                unit = unit_targets(cfg.update, palette, pal_idx, n_obs, predict,
                                    state.scratch.rows("targets", n_sample,
                                                       state.embedding_dim, dev))

    # 4. eq. (1): optimise the frame's corner features and F vectors, decoder frozen
    t2 = time.perf_counter()
    set_trainable(state.decoder, False)
    corners = tables.corners.requires_grad_(True)
    fv = tables.fvectors
    groups = [{"params": [corners], "lr": cfg.lr_features}]
    if fv is not None:
        groups.append({"params": [fv.requires_grad_(True)],
                       "lr": cfg.lr_features if cfg.lr_fvectors is None else cfg.lr_fvectors})
    opt = make_adam(groups, cfg.lr_features)
    bs = min(cfg.batch_size, n_sample)
    # with a body the step needs no autograd, and the gradients land in the same buffers
    # every iteration (autograd would allocate and zero a table-sized gradient each time);
    # the iteration's other arrays are made once for the frame too (IterationBuffers)
    bufs = None
    if head is not None:
        corners.grad = torch.zeros_like(corners)
        if fv is not None:
            fv.grad = torch.zeros_like(fv)
        bufs = IterationBuffers.empty(frame_decoder, head, tables, bs)
        # Adam steps only the rows the batches have touched so far (a prefix of each table)
        corner_prefix = touched_rows(tables.corner_first, len(corners), bs, n_sample, iters)
        f_prefix = touched_rows(tables.f_first, 0 if fv is None else len(fv), bs, n_sample,
                                iters)
    scale = -(torch.ones((), device=dev) / bs)  # d loss / d cosine sum, as autograd has it
    last_loss: torch.Tensor | None = None
    for it in range(iters):
        start = (it * bs) % n_sample
        if start + bs <= n_sample:
            sl: slice | torch.Tensor = slice(start, start + bs)
        else:
            sl = torch.arange(start, start + bs, device=dev) % n_sample
        if head is not None and t_v is not None and t_c is not None and bufs is not None:
            with torch.inference_mode():  # no autograd bookkeeping; the same arithmetic
                e, f_b = sample_inputs(tables, corners, fv, sl, bufs)
                cos_sum, ge, gf = frozen_cosine_grads(frame_decoder, head, e, f_b,
                                                      _rows(t_v, sl), _rows(t_c, sl), scale,
                                                      bufs.body, bufs.head)
                nc, nf = corner_prefix[it], f_prefix[it]
                scatter_sample_grads(tables, sl, ge, gf, corners.grad[:nc],
                                     None if fv is None else fv.grad[:nf], bufs)
                loss = -cos_sum / bs
            step_rows(opt, {corners: nc} if fv is None else {corners: nc, fv: nf})
        else:
            loss = -adaptive.cosine_sum(
                decode_rows(frame_decoder, tables, corners, fv, sl, bf16), _rows(unit, sl)) / bs
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        last_loss = loss.detach()
    if last_loss is not None:
        require_finite("eq. (1) (map optimisation)", "loss, corner feature or F vector",
                       last_loss, corners, *([fv] if fv is not None else []))
    loss_v = float(last_loss) if last_loss is not None else float("nan")
    t_opt = time.perf_counter() - t2

    # 5. scatter the frame's parameters back; count the observation of each finest voxel
    with torch.no_grad():
        for lv, u, here in zip(tree.levels, tables.corner_rows, tables.corner_local,
                               strict=True):
            lv.features.data[torch.from_numpy(u).to(dev)] = corners.index_select(
                0, torch.from_numpy(here).to(dev))
        if fv is not None and len(tables.f_rows):
            tree.fvectors.data[torch.from_numpy(tables.f_rows).to(dev)] = fv.detach()
    seen = np.zeros(len(state.counts), bool)  # each finest voxel the frame saw, once
    seen[fine_all] = True
    state.counts.data[seen] += 1
    return FrameStats(n, new, t_dec, time.perf_counter() - t1, t_opt, iters, loss_v)
