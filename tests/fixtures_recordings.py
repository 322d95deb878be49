"""Unlabelled RGB-D recordings written from a built-in scene, in the REAL on-disk layouts.

* TUM RGB-D: ``rgb.txt`` / ``depth.txt`` (``# `` comments, ``timestamp filename``),
  ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``), ``rgb/*.png``, ``depth/*.png``
  (uint16, 5000 per metre). Timestamps carry jitter; chosen frames lose their colour image
  or their pose, so that the association and its skip counts are tested.
* Replica in NICE-SLAM's layout: ``results/frame<i>.jpg``, ``results/depth<i>.png`` (uint16,
  6553.5 per metre), ``traj.txt`` (a row-major 4x4 per line).
* A ScanNet SensReader export without its labels ply: ``color/``, ``depth/`` (uint16 mm),
  ``pose/``, ``intrinsic/intrinsic_depth.txt``.

The scene is ``synthetic:studio`` read through its source (frames with depth, RGB, semantic
images and poses, the camera, the GT points), small enough for fast tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from lilmaps_cli.config import PrepareOptions
from lilmaps_cli.datasets.sources import load_source


@dataclass
class Scene:
    """The source scene's frames, camera and GT, as arrays."""

    depth: np.ndarray  # (T, H, W) float32 metres
    rgb: np.ndarray  # (T, H, W, 3) uint8
    semantic: np.ndarray  # (T, H, W) int32 index into label_names
    poses: np.ndarray  # (T, 4, 4) camera-to-world
    intrinsics: np.ndarray  # (3, 3)
    label_names: list[str]
    gt_points: np.ndarray
    gt_labels: np.ndarray

    @property
    def fxfycxcy(self) -> str:
        k = self.intrinsics
        return ",".join(repr(float(v)) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))


def studio_scene(frames: int = 8, width: int = 64, height: int = 48) -> Scene:
    src = load_source("synthetic:studio", PrepareOptions(frames=frames, width=width,
                                                         height=height, density=300.0))
    fr = list(src.frames())
    return Scene(np.stack([f.depth for f in fr]), np.stack([f.rgb for f in fr]),
                 np.stack([f.semantic for f in fr]), np.stack([f.pose for f in fr]),
                 np.asarray(src.intrinsics, np.float64), list(src.label_names),
                 np.asarray(src.gt_points), np.asarray(src.gt_labels))


def depth_png(path: Path, depth: np.ndarray, scale: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    q = np.round(np.asarray(depth, np.float64) * scale)
    assert q.max() < 65536, "depth beyond the 16-bit range"
    assert cv2.imwrite(str(path), q.astype(np.uint16))


def colour_image(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


@dataclass
class TumRecording:
    root: Path
    kept: list[int]  # source frames that must come out, in order
    no_colour: list[int]  # source frames skipped for want of a colour image
    no_pose: list[int]  # ... of a pose


def write_tum(root: Path, scene: Scene, *, drop_colour: tuple[int, ...] = (2,),
              late_colour: tuple[int, ...] = (5,), drop_pose: tuple[int, ...] = (4,),
              seed: int = 0) -> TumRecording:
    """``scene`` as a TUM sequence at 30 Hz. Colour stamps are jittered by up to 5 ms (22 ms
    late for ``late_colour`` frames: beyond the 20 ms default), poses by up to 4 ms, plus one
    far pose between two frames; ``drop_*`` frames lose theirs."""
    rng = np.random.default_rng(seed)
    t0 = 1305031102.175304
    times = t0 + np.arange(len(scene.depth)) / 30.0
    depth_lines, rgb_lines, gt_lines = [], [], []
    for k, t in enumerate(times):
        depth_png(root / "depth" / f"{t:.6f}.png", scene.depth[k], 5000.0)
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
        if k not in drop_colour:
            tc = t + (0.022 if k in late_colour else rng.uniform(-0.005, 0.005))
            colour_image(root / "rgb" / f"{tc:.6f}.png", scene.rgb[k])
            rgb_lines.append(f"{tc:.6f} rgb/{tc:.6f}.png")
        if k not in drop_pose:
            R = scene.poses[k, :3, :3]
            q = Rotation.from_matrix(R).as_quat()  # x y z w
            tp = t + rng.uniform(-0.004, 0.004)
            gt_lines.append(f"{tp:.4f} " + " ".join(f"{v:.9f}" for v in scene.poses[k, :3, 3])
                            + " " + " ".join(f"{v:.9f}" for v in q))
    # a pose between frames 0 and 1, nearer to neither than their own
    gt_lines.insert(1, f"{times[0] + 0.0166:.4f} 9 9 9 0 0 0 1")
    header = "# {}\n# file: 'rgbd_dataset_freiburg1_xyz.bag'\n# timestamp {}\n"
    (root / "depth.txt").write_text(header.format("depth maps", "filename")
                                    + "\n".join(depth_lines) + "\n")
    (root / "rgb.txt").write_text(header.format("color images", "filename")
                                  + "\n".join(rgb_lines) + "\n")
    (root / "groundtruth.txt").write_text(header.format("ground truth trajectory",
                                                        "tx ty tz qx qy qz qw")
                                          + "\n".join(gt_lines) + "\n")
    no_colour = [k for k in range(len(times)) if k in drop_colour or k in late_colour]
    no_pose = [k for k in drop_pose if k not in no_colour]
    kept = [k for k in range(len(times)) if k not in no_colour and k not in no_pose]
    return TumRecording(root, kept, no_colour, no_pose)


def write_replica(root: Path, scene: Scene) -> Path:
    """``scene`` in NICE-SLAM's Replica layout (colour as JPEG, depth 6553.5 per metre)."""
    (root / "results").mkdir(parents=True, exist_ok=True)
    lines = []
    for k in range(len(scene.depth)):
        assert cv2.imwrite(str(root / "results" / f"frame{k:06d}.jpg"),
                           cv2.cvtColor(scene.rgb[k], cv2.COLOR_RGB2BGR))
        depth_png(root / "results" / f"depth{k:06d}.png", scene.depth[k], 6553.5)
        lines.append(" ".join(f"{v:.18e}" for v in scene.poses[k].ravel()))
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    return root


def write_scannet_export(root: Path, scene: Scene) -> Path:
    """``scene`` as ScanNet's SensReader export, without the labels ply."""
    for d in ("color", "depth", "pose", "intrinsic"):
        (root / d).mkdir(parents=True, exist_ok=True)
    for k in range(len(scene.depth)):
        colour_image(root / "color" / f"{k}.jpg", scene.rgb[k])
        depth_png(root / "depth" / f"{k}.png", scene.depth[k], 1000.0)
        np.savetxt(root / "pose" / f"{k}.txt", scene.poses[k], fmt="%.12f")
    k4 = np.eye(4)
    k4[:3, :3] = scene.intrinsics
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", k4, fmt="%.6f")
    return root
