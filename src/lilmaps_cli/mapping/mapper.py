"""Incremental LiLMaps mapping, frame by frame (paper Sections 3.1-3.3).

Per frame:

1. the input source turns the frame into a language point cloud (palette + index);
2. Algorithm 1 (:mod:`.adaptive`) runs on the frame's candidate features (the palette
   entries its points use; for big palettes those of ``cfg.unique_samples`` random points);
   nothing new -> no decoder step. Skipped when the decoder is frozen (pretrained or loaded);
3. voxels are allocated on every level where the frame's points fell (new coarse voxels get
   the mean of the stored F vectors);
4. the frame's *sample* is drawn: ``min(N, map_iters * batch_size)`` distinct points in
   random order, consumed batch by batch (each point once when the frame is big enough).
   The measurement update (:mod:`.update`) computes each sampled point's target from its
   measurement and the map's prediction before this frame's optimisation; the prediction is
   computed only on the sample, and only for points whose finest voxel was observed before;
5. the corner features and F vectors touched by the sample are gathered into small leaf
   tensors, optimised with eq. (1) (negative mean cosine) for ``map_iters`` Adam steps of
   ``batch_size`` points with the decoder frozen, and scattered back. A fresh Adam per frame
   (as in SHINE-style incremental mapping) keeps the cost per frame independent of the map.

Checkpoints (every ``checkpoint_every`` frames and at the end) write the whole state,
including the RNG states and the next frame, atomically to the map file; ``resume=True``
continues from it and ends with the same map as an uninterrupted run with the same seed
(bit for bit on the same machine and thread count). No optimiser state outlives a frame
(Algorithm 1 and eq. (1) each start a fresh Adam), so none needs saving. Runs are seeded and
deterministic on CPU: every random draw comes from the state's numpy / torch generators, and
gathers use ``index_select`` (whose backward is deterministic, unlike advanced indexing's).

Speed (2-core CPU, 640x480 at stride 2, D = 512): the decoder's last layer (L x D) dominates;
the decoder is frozen during eq. (1) (no weight gradients). ``batch_size`` 384 keeps the
paper's 100 iterations per frame above 1 frame/s; ``precision="bf16"`` runs the decoder's
products in bfloat16 (autocast; about 1.2-1.7x faster where the CPU has AMX/AVX512-BF16, same
accuracy in our runs); ``threads=1`` avoids the 2-10x slow-down of 2 torch threads when
other jobs share the cores.
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..config import MappingConfig, to_dict
from ..datasets.store import Dataset
from ..device import resolve_device
from ..encoders.pointcloud import LanguagePointCloud
from ..errors import InputFormatError, LilmapsError
from ..mapheader import MapHeader
from ..progress import ProgressCallback, report
from . import adaptive
from .decoder import set_trainable
from .mapfile import MapState, load_decoder_from_map
from .update import RULES, update_targets

# MappingConfig fields that may differ between a run and the run it resumes
RUN_FIELDS = ("max_frames", "checkpoint_every", "device", "threads")


@dataclass
class MappingSummary:
    frames: int  # frames mapped in total (over all resumed runs)
    seconds: float  # wall time of mapping in total
    fps: float
    decoder_steps: int  # Algorithm 1 optimisations that ran
    known_features: int
    voxels_per_level: list[int]
    map_bytes: int
    peak_rss_mb: float
    final_loss: float
    # additive details (this project's benchmarks use them)
    path: str = ""
    frames_this_run: int = 0
    decoder_seconds: float = 0.0  # total time inside Algorithm 1
    map_seconds: float = 0.0  # total time of allocation + update + optimisation
    opt_seconds: float = 0.0  # total time inside the eq. (1) iterations
    map_iterations: int = 0
    frame_seconds: list[float] = field(default_factory=list)  # this run, per frame
    frame_points: list[int] = field(default_factory=list)  # this run: points per frame
    resumed_from: int = 0  # frames already done when this run started


@dataclass
class FrameStats:
    points: int
    new_features: int
    decoder_seconds: float  # Algorithm 1
    map_seconds: float  # allocation, measurement update and optimisation
    opt_seconds: float  # the eq. (1) iterations alone
    iterations: int
    loss: float


def validate_config(cfg: MappingConfig) -> None:
    """Raise a one-line :class:`LilmapsError` for an impossible configuration."""
    checks = [
        (cfg.tau >= 0, f"tau must be >= 0, got {cfg.tau}"),
        (cfg.decoder_iters >= 0, f"decoder iterations must be >= 0, got {cfg.decoder_iters}"),
        (cfg.map_iters >= 0, f"map iterations must be >= 0, got {cfg.map_iters}"),
        (cfg.batch_size >= 1, f"batch size must be >= 1, got {cfg.batch_size}"),
        (cfg.lr_features > 0 and cfg.lr_decoder > 0, "learning rates must be > 0"),
        (cfg.update in RULES, f"unknown update rule {cfg.update!r} ({', '.join(RULES)})"),
        (cfg.decoder.kind in ("full", "simple"),
         f"unknown decoder {cfg.decoder.kind!r} (full, simple)"),
        (cfg.octree.feature_size >= 1 and cfg.decoder.simple_feature_size >= 1,
         "feature sizes must be >= 1"),
        (cfg.decoder.f_size >= 1 and cfg.decoder.hidden_size >= 1,
         "F size and hidden size must be >= 1"),
        (len(cfg.octree.levels) >= 1 and len(set(cfg.octree.levels)) == len(cfg.octree.levels),
         f"octree levels must be distinct, got {cfg.octree.levels}"),
        (cfg.octree.leaf_size > 0, f"leaf size must be > 0, got {cfg.octree.leaf_size}"),
        (cfg.frame_step >= 1, f"frame step must be >= 1, got {cfg.frame_step}"),
        (cfg.max_frames is None or cfg.max_frames >= 0, "max frames must be >= 0"),
        (cfg.checkpoint_every >= 0, "checkpoint-every must be >= 0"),
        (cfg.unique_samples >= 1, "unique_samples must be >= 1"),
        (cfg.threads >= 0, f"threads must be >= 0, got {cfg.threads}"),
        (cfg.precision in ("fp32", "bf16"), f"precision must be fp32 or bf16, got "
                                             f"{cfg.precision!r}"),
    ]
    for ok, msg in checks:
        if not ok:
            raise LilmapsError(msg)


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
    used = np.unique(lpc.index)
    if len(used) > max_points:
        pick = rng.choice(len(lpc), size=max_points, replace=False)
        used = np.unique(lpc.index[pick])
    return lpc.palette[used]


@dataclass
class FrameTables:
    """The frame's sample expressed in frame-local parameter rows.

    ``corners`` / ``fvectors`` are copies of the map rows the sample touches (all levels'
    corners stacked); ``local`` (S, n_levels * 8) indexes ``corners``, ``weights`` holds the
    trilinear weights (0 where a level has no voxel), ``f_local`` (S,) indexes ``fvectors``.
    """

    corners: torch.Tensor
    corner_rows: list[np.ndarray]  # per level: map rows of the stacked corner blocks
    local: torch.Tensor
    weights: torch.Tensor
    fvectors: torch.Tensor | None
    f_rows: np.ndarray
    f_local: torch.Tensor | None


def frame_tables(state: MapState, points: np.ndarray, vidx: np.ndarray) -> FrameTables:
    """Gather the corner features and F vectors that ``points`` (with voxel indices
    ``vidx``) touch. Works on unique voxels first, so its cost follows the frame."""
    tree, dev = state.octree, state.device
    n, nl = len(points), len(tree.levels)
    local = np.zeros((n, nl, 8), np.int64)
    weights = np.zeros((n, nl, 8), np.float32)
    rows_per_level, parts, base = [], [], 0
    for li, lv in enumerate(tree.levels):
        ok = vidx[:, li] >= 0
        uv, vinv = np.unique(vidx[ok, li], return_inverse=True)
        uc, cinv = np.unique(lv.voxel_corners.data[uv].reshape(-1), return_inverse=True)
        local[ok, li] = cinv.reshape(len(uv), 8)[vinv.reshape(-1)] + base
        weights[ok, li] = lv.trilinear_weights(points[ok])
        rows_per_level.append(uc)
        parts.append(lv.features.data[torch.from_numpy(uc).to(dev)])
        base += len(uc)
    fv = f_local = None
    f_rows = np.zeros(0, np.int64)
    if tree.f_size:
        f_rows, finv = np.unique(vidx[:, tree.coarse], return_inverse=True)
        fv = tree.fvectors.data[torch.from_numpy(f_rows).to(dev)].clone()
        f_local = torch.from_numpy(finv.reshape(-1)).to(dev)
    return FrameTables(torch.cat(parts).clone(), rows_per_level,
                       torch.from_numpy(local.reshape(n, nl * 8)).to(dev),
                       torch.from_numpy(weights.reshape(n, nl * 8)).to(dev), fv, f_rows, f_local)


def decode_rows(decoder: torch.nn.Module, tables: FrameTables, corners: torch.Tensor,
                fvectors: torch.Tensor | None, sl: slice | torch.Tensor, bf16: bool = False
                ) -> torch.Tensor:
    """Decoder output (float32) for sample rows ``sl`` from frame-local parameters; with
    ``bf16`` the decoder's matrix products run in bfloat16 (autocast)."""
    # index_select, not table[idx]: its backward (index_add) is deterministic on CPU,
    # advanced indexing's (index_put with accumulate) is not
    rows_b = tables.local[sl]
    e = (corners.index_select(0, rows_b.reshape(-1)).view(*rows_b.shape, -1)
         * tables.weights[sl][..., None]).sum(dim=1)
    f_b = None
    if fvectors is not None and tables.f_local is not None:
        f_b = fvectors.index_select(0, tables.f_local[sl])
    if not bf16:
        return decoder(e, f_b)
    with torch.autocast(e.device.type, dtype=torch.bfloat16):
        out = decoder(e, f_b)
    return out.float()


