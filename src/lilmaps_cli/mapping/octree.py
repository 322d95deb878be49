"""Sparse multi-level octree with learnable corner features (paper Section 3.1).

Each level is a sparse grid of voxels (edge ``leaf_size * 2**(finest - level)``) that exist
only where points fell. Voxel corners carry learnable ``m``-dimensional features shared by
every voxel that has that corner. A point's encoding is the sum over levels of the trilinear
interpolation of the 8 corner features of the voxel that holds it; a level without a voxel
there contributes zero. The coarsest level additionally holds one ``L``-dimensional F vector
per voxel (the decoder's high-dimensional input).

Lookups are exact: integer voxel/corner coordinates are packed into int64 keys
(:mod:`lilmaps_cli.keys`: 21 bits per axis, +-2**20 voxels: +-52 km at 0.05 m, more on
coarser levels) and found by binary search in a sorted copy of the keys. Rows (voxels, corners,
features) are numbered in insertion order, so indices stay stable while the map grows: a
new frame only appends rows, never moves old ones. All operations are vectorised; the
per-frame cost follows the frame except the O(map) memory copy of merging new keys into
the sorted arrays, which is negligible next to the optimisation.
"""

from __future__ import annotations

import numpy as np
import torch

from ..config import OctreeConfig
from ..errors import LilmapsError
from ..keys import pack_keys, unpack_keys
from .interp import weighted_rows

# corner c of a voxel sits at voxel + CORNER_OFFSETS[c]; c = 4 * dx + 2 * dy + dz
CORNER_OFFSETS = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], np.int64)


class GrowArray:
    """A numpy array that grows along axis 0 with amortised O(1) appends."""

    def __init__(self, width: tuple[int, ...] = (), dtype: type = np.int64) -> None:
        self._buf = np.zeros((16, *width), dtype)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    @property
    def data(self) -> np.ndarray:
        """The valid rows (a view: do not keep it across appends)."""
        return self._buf[: self._n]

    def append(self, rows: np.ndarray) -> np.ndarray:
        """Append rows; returns their indices."""
        k = len(rows)
        need = self._n + k
        if need > len(self._buf):
            cap = max(need, 2 * len(self._buf))
            buf = np.zeros((cap, *self._buf.shape[1:]), self._buf.dtype)
            buf[: self._n] = self._buf[: self._n]
            self._buf = buf
        self._buf[self._n: need] = rows
        ids = np.arange(self._n, need, dtype=np.int64)
        self._n = need
        return ids


class GrowTensor:
    """A torch tensor of rows that grows along dim 0 with amortised O(1) appends."""

    def __init__(self, width: int, device: torch.device | str = "cpu") -> None:
        self._buf = torch.zeros((16, width), dtype=torch.float32, device=device)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    @property
    def width(self) -> int:
        return int(self._buf.shape[1])

    @property
    def data(self) -> torch.Tensor:
        """The valid rows (a view: writes go to the store)."""
        return self._buf[: self._n]

    def append(self, rows: torch.Tensor) -> None:
        k = int(rows.shape[0])
        need = self._n + k
        if need > self._buf.shape[0]:
            cap = max(need, 2 * self._buf.shape[0])
            buf = torch.zeros((cap, self.width), dtype=self._buf.dtype, device=self._buf.device)
            buf[: self._n] = self._buf[: self._n]
            self._buf = buf
        self._buf[self._n: need] = rows.to(self._buf)
        self._n = need


