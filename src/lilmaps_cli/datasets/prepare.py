"""``prepare``: a scene source -> the prepared dataset h5 (GT points, frames, label embeddings).

``prepare_dataset(spec, out, opts)`` parses the source spec (``synthetic[:NAME]``,
``vlmaps:DIR``, ``scannet:DIR``, ``mesh:PATH``), gets a :class:`SceneSource` from its
reader, embeds the label names with the text encoder ``opts.text_encoder`` (prompt
``opts.prompt``), and streams the frames into :class:`DatasetWriter`, which writes to a
temporary file renamed into place at the end: an interrupted or failed prepare leaves no
file under the output name (and an older file there untouched).

``opts.world_offset`` (``--world-offset``) moves the world frame: every pose and GT point
plus the offset (:func:`.source.moved_world`), for a scene whose planes lie on voxel faces.

``opts.label_set`` (``--label-set``) maps the source's categories onto a label set's classes
first (:mod:`.label_sets`); its name goes into the dataset's ``label_set`` attribute.

Label names are stored in natural text form (``"tv monitor"``, not ``tv_monitor``) so that
queries by name find them; the names a reader gave, when different, are kept in
``extra["source_label_names"]``.

A recording without ground truth (the source's ``has_gt`` false) gets a vocabulary instead
of labels: ``opts.labels`` (``--labels``), the classes of ``opts.label_set``, the labels of
a table text encoder, or matterport21's (:func:`.label_sets.recording_vocabulary`); the
dataset holds no ``gt/`` arrays and its ``has_gt`` attribute is false.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..config import PrepareOptions
from ..errors import InputFormatError, LilmapsError
from ..labels import natural_name
from ..progress import ProgressCallback, report
from ..validate.options import check_prepare_options
from .label_sets import apply_label_set, load_label_set, recording_vocabulary
from .observed import frame_observes, observed_record
from .source import SceneSource, moved_world
from .sources import load_source, parse_source_spec
from .store import DatasetHeader, DatasetWriter


@dataclass
class PrepareSummary:
    path: Path
    source: str
    frames: int
    width: int
    height: int
    n_gt_points: int
    labels: list[str]
    seconds: float
    text_encoder: str = ""
    embedding_dim: int = 0
    fps: float = 0.0  # frames per second of rendering/reading + writing
    label_set: str = ""  # the label set the categories were mapped onto ("" = none)
    has_gt: bool = True
    notes: dict[str, str] = field(default_factory=dict)  # the source's summary rows
    cautions: list[str] = field(default_factory=list)  # e.g. degenerate mesh faces dropped


def make_encoder(spec: str, prompt: str):
    """The text encoder (a seam for tests; imports the encoders on demand)."""
    from ..encoders.text import make_text_encoder

    return make_text_encoder(spec, prompt)


def _check_source(src: SceneSource) -> None:
    if src.n_frames <= 0:
        raise InputFormatError("the source has no frames", path=src.spec, field="frames")
    if not src.has_gt:
        return
    k = len(src.label_names)
    if k == 0:
        raise InputFormatError("the source has no labels", path=src.spec, field="labels")
    if len(src.gt_points) == 0:
        raise InputFormatError("the source has no ground-truth points", path=src.spec,
                               field="gt/points")
    if len(src.gt_points) != len(src.gt_labels):
        raise InputFormatError("ground-truth points and labels differ in number",
                               path=src.spec, field="gt/labels")
    if len(src.gt_labels) and int(np.max(src.gt_labels)) >= k:
        raise InputFormatError(f"ground-truth label {int(np.max(src.gt_labels))} is out of "
                               f"range for {k} labels", path=src.spec, field="gt/labels")


def _with_vocabulary(src: SceneSource, opts: PrepareOptions, label_set, encoder
                     ) -> tuple[SceneSource, str]:
    """``src`` with its labels and the label set's name: a recording without GT takes its
    vocabulary (module docstring); a labelled source its categories, mapped onto the label
    set if one is given."""
    if not src.has_gt:
        if opts.gt_region != "all":
            raise LilmapsError(f"--gt-region {opts.gt_region} needs ground truth; "
                               f"{src.spec} has none (an unlabelled recording)",
                               field="gt_region")
        names, set_name = recording_vocabulary(opts.labels, label_set,
                                               getattr(encoder, "labels", None))
        return replace(src, label_names=names), set_name
    if opts.labels is not None:
        raise LilmapsError(f"--labels names the vocabulary of a recording without GT; "
                           f"{src.spec} has its own labels (map them with --label-set)",
                           field="labels")
    if label_set is not None:
        return apply_label_set(src, label_set), label_set.name
    return src, ""


def prepare_dataset(source_spec: str, out_path: str | Path, opts: PrepareOptions,
                    on_progress: ProgressCallback | None = None) -> PrepareSummary:
    """Prepare ``source_spec`` into the dataset file ``out_path`` (atomically)."""
    t0 = time.perf_counter()
    out_path = Path(out_path)
    parse_source_spec(source_spec)  # bad specs and options fail before any work
    check_prepare_options(opts)
    label_set = load_label_set(opts.label_set) if opts.label_set is not None else None
    encoder = make_encoder(opts.text_encoder, opts.prompt)
    src = load_source(source_spec, opts)
    _check_source(src)
    src = moved_world(src, opts.world_offset)
    src, label_set_name = _with_vocabulary(src, opts, label_set, encoder)
    names = [natural_name(n) for n in src.label_names]
    if len(set(names)) != len(names):
        raise InputFormatError("label names are not unique after normalisation: "
                               f"{names}", path=src.spec, field="labels")
    emb = np.asarray(encoder.encode(names), np.float32)
    if emb.shape != (len(names), encoder.dim):
        raise LilmapsError(f"text encoder {encoder.spec!r} returned {emb.shape} embeddings "
                           f"for {len(names)} labels")
    extra = dict(src.extra)
    if names != list(src.label_names):
        extra["source_label_names"] = list(src.label_names)
    extra["text_encoder_dim"] = int(encoder.dim)
    extra["frames"] = int(src.n_frames)
    header = DatasetHeader(
        source=src.spec, label_names=names, label_embeddings=emb, gt_points=src.gt_points,
        gt_labels=src.gt_labels, intrinsics=np.asarray(src.intrinsics, np.float64),
        width=int(src.width), height=int(src.height), text_encoder=encoder.spec,
        prompt=encoder.prompt, extra=extra, label_set=label_set_name, has_gt=src.has_gt)
    with_rgb = bool(src.has_rgb and opts.with_rgb)
    if opts.gt_region not in ("all", "observed"):
        raise LilmapsError(f"--gt-region must be 'all' or 'observed', got {opts.gt_region!r}",
                           field="gt_region")
    seen = np.zeros(len(src.gt_points), bool) if opts.gt_region == "observed" else None
    count = 0
    t_frames = time.perf_counter()
    with DatasetWriter(out_path, header, src.n_frames, with_semantic=src.has_semantic,
                       with_rgb=with_rgb) as writer:
        for frame in src.frames():
            _check_frame(frame, src, count)
            writer.add_frame(frame)
            if seen is not None:
                seen |= frame_observes(src.gt_points, frame, header.intrinsics, header.width,
                                       header.height, tol=opts.gt_tol)
            count += 1
            elapsed = time.perf_counter() - t_frames
            report(on_progress, count, src.n_frames, fps=count / max(elapsed, 1e-9))
        if count != src.n_frames:
            raise InputFormatError(f"the source yielded {count} frames, announced "
                                   f"{src.n_frames}", path=src.spec, field="frames")
        if seen is not None:
            extra["gt_observed"] = observed_record(int(seen.sum()), len(seen), opts.gt_tol)
            writer.replace_gt(src.gt_points[seen], src.gt_labels[seen], extra)
    seconds = time.perf_counter() - t0
    return PrepareSummary(
        path=out_path, source=src.spec, frames=count, width=int(src.width),
        height=int(src.height),
        n_gt_points=int(len(src.gt_points) if seen is None else seen.sum()), labels=names,
        seconds=seconds, text_encoder=encoder.spec, embedding_dim=int(encoder.dim),
        fps=count / max(time.perf_counter() - t_frames, 1e-9),
        label_set=header.label_set, has_gt=src.has_gt, notes=dict(src.notes),
        cautions=list(src.cautions))


def _check_frame(frame, src: SceneSource, k: int) -> None:
    if k >= src.n_frames:
        raise InputFormatError(f"the source yielded more than the {src.n_frames} frames it "
                               "announced", path=src.spec, frame=k, field="frames")
    if frame.depth.shape != (src.height, src.width):
        raise InputFormatError(f"depth is {frame.depth.shape[1]}x{frame.depth.shape[0]}, "
                               f"expected {src.width}x{src.height}", path=src.spec, frame=k,
                               field="depth")