def map_frame(state: MapState, lpc: LanguagePointCloud) -> FrameStats:
    """Add one language point cloud to the map (Algorithm 1, allocation, measurement
    update, eq. (1) optimisation). Updates ``state`` in place."""
    cfg, tree, dev = state.cfg, state.octree, state.device
    n = len(lpc)
    if n == 0:
        return FrameStats(0, 0, 0.0, 0.0, 0.0, 0, float("nan"))
    if lpc.palette.shape[1] != state.embedding_dim:
        raise InputFormatError(f"input features have dimension {lpc.palette.shape[1]}, the map "
                               f"{state.embedding_dim}", field="palette")

    # 1. adaptive decoder optimisation (Algorithm 1)
    t0 = time.perf_counter()
    new = 0
    if not state.decoder_frozen:
        cands = candidate_features(lpc, cfg.unique_samples, state.rng)
        res = adaptive.optimize(state.decoder, state.memory, cands, tau=cfg.tau,
                                iters=cfg.decoder_iters, lr=cfg.lr_decoder,
                                generator=state.torch_gen)
        new = res.new_features
        if new:
            state.decoder_steps += 1
    t_dec = time.perf_counter() - t0

    # 2. allocation (every point) and the frame's sample
    t1 = time.perf_counter()
    vidx_all, _ = tree.allocate(lpc.points, initial_f(state))
    fine_all = vidx_all[:, tree.fine]
    state.counts.append(np.zeros(len(tree.levels[tree.fine].voxels) - len(state.counts),
                                 np.int64))
    n_sample = min(n, cfg.map_iters * cfg.batch_size)
    iters = cfg.map_iters if n_sample else 0
    sample = state.rng.permutation(n)[:n_sample]
    vidx = vidx_all[sample]
    n_obs_np = state.counts.data[vidx[:, tree.fine]] + 1  # observation number, this frame incl.
    tables = frame_tables(state, lpc.points[sample], vidx)
    bf16 = cfg.precision == "bf16"

    # 3. measurement update: the map's prediction before this frame's optimisation, on the
    #    sampled points whose finest voxel was observed before (targets are mixed per batch)
    palette = torch.from_numpy(np.ascontiguousarray(lpc.palette, np.float32)).to(dev)
    pal_idx = torch.from_numpy(lpc.index[sample].astype(np.int64)).to(dev)
    n_obs = torch.from_numpy(n_obs_np).to(dev)
    observed = np.flatnonzero(n_obs_np > 1)
    pred: torch.Tensor | None = None
    if cfg.update != "none" and len(observed):
        pred = torch.zeros((n_sample, state.embedding_dim), device=dev)
        obs_t = torch.from_numpy(observed).to(dev)
        with torch.no_grad():
            for s in range(0, len(observed), 8192):
                sl = obs_t[s: s + 8192]
                pred[sl] = decode_rows(state.decoder, tables, tables.corners, tables.fvectors,
                                       sl, bf16)

    # 4. eq. (1): optimise the frame's corner features and F vectors, decoder frozen
    t2 = time.perf_counter()
    set_trainable(state.decoder, False)
    corners = tables.corners.requires_grad_(True)
    fv = tables.fvectors
    params = [corners] + ([fv.requires_grad_(True)] if fv is not None else [])
    opt = adaptive.make_adam(params, cfg.lr_features)
    bs = min(cfg.batch_size, n_sample)
    last_loss: torch.Tensor | None = None
    for it in range(iters):
        start = (it * bs) % n_sample
        if start + bs <= n_sample:
            sl: slice | torch.Tensor = slice(start, start + bs)
        else:
            sl = torch.arange(start, start + bs, device=dev) % n_sample
        meas = palette.index_select(0, pal_idx[sl])
        target = update_targets(cfg.update, meas, None if pred is None else pred[sl], n_obs[sl])
        loss = adaptive.cosine_loss(target,
                                    decode_rows(state.decoder, tables, corners, fv, sl, bf16))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        last_loss = loss.detach()
    loss_v = float(last_loss) if last_loss is not None else float("nan")  # one sync per frame
    t_opt = time.perf_counter() - t2

    # 5. scatter the frame's parameters back; count the observation of each finest voxel
    with torch.no_grad():
        base = 0
        for lv, u in zip(tree.levels, tables.corner_rows, strict=True):
            lv.features.data[torch.from_numpy(u).to(dev)] = corners[base: base + len(u)]
            base += len(u)
        if fv is not None and len(tables.f_rows):
            tree.fvectors.data[torch.from_numpy(tables.f_rows).to(dev)] = fv.detach()
    state.counts.data[np.unique(fine_all)] += 1
    return FrameStats(n, new, t_dec, time.perf_counter() - t1, t_opt, iters, loss_v)


