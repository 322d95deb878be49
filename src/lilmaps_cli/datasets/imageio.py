"""Frame files of real datasets (png / jpg / npy / pose txt) read with errors that say where.

Every reader takes the frame index so that an error names the file, the frame and the field.
Also the helpers that list a folder of frame files in the numeric order of their index
(``000012.png``, ``5LpN3gDmAk7_12.npy`` and ``12.jpg`` all have index 12).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputFormatError
from ..fileio import read_text
from ..validate.core import shown

_INDEX = re.compile(r"(\d+)$")


def frame_index(path: Path) -> int | None:
    """The integer at the end of the file's stem, or None."""
    m = _INDEX.search(path.stem)
    return int(m.group(1)) if m else None


def indexed_files(folder: Path, suffixes: tuple[str, ...], field: str) -> list[tuple[int, Path]]:
    """``(index, path)`` of the frame files in ``folder`` sorted by index.

    Raises when the folder is missing, holds no such file, a name has no index or two files
    share one.
    """
    if not folder.is_dir():
        raise InputFormatError("missing folder", path=folder, field=field)
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes]
    if not files:
        raise InputFormatError(f"no {'/'.join(suffixes)} files in folder", path=folder,
                               field=field)
    out: dict[int, Path] = {}
    for p in files:
        i = frame_index(p)
        if i is None:
            raise InputFormatError("file name has no frame index (expected e.g. 000012"
                                   f"{p.suffix})", path=p, field=field)
        if i in out:
            raise InputFormatError(f"two files for frame index {i}: {out[i].name}, {p.name}",
                                   path=folder, frame=i, field=field)
        out[i] = p
    return sorted(out.items())


def check_same_indices(lists: dict[str, tuple[Path, list[tuple[int, Path]]]]) -> None:
    """All frame-file lists must hold the same frame indices; the first frame one folder
    lacks is named, e.g. ``depth/000003.npy missing (rgb/ has 000003.png)``."""
    items = list(lists.items())
    field0, (folder0, files0) = items[0]
    by0 = dict(files0)
    for field, (folder, files) in items[1:]:
        by = dict(files)
        if by.keys() == by0.keys():
            continue
        lacking = sorted(set(by0) - set(by))
        if lacking:  # this folder lacks a frame the first one has
            i, have, have_folder, short, short_files = lacking[0], by0, folder0, folder, files
            short_field = field
        else:
            i = sorted(set(by) - set(by0))[0]
            have, have_folder, short, short_files, short_field = by, folder, folder0, files0, \
                field0
        suffix = short_files[0][1].suffix if short_files else have[i].suffix
        raise InputFormatError(f"{short.name}/{have[i].stem}{suffix} missing ({have_folder.name}"
                               f"/ has {have[i].name})", path=short, frame=i, field=short_field)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _decode(path: Path, flags: int, frame: int, field: str, what: str = "image") -> np.ndarray:
    """Decode an image file with OpenCV (bytes read here, so any path works and a missing
    file is an error that says so, not a silent ``None``)."""
    import cv2

    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise InputFormatError(f"cannot read {what} ({e})", path=path, frame=frame,
                               field=field) from e
    img = cv2.imdecode(buf, flags) if buf.size else None
    if img is None:
        raise InputFormatError(f"cannot read {what} (not a PNG/JPG image OpenCV decodes)",
                               path=path, frame=frame, field=field)
    return img


def image_size(path: Path, frame: int, field: str) -> tuple[int, int]:
    """(width, height) of an image file: from a PNG's IHDR header (its first 24 bytes,
    nothing decoded), decoding other formats."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except OSError as e:
        raise InputFormatError(f"cannot read image ({e})", path=path, frame=frame,
                               field=field) from e
    if head[:8] == _PNG_SIGNATURE and head[12:16] == b"IHDR":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    import cv2

    img = _decode(path, cv2.IMREAD_UNCHANGED, frame, field)
    return int(img.shape[1]), int(img.shape[0])


def read_rgb(path: Path, frame: int, field: str = "rgb",
             size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a png/jpg (grey, palette and alpha images converted, the
    EXIF orientation ignored); resized to ``size`` = (w, h) if given (pixel-area averaging
    when shrinking, bilinear when enlarging)."""
    import cv2

    bgr = _decode(path, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION, frame, field)
    if size is not None and (bgr.shape[1], bgr.shape[0]) != tuple(size):
        w, h = int(size[0]), int(size[1])
        shrink = w <= bgr.shape[1] and h <= bgr.shape[0]
        bgr = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA if shrink
                         else cv2.INTER_LINEAR)
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def read_depth_png_mm(path: Path, frame: int, field: str = "depth") -> np.ndarray:
    """(H, W) float32 metres from a 16-bit png in millimetres (0 = invalid)."""
    return read_depth_png(path, frame, 1000.0, field)


