"""Exact int64 keys of integer cell coordinates, shared by the octree and the baselines'
grids: no hashing, no collisions, lexicographic order kept (so sorted keys are sorted
coordinates).

Each axis gets 21 bits (3D: +-1 048 576 cells, i.e. +-52 km at 5 cm) or 31 bits (2D),
offset to be non-negative, the first axis in the highest bits. Out-of-range coordinates are
an error, never a silent collision. The 3D layout is what LiLMaps map files store.
"""

from __future__ import annotations

import numpy as np

from .errors import LilmapsError

#: bits per axis of a packed key, by number of axes (3 * 21 = 63 and 2 * 31 = 62 bits)
_BITS = {2: 31, 3: 21}


def key_offset(ndim: int) -> int:
    """The offset added to each coordinate: coordinates lie in ``[-offset, offset)``."""
    return 1 << (_BITS[ndim] - 1)


def pack_keys(coords: np.ndarray) -> np.ndarray:
    """Integer cell coordinates (N, 2 or 3) -> (N,) int64 keys."""
    c = np.asarray(coords, dtype=np.int64)
    ndim = c.shape[1]
    bits = _BITS[ndim]
    off = np.int64(key_offset(ndim))
    if c.size and (c.min() < -off or c.max() >= off):
        raise LilmapsError(f"scene too large for {ndim}D cell keys: a coordinate is beyond "
                           f"{int(off)} cells from the origin (check the poses and depth "
                           "units)")
    key = np.zeros(c.shape[0], dtype=np.int64)
    for axis in range(ndim):
        key = (key << np.int64(bits)) | (c[:, axis] + off)
    return key


def unpack_keys(keys: np.ndarray, ndim: int = 3) -> np.ndarray:
    """Inverse of :func:`pack_keys`: (N,) int64 -> (N, ndim) int64 cell coordinates."""
    bits = _BITS[ndim]
    off = np.int64(key_offset(ndim))
    mask = np.int64((1 << bits) - 1)
    k = np.asarray(keys, dtype=np.int64)
    out = np.empty((k.shape[0], ndim), dtype=np.int64)
    for axis in range(ndim - 1, -1, -1):
        out[:, axis] = (k & mask) - off
        k = k >> np.int64(bits)
    return out