def frame_schedule(n_frames: int, cfg: MappingConfig) -> list[int]:
    frames = list(range(0, n_frames, cfg.frame_step))
    return frames if cfg.max_frames is None else frames[: cfg.max_frames]


def _algorithm_fields(cfg: MappingConfig) -> dict:
    d = to_dict(cfg)
    for k in RUN_FIELDS:
        d.pop(k, None)
    return d


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_resume(path: str | Path, cfg: MappingConfig) -> None:
    """Raise :class:`LilmapsError` now if ``run_mapping(..., resume=True)`` would refuse
    ``cfg`` for the map at ``path`` (different algorithm settings); no-op without a file."""
    import h5py

    from ..config import from_dict
    from ..mapheader import read_map_header

    path = Path(path)
    if not path.exists():
        return
    with h5py.File(path, "r") as f:
        stored = from_dict(MappingConfig, read_map_header(f, path).config)
    _check_resumable(stored, cfg, path)


def _check_resumable(stored: MappingConfig, cfg: MappingConfig, path: Path) -> None:
    a, b = _flatten(_algorithm_fields(stored)), _flatten(_algorithm_fields(cfg))
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if diff:
        shown = ", ".join(f"{k} ({a.get(k)} in the map, {b.get(k)} now)" for k in diff[:3])
        raise LilmapsError(f"cannot resume with different settings: {shown}", path=path)


