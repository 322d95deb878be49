"""Incremental LiLMaps mapping, frame by frame (paper Sections 3.1-3.3).

Per frame (:func:`.frame.map_frame`):

1. the input source turns the frame into a language point cloud (palette + index);
2. Algorithm 1 (:mod:`.adaptive`) runs on the frame's candidate features (the palette
   entries its points use; for big palettes those of ``cfg.unique_samples`` random points);
   nothing new -> no decoder step. Skipped when the decoder is frozen (pretrained or loaded);
3. voxels are allocated on every level where the frame's points fell (new coarse voxels get
   the mean of the stored F vectors; new corners start so that the frame's points encode to
   the replay encoding of their nearest known feature, :mod:`.warmstart`, unless
   ``corner_init="zero"``);
4. the frame's *sample* is drawn: ``min(N, map_iters * batch_size)`` distinct points in
   random order, consumed batch by batch (each point once when the frame is big enough).
   The measurement update (:mod:`.update`) computes each sampled point's target from its
   measurement and the map's prediction before this frame's optimisation; the prediction is
   computed only on the sample, and only for points whose finest voxel was observed before;
5. the corner features and F vectors touched by the sample are gathered into small leaf
   tensors, optimised with eq. (1) (negative mean cosine) for ``map_iters`` Adam steps of
   ``batch_size`` points with the decoder frozen (lr ``lr_features``, F vectors
   ``lr_fvectors``), and scattered back. A fresh Adam per frame
   (as in SHINE-style incremental mapping) keeps the cost per frame independent of the map.

Checkpoints (every ``checkpoint_every`` frames) write the whole state, including the RNG
states and the next frame, atomically to the side file ``MAP.h5.partial``; the complete map
replaces ``MAP.h5`` only at the end, and that rename removes the side file. ``resume=True``
continues from the side file (else from the map itself, e.g. after ``max_frames``) and ends
with the same map as an uninterrupted run with the same seed
(bit for bit on the same machine and thread count). No optimiser state outlives a frame
(Algorithm 1 and eq. (1) each start a fresh Adam), so none needs saving. Runs are seeded and
deterministic on CPU: every random draw comes from the state's numpy / torch generators, and
gathers use ``index_select`` (whose backward is deterministic, unlike advanced indexing's).

Speed: the decoder's last layer (L x D) dominates; the decoder is frozen during eq. (1) (no
weight gradients), so eq. (1) runs that layer in its Gram form (:mod:`.gram`: one L x L product an iteration for the cosines and their
gradient, the targets projected once per frame). ``precision="auto"`` (the default) runs
the decoder's products in bfloat16 where the CPU has AMX/AVX512-BF16 or the GPU supports it
(:func:`lilmaps_cli.device.resolve_precision`; eq. (1) through a frozen bfloat16 copy of the
decoder per frame, Algorithm 1's replay as :func:`.adaptive.optimize` does it), ``"fp32"``
everywhere. ``threads=1`` avoids torch's threads waiting on each other when other jobs share
the cores (docs/speed.md has the numbers).
"""

from __future__ import annotations

import contextlib
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..config import MappingConfig, to_dict
from ..datasets.schedule import frame_schedule
from ..datasets.store import Dataset
from ..device import resolve_device, resolve_precision
from ..errors import InputFormatError, LilmapsError, NumericalError, StorageError
from ..mapheader import LILMAPS_KIND, MapHeader
from ..memory import MemoryCap
from ..progress import ProgressCallback, report
from ..validate.dataset import voxel_face_caution
from . import adaptive, track
from .frame import algorithm1, map_frame
from .mapfile import MapState, load_decoder_from_map
from .resume import check_resume_agrees, partial_path, resume_point
from .validate import validate_config