class KeyIndex:
    """Keys in insertion order plus a sorted copy for exact O(log n) lookups."""

    def __init__(self) -> None:
        self._keys = GrowArray()
        self._sorted = np.zeros(0, np.int64)
        self._order = np.zeros(0, np.int64)  # insertion index of each sorted key

    def __len__(self) -> int:
        return len(self._keys)

    @property
    def keys(self) -> np.ndarray:
        return self._keys.data

    def lookup(self, query: np.ndarray) -> np.ndarray:
        """Insertion index of each query key, -1 where absent."""
        query = np.asarray(query, np.int64)
        if len(self._sorted) == 0:
            return np.full(query.shape, -1, np.int64)
        pos = np.searchsorted(self._sorted, query)
        pos = np.minimum(pos, len(self._sorted) - 1)
        hit = self._sorted[pos] == query
        return np.where(hit, self._order[pos], -1)

    def add(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Insert the absent keys (in ascending key order). Returns (index of every query key,
        indices of the newly inserted keys)."""
        uniq, inverse = np.unique(np.asarray(query, np.int64), return_inverse=True)
        idx = self.lookup(uniq)
        new = idx < 0
        new_keys = uniq[new]
        new_ids = self._keys.append(new_keys)
        idx[new] = new_ids
        if len(new_keys):
            pos = np.searchsorted(self._sorted, new_keys)
            self._sorted = np.insert(self._sorted, pos, new_keys)
            self._order = np.insert(self._order, pos, new_ids)
        return idx[inverse.reshape(-1)], new_ids

    @classmethod
    def from_keys(cls, keys: np.ndarray) -> KeyIndex:
        """Rebuild from keys in insertion order (e.g. read from a map file)."""
        out = cls()
        keys = np.asarray(keys, np.int64)
        out._keys.append(keys)
        order = np.argsort(keys, kind="stable")
        out._sorted = keys[order]
        out._order = order.astype(np.int64)
        if len(keys) and np.any(np.diff(out._sorted) == 0):
            raise ValueError("duplicate keys")
        return out


class OctreeLevel:
    """One level: its voxels, their 8 corner rows, and the corner features."""

    def __init__(self, level: int, voxel_size: float, feature_size: int,
                 device: torch.device | str) -> None:
        self.level = level
        self.voxel_size = float(voxel_size)
        self.voxels = KeyIndex()
        self.corners = KeyIndex()
        self.voxel_corners = GrowArray((8,))  # (Nv, 8) corner row of each voxel corner
        self.features = GrowTensor(feature_size, device)  # (Nc, m)

    def voxel_coords(self, points: np.ndarray) -> np.ndarray:
        """Integer coordinates of the voxel holding each point (float64 arithmetic)."""
        return np.floor(np.asarray(points, np.float64) / self.voxel_size).astype(np.int64)

    def lookup(self, points: np.ndarray) -> np.ndarray:
        return self.voxels.lookup(pack_keys(self.voxel_coords(points)))

    def trilinear_weights(self, points: np.ndarray) -> np.ndarray:
        """(N, 8) float32 trilinear weights of each point's voxel corners (sum 1)."""
        scaled = np.asarray(points, np.float64) / self.voxel_size
        frac = np.subtract(scaled, np.floor(scaled), out=scaled).astype(np.float32)
        # weight of corner c = 4 dx + 2 dy + dz: (wx * wy) * wz, w = frac where d = 1 and
        # 1 - frac where d = 0; one axis at a time over contiguous columns
        axes = [(1.0 - f, f) for f in np.ascontiguousarray(frac.T)]
        out = np.empty((len(frac), 8), np.float32)
        for dx in (0, 1):
            for dy in (0, 1):
                xy = axes[0][dx] * axes[1][dy]
                for dz in (0, 1):
                    np.multiply(xy, axes[2][dz], out=out[:, 4 * dx + 2 * dy + dz])
        return out

    def add_voxel_coords(self, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Insert voxels (and their missing corners, zero features). Returns (voxel index of
        every coordinate row, indices of the new voxels)."""
        return self.add_voxel_keys(pack_keys(coords))

    def add_voxel_keys(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx, new_vox = self.voxels.add(keys)
        if len(new_vox):
            vcoords = unpack_keys(self.voxels.keys[new_vox])
            ccoords = (vcoords[:, None, :] + CORNER_OFFSETS[None]).reshape(-1, 3)
            crow, new_corners = self.corners.add(pack_keys(ccoords))
            if len(new_corners):
                self.features.append(torch.zeros(len(new_corners), self.features.width))
            self.voxel_corners.append(crow.reshape(-1, 8))
        return idx, new_vox


class SparseOctree:
    """The multi-level sparse octree of a LiLMaps map.

    ``levels`` follow ``cfg.levels``; ``coarse`` is the index of the coarsest level (the one
    with F vectors), ``fine`` the finest (whose voxels define the observed region).
    """

    def __init__(self, cfg: OctreeConfig, feature_size: int, f_size: int = 0,
                 device: torch.device | str = "cpu") -> None:
        if len(cfg.levels) == 0 or len(set(cfg.levels)) != len(cfg.levels):
            raise LilmapsError(f"octree levels must be distinct and non-empty, got {cfg.levels}")
        if not cfg.leaf_size > 0:
            raise LilmapsError(f"leaf size must be positive, got {cfg.leaf_size}")
        self.cfg = cfg
        self.device = torch.device(device)
        self.feature_size = int(feature_size)
        self.f_size = int(f_size)
        self.levels = [OctreeLevel(lvl, size, feature_size, self.device)
                       for lvl, size in zip(cfg.levels, cfg.voxel_sizes(), strict=True)]
        self.coarse = int(np.argmin(cfg.levels))
        self.fine = int(np.argmax(cfg.levels))
        self.fvectors = GrowTensor(max(self.f_size, 1), self.device)  # aligned with coarse voxels

    # -- lookups ---------------------------------------------------------------------------
    def lookup(self, points: np.ndarray) -> np.ndarray:
        """(N, n_levels) voxel index of each point per level, -1 where there is no voxel."""
        if len(points) == 0:
            return np.zeros((0, len(self.levels)), np.int64)
        return np.stack([lv.lookup(points) for lv in self.levels], axis=1)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the point's finest-level voxel exists (was observed)."""
        return self.levels[self.fine].lookup(points) >= 0

    def in_support(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the point's coarse-level voxel exists. Every observed point allocates a
        voxel on every level, so this is the region where the map decodes: the coarse and
        middle levels (and the F vector) answer there even where the finest voxel holds no
        observation of its own."""
        return self.levels[self.coarse].lookup(points) >= 0

    def interpolation(self, points: np.ndarray, voxel_idx: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Corner rows and trilinear weights of every point on every level.

        Returns ``rows (N, n_levels, 8) int64`` (-1 where the level has no voxel) and
        ``weights (N, n_levels, 8) float32`` (0 there).
        """
        if voxel_idx is None:
            voxel_idx = self.lookup(points)
        pts = np.asarray(points, np.float64)
        n, nl = len(pts), len(self.levels)
        rows = np.full((n, nl, 8), -1, np.int64)
        weights = np.zeros((n, nl, 8), np.float32)
        for li, lv in enumerate(self.levels):  # loop over levels, not points
            v = voxel_idx[:, li]
            ok = v >= 0
            if not ok.any():
                continue
            weights[ok, li] = lv.trilinear_weights(pts[ok])
            rows[ok, li] = lv.voxel_corners.data[v[ok]]
        return rows, weights

    # -- growth ----------------------------------------------------------------------------
    def allocate(self, points: np.ndarray, f_init: torch.Tensor | None = None
                 ) -> tuple[np.ndarray, list[np.ndarray]]:
        """Create the voxels (on every level) that hold ``points`` and do not exist yet.

        New corners get zero features (existing ones are kept); new coarse voxels get
        ``f_init`` (an (L,) tensor) as their F vector. Returns ``(voxel index of every point
        on every level (N, n_levels), the new voxel indices per level)``.
        """
        idx = np.zeros((len(points), len(self.levels)), np.int64)
        new_per_level = []
        for li, lv in enumerate(self.levels):
            if len(points) == 0:
                new_per_level.append(np.zeros(0, np.int64))
                continue
            idx[:, li], new_vox = lv.add_voxel_keys(pack_keys(lv.voxel_coords(points)))
            new_per_level.append(new_vox)
            if li == self.coarse and self.f_size and len(new_vox):
                if f_init is None:
                    raise ValueError("f_init is required when new coarse voxels get F vectors")
                self.fvectors.append(f_init.reshape(1, -1).expand(len(new_vox), -1))
        return idx, new_per_level

    # -- encoding --------------------------------------------------------------------------
    def features_cat(self) -> tuple[torch.Tensor, np.ndarray]:
        """All levels' corner features in one (sum Nc, m) tensor and each level's row offset."""
        offsets = np.cumsum([0] + [len(lv.features) for lv in self.levels])
        return torch.cat([lv.features.data for lv in self.levels]), offsets

    def encode(self, points: np.ndarray, voxel_idx: np.ndarray | None = None,
               features: tuple[torch.Tensor, np.ndarray] | None = None) -> torch.Tensor:
        """(N, m) point encodings: the sum over levels of trilinearly interpolated corners.
        ``features``: :meth:`features_cat`'s result, for a caller that encodes many chunks
        of points from an unchanged map (the concatenation copies every corner feature)."""
        rows, weights = self.interpolation(points, voxel_idx)
        table, offsets = self.features_cat() if features is None else features
        flat = np.where(rows >= 0, rows + offsets[:-1][None, :, None], 0).reshape(len(rows), -1)
        idx = torch.from_numpy(flat).to(self.device)
        w = torch.from_numpy(weights.reshape(len(rows), -1)).to(self.device)
        return weighted_rows(table, idx, w)  # zeros for an empty map

    # -- bookkeeping -----------------------------------------------------------------------
    def voxels_per_level(self) -> list[int]:
        return [len(lv.voxels) for lv in self.levels]

    def fine_voxel_centres(self) -> np.ndarray:
        lv = self.levels[self.fine]
        return ((unpack_keys(lv.voxels.keys) + 0.5) * lv.voxel_size).astype(np.float32)

    def nbytes(self, value_bytes: int = 4) -> int:
        """Corner features and F vectors (``value_bytes`` per value: 4 stored as float32,
        2 as float16) and keys (int64 voxel and corner keys of every level)."""
        total = 0
        for lv in self.levels:
            total += len(lv.features) * lv.features.width * value_bytes
            total += (len(lv.voxels) + len(lv.corners)) * 8
        if self.f_size:
            total += len(self.fvectors) * self.f_size * value_bytes
        return total
