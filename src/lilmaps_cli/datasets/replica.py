"""Replica sequences in NICE-SLAM's layout (``replica:DIR``): an RGB-D recording with poses.

``DIR`` holds ``results/frame<i>.jpg`` (colour), ``results/depth<i>.png`` (16-bit,
``depth_scale`` = 6553.5 per metre, 0 = no depth) and ``traj.txt``: line ``k`` the k-th
frame's camera-to-world pose, 16 numbers of a row-major 4x4 (OpenCV camera axes, as NICE-SLAM
writes them; it flips y and z into its own convention when reading). Frame order is the
numeric order of ``<i>``; the k-th image pair takes the k-th pose.

Intrinsics: ``--intrinsics``; without it, NICE-SLAM's camera of these renders
(:data:`NICE_SLAM_CAMERA`) when the images are its 1200x680, an error otherwise. There is
no ground truth (``has_gt`` false).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..config import PrepareOptions
from ..errors import InputFormatError, LilmapsError
from ..fileio import read_text
from ..geometry import camera_matrix, is_rigid
from .imageio import check_shape, image_size, read_depth_png, read_rgb
from .source import SceneSource, no_gt
from .source_options import ReplicaOptions
from .store import Frame

#: (width, height) -> fx, fy, cx, cy of NICE-SLAM's Replica renders (configs/Replica)
NICE_SLAM_CAMERA = {(1200, 680): (600.0, 600.0, 599.5, 339.5)}


def _numbered(folder: Path, prefix: str, suffixes: tuple[str, ...], field: str
              ) -> dict[int, Path]:
    pattern = re.compile(rf"{prefix}(\d+)$")
    out: dict[int, Path] = {}
    for p in folder.iterdir():
        m = pattern.match(p.stem)
        if m and p.suffix.lower() in suffixes and p.is_file():
            i = int(m.group(1))
            if i in out:
                raise InputFormatError(f"two files for frame {i}: {out[i].name}, {p.name}",
                                       path=folder, frame=i, field=field)
            out[i] = p
    if not out:
        raise InputFormatError(f"no {prefix}<i>{'/'.join(suffixes)} files (NICE-SLAM's "
                               "Replica layout: results/frame*.jpg, results/depth*.png, "
                               "traj.txt)", path=folder, field=field)
    return out


def read_trajectory(path: Path) -> np.ndarray:
    """``traj.txt``: one row-major 4x4 camera-to-world per non-empty line -> (N, 4, 4)."""
    if not path.is_file():
        raise InputFormatError("missing traj.txt (one row-major 4x4 camera-to-world per "
                               "line)", path=path, field="pose")
    poses = []
    for lineno, line in enumerate(read_text(path, field="pose").splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            vals = np.array([float(v) for v in parts], np.float64)
        except ValueError:
            raise InputFormatError(f"line {lineno}: not a list of numbers", path=path,
                                   field="pose") from None
        if vals.size != 16:
            raise InputFormatError(f"line {lineno}: a pose needs 16 numbers (4x4), got "
                                   f"{vals.size}", path=path, field="pose")
        pose = vals.reshape(4, 4)
        if not np.all(np.isfinite(pose)) or not is_rigid(pose, atol=1e-3):
            raise InputFormatError(f"line {lineno}: not a rigid pose (rotation not "
                                   "orthonormal, last row not 0 0 0 1, or not finite)",
                                   path=path, field="pose")
        poses.append(pose)
    if not poses:
        raise InputFormatError("no pose line", path=path, field="pose")
    return np.stack(poses)


def load_replica_source(dir: str | Path, opts: PrepareOptions) -> SceneSource:
    """A Replica / NICE-SLAM sequence as a :class:`SceneSource` without GT (module doc)."""
    root = Path(dir)
    results = root / "results"
    if not results.is_dir():
        raise InputFormatError("missing folder results/ (NICE-SLAM's Replica layout: "
                               "results/frame*.jpg, results/depth*.png, traj.txt)",
                               path=results, field="frames")
    scale = opts.source_options(ReplicaOptions).depth_scale
    if not scale > 0 or not np.isfinite(scale):
        raise LilmapsError(f"--depth-scale must be > 0, got {scale}", field="depth_scale")
    depth = _numbered(results, "depth", (".png",), "depth")
    colour = _numbered(results, "frame", (".jpg", ".jpeg", ".png"), "rgb")
    poses = read_trajectory(root / "traj.txt")
    indices = sorted(depth)
    lacking = sorted(set(depth) ^ set(colour))
    if lacking:
        i = lacking[0]
        have, miss = ("depth", "frame") if i in depth else ("frame", "depth")
        raise InputFormatError(f"{have}{i} has no {miss}{i} image", path=results, frame=i,
                               field="rgb" if miss == "frame" else "depth")
    if len(poses) != len(indices):
        raise InputFormatError(f"traj.txt holds {len(poses)} poses for {len(indices)} frames",
                               path=root / "traj.txt", field="pose")
    if opts.frames is not None:
        indices = indices[:int(opts.frames)]
    width, height = image_size(depth[indices[0]], indices[0], "depth")
    fxfycxcy = opts.intrinsics or NICE_SLAM_CAMERA.get((width, height))
    if fxfycxcy is None:
        raise LilmapsError(f"replica recordings of {width}x{height} need --intrinsics "
                           "fx,fy,cx,cy (NICE-SLAM's camera is for 1200x680 renders)",
                           field="intrinsics")
    intr = camera_matrix(width, height, intrinsics=fxfycxcy)
    with_rgb = bool(opts.with_rgb)

    def frames() -> Iterator[Frame]:
        for k, i in enumerate(indices):
            d = read_depth_png(depth[i], i, scale)
            check_shape(d, width, height, depth[i], i, "depth")
            rgb = read_rgb(colour[i], i, "rgb", size=(width, height)) if with_rgb else None
            yield Frame(index=k, pose=poses[k], depth=d, rgb=rgb)

    points, labels = no_gt()
    extra = {"reader": "replica", "depth_scale": scale,
             "intrinsics": "given" if opts.intrinsics else "NICE-SLAM's default",
             "frame_indices": [int(indices[0]), int(indices[-1])]}
    return SceneSource(
        spec=f"replica:{root}", label_names=[], gt_points=points, gt_labels=labels,
        intrinsics=intr, width=width, height=height, n_frames=len(indices), frames=frames,
        has_semantic=False, has_rgb=with_rgb, extra=extra, has_gt=False)