#: depth points of a frame checked for lying on voxel faces (a plane on the grid holds a
#: share of them in the tens of %, which a few thousand measure well)
FACE_CHECK_POINTS = 4096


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
    # "recorded" | "replayed" (mapping/track.py) | "" ; for a replay, the recording run's
    # Algorithm 1 seconds of the frames this run took from it (not in decoder_seconds)
    decoder_track: str = ""
    track_decoder_seconds: float = 0.0
    # what the map may not mean elsewhere: the first frame of this run whose depth points
    # lie on voxel faces (validate.dataset.voxel_face_caution), once
    cautions: list[str] = field(default_factory=list)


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
                                generator=state.torch_gen, encoding_std=cfg.encoding_std)
        state.decoder_steps += int(res.new_features > 0)
    else:
        path = Path(init)
        if not path.is_file():
            raise InputFormatError("--decoder-init is neither 'adaptive', 'pretrained' nor "
                                   "an existing map file", path=path)
        state.decoder, state.memory = load_decoder_from_map(path, cfg, ds.embedding_dim,
                                                            device)
    state.decoder_frozen = True
    state.decoder_seconds += time.perf_counter() - t0
    return state


def _header(ds: Dataset, state: MapState, digest: str) -> MapHeader:
    return MapHeader(kind=LILMAPS_KIND, dataset_source=ds.source,
                     dataset_path=str(Path(ds.path).resolve()), text_encoder=ds.text_encoder,
                     prompt=ds.prompt, label_names=list(ds.label_names),
                     label_embeddings=ds.label_embeddings, config=to_dict(state.cfg),
                     stats=_stats(state), dataset_digest=digest)


def _stats(state: MapState) -> dict:
    return {"frames": state.frames_done, "seconds": round(state.elapsed_seconds, 3),
            "decoder_steps": state.decoder_steps, "known_features": len(state.memory),
            "voxels_per_level": state.octree.voxels_per_level(),
            "map_bytes": state.nbytes(), "final_loss": state.last_loss}


def run_mapping(dataset_path: str | Path, out_path: str | Path, cfg: MappingConfig, *,
                on_progress: ProgressCallback | None = None, resume: bool = False,
                allow_empty: bool = False, record_track: str | Path | None = None,
                replay_track: str | Path | None = None) -> MappingSummary:
    """Map a prepared dataset into a LiLMaps map file at ``out_path``.

    With ``resume=True``, continue from the last checkpoint (``out_path`` + ``.partial``,
    else ``out_path`` itself); the algorithm settings must equal the map's
    (``max_frames``, ``checkpoint_every``, ``device`` and ``threads`` may differ). Nothing
    to resume is an error. Without it, a checkpoint of an interrupted run at
    ``out_path.partial`` is an error too (resume it or delete it). A run in which no frame
    gives a point is an :class:`InputFormatError` unless ``allow_empty``; a non-finite
    value stops it with a :class:`NumericalError` naming the frame and the stage.

    ``record_track`` writes Algorithm 1's decoder track to that path (from the first frame:
    not with ``resume``); ``replay_track`` takes Algorithm 1 from such a track, recorded by
    a run with the same settings but for ``update`` and the run-only fields, and gives the
    map that run would give with this ``update`` (:mod:`.track`).
    """
    validate_config(cfg)
    track.check_track_options(cfg, record_track, replay_track, resume)
    out_path = Path(out_path)
    if out_path.is_dir():
        raise LilmapsError("the output path is a directory; give a map file name",
                           path=out_path)
    if Path(dataset_path).exists() and out_path.exists() and out_path.samefile(dataset_path):
        raise LilmapsError("the map would replace the dataset it is made from; choose "
                           "another output name", path=out_path)
    part = partial_path(out_path)
    if not resume and part.exists():
        raise LilmapsError(f"{part.name} holds the checkpoint of an interrupted run: "
                           "continue it with --resume, or delete it to start afresh",
                           path=part)
    device = resolve_device(cfg.device)
    threads_before = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _run(dataset_path, out_path, cfg, device, on_progress, resume, allow_empty,
                    record_track, replay_track)
    finally:
        torch.set_num_threads(threads_before)


def _decoder_stage(stack: contextlib.ExitStack, state: MapState, ds: Dataset,
                   record: str | Path | None, replay: str | Path | None
                   ) -> track.TrackRecorder | track.TrackReplay | None:
    """The run's stand-in for Algorithm 1, if it records or replays a decoder track."""
    if record is None and replay is None:
        return None
    precision = resolve_precision(state.cfg.precision, state.device)
    if record is not None:
        return stack.enter_context(track.TrackRecorder(record, state, precision, ds.source,
                                                       algorithm1))
    return stack.enter_context(track.TrackReplay(replay, state, precision, ds.source))


