"""Collision-free camera trajectories through a labelled mesh, like a teleoperated robot's.

The free space is derived from the mesh itself, so any scene works (synthetic apartments,
ScanNet or Matterport meshes):

1. the floor height is the lowest large upward-facing surface;
2. every triangle part between ``floor + 0.1 m`` and ``floor + camera_height + 0.3 m`` is
   rasterised (dense surface samples) into a 2D occupancy grid; cells without floor under
   them are obstacles too;
3. a cell is free when its distance to the nearest obstacle cell is at least
   ``clearance + cell`` (so the camera stays ``clearance`` from every surface within that
   height band, whatever the sub-cell position of the surface).

Waypoints are the room viewpoints a scene provides, or else the most open free cells, picked
greedily at least ``spacing`` apart. The robot starts at the first (or a seeded random)
waypoint, visits the others in greedy geodesic order along shortest paths on the grid
(Dijkstra on the 8-connected free cells, with a cost that prefers staying away from
obstacles), drives at ``speed`` looking where it goes, turns in place at ``turn_rate`` and
looks around (a full 360 degree turn) at every waypoint. ``n_frames`` poses are sampled at
equal time steps along that motion. The camera is level with a slight downward ``pitch``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from ..errors import LilmapsError
from .mesh import LabelledMesh
from .sampling import points_per_face, sample_triangles


@dataclass
class FreeSpace:
    """A 2D grid over the floor: ``clearance`` (m to the nearest obstacle cell) and the
    cells where the camera may be (``free``)."""

    origin: np.ndarray  # (2,) world xy of the corner of cell (0, 0)
    cell: float
    floor_z: float
    clearance: np.ndarray  # (nx, ny) float, metres
    free: np.ndarray  # (nx, ny) bool

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor((np.atleast_2d(xy) - self.origin) / self.cell).astype(np.int64)
        return np.clip(ij, 0, np.array(self.free.shape) - 1)

    def center_of(self, ij: np.ndarray) -> np.ndarray:
        return self.origin + (np.atleast_2d(ij) + 0.5) * self.cell

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)
        ij = np.floor((xy - self.origin) / self.cell).astype(np.int64)
        inside = np.all((ij >= 0) & (ij < np.array(self.free.shape)), axis=1)
        out = np.zeros(len(xy), bool)
        out[inside] = self.free[ij[inside, 0], ij[inside, 1]]
        return out


def floor_height(mesh: LabelledMesh, bin_size: float = 0.05) -> float:
    """Height of the lowest large upward-facing surface (area-weighted, 5 cm bins)."""
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    up = n[:, 2] > 0.9 * np.maximum(area2, 1e-12)
    if not up.any():
        raise LilmapsError("the mesh has no upward-facing surface to stand on (no floor)")
    z = tri[up, :, 2].mean(axis=1)
    area = area2[up] / 2
    bins = np.floor((z - z.min()) / bin_size).astype(np.int64)
    per_bin = np.bincount(bins, weights=area)
    big = per_bin >= max(1.0, 0.1 * per_bin.sum()) if per_bin.sum() > 1.0 else per_bin > 0
    first = int(np.flatnonzero(big)[0])
    sel = bins == first
    # area-weighted median of that bin: the floor itself, not the small things standing on it
    zs, ws = z[sel], area[sel]
    order = np.argsort(zs)
    cum = np.cumsum(ws[order])
    return float(zs[order][np.searchsorted(cum, 0.5 * cum[-1])])


def _band_points(mesh: LabelledMesh, z0: float, z1: float, density: float,
                 rng: np.random.Generator, upward: bool = False) -> np.ndarray:
    """Surface samples (plus vertices) of the faces within z0..z1 (upward faces only if
    ``upward``), clipped to that band."""
    tri = mesh.vertices[mesh.faces]
    zmin, zmax = tri[:, :, 2].min(1), tri[:, :, 2].max(1)
    keep = (zmax >= z0) & (zmin <= z1)
    if upward:
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        keep &= n[:, 2] > 0.8 * np.linalg.norm(n, axis=1)
    tri = tri[keep]
    if len(tri) == 0:
        return np.zeros((0, 3))
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pts, _ = sample_triangles(tri, points_per_face(areas, density, rng), rng)
    pts = np.concatenate([pts, tri.reshape(-1, 3), tri.mean(axis=1)])
    return pts[(pts[:, 2] >= z0) & (pts[:, 2] <= z1)]


def free_space(mesh: LabelledMesh, camera_height: float = 1.5, *, cell: float = 0.05,
               clearance: float = 0.3, seed: int = 0) -> FreeSpace:
    """The free-space grid of ``mesh`` for a camera ``camera_height`` above its floor."""
    if mesh.n_faces == 0:
        raise LilmapsError("cannot plan a trajectory through an empty mesh")
    rng = np.random.default_rng([seed, 0x46524545])
    fz = floor_height(mesh)
    density = (2.0 / cell) ** 2
    occ_pts = _band_points(mesh, fz + 0.1, fz + camera_height + 0.3, density, rng)
    floor_pts = _band_points(mesh, fz - 0.05, fz + 0.08, 4 * density, rng, upward=True)
    lo = floor_pts[:, :2].min(0) - 2 * cell
    hi = floor_pts[:, :2].max(0) + 2 * cell
    shape = tuple(np.ceil((hi - lo) / cell).astype(int))
    if shape[0] * shape[1] > 40_000_000:
        raise LilmapsError(f"the floor spans {hi - lo} m: too large for a {cell} m grid")

    def raster(pts: np.ndarray) -> np.ndarray:
        grid = np.zeros(shape, bool)
        ij = np.floor((pts[:, :2] - lo) / cell).astype(np.int64)
        ok = np.all((ij >= 0) & (ij < np.array(shape)), axis=1)
        grid[ij[ok, 0], ij[ok, 1]] = True
        return grid

    floor = ndimage.binary_closing(raster(floor_pts), structure=np.ones((3, 3), bool))
    obstacle = raster(occ_pts) | ~floor
    obstacle = np.pad(obstacle, 1, constant_values=True)
    dist = ndimage.distance_transform_edt(~obstacle)[1:-1, 1:-1] * cell
    return FreeSpace(lo, cell, fz, dist, dist >= clearance + cell)


def _component(fs: FreeSpace, points: np.ndarray | None) -> np.ndarray:
    """The connected free region holding most ``points`` (the largest one if none)."""
    labels, n = ndimage.label(fs.free, structure=np.ones((3, 3), bool))
    if n == 0:
        raise LilmapsError("no free space for the camera: the floor is fully occupied "
                           "between 0.1 m and the camera height + 0.3 m")
    if points is not None and len(points):
        ij = fs.cell_of(points)
        ids = labels[ij[:, 0], ij[:, 1]]
        ids = ids[ids > 0]
        if len(ids):
            return labels == np.bincount(ids).argmax()
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == sizes.argmax()


def _snap(fs: FreeSpace, comp: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Move points outside ``comp`` to the nearest cell of it (cell centres)."""
    _, (ii, jj) = ndimage.distance_transform_edt(~comp, return_indices=True)
    ij = fs.cell_of(points)
    out = np.asarray(points, float).copy()
    bad = ~comp[ij[:, 0], ij[:, 1]]
    if bad.any():
        snapped = np.stack([ii[ij[bad, 0], ij[bad, 1]], jj[ij[bad, 0], ij[bad, 1]]], 1)
        out[bad] = fs.center_of(snapped)
    return out