def read_depth_png(path: Path, frame: int, scale: float, field: str = "depth") -> np.ndarray:
    """(H, W) float32 metres from a 16-bit png of ``scale`` units per metre (1000: millimetres;
    TUM 5000, Replica 6553.5; 0 = invalid)."""
    import cv2

    arr = _decode(path, cv2.IMREAD_UNCHANGED, frame, field, "depth image")
    unit = "millimetres" if scale == 1000.0 else f"1/{scale:g} m"
    if arr.dtype != np.uint16:
        raise InputFormatError(f"depth png must be 16-bit {unit}, got "
                               f"{8 * arr.dtype.itemsize}-bit pixels", path=path, frame=frame,
                               field=field)
    if arr.ndim != 2:
        raise InputFormatError(f"depth image must be single-channel, got shape {arr.shape}",
                               path=path, frame=frame, field=field)
    return (arr.astype(np.float64) / float(scale)).astype(np.float32)


def npy_shape(path: Path, frame: int, field: str) -> tuple[int, ...]:
    """Shape of an .npy array, reading only its header."""
    try:
        return tuple(np.load(path, mmap_mode="r", allow_pickle=False).shape)
    except (OSError, ValueError) as e:
        raise InputFormatError(f"cannot read .npy ({e})", path=path, frame=frame,
                               field=field) from e


def read_npy(path: Path, frame: int, field: str) -> np.ndarray:
    """An array from an .npy file (no pickle); a trailing singleton channel is dropped."""
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputFormatError(f"cannot read .npy ({e})", path=path, frame=frame,
                               field=field) from e
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise InputFormatError(f"expected an (H, W) array, got shape {arr.shape}", path=path,
                               frame=frame, field=field)
    return arr


def check_depth(depth: np.ndarray, path: Path, frame: int, field: str = "depth") -> np.ndarray:
    """Depth in metres must be finite and >= 0 (0 = invalid); returns it as float32."""
    depth = np.asarray(depth, dtype=np.float32)
    bad_nan = ~np.isfinite(depth)
    if bad_nan.any():
        r, c = np.argwhere(bad_nan)[0]
        raise InputFormatError(f"NaN or infinite depth ({int(bad_nan.sum())} pixels, first at "
                               f"row {r}, col {c})", path=path, frame=frame, field=field)
    neg = depth < 0
    if neg.any():
        r, c = np.argwhere(neg)[0]
        raise InputFormatError(f"negative depth ({int(neg.sum())} pixels, first at row {r}, "
                               f"col {c}: {depth[r, c]:.3f})", path=path, frame=frame,
                               field=field)
    return depth


def check_shape(arr: np.ndarray, width: int, height: int, path: Path, frame: int,
                field: str) -> None:
    if arr.shape[:2] != (height, width):
        raise InputFormatError(f"image is {arr.shape[1]}x{arr.shape[0]}, the sequence is "
                               f"{width}x{height}", path=path, frame=frame, field=field)


def read_numbers(path: Path, frame: int | None, field: str) -> np.ndarray:
    """All whitespace-separated numbers of a small text file, as float64."""
    text = read_text(path, field=field, frame=frame)
    values = []
    for token in text.split():
        try:
            values.append(float(token))
        except ValueError:
            raise InputFormatError(f"not a list of numbers ({shown(token)} is not a number)",
                                   path=path, frame=frame, field=field) from None
    return np.array(values, dtype=np.float64)