def _save_or_stop(state: MapState, path: Path, header: MapHeader, part: Path) -> None:
    """Save ``state`` to ``path``; a write the storage refuses stops the run, and the error
    says what is kept: the last good checkpoint ``part`` (the save is atomic)."""
    try:
        state.save(path, header)
    except StorageError as e:
        kept = (f"; the run stops, the last good checkpoint {part} is kept (--resume "
                "continues from it)" if part.exists() else "; the run stops, nothing was written")
        raise StorageError(e.message + kept, path=e.path) from None


def _run(dataset_path: str | Path, out_path: Path, cfg: MappingConfig, device: torch.device,
         on_progress: ProgressCallback | None, resume: bool, allow_empty: bool,
         record_track: str | Path | None = None, replay_track: str | Path | None = None
         ) -> MappingSummary:
    part = partial_path(out_path)
    src = out_path
    with Dataset(dataset_path) as ds, contextlib.ExitStack() as stack:
        from ..encoders.input_variants import make_input_source

        digest = ds.content_digest()  # once: every checkpoint's header carries it
        if resume:
            point = resume_point(out_path)
            src = point.path
            state, old_header = MapState.load(src, device)
            check_resume_agrees(point, cfg, ds)
            if (old_header.dataset_source != ds.source
                    or state.embedding_dim != ds.embedding_dim
                    or old_header.label_names != list(ds.label_names)):
                raise LilmapsError(f"the map was built from another dataset "
                                   f"({old_header.dataset_source!r}), cannot resume it with "
                                   f"{ds.source!r}", path=src)
            state.cfg = cfg
        else:
            state = _initial_state(cfg, ds, device)
        resumed_from = state.frames_done
        stage = _decoder_stage(stack, state, ds, record_track, replay_track)
        source = make_input_source(ds, cfg.inputs, seed=cfg.seed)
        schedule = frame_schedule(ds.n_frames, cfg.frame_step, cfg.max_frames)
        total = len(schedule)
        frame_seconds: list[float] = []
        frame_points: list[int] = []
        memory_cap = MemoryCap()
        cautions: list[str] = []
        run_start = time.perf_counter()
        for pos in range(state.frames_done, total):
            t0 = time.perf_counter()
            index = schedule[pos]
            lpc = source(ds.frame(index))
            if not cautions and len(lpc):  # every frame until one is on the grid, cheaply
                every = max(1, len(lpc) // FACE_CHECK_POINTS)
                caution = voxel_face_caution(lpc.points[::every], f"{ds.path}, frame {index}",
                                             what="its depth points",
                                             cell=cfg.octree.leaf_size)
                if caution is not None:
                    cautions.append(caution)
            try:
                st = map_frame(state, lpc, stage)
            except NumericalError as e:
                kept = (f"; the last good checkpoint {part.name} is kept" if part.exists()
                        else "; nothing was written") + " (is a learning rate too high?)"
                raise NumericalError(e.message + kept, path=ds.path, frame=index) from e
            except InputFormatError as e:
                if e.frame is not None:
                    raise
                raise InputFormatError(e.message, path=e.path or ds.path, frame=index,
                                       field=e.field) from e
            memory_cap.after_frame()  # freed arrays back to the system once they add up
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
                _save_or_stop(state, part, _header(ds, state, digest), part)
                state.elapsed_seconds += time.perf_counter() - t_ck
            frame_points.append(st.points)
            report(on_progress, pos + 1, total, loss=st.loss, known=len(state.memory),
                   voxels=len(state.counts),
                   fps=len(frame_seconds) / max(time.perf_counter() - run_start, 1e-9))
        if not allow_empty and len(state.counts) == 0:
            raise InputFormatError(
                f"no frame of the {total} mapped gave a point (every depth pixel 0 or beyond "
                f"{cfg.inputs.max_depth:g} m, or no label for any): nothing to map",
                path=ds.path, field="frames/depth")
        if frame_seconds or resumed_from == 0 or src != out_path:
            _save_or_stop(state, out_path, _header(ds, state, digest), part)  # atomically
        part.unlink(missing_ok=True)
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
        resumed_from=resumed_from,
        decoder_track="" if stage is None else (
            "recorded" if isinstance(stage, track.TrackRecorder) else "replayed"),
        track_decoder_seconds=getattr(stage, "recorded_seconds", 0.0), cautions=cautions)
