"""TUM RGB-D sequences (``tum:DIR``): an unlabelled RGB-D recording with poses.

``DIR`` holds the layout of the TUM RGB-D benchmark's sequences:

* ``rgb.txt`` and ``depth.txt``: lines ``timestamp filename`` (seconds; the file relative to
  ``DIR``), comment lines starting with ``#``;
* ``groundtruth.txt``: lines ``timestamp tx ty tz qx qy qz qw``, the camera-to-world pose of
  the colour camera's optical frame (OpenCV axes: x right, y down, z forward), quaternion
  scalar last; kept in the recording's own world frame (its z need not be up);
* depth PNGs of 16-bit integers, ``depth_scale`` (5000) per metre, 0 = no depth.

Association: depth is the reference. Each depth frame takes the colour image and the pose
nearest in time, each within ``max_dt`` seconds (20 ms); a depth frame without one of them
is skipped and counted (``notes["skipped"]``, ``extra["association"]``). The camera is
``--intrinsics`` (``opts.intrinsics``): TUM publishes one per sensor, offered as the presets
``fr1``, ``fr2``, ``fr3`` (:data:`~.source_options.TUM_INTRINSICS`). Colour images of another
size than the depth are resized to it; without colour (``--no-rgb``) ``rgb.txt`` is not
read and only the pose is associated. There is no ground truth (``has_gt`` false).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import PrepareOptions
from ..errors import InputFormatError, LilmapsError
from ..fileio import read_text
from ..geometry import camera_matrix
from ..validate.core import shown
from .imageio import check_shape, image_size, read_depth_png, read_rgb
from .source import SceneSource, no_gt
from .source_options import TUM_INTRINSICS, TumOptions
from .store import Frame

#: a pose quaternion's norm may differ from 1 by this much (files print 4 decimals)
QUATERNION_NORM_TOL = 1e-2


@dataclass
class StampedFiles:
    """The lines of ``rgb.txt`` / ``depth.txt``: times, files and their line numbers."""

    path: Path
    times: np.ndarray  # (N,) float64 seconds
    files: list[Path]
    lines: list[int]


def _stamped_lines(path: Path, field: str) -> Iterator[tuple[int, list[str]]]:
    if not path.is_file():
        raise InputFormatError(f"missing {path.name} (a TUM sequence holds rgb.txt, depth.txt "
                               "and groundtruth.txt)", path=path, field=field)
    for lineno, line in enumerate(read_text(path, field=field).splitlines(), start=1):
        text = line.strip()
        if text and not text.startswith("#"):
            yield lineno, text.split()


def _time(token: str, path: Path, lineno: int, field: str, line: list[str]) -> float:
    try:
        t = float(token)
    except ValueError:
        t = float("nan")
    if not np.isfinite(t):
        raise InputFormatError(f"line {lineno}: the timestamp {shown(token)} is not a number "
                               f"(line {shown(' '.join(line))})", path=path, field=field)
    return t


def read_stamped_files(path: Path, field: str) -> StampedFiles:
    """``rgb.txt`` / ``depth.txt``: one ``timestamp filename`` per line."""
    times, files, lines = [], [], []
    for lineno, parts in _stamped_lines(path, field):
        if len(parts) != 2:
            raise InputFormatError(f"line {lineno}: expected 'timestamp filename', got "
                                   f"{shown(' '.join(parts))}", path=path, field=field)
        times.append(_time(parts[0], path, lineno, field, parts))
        files.append(path.parent / parts[1])
        lines.append(lineno)
    if not times:
        raise InputFormatError("no 'timestamp filename' line", path=path, field=field)
    return StampedFiles(path, np.array(times, np.float64), files, lines)


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``groundtruth.txt`` -> ``(times (N,), camera-to-world poses (N, 4, 4))``."""
    from .vlmaps import quaternion_to_matrix

    times, rows = [], []
    for lineno, parts in _stamped_lines(path, "pose"):
        if len(parts) != 8:
            raise InputFormatError(f"line {lineno}: expected 'timestamp tx ty tz qx qy qz qw' "
                                   f"(8 numbers), got {len(parts)} fields", path=path,
                                   field="pose")
        times.append(_time(parts[0], path, lineno, "pose", parts))
        try:
            row = [float(v) for v in parts[1:]]
        except ValueError:
            raise InputFormatError(f"line {lineno}: not a number in "
                                   f"{shown(' '.join(parts))}", path=path, field="pose") from None
        if not np.all(np.isfinite(row)):
            raise InputFormatError(f"line {lineno}: the pose is not finite (nan/inf)",
                                   path=path, field="pose")
        norm = float(np.linalg.norm(row[3:]))
        if abs(norm - 1.0) > QUATERNION_NORM_TOL:
            raise InputFormatError(f"line {lineno}: the quaternion's norm is {norm:.4f} "
                                   "(must be 1)", path=path, field="pose")
        rows.append(row)
    if not rows:
        raise InputFormatError("no pose line", path=path, field="pose")
    arr = np.array(rows, np.float64)
    poses = np.tile(np.eye(4), (len(arr), 1, 1))
    poses[:, :3, :3] = quaternion_to_matrix(arr[:, 3:])
    poses[:, :3, 3] = arr[:, :3]
    return np.array(times, np.float64), poses


