"""Per-pixel features computed elsewhere (``--encoder features:PATH``): the features file.

The contract (HDF5) between any external per-pixel encoder (LSeg, OpenSeg, MaskCLIP,
SigLIP, ...) and ``lilmaps map --input encoder``; ``lilmaps encode`` writes it too::

    attrs: format ("lilmaps-features"), version (1), encoder (free text: what made them)
    features   (T, h, w, D) float16 or float32: one map per dataset frame, in frame order
    valid      (T, h, w) bool (optional): False = no feature in that cell

``T`` is the prepared dataset's frame count and ``D`` its label embeddings' dimension. A map
covers the whole image at any resolution ``h x w``: pixel ``(v, u)`` of an ``H x W`` frame
takes the feature of cell ``(floor(v * h / H), floor(u * w / W))``. Features need not be
normalised (rows are scaled to unit length when read); a cell that is masked invalid or all
zero carries no feature. Non-finite values are allowed only in cells masked invalid.

:func:`check_features_file` validates a file on open (attributes, shapes, dtypes, frame
count and dimension against the dataset, finite values frame by frame); every mismatch is
one :class:`~lilmaps_cli.errors.InputFormatError` line naming the file and the field (the
rules live with the other file kinds' in :mod:`lilmaps_cli.validate.features`).
:class:`FeaturesFile` reads one frame at a time, so memory stays at one frame whatever T is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import InputFormatError, LilmapsError
from ..fileio import H5Output, create_array
from ..signals import raise_if_stopped
from ..validate.core import read_array
from ..validate.features import STORED_DTYPES, VERSION

if TYPE_CHECKING:
    import h5py

    from ..datasets.store import Dataset, Frame

FORMAT = "lilmaps-features"


@dataclass(frozen=True)
class FeaturesInfo:
    """What a valid features file holds."""

    path: Path
    encoder: str  # attrs["encoder"]
    frames: int  # T
    height: int  # h
    width: int  # w
    dim: int  # D
    dtype: str  # "float16" | "float32"
    has_valid: bool


def _attr_text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def check_features_file(f: h5py.File, path: str | Path, *, frames: int | None = None,
                        dim: int | None = None, check_values: bool = True) -> FeaturesInfo:
    """Validate an open features file against the contract (module doc) and, where given,
    the dataset's frame count ``frames`` and embedding dimension ``dim``
    (:func:`lilmaps_cli.validate.validate_features`; with ``check_values`` every frame is
    read once, one at a time)."""
    from ..validate import validate_features

    chk = validate_features(f, path, frames=frames, dim=dim, check_values=check_values)
    return FeaturesInfo(Path(path), str(chk.value("encoder")), chk.dims["T"], chk.dims["h"],
                        chk.dims["w"], chk.dims["D"], str(f["features"].dtype),
                        chk.has("valid"))


class FeaturesFile:
    """Reads a features file frame by frame (use as a context manager or call :meth:`close`)."""

    def __init__(self, path: str | Path, *, frames: int | None = None, dim: int | None = None,
                 check_values: bool = True) -> None:
        from ..fileio import open_h5

        self.path = Path(path)
        self._f = open_h5(self.path, "features")
        try:
            self.info = check_features_file(self._f, self.path, frames=frames, dim=dim,
                                            check_values=check_values)
        except BaseException:
            self._f.close()
            raise
        self._feats = self._f["features"]
        self._valid = self._f["valid"] if self.info.has_valid else None

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``index``: ``(features (h, w, D) float32 as stored, valid (h, w) bool)``;
        invalid cells (masked, non-finite or all zero) hold zeros."""
        if not 0 <= index < self.info.frames:
            raise InputFormatError(f"frame {index} out of range 0..{self.info.frames - 1}",
                                   path=self.path, field="features")
        feats = read_array(self._feats, self.path, index, frame=index).astype(np.float32)
        ok = np.isfinite(feats).all(axis=-1)
        if self._valid is not None:
            ok &= read_array(self._valid, self.path, index, frame=index).astype(bool)
        feats[~ok] = 0.0
        ok &= np.any(feats != 0.0, axis=-1)
        return feats, ok

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> FeaturesFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FeaturesFileEncoder:
    """``--encoder features:PATH``: the stored feature map of each frame as stored (the
    ``encoder`` input variant scales rows to unit length), cells without a feature all zero
    (the :class:`PixelEncoder` interface)."""

    def __init__(self, path: str | Path, dataset: Dataset | None) -> None:
        self.file = FeaturesFile(path, frames=None if dataset is None else dataset.n_frames,
                                 dim=None if dataset is None else dataset.embedding_dim)
        self.name = f"features:{path}"
        self.dim = self.file.info.dim

    def encode(self, frame: Frame) -> np.ndarray:
        return self.file.read(frame.index)[0]

    def close(self) -> None:
        self.file.close()


def from_spec(rest: str, spec: str, dataset: Dataset | None, seed: int = 0
              ) -> FeaturesFileEncoder:
    """``features:PATH`` (the seed is unused: the features are what the file holds)."""
    if not rest.strip():
        raise LilmapsError(f"encoder {spec!r}: expected features:PATH (a lilmaps features "
                           "file, e.g. from `lilmaps encode`)")
    return FeaturesFileEncoder(Path(rest.strip()).expanduser(), dataset)


def check_spec(rest: str, spec: str, dataset: Dataset) -> None:
    """Before any work: the features file opens and fits ``dataset`` (frames, dimension);
    its values are checked when mapping reads them."""
    if not rest.strip():
        raise LilmapsError(f"encoder {spec!r}: expected features:PATH (a lilmaps features "
                           "file, e.g. from `lilmaps encode`)")
    FeaturesFile(Path(rest.strip()).expanduser(), frames=dataset.n_frames,
                 dim=dataset.embedding_dim, check_values=False).close()


