"""Ray-cast rendering of a labelled mesh through a pinhole camera (Embree via embreex).

One ray per pixel centre (pixel (r, c) looks through (c + 0.5, r + 0.5), the convention of
:func:`lilmaps_cli.geometry.backproject`). Ray directions are built in the camera frame as
``((u - cx) / fx, (v - cy) / fy, 1)`` (OpenCV: x right, y down, z forward) and rotated to
the world *without* normalising, so Embree's hit parameter ``t`` is directly the depth along
the camera z axis (not the ray length). Outputs: depth (m, 0 = miss), semantic label image
(-1 = miss), face ids (-1 = miss) and a shaded RGB image: albedo x (ambient + headlight
Lambert + a fixed sky light), with a gentle distance falloff.

Embree (``embreex``) releases the GIL, so the rays of one frame are traced in a few chunks
on a thread pool. Without embreex the renderer falls back to a brute-force numpy ray
tracer (exact, but only practical for small meshes and images).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .mesh import LabelledMesh

DEFAULT_ALBEDO = np.array([180, 180, 180], np.uint8)


@dataclass
class RenderedView:
    depth: np.ndarray  # (H, W) float32 metres along the camera z axis, 0 = miss
    semantic: np.ndarray  # (H, W) int32 label index, -1 = none
    rgb: np.ndarray  # (H, W, 3) uint8
    face_ids: np.ndarray  # (H, W) int64, -1 = miss


def camera_rays(intrinsics: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H*W, 3) camera-frame ray directions with z = 1 through every pixel centre."""
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    rows, cols = np.mgrid[0:height, 0:width]
    x = (cols.ravel() + 0.5 - cx) / fx
    y = (rows.ravel() + 0.5 - cy) / fy
    return np.stack([x, y, np.ones_like(x)], axis=1)


def has_embree() -> bool:
    try:
        import embreex  # noqa: F401
    except ImportError:
        return False
    return True


class _EmbreeCaster:
    def __init__(self, vertices: np.ndarray, faces: np.ndarray, threads: int) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        # shift to the mesh origin: float32 keeps sub-millimetre precision near the scene
        self.offset = vertices.min(axis=0) if len(vertices) else np.zeros(3)
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self.scene, vertices=(vertices - self.offset).astype(np.float32),
                     indices=faces.astype(np.int32))
        self.threads = max(1, threads)
        self.pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(directions)
        o = np.empty((n, 3), np.float32)
        o[:] = np.asarray(origins, np.float64) - self.offset
        d = np.ascontiguousarray(directions, dtype=np.float32)

        def run(sl: slice) -> dict:
            return self.scene.run(o[sl], d[sl], output=1)

        if self.pool is None or n < 20000:
            parts = [run(slice(0, n))]
        else:
            bounds = np.linspace(0, n, self.threads * 2 + 1).astype(int)
            parts = list(self.pool.map(run, [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:],
                                                                        strict=True)]))
        prim = np.concatenate([p["primID"] for p in parts]).astype(np.int64)
        t = np.concatenate([p["tfar"] for p in parts])
        miss = prim < 0
        t[miss] = 0.0
        prim[miss] = -1
        return t, prim


