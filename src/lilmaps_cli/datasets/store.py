"""The prepared dataset (h5): the contract between ``prepare`` and ``map``/``eval``.

Layout (DESIGN.md)::

    attrs: format ("lilmaps-dataset"), version, source, text_encoder, prompt,
           label_set ("" = the source's own categories; else e.g. "matterport21"),
           has_gt (absent = true; false: an unlabelled recording without gt/)
    labels/names        (K,) utf-8 strings
    labels/embeddings   (K, D) float32, L2-normalised
    gt/points           (N, 3) float32, world                    (absent when has_gt false)
    gt/labels           (N,) int32 index into labels/names, -1 = unlabelled     (idem)
    camera/intrinsics   (3, 3) float64; attrs width, height
    frames/pose         (T, 4, 4) float64 camera-to-world
    frames/depth        (T, H, W) float32 metres, 0 = invalid   (chunked, compressed)
    frames/semantic     (T, H, W) int32 label index, -1 = none   (optional)
    frames/rgb          (T, H, W, 3) uint8                       (optional)

Writing is streamed frame by frame (:class:`DatasetWriter`) into a temporary file that is
renamed into place when complete. Reading is lazy (:class:`Dataset`): frames are read one
at a time, each checked as it is read (:mod:`lilmaps_cli.validate.dataset`).
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..fileio import H5Output, atomic_path, create_array, open_h5
from ..vectors import normalize_rows

FORMAT = "lilmaps-dataset"
VERSION = 1


@dataclass
class Frame:
    """One RGB-D frame of a prepared dataset."""

    index: int
    pose: np.ndarray  # (4, 4) float64 camera-to-world
    depth: np.ndarray  # (H, W) float32 metres, 0 = invalid
    semantic: np.ndarray | None = None  # (H, W) int32 label index, -1 = none
    rgb: np.ndarray | None = None  # (H, W, 3) uint8


@dataclass
class DatasetHeader:
    """Everything of a dataset except the frames."""

    source: str
    label_names: list[str]
    label_embeddings: np.ndarray  # (K, D) float32, L2-normalised
    gt_points: np.ndarray  # (N, 3) float32
    gt_labels: np.ndarray  # (N,) int32, -1 = unlabelled
    intrinsics: np.ndarray  # (3, 3) float64
    width: int
    height: int
    text_encoder: str = "minilm"
    prompt: str = "{}"
    extra: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable provenance
    label_set: str = ""  # the label set the source's categories were mapped onto ("" = none)
    has_gt: bool = True  # False: an unlabelled recording (no gt/ arrays; labels = a vocabulary)


class DatasetWriter:
    """Streams a prepared dataset to ``path`` (atomically: the file appears when closed).

    Use as a context manager::

        with DatasetWriter(path, header, n_frames, with_semantic=True, with_rgb=True) as w:
            for frame in frames:
                w.add_frame(frame)
    """

    def __init__(self, path: str | Path, header: DatasetHeader, n_frames: int, *,
                 with_semantic: bool = True, with_rgb: bool = True) -> None:
        self.path = Path(path)
        self.header = header
        self.n_frames = n_frames
        self.with_semantic = with_semantic
        self.with_rgb = with_rgb
        self._count = 0
        self._stack = contextlib.ExitStack()
        self._output: H5Output
        self._header_bytes = 0
        self._file: h5py.File | None = None

    def __enter__(self) -> DatasetWriter:
        self._stack = contextlib.ExitStack()
        with self._stack:
            tmp = self._stack.enter_context(atomic_path(self.path))
            self._output = H5Output(tmp, self.path)
            self._file = self._stack.enter_context(self._output)
            self._write_header()
            self._file.flush()
            self._header_bytes = self._output.size
            self._stack = self._stack.pop_all()
        return self

    def _write_header(self) -> None:
        f, h = self._file, self.header
        assert f is not None
        f.attrs["format"] = FORMAT
        f.attrs["version"] = VERSION
        f.attrs["source"] = h.source
        f.attrs["text_encoder"] = h.text_encoder
        f.attrs["prompt"] = h.prompt
        f.attrs["label_set"] = h.label_set
        f.attrs["extra"] = json.dumps(h.extra)
        f.attrs["has_gt"] = bool(h.has_gt)
        emb = normalize_rows(h.label_embeddings)
        if emb.shape[0] != len(h.label_names):
            raise ValueError("label_embeddings and label_names disagree in length")
        create_array(f, "labels/names", data=np.array(h.label_names, dtype=h5py.string_dtype()))
        create_array(f, "labels/embeddings", data=emb)
        if h.has_gt:
            create_array(f, "gt/points", data=np.asarray(h.gt_points, np.float32),
                         compression="gzip", compression_opts=1)
            create_array(f, "gt/labels", data=np.asarray(h.gt_labels, np.int32),
                         compression="gzip", compression_opts=1)
        cam = create_array(f, "camera/intrinsics", data=np.asarray(h.intrinsics, np.float64))
        cam.attrs["width"] = int(h.width)
        cam.attrs["height"] = int(h.height)
        t, hh, ww = self.n_frames, int(h.height), int(h.width)
        create_array(f, "frames/pose", shape=(t, 4, 4), dtype=np.float64)
        create_array(f, "frames/depth", shape=(t, hh, ww), dtype=np.float32,
                     chunks=(1, hh, ww), compression="gzip", compression_opts=1)
        if self.with_semantic:
            create_array(f, "frames/semantic", shape=(t, hh, ww), dtype=np.int32,
                         chunks=(1, hh, ww), compression="gzip", compression_opts=1)
        if self.with_rgb:
            create_array(f, "frames/rgb", shape=(t, hh, ww, 3), dtype=np.uint8,
                         chunks=(1, hh, ww, 3), compression="gzip", compression_opts=1)

    def add_frame(self, frame: Frame) -> None:
        f = self._file
        assert f is not None, "use DatasetWriter as a context manager"
        i = self._count
        if i >= self.n_frames:
            raise ValueError(f"more frames than announced ({self.n_frames})")
        f["frames/pose"][i] = frame.pose
        f["frames/depth"][i] = frame.depth
        if self.with_semantic:
            f["frames/semantic"][i] = (frame.semantic if frame.semantic is not None else -1)
        if self.with_rgb and frame.rgb is not None:
            f["frames/rgb"][i] = frame.rgb
        self._count += 1
        if self._output.failed:  # stop at the first refused write, not at the last frame
            per_frame = max(0, self._output.size - self._header_bytes) / self._count
            self._output.check(needed=int(self._header_bytes + per_frame * self.n_frames),
                               about=True)

    def replace_gt(self, points: np.ndarray, labels: np.ndarray,
                   extra: dict[str, Any] | None = None) -> None:
        """Replace the GT point cloud (and optionally ``extra``) before the file is closed,
        e.g. to keep only the GT points the frames observed."""
        f = self._file
        assert f is not None, "use DatasetWriter as a context manager"
        del f["gt/points"], f["gt/labels"]
        create_array(f, "gt/points", data=np.asarray(points, np.float32),
                     compression="gzip", compression_opts=1)
        create_array(f, "gt/labels", data=np.asarray(labels, np.int32),
                     compression="gzip", compression_opts=1)
        if extra is not None:
            f.attrs["extra"] = json.dumps(extra)

    def __exit__(self, exc_type, exc, tb) -> None:
        assert self._file is not None
        if exc_type is None and self._count != self.n_frames:
            err = ValueError(f"wrote {self._count} frames, announced {self.n_frames}")
            self._stack.__exit__(type(err), err, None)
            raise err
        self._stack.__exit__(exc_type, exc, tb)  # closes the file, then renames or removes


def write_dataset(path: str | Path, header: DatasetHeader, frames: list[Frame]) -> None:
    """Write a whole dataset at once (small datasets, tests)."""
    with_sem = any(fr.semantic is not None for fr in frames)
    with_rgb = any(fr.rgb is not None for fr in frames)
    with DatasetWriter(path, header, len(frames), with_semantic=with_sem, with_rgb=with_rgb) as w:
        for fr in frames:
            w.add_frame(fr)


class Dataset:
    """Lazy reader of a prepared dataset. Use as a context manager or call :meth:`close`."""

    def __init__(self, path: str | Path) -> None:
        from ..validate import validate_dataset

        self.path = Path(path)
        self._f = open_h5(self.path, "dataset")
        try:
            chk = validate_dataset(self._f, self.path)
            self.label_names: list[str] = [str(n) for n in chk.read("labels/names")]
            self.label_embeddings: np.ndarray = chk.read("labels/embeddings").astype(np.float32)
            self.intrinsics: np.ndarray = chk.read("camera/intrinsics").astype(np.float64)
            self.poses: np.ndarray = chk.read("frames/pose").astype(np.float64)
        except BaseException:
            self._f.close()
            raise
        self._chk = chk
        self.source: str = chk.value("source")
        self.text_encoder: str = chk.value("text_encoder", default="")
        self.prompt: str = chk.value("prompt", default="{}")
        self.label_set: str = chk.value("label_set", default="")
        self.extra: dict[str, Any] = chk.value("extra", default={})
        self.width = int(chk.dims["W"])
        self.height = int(chk.dims["H"])
        self.has_semantic = chk.has("frames/semantic")
        self.has_rgb = chk.has("frames/rgb")
        self.has_gt = bool(chk.value("has_gt", default=True))
        self._gt_points: np.ndarray | None = None
        self._gt_labels: np.ndarray | None = None

    # -- header -----------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(self.poses.shape[0])

    @property
    def embedding_dim(self) -> int:
        return int(self.label_embeddings.shape[1])

    def require_gt(self, needed_by: str) -> None:
        """A one-line error when this dataset has no ground truth and ``needed_by`` needs it
        (:func:`lilmaps_cli.validate.dataset.require_gt`)."""
        from ..validate.dataset import require_gt

        require_gt(self.has_gt, self.path, needed_by)

    @property
    def gt_points(self) -> np.ndarray:
        self.require_gt("reading gt/points")
        if self._gt_points is None:
            self._gt_points = self._chk.read("gt/points").astype(np.float32)
        return self._gt_points

    @property
    def gt_labels(self) -> np.ndarray:
        self.require_gt("reading gt/labels")
        if self._gt_labels is None:
            self._gt_labels = self._chk.read("gt/labels").astype(np.int32)
        return self._gt_labels

    def header(self) -> DatasetHeader:
        no_points, no_labels = np.zeros((0, 3), np.float32), np.zeros(0, np.int32)
        return DatasetHeader(
            source=self.source, label_names=list(self.label_names),
            label_embeddings=self.label_embeddings,
            gt_points=self.gt_points if self.has_gt else no_points,
            gt_labels=self.gt_labels if self.has_gt else no_labels,
            intrinsics=self.intrinsics, width=self.width,
            height=self.height, text_encoder=self.text_encoder, prompt=self.prompt,
            extra=dict(self.extra), label_set=self.label_set, has_gt=self.has_gt)

    def content_digest(self) -> str:
        """A short SHA-256 of what every evaluation of this dataset rests on: the label
        names and embeddings, the camera, the poses and the GT points and labels (not the
        frames' images, which would mean decompressing all of them). Two files with the
        same digest hold the same scene to the bit, wherever they were prepared (a
        manifest records it: a scene rendered on another machine can differ in a point)."""
        import hashlib

        h = hashlib.sha256()
        h.update("\n".join(self.label_names).encode())
        h.update(np.asarray([self.width, self.height], np.int64).tobytes())
        gt = (self.gt_points, self.gt_labels) if self.has_gt else ()
        for a in (self.label_embeddings, self.intrinsics, self.poses, *gt):
            h.update(str(a.shape).encode())
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]

    # -- frames -----------------------------------------------------------------------
    def frame(self, index: int) -> Frame:
        """Frame ``index``, its depth (finite, >= 0) and semantic labels (in range) checked
        as they are read (an :class:`InputFormatError` naming the frame otherwise)."""
        if not 0 <= index < self.n_frames:
            raise IndexError(f"frame {index} out of range 0..{self.n_frames - 1}")
        chk = self._chk
        return Frame(
            index=index,
            pose=self.poses[index],
            depth=chk.read("frames/depth", index),
            semantic=chk.read("frames/semantic", index) if self.has_semantic else None,
            rgb=chk.read("frames/rgb", index) if self.has_rgb else None,
        )

    def frames(self, indices: list[int] | range | None = None) -> Iterator[Frame]:
        for i in (range(self.n_frames) if indices is None else indices):
            yield self.frame(i)

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_dataset(path: str | Path) -> Dataset:
    return Dataset(path)