def nearest_within(ref: np.ndarray, times: np.ndarray, max_dt: float) -> np.ndarray:
    """For each time in ``ref`` the index of the nearest of ``times`` (ties: the earlier),
    or -1 when none lies within ``max_dt`` seconds."""
    order = np.argsort(times, kind="stable")
    sorted_t = times[order]
    right = np.clip(np.searchsorted(sorted_t, ref), 0, len(sorted_t) - 1)
    left = np.clip(right - 1, 0, len(sorted_t) - 1)
    take_left = np.abs(ref - sorted_t[left]) <= np.abs(sorted_t[right] - ref)
    best = np.where(take_left, left, right)
    ok = np.abs(sorted_t[best] - ref) <= max_dt
    return np.where(ok, order[best], -1)


def intrinsics_matrix(opts: PrepareOptions, reader: str) -> np.ndarray:
    """The 3x3 camera of ``--intrinsics``; a one-line error when it was not given."""
    if opts.intrinsics is None:
        raise LilmapsError(f"{reader} recordings need --intrinsics fx,fy,cx,cy (their files do "
                           f"not hold the camera){_presets_hint(reader)}", field="intrinsics")
    return camera_matrix(1, 1, intrinsics=opts.intrinsics)


def _presets_hint(reader: str) -> str:
    return f"; TUM's sensors: --intrinsics {'|'.join(TUM_INTRINSICS)}" if reader == "tum" else ""


def skip_note(counts: dict[str, int], max_dt: float) -> str:
    """``"3 without colour within 20 ms, 1 without pose"`` ("" when nothing was skipped)."""
    parts = [f"{n} without {what}" for what, n in counts.items() if n]
    if parts:
        parts[0] += f" within {1000 * max_dt:g} ms"
    return ", ".join(parts)


def load_tum_source(dir: str | Path, opts: PrepareOptions) -> SceneSource:
    """A TUM RGB-D sequence as a :class:`SceneSource` without GT (module docstring)."""
    root = Path(dir)
    if not root.is_dir():
        raise InputFormatError("no such folder", path=root)
    tum = opts.source_options(TumOptions)
    if not tum.depth_scale > 0 or not np.isfinite(tum.depth_scale):
        raise LilmapsError(f"--depth-scale must be > 0, got {tum.depth_scale}",
                           field="depth_scale")
    if not tum.max_dt >= 0 or not np.isfinite(tum.max_dt):
        raise LilmapsError(f"--max-dt must be >= 0 seconds, got {tum.max_dt}", field="max_dt")
    intr = intrinsics_matrix(opts, "tum")
    depth = read_stamped_files(root / "depth.txt", "depth")
    colour = read_stamped_files(root / "rgb.txt", "rgb") if opts.with_rgb else None
    gt_times, gt_poses = read_groundtruth(root / "groundtruth.txt")

    pose_at = nearest_within(depth.times, gt_times, tum.max_dt)
    rgb_at = (nearest_within(depth.times, colour.times, tum.max_dt) if colour is not None
              else np.zeros(len(depth.times), np.int64))
    skipped = {"colour": int(np.sum(rgb_at < 0)),
               "pose": int(np.sum((rgb_at >= 0) & (pose_at < 0)))}
    keep = np.flatnonzero((rgb_at >= 0) & (pose_at >= 0))
    keep = keep[np.argsort(depth.times[keep], kind="stable")]
    if opts.frames is not None:
        keep = keep[:int(opts.frames)]
    if len(keep) == 0:
        raise InputFormatError(f"no depth frame has a colour image and a pose within "
                               f"{1000 * tum.max_dt:g} ms (--max-dt)", path=depth.path,
                               field="depth")
    for k in keep:
        for listed, i in ((depth, k), *(((colour, rgb_at[k]),) if colour is not None else ())):
            if not listed.files[i].is_file():
                raise InputFormatError(f"line {listed.lines[i]} of {listed.path.name} names a "
                                       "missing file", path=listed.files[i],
                                       field="rgb" if listed is colour else "depth")
    width, height = image_size(depth.files[keep[0]], 0, "depth")
    poses = gt_poses[pose_at[keep]]
    depth_files = [depth.files[k] for k in keep]
    rgb_files = [colour.files[rgb_at[k]] for k in keep] if colour is not None else None

    def frames() -> Iterator[Frame]:
        for n, path in enumerate(depth_files):
            d = read_depth_png(path, n, tum.depth_scale)
            check_shape(d, width, height, path, n, "depth")
            rgb = (read_rgb(rgb_files[n], n, "rgb", size=(width, height))
                   if rgb_files is not None else None)
            yield Frame(index=n, pose=poses[n], depth=d, rgb=rgb)

    points, labels = no_gt()
    note = skip_note(skipped, tum.max_dt)
    extra = {"reader": "tum", "depth_scale": tum.depth_scale,
             "association": {"reference": "depth", "max_dt": tum.max_dt,
                             "depth_frames": len(depth.times),
                             "skipped_without_colour": skipped["colour"],
                             "skipped_without_pose": skipped["pose"]},
             "time_range": [float(depth.times[keep[0]]), float(depth.times[keep[-1]])]}
    return SceneSource(
        spec=f"tum:{root}", label_names=[], gt_points=points, gt_labels=labels,
        intrinsics=intr, width=width, height=height, n_frames=len(keep), frames=frames,
        has_semantic=False, has_rgb=rgb_files is not None, extra=extra, has_gt=False,
        notes={"skipped": note} if note else {})