class _NumpyCaster:
    """Fallback without Embree: brute-force Moller-Trumbore over blocks of rays x faces.

    Exact but O(rays x faces): fine for small meshes and images (tests, tiny scenes), far
    too slow for full scenes, where embreex is needed."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, block: int = 2_000_000) -> None:
        tri = vertices[faces]
        self.v0 = tri[:, 0]
        self.e1 = tri[:, 1] - tri[:, 0]
        self.e2 = tri[:, 2] - tri[:, 0]
        self.block = block

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = np.asarray(directions, np.float64)
        o = np.broadcast_to(np.asarray(origins, np.float64), d.shape)
        n_rays, n_faces = len(d), len(self.v0)
        best_t = np.full(n_rays, np.inf)
        best_f = np.full(n_rays, -1, np.int64)
        step = max(1, self.block // max(n_faces, 1))
        for a in range(0, n_rays, step):
            dd, oo = d[a:a + step, None, :], o[a:a + step, None, :]
            p = np.cross(dd, self.e2[None])
            det = np.einsum("rfk,fk->rf", p, self.e1)
            ok = np.abs(det) > 1e-12
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            s = oo - self.v0[None]
            u = np.einsum("rfk,rfk->rf", s, p) * inv
            q = np.cross(s, self.e1[None])
            v = np.einsum("rk,rfk->rf", d[a:a + step], q) * inv
            t = np.einsum("fk,rfk->rf", self.e2, q) * inv
            hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
            t = np.where(hit, t, np.inf)
            f = np.argmin(t, axis=1)
            tf = t[np.arange(len(f)), f]
            best_t[a:a + step] = tf
            best_f[a:a + step] = np.where(np.isfinite(tf), f, -1)
        miss = best_f < 0
        best_t[miss] = 0.0
        return best_t, best_f


class MeshRenderer:
    """Renders depth / semantic / RGB / face ids of ``mesh`` from camera-to-world poses.

    ``ambient`` and the two light weights shape the shading; ``threads`` defaults to the
    number of CPUs.
    """

    def __init__(self, mesh: LabelledMesh, *, ambient: float = 0.3, headlight: float = 0.5,
                 skylight: float = 0.3, falloff: float = 0.04, threads: int | None = None,
                 use_embree: bool | None = None) -> None:
        self.mesh = mesh
        if mesh.n_faces == 0:
            raise ValueError("cannot render an empty mesh")
        use_embree = has_embree() if use_embree is None else use_embree
        threads = (os.cpu_count() or 1) if threads is None else threads
        self._caster = (_EmbreeCaster(mesh.vertices, mesh.faces, threads) if use_embree
                        else _NumpyCaster(mesh.vertices, mesh.faces))
        self.backend = "embree" if use_embree else "numpy"
        tri = mesh.vertices[mesh.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self._normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self._albedo = (np.asarray(mesh.face_colors, np.float32) if mesh.face_colors is not None
                        else np.broadcast_to(DEFAULT_ALBEDO.astype(np.float32), (mesh.n_faces, 3)))
        self._labels = np.asarray(mesh.face_labels, np.int32)
        self.ambient, self.headlight, self.skylight, self.falloff = (
            ambient, headlight, skylight, falloff)
        sky_dir = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
        self._normal_sky = (self._normals @ sky_dir).astype(np.float32)
        self._normals = self._normals.astype(np.float32)
        self._ray_cache: dict[tuple, np.ndarray] = {}

    def _rays(self, intrinsics: np.ndarray, width: int, height: int) -> np.ndarray:
        key = (width, height, *np.asarray(intrinsics, float).ravel().round(9).tolist())
        rays = self._ray_cache.get(key)
        if rays is None:
            rays = camera_rays(np.asarray(intrinsics, float), width, height).astype(np.float32)
            self._ray_cache = {key: rays}
        return rays

    def cast(self, pose: np.ndarray, intrinsics: np.ndarray, width: int, height: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(z-depth (H*W,), face id (H*W,), world ray directions (H*W, 3)) of one view."""
        pose = np.asarray(pose, np.float64)
        rays = self._rays(intrinsics, width, height)
        rot = pose[:3, :3].astype(np.float32)
        # rays @ rot.T written out: three axpys beat a (N, 3) x (3, 3) BLAS call
        dirs = rays[:, :1] * rot[:, 0] + rays[:, 1:2] * rot[:, 1] + rot[:, 2]
        t, prim = self._caster.cast(pose[:3, 3], dirs)
        return t, prim, dirs

    def render(self, pose: np.ndarray, intrinsics: np.ndarray, width: int, height: int,
               *, with_rgb: bool = True) -> RenderedView:
        t, prim, dirs = self.cast(pose, intrinsics, width, height)
        hit = prim >= 0
        depth = t.astype(np.float32)
        semantic = np.full(len(prim), -1, np.int32)
        semantic[hit] = self._labels[prim[hit]]
        rgb = np.zeros((len(prim), 3), np.uint8)
        if with_rgb and hit.any():
            rgb[hit] = self._shade(prim[hit], dirs[hit], t[hit])
        shape = (height, width)
        return RenderedView(depth.reshape(shape), semantic.reshape(shape),
                            rgb.reshape(height, width, 3), prim.reshape(shape))

    def _shade(self, prim: np.ndarray, dirs: np.ndarray, t: np.ndarray) -> np.ndarray:
        # faces are two-sided: the lit side is the one facing the camera
        dn = np.sqrt(np.einsum("ij,ij->i", dirs, dirs))
        cos = np.einsum("ij,ij->i", self._normals[prim], dirs) / dn
        sky = np.clip(-np.sign(cos) * self._normal_sky[prim], 0.0, 1.0)
        light = (self.ambient + self.headlight * np.abs(cos) + self.skylight * sky) / (
            1.0 + self.falloff * t * dn)
        return np.clip(self._albedo[prim] * light[:, None], 0, 255).astype(np.uint8)