def _initial_state(cfg: MappingConfig, ds: Dataset, device: torch.device) -> MapState:
    state = MapState.new(cfg, ds.embedding_dim, device)
    init = cfg.decoder_init
    if init == "adaptive":
        return state
    t0 = time.perf_counter()
    if init == "pretrained":
        # LiLMaps_pretrained: Algorithm 1 once on the dataset's label embeddings, then frozen
        res = adaptive.optimize(state.decoder, state.memory, ds.label_embeddings, tau=cfg.tau,
                                iters=cfg.decoder_iters, lr=cfg.lr_decoder,
                                generator=state.torch_gen)
        state.decoder_steps += int(res.new_features > 0)
    else:
        path = Path(init)
        if not path.exists():
            raise LilmapsError("--decoder-init is neither 'adaptive', 'pretrained' nor an "
                               "existing map file", path=path)
        state.decoder, state.memory = load_decoder_from_map(path, cfg, ds.embedding_dim,
                                                            device)
    state.decoder_frozen = True
    state.decoder_seconds += time.perf_counter() - t0
    return state


def _header(ds: Dataset, state: MapState) -> MapHeader:
    return MapHeader(kind="lilmaps", dataset_source=ds.source,
                     dataset_path=str(Path(ds.path).resolve()), text_encoder=ds.text_encoder,
                     prompt=ds.prompt, label_names=list(ds.label_names),
                     label_embeddings=ds.label_embeddings, config=to_dict(state.cfg),
                     stats=_stats(state))


