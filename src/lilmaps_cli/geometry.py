"""Camera geometry shared by readers, input variants and baselines.

Conventions (DESIGN.md): world right-handed, z up, metres; camera OpenCV (x right, y down,
z forward); poses are 4x4 camera-to-world float64.
"""

from __future__ import annotations

import numpy as np

from .errors import LilmapsError

Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Rotation taking y-up coordinates (Habitat's world, glTF and most mesh tools) to the
lilmaps world (z up): ``(x, y, z) -> (x, -z, y)``, +90 deg about x."""


def camera_matrix(width: int, height: int, hfov_deg: float = 90.0,
                  intrinsics: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """The 3x3 camera matrix of frames: ``intrinsics`` (fx, fy, cx, cy) when given, else
    square pixels at ``hfov_deg`` about the image centre. Impossible values are a one-line
    :class:`LilmapsError` (``--intrinsics`` / ``--hfov``)."""
    if intrinsics is None:
        if not 1.0 <= hfov_deg <= 179.0:
            raise LilmapsError(f"--hfov must be within 1..179 degrees, got {hfov_deg}",
                               field="hfov")
        return intrinsics_from_hfov(width, height, hfov_deg)
    vals = [float(v) for v in intrinsics]
    if len(vals) != 4 or not np.all(np.isfinite(vals)) or vals[0] <= 0 or vals[1] <= 0:
        raise LilmapsError(f"intrinsics must be fx,fy,cx,cy with fx, fy > 0, got {intrinsics}",
                           field="intrinsics")
    fx, fy, cx, cy = vals
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def intrinsics_from_hfov(width: int, height: int, hfov_deg: float = 90.0) -> np.ndarray:
    """Pinhole intrinsics with square pixels and the principal point at the image centre."""
    fx = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return np.array([[fx, 0.0, width / 2.0], [0.0, fx, height / 2.0], [0.0, 0.0, 1.0]])


def pixel_grid(height: int, width: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices (flattened) of the pixels sampled with ``stride``."""
    rows, cols = np.mgrid[0:height:stride, 0:width:stride]
    return rows.ravel(), cols.ravel()


def backproject(depth: np.ndarray, intrinsics: np.ndarray, pose: np.ndarray, stride: int = 1,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Back-project valid depth pixels into the world.

    Returns ``(points (N, 3) float32 world, rows (N,), cols (N,))`` for pixels with finite
    depth > 0, sampled on a grid with ``stride``. Pixel centres are at integer + 0.5.
    """
    h, w = depth.shape
    rows, cols = pixel_grid(h, w, stride)
    z = depth[rows, cols].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    rows, cols, z = rows[valid], cols[valid], z[valid]
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    x = (cols + 0.5 - cx) / fx * z
    y = (rows + 0.5 - cy) / fy * z
    # R @ cam + t written out: a BLAS product here would wake numpy's BLAS threads, whose
    # spinning after the call takes the cores from the mapper's torch threads
    rot = pose[:3, :3]
    world = x[:, None] * rot[:, 0] + y[:, None] * rot[:, 1] + z[:, None] * rot[:, 2]
    world += pose[:3, 3]
    return world.astype(np.float32), rows, cols


def project(points: np.ndarray, intrinsics: np.ndarray, pose: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into the camera: returns ``(uv (N, 2) pixel coords, z (N,))``."""
    world_to_cam = np.linalg.inv(pose)
    cam = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics[0, 0] * cam[:, 0] / z + intrinsics[0, 2]
        v = intrinsics[1, 1] * cam[:, 1] / z + intrinsics[1, 2]
    return np.stack([u, v], axis=1), z


def is_rigid(pose: np.ndarray, atol: float = 1e-4) -> bool:
    """True if ``pose`` is a finite 4x4 rigid transform (orthonormal rotation, det +1)."""
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return False
    r = pose[:3, :3]
    return (np.allclose(r @ r.T, np.eye(3), atol=atol) and abs(np.linalg.det(r) - 1.0) < atol
            and np.allclose(pose[3], [0, 0, 0, 1], atol=atol))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """Camera-to-world pose (OpenCV camera) at ``eye`` looking at ``target`` (world z up)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


#: metres: a point this close to a voxel face sits on it as far as rounding goes
ON_FACE_TOL = 5e-6
#: metres: a move that takes every plane on a 5 mm grid at least 2.3 mm off the faces of
#: 5, 10 and 20 cm voxels (the built-in scenes' world frame, ``prepare --world-offset``)
OFF_GRID_OFFSET = (0.0123, 0.0123, 0.0123)


def share_on_voxel_faces(points: np.ndarray, cell: float, tol: float = ON_FACE_TOL
                         ) -> list[float]:
    """Per axis, the share of ``points`` within ``tol`` of a face of the ``cell`` grid
    (every level of the octree shares the finest level's faces). Points sampled on a
    surface at a random offset give about ``2 tol / cell`` (0.02 % at 5 cm); a plane on a
    face, a floor at z = 0 say, gives its share of the points. There the back-projected
    depth falls on either side of the face by its rounding, so which voxels a map observes,
    and its coverage, follow the last bits of the arithmetic, machine by machine."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if not len(p):
        return [0.0, 0.0, 0.0]
    off = np.abs(p / cell - np.round(p / cell)) * cell
    return [float(v) for v in (off < tol).mean(axis=0)]