# -- writing ------------------------------------------------------------------------------

PARTIAL_FORMAT = "lilmaps-features-partial"
FLOAT16_MAX = float(np.finfo(np.float16).max)


class FeaturesWriter:
    """Writes a features file frame by frame into ``PATH.partial`` and renames it to ``PATH``
    when every announced frame is there, so an interrupted run never leaves a half file
    under the final name and a rerun with the same ``key`` continues where it stopped.

    The partial file is a features file with ``attrs["format"] = "lilmaps-features-partial"``,
    ``attrs["key"]`` (what it is a partial result of) and ``done`` (T,) bool: the frames
    written so far. Its datasets are created with the first frame (its grid and dimension).
    Frames that are never written keep ``valid`` False (no feature).
    """

    def __init__(self, path: str | Path, *, frames: int, key: str, encoder: str,
                 dtype: str = "float16", attrs: dict[str, Any] | None = None) -> None:
        if np.dtype(dtype) not in STORED_DTYPES:
            raise LilmapsError(f"features dtype must be float16 or float32, got {dtype!r}")
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.frames, self.key, self.encoder = int(frames), key, encoder
        self.dtype = np.dtype(dtype)
        self.attrs = dict(attrs or {})
        self.resumed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = self._reopen() if self.partial.exists() else None
        if f is None:
            self._output = H5Output(self.partial, self.path)
            f = self._output.__enter__()
            try:
                f.attrs["format"] = PARTIAL_FORMAT
                f.attrs["version"] = VERSION
                f.attrs["key"] = key
                create_array(f, "done", shape=(self.frames,), dtype=bool, fillvalue=False)
            except BaseException:
                self._abandon()
                raise
        self._f = f

    def _reopen(self) -> h5py.File | None:
        """The partial file of an interrupted run with the same key, or None (a partial file
        of something else, or one a kill left unreadable, is started afresh)."""
        self._output = H5Output(self.partial, self.path, mode="r+")
        try:
            f = self._output.__enter__()
        except OSError:
            return None
        try:
            ok = (_attr_text(f.attrs.get("format", "")) == PARTIAL_FORMAT
                  and _attr_text(f.attrs.get("key", "")) == self.key
                  and "done" in f and f["done"].shape == (self.frames,)
                  and ("features" not in f or f["features"].dtype == self.dtype))
            if ok:
                f["done"][()]  # a kill can leave the file's metadata unreadable
        except Exception:
            ok = False
        if not ok:
            self._output.close()
            return None
        self.resumed = True
        return f

    @property
    def done(self) -> np.ndarray:
        """(T,) bool: the frames already written (by this run or an interrupted one)."""
        return np.asarray(self._f["done"][()], dtype=bool)

    @property
    def grid(self) -> tuple[int, int, int]:
        """(h, w, D) of the frames written so far ((0, 0, 0) before the first)."""
        if "features" not in self._f:
            return (0, 0, 0)
        _, h, w, d = self._f["features"].shape
        return int(h), int(w), int(d)

    def _create(self, h: int, w: int, d: int) -> None:
        f = self._f
        create_array(f, "features", shape=(self.frames, h, w, d), dtype=self.dtype,
                     chunks=(1, h, w, d), fillvalue=0)
        create_array(f, "valid", shape=(self.frames, h, w), dtype=bool, chunks=(1, h, w),
                     fillvalue=False)

    def write(self, index: int, features: np.ndarray, valid: np.ndarray | None = None) -> None:
        """Store frame ``index``: ``features (h, w, D)``; ``valid (h, w)`` defaults to the
        cells that are finite and not all zero."""
        feats = np.asarray(features)
        if feats.ndim != 3:
            raise ValueError(f"frame features must be (h, w, D), got {feats.shape}")
        ok = np.isfinite(feats).all(axis=-1) & np.any(feats != 0, axis=-1)
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool)
        with np.errstate(over="ignore"):
            stored = np.where(ok[..., None], feats, 0).astype(self.dtype)
        if self.dtype == np.float16 and not np.isfinite(stored).all():
            raise LilmapsError(f"frame {index}: features beyond float16's range "
                               f"(|x| > {FLOAT16_MAX:g}); store them as float32",
                               path=self.path)
        if "features" not in self._f:
            self._create(*feats.shape)
        if self._f["features"].shape[1:] != feats.shape:
            raise ValueError(f"frame {index}: features {feats.shape}, earlier frames "
                             f"{self._f['features'].shape[1:]}")
        self._f["features"][index] = stored
        self._f["valid"][index] = ok
        self._f["done"][index] = True
        self._f.flush()
        self._check()

    def finish(self) -> Path:
        """Close the file as a features file and rename it to its final name."""
        import os

        f = self._f
        if "features" not in f:
            raise LilmapsError("no frame was encoded: nothing to write", path=self.path)
        del f["done"]
        f.attrs["format"] = FORMAT
        f.attrs["encoder"] = self.encoder
        del f.attrs["key"]
        for k, v in self.attrs.items():
            f.attrs[k] = v
        self._output.close()
        self._check()
        raise_if_stopped()
        os.replace(self.partial, self.path)
        return self.path

    def _check(self) -> None:
        """A write the storage refused: the partial file is not a consistent state to
        continue from, so it goes (one :class:`StorageError` naming the output)."""
        if self._output.failed:
            try:
                self._output.check(needed=self._output.size)
            finally:
                self._abandon()

    def _abandon(self) -> None:
        self._output.close()
        self.partial.unlink(missing_ok=True)

    def close(self) -> None:
        """Stop without finishing (the partial file stays for a rerun to continue)."""
        self._output.close()