def _stats(state: MapState) -> dict:
    return {"frames": state.frames_done, "seconds": round(state.elapsed_seconds, 3),
            "decoder_steps": state.decoder_steps, "known_features": len(state.memory),
            "voxels_per_level": state.octree.voxels_per_level(),
            "map_bytes": state.nbytes(), "final_loss": state.last_loss}


def run_mapping(dataset_path: str | Path, out_path: str | Path, cfg: MappingConfig, *,
                on_progress: ProgressCallback | None = None, resume: bool = False
                ) -> MappingSummary:
    """Map a prepared dataset into a LiLMaps map file at ``out_path``.

    With ``resume=True`` and an existing ``out_path``, continue from its last checkpoint
    (the algorithm settings must equal the map's; ``max_frames``, ``checkpoint_every``,
    ``device`` and ``threads`` may differ); without a map file there, start afresh.
    """
    validate_config(cfg)
    out_path = Path(out_path)
    if out_path.is_dir():
        raise LilmapsError("the output path is a directory; give a map file name",
                           path=out_path)
    device = resolve_device(cfg.device)
    threads_before = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _run(dataset_path, out_path, cfg, device, on_progress, resume)
    finally:
        torch.set_num_threads(threads_before)


def _run(dataset_path: str | Path, out_path: Path, cfg: MappingConfig, device: torch.device,
         on_progress: ProgressCallback | None, resume: bool) -> MappingSummary:
    with Dataset(dataset_path) as ds:
        from ..encoders.input_variants import make_input_source

        if resume and out_path.exists():
            state, old_header = MapState.load(out_path, device)
            _check_resumable(state.cfg, cfg, out_path)
            if (old_header.dataset_source != ds.source
                    or state.embedding_dim != ds.embedding_dim
                    or old_header.label_names != list(ds.label_names)):
                raise LilmapsError(f"the map was built from another dataset "
                                   f"({old_header.dataset_source!r}), cannot resume it with "
                                   f"{ds.source!r}", path=out_path)
            state.cfg = cfg
        else:
            state = _initial_state(cfg, ds, device)
        resumed_from = state.frames_done
        source = make_input_source(ds, cfg.inputs, seed=cfg.seed)
        schedule = frame_schedule(ds.n_frames, cfg)
        total = len(schedule)
        frame_seconds: list[float] = []
        frame_points: list[int] = []
        run_start = time.perf_counter()
        for pos in range(state.frames_done, total):
            t0 = time.perf_counter()
            index = schedule[pos]
            lpc = source(ds.frame(index))
            st = map_frame(state, lpc)
            state.frames_done = pos + 1
            state.next_frame = schedule[pos + 1] if pos + 1 < total else ds.n_frames
            state.decoder_seconds += st.decoder_seconds
            state.map_seconds += st.map_seconds
            state.opt_seconds += st.opt_seconds
            state.map_iterations += st.iterations
            if st.points:
                state.last_loss = st.loss
            dt = time.perf_counter() - t0
            state.elapsed_seconds += dt
            frame_seconds.append(dt)
            last = pos + 1 == total
            if cfg.checkpoint_every and state.frames_done % cfg.checkpoint_every == 0 and not last:
                t_ck = time.perf_counter()
                state.save(out_path, _header(ds, state))
                state.elapsed_seconds += time.perf_counter() - t_ck
            frame_points.append(st.points)
            report(on_progress, pos + 1, total, loss=st.loss, known=len(state.memory),
                   voxels=len(state.counts),
                   fps=len(frame_seconds) / max(time.perf_counter() - run_start, 1e-9))
        state.save(out_path, _header(ds, state))
    return MappingSummary(
        frames=state.frames_done, seconds=state.elapsed_seconds,
        fps=state.frames_done / state.elapsed_seconds if state.elapsed_seconds > 0 else 0.0,
        decoder_steps=state.decoder_steps, known_features=len(state.memory),
        voxels_per_level=state.octree.voxels_per_level(), map_bytes=state.nbytes(),
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        final_loss=state.last_loss, path=str(out_path), frames_this_run=len(frame_seconds),
        decoder_seconds=state.decoder_seconds, map_seconds=state.map_seconds,
        opt_seconds=state.opt_seconds,
        map_iterations=state.map_iterations, frame_seconds=frame_seconds,
        frame_points=frame_points,
        resumed_from=resumed_from)