def pick_waypoints(fs: FreeSpace, comp: np.ndarray, *, spacing: float = 2.0,
                   min_clearance: float = 0.5, max_points: int = 16) -> np.ndarray:
    """The most open cells of ``comp``, greedily, at least ``spacing`` apart."""
    ii, jj = np.nonzero(comp)
    xy = fs.center_of(np.stack([ii, jj], 1))
    c = fs.clearance[ii, jj]
    order = np.argsort(-c, kind="stable")
    xy, c = xy[order], c[order]
    alive = np.ones(len(xy), bool)
    picks: list[np.ndarray] = []
    while len(picks) < max_points and alive.any():
        k = int(np.flatnonzero(alive)[0])
        if picks and c[k] < min_clearance:
            break
        picks.append(xy[k])
        alive &= np.linalg.norm(xy - xy[k], axis=1) >= spacing
    return np.array(picks)


def _graph(fs: FreeSpace, comp: np.ndarray) -> tuple[coo_matrix, np.ndarray]:
    """8-connected grid graph of ``comp``; edge cost = length x (1 + closeness penalty), so
    paths keep to the middle of passages where they can."""
    index = np.full(comp.shape, -1, np.int64)
    n = int(comp.sum())
    index[comp] = np.arange(n)
    pen = 1.0 + 2.0 * np.clip(1.0 - fs.clearance, 0.0, 1.0)
    ii, jj = np.nonzero(comp)
    rows, cols, weights = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        ti, tj = ii + di, jj + dj
        ok = (ti >= 0) & (ti < comp.shape[0]) & (tj >= 0) & (tj < comp.shape[1])
        ok[ok] = comp[ti[ok], tj[ok]]
        a_i, a_j, b_i, b_j = ii[ok], jj[ok], ti[ok], tj[ok]
        step = fs.cell * (2 ** 0.5 if di and dj else 1.0)
        rows.append(index[a_i, a_j])
        cols.append(index[b_i, b_j])
        weights.append(step * 0.5 * (pen[a_i, a_j] + pen[b_i, b_j]))
    g = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                   shape=(n, n))
    return g, index


