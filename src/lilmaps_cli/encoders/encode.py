"""``lilmaps encode DATASET.h5 --encoder SPEC -o FEATURES.h5``: run a per-pixel encoder once
over a prepared dataset and store its features (the features file of :mod:`.features`).

Frames are encoded one at a time (or ``batch_size`` at a time where the encoder takes
batches: MaskCLIP on a GPU) and written as they come into ``FEATURES.h5.partial``; the final
name appears only when every frame is there. A rerun with the same dataset, spec, seed,
frames and dtype continues from the frames the partial file holds. The simulated encoder is
deterministic per seed and frame, so a resumed file equals an uninterrupted one.

``device`` reaches the encoders that run a network (``maskclip``: ``device=`` of its spec,
unless the spec sets it); the simulated encoder runs on the CPU (numpy) whatever it is.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import LilmapsError
from ..progress import ProgressCallback, report
from .features import FeaturesWriter

ENCODABLE = "simulated[:key=value,...] or maskclip:ARCH:WEIGHTS[,key=value,...]"


@dataclass
class EncodeSummary:
    path: str
    encoder: str  # the spec
    frames: int  # frames encoded (by this run and an interrupted one)
    encoded: int  # frames encoded by this run
    resumed: int  # frames an interrupted run had already written
    dataset_frames: int  # T: frames in the file (frames not encoded carry no feature)
    grid: tuple[int, int]  # (h, w)
    dim: int
    dtype: str
    seconds: float
    file_bytes: int


def spec_with_device(spec: str, device: str) -> str:
    """``maskclip:ARCH:WEIGHTS[,opts]`` with ``device=DEVICE`` added unless it has one;
    other specs unchanged."""
    spec = spec.strip()
    if not spec.startswith("maskclip:") or device in ("", "auto"):
        return spec
    _, _, rest = spec.partition(":")
    _, _, weights_opts = rest.partition(":")
    _, _, opts = weights_opts.partition(",")
    if any(p.strip().startswith("device=") for p in opts.split(",")):
        return spec
    return f"{spec},device={device}"


def describe(spec: str, seed: int, source: str) -> str:
    """The features file's ``encoder`` attribute: what made the features."""
    from .. import __version__

    scheme = spec.partition(":")[0]
    what = {"simulated": "the simulated LSeg-like encoder (a model of LSeg's errors built "
                         "from the scene's ground truth)",
            "maskclip": "MaskCLIP dense CLIP features"}.get(scheme, scheme)
    return f"{spec}: {what}; seed {seed}; dataset {source}; lilmaps {__version__}"


def _key(dataset_path: Path, spec: str, seed: int, frames: Sequence[int], dtype: str,
         grid: Sequence[int] | None = None) -> str:
    """What a partial features file is a partial result of. ``grid``: the encoder's cell
    grid where it has a fixed one (the simulated encoder's default cell follows the image
    size since a later version: a partial file of the earlier cells is not continued)."""
    st = dataset_path.stat()
    payload = {"dataset": str(dataset_path.resolve()), "size": st.st_size,
               "mtime_ns": st.st_mtime_ns, "spec": spec, "seed": int(seed), "dtype": dtype,
               "frames": hashlib.sha256(np.asarray(frames, np.int64).tobytes()).hexdigest()}
    if grid is not None:
        payload["grid"] = [int(g) for g in grid]
    return json.dumps(payload, sort_keys=True)


def encode_dataset(dataset_path: str | Path, spec: str, out_path: str | Path, *,
                   seed: int = 0, device: str = "auto", frames: Sequence[int] | None = None,
                   dtype: str = "float16", batch_size: int = 1,
                   on_progress: ProgressCallback | None = None) -> EncodeSummary:
    """Encode the frames ``frames`` (default: all) of a prepared dataset with the per-pixel
    encoder ``spec`` into the features file ``out_path`` (module doc)."""
    from ..datasets.store import open_dataset
    from .per_pixel import make_pixel_encoder

    dataset_path, out_path = Path(dataset_path), Path(out_path)
    scheme = spec.strip().partition(":")[0]
    if scheme not in ("simulated", "maskclip"):
        raise LilmapsError(f"lilmaps encode runs {ENCODABLE}, not {spec!r}")
    if dtype not in ("float16", "float32"):
        raise LilmapsError(f"--dtype must be float16 or float32, got {dtype!r}")
    if batch_size < 1:
        raise LilmapsError(f"--batch-size must be >= 1, got {batch_size}")
    if out_path.is_dir():
        raise LilmapsError("the output path is a directory; give a features file name",
                           path=out_path)
    if device not in ("", "auto"):
        from ..mapping.mapper import resolve_device

        resolve_device(device)  # "cuda" without a GPU: a clear error now
    spec = spec_with_device(spec, device)
    t0 = time.perf_counter()
    with open_dataset(dataset_path) as ds:
        todo_frames = list(range(ds.n_frames)) if frames is None else [int(i) for i in frames]
        bad = [i for i in todo_frames if not 0 <= i < ds.n_frames]
        if bad:
            raise LilmapsError(f"frame {bad[0]} out of range 0..{ds.n_frames - 1}",
                               path=dataset_path)
        if not todo_frames:
            raise LilmapsError("no frames to encode", path=dataset_path)
        encoder = make_pixel_encoder(spec, ds, seed=seed)
        writer = FeaturesWriter(out_path, frames=ds.n_frames,
                                key=_key(dataset_path, spec, seed, todo_frames, dtype,
                                         getattr(encoder, "grid", None)),
                                encoder=describe(spec, seed, ds.source), dtype=dtype,
                                attrs={"spec": spec, "seed": int(seed),
                                       "dataset_source": ds.source})
        try:
            done = writer.done
            resumed = int(done[todo_frames].sum())
            todo = [i for i in todo_frames if not done[i]]
            batch_fn = getattr(encoder, "encode_batch", None)
            step = batch_size if batch_fn is not None else 1
            count = resumed
            report(on_progress, count, len(todo_frames))
            for s in range(0, len(todo), step):
                chunk = [ds.frame(i) for i in todo[s:s + step]]
                feats = batch_fn(chunk) if batch_fn is not None and step > 1 \
                    else [encoder.encode(fr) for fr in chunk]
                for fr, fe in zip(chunk, feats, strict=True):
                    writer.write(fr.index, fe)
                count += len(chunk)
                report(on_progress, count, len(todo_frames),
                       fps=(count - resumed) / max(time.perf_counter() - t0, 1e-9))
            grid = writer.grid
            path = writer.finish()
        finally:
            writer.close()
            close = getattr(encoder, "close", None)
            if close is not None:
                close()
    return EncodeSummary(path=str(path), encoder=spec, frames=len(todo_frames),
                         encoded=len(todo), resumed=resumed, dataset_frames=len(done),
                         grid=grid[:2], dim=grid[2], dtype=str(np.dtype(dtype)),
                         seconds=time.perf_counter() - t0, file_bytes=path.stat().st_size)