def _trace(pred: np.ndarray, src: int, dst: int) -> list[int]:
    path = [dst]
    while path[-1] != src:
        p = int(pred[path[-1]])
        if p < 0:
            raise LilmapsError("trajectory planning failed: waypoint unreachable")
        path.append(p)
    return path[::-1]


def _smooth(fs: FreeSpace, pts: np.ndarray, iterations: int = 12) -> np.ndarray:
    """Laplacian smoothing of a polyline that never leaves the free cells."""
    pts = pts.copy()
    if len(pts) < 3:
        return pts

    def segment_free(p: np.ndarray, q: np.ndarray) -> bool:
        n = max(2, int(np.ceil(np.linalg.norm(q - p) / (fs.cell / 2))) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return bool(fs.is_free(p + t * (q - p)).all())

    for _ in range(iterations):
        for i in range(1, len(pts) - 1):
            cand = 0.5 * pts[i] + 0.25 * (pts[i - 1] + pts[i + 1])
            if segment_free(pts[i - 1], cand) and segment_free(cand, pts[i + 1]):
                pts[i] = cand
    return pts


def _unwrap_to(current: float, target: float) -> float:
    """``target`` shifted by multiples of 2 pi to within pi of ``current``."""
    return current + (target - current + np.pi) % (2 * np.pi) - np.pi


def poses_from_yaw(xy: np.ndarray, yaw: np.ndarray, z: float, pitch: float) -> np.ndarray:
    """(T, 4, 4) camera-to-world OpenCV poses at ``xy``/``z`` looking along ``yaw`` (rad,
    from +x towards +y) tilted by ``pitch`` (rad, negative looks down)."""
    t = len(xy)
    c, s = np.cos(yaw), np.sin(yaw)
    x_axis = np.stack([s, -c, np.zeros(t)], 1)
    z_axis = np.stack([c * np.cos(pitch), s * np.cos(pitch), np.full(t, np.sin(pitch))], 1)
    y_axis = np.cross(z_axis, x_axis)
    poses = np.tile(np.eye(4), (t, 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = x_axis, y_axis, z_axis
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = z
    return poses


def generate_trajectory(mesh: LabelledMesh, n_frames: int, seed: int,
                        camera_height: float = 1.5, *, waypoints: np.ndarray | None = None,
                        start: np.ndarray | None = None, cell: float = 0.05,
                        clearance: float = 0.3, speed: float = 0.5,
                        turn_rate_deg: float = 30.0, pitch_deg: float = -10.0,
                        jitter: float = 0.2, spacing: float = 2.0) -> np.ndarray:
    """``n_frames`` camera-to-world poses (T, 4, 4) of a robot touring ``mesh``.

    ``waypoints`` (K, 2) are places to visit and look around at (default: picked from the
    free space); ``start`` is where the tour begins (default: a seeded random waypoint).
    ``seed`` also jitters the waypoints by about ``jitter`` metres and picks the direction
    of each look-around turn. Every camera position is at least ``clearance`` metres from
    the mesh surfaces between the floor + 0.1 m and the camera + 0.3 m.
    """
    if n_frames <= 0:
        raise LilmapsError(f"the number of frames must be positive, got {n_frames}")
    rng = np.random.default_rng([seed, 0x54524A])
    fs = free_space(mesh, camera_height, cell=cell, clearance=clearance, seed=seed)
    given = None if waypoints is None else np.asarray(waypoints, float).reshape(-1, 2)
    anchors = given if given is not None else None
    if start is not None:
        s = np.asarray(start, float).reshape(1, 2)
        anchors = s if anchors is None else np.concatenate([s, anchors])
    comp = _component(fs, anchors)
    if given is None:
        wps = pick_waypoints(fs, comp, spacing=spacing)
    else:
        wps = given + rng.normal(0.0, jitter, given.shape) if jitter > 0 else given.copy()
        # keep a jittered waypoint only where it is free, else the given one
        moved_ok = fs.is_free(wps) & comp[tuple(fs.cell_of(wps).T)]
        wps = np.where(moved_ok[:, None], wps, given)
    wps = _snap(fs, comp, wps)
    if start is not None:
        first = _snap(fs, comp, np.asarray(start, float).reshape(1, 2))[0]
        wps = np.concatenate([first[None], wps])
        start_k = 0
    else:
        start_k = int(rng.integers(len(wps)))

    g, index = _graph(fs, comp)
    nodes = index[tuple(fs.cell_of(wps).T)]
    dist, pred = dijkstra(g, directed=False, indices=nodes, return_predecessors=True)
    # greedy geodesic tour from the start
    order = [start_k]
    left = set(range(len(wps))) - {start_k}
    while left:
        cur = order[-1]
        nxt = min(left, key=lambda k: dist[cur, nodes[k]])
        order.append(nxt)
        left.remove(nxt)

    # key frames (t, x, y, yaw): look around at each waypoint, drive between them
    yaw = float(rng.uniform(-np.pi, np.pi))
    turn = np.deg2rad(turn_rate_deg)
    keys: list[tuple[float, float, float, float]] = []
    t = 0.0
    pos = wps[order[0]]

    def spin() -> None:
        nonlocal t, yaw
        keys.append((t, pos[0], pos[1], yaw))
        direction = 1.0 if rng.random() < 0.5 else -1.0
        yaw += direction * 2 * np.pi
        t += 2 * np.pi / turn
        keys.append((t, pos[0], pos[1], yaw))

    spin()
    for a, b in zip(order[:-1], order[1:], strict=True):
        cells = _trace(pred[a], int(nodes[a]), int(nodes[b]))
        path = _path_points(fs, index, cells)
        path = np.concatenate([pos[None], path[1:-1], wps[b][None]]) if len(path) > 2 else \
            np.stack([pos, wps[b]])
        path = _smooth(fs, path)
        for q in path[1:]:
            step = q - pos
            length = float(np.linalg.norm(step))
            if length < 1e-6:
                continue
            heading = _unwrap_to(yaw, float(np.arctan2(step[1], step[0])))
            keys.append((t, pos[0], pos[1], yaw))
            t += abs(heading - yaw) / turn
            yaw = heading
            keys.append((t, pos[0], pos[1], yaw))
            t += length / speed
            pos = q
            keys.append((t, pos[0], pos[1], yaw))
        spin()

    k = np.array(keys)
    times = np.linspace(0.0, k[-1, 0], n_frames) if n_frames > 1 else np.array([0.0])
    x = np.interp(times, k[:, 0], k[:, 1])
    y = np.interp(times, k[:, 0], k[:, 2])
    psi = np.interp(times, k[:, 0], k[:, 3])
    return poses_from_yaw(np.stack([x, y], 1), psi, fs.floor_z + camera_height,
                          np.deg2rad(pitch_deg))


def _path_points(fs: FreeSpace, index: np.ndarray, cells: list[int]) -> np.ndarray:
    """World xy of graph nodes ``cells`` (every second one kept, ends always)."""
    ii, jj = np.nonzero(index >= 0)
    nodes = np.asarray(cells)
    keep = np.zeros(len(nodes), bool)
    keep[::2] = True
    keep[-1] = True
    return fs.center_of(np.stack([ii[nodes[keep]], jj[nodes[keep]]], 1))
