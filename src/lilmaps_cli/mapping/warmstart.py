"""Warm start of new corner features: the encoding a point starts from.

New voxel corners used to start at zero, so a newly observed point decoded to the constant
``decoder(0, F)`` and eq. (1) had to move its 16-d encoding from 0 to the scale of
Algorithm 1's replay encodings, about ``lr`` per Adam step. Here, right after allocation,
each new corner gets the value that makes the frame's points start at the *replay
encoding* of their measured feature, i.e. the encoding that Algorithm 1 has just trained the
decoder to map to the stored feature nearest the measurement (the same memory the method
already keeps). Nothing outside the method changes: eq. (1) then optimises as before, from a
better starting point.

Per point ``p``: target ``t_p`` = replay encoding of the known feature nearest (cosine) to
the point's measurement. Levels are set coarse to fine: the new corners of a level take
the trilinear-weighted mean, over the frame's points around them, of the residual ``t_p``
minus the encoding so far (old corners and the levels already set). The coarse level thus
decodes the measured features on its own (points whose finest voxel is never observed
decode from the coarse levels alone), and the finer levels start at what is left.
Coarse to fine, not the residual shared equally among the levels: the coarse level alone
then decodes the measured feature, which the other order's start leaves to eq. (1).
"""

from __future__ import annotations

import numpy as np
import torch

from .adaptive import AdaptiveMemory
from .interp import weighted_rows_value
from .octree import SparseOctree

#: points per frame that set the new corners (every k-th of those touching one): the cost
#: stays a small part of a frame's; a corner no chosen point touches starts at zero
MAX_POINTS = 20000
#: points per block of the computation
_CHUNK = 8192
#: palette rows compared with the memory per block (bounds the cosine block's size)
_BLOCK = 4096


def nearest_known(memory: AdaptiveMemory, features: np.ndarray) -> np.ndarray:
    """(P,) int64: the index of the known feature nearest (cosine) to each row."""
    known = torch.nn.functional.normalize(memory.features.detach().float().cpu(), dim=1)
    x = torch.from_numpy(np.ascontiguousarray(features, np.float32))
    x = torch.nn.functional.normalize(x, dim=1)
    out = np.empty(len(x), np.int64)
    for s in range(0, len(x), _BLOCK):
        out[s:s + _BLOCK] = (x[s:s + _BLOCK] @ known.T).argmax(dim=1).numpy()
    return out


def point_targets(memory: AdaptiveMemory, palette: np.ndarray, index: np.ndarray
                  ) -> torch.Tensor:
    """(N, m) replay encoding of the known feature nearest each point's measurement
    (``palette[index]``); computed once per palette entry the points use."""
    used, inv = np.unique(index, return_inverse=True)
    k = nearest_known(memory, palette[used])
    enc = memory.encodings.detach().float().cpu()
    return enc[torch.from_numpy(k[inv.reshape(-1)])]


def touches_new(tree: SparseOctree, vidx: np.ndarray, first_new: list[int],
                first_voxel: list[int]) -> np.ndarray:
    """(N,) bool: the point's voxel has a corner allocated for this frame on some level
    (rows >= ``first_new``). A voxel's corners are allocated with it, so only a voxel
    allocated for this frame (index >= ``first_voxel``) can have one: only those points'
    corners are looked at (late in a run, the few on newly seen surface)."""
    out = np.zeros(len(vidx), bool)
    for li, lv in enumerate(tree.levels):
        cand = np.flatnonzero(vidx[:, li] >= first_voxel[li])
        if len(cand):
            out[cand] |= (lv.voxel_corners.data[vidx[cand, li]] >= first_new[li]).any(axis=1)
    return out


def warm_start(tree: SparseOctree, memory: AdaptiveMemory, points: np.ndarray,
               palette: np.ndarray, index: np.ndarray, vidx: np.ndarray,
               first_new: list[int], first_voxel: list[int], max_points: int = MAX_POINTS
               ) -> int:
    """Warm-start the corners allocated for this frame (each level's corner rows from
    ``first_new``, voxels from ``first_voxel``: the sizes before the allocation) from the
    frame's points (palette entries ``palette[index]``); only the points that touch a new
    corner take part (in later frames: the newly seen surface), at most about
    ``max_points`` of them. Returns the number of corners set."""
    if len(memory) == 0:
        return 0
    keep = np.flatnonzero(touches_new(tree, vidx, first_new, first_voxel))
    if len(keep) == 0:
        return 0
    if len(keep) > max_points:  # every k-th in image order: spread over the new surface
        keep = keep[:: -(-len(keep) // max_points)]
    return init_new_corners(tree, points[keep], vidx[keep], first_new,
                            point_targets(memory, palette, index[keep]))


def init_new_corners(tree: SparseOctree, points: np.ndarray, vidx: np.ndarray,
                     first_new: list[int], targets: torch.Tensor) -> int:
    """Set the features of every level's corners with row >= ``first_new[level]`` (the
    corners allocated for this frame) so that ``points`` (voxel indices ``vidx``, every
    level allocated) start near ``targets`` (N, m), coarse level first: each new corner
    takes the trilinear-weighted mean, over the points around it, of what the levels set so
    far (and the old corners) leave of the target. Returns the number of corners set."""
    n, dev, m = len(points), tree.device, tree.feature_size
    if n == 0:
        return 0
    chunks = [slice(s, s + _CHUNK) for s in range(0, n, _CHUNK)]  # keeps the tensors in cache
    rows = [torch.from_numpy(lv.voxel_corners.data[vidx[:, li]]).to(dev)
            for li, lv in enumerate(tree.levels)]
    weights = [torch.from_numpy(lv.trilinear_weights(points)).to(dev) for lv in tree.levels]

    def encode(li: int, table: torch.Tensor, idx: torch.Tensor, c: slice) -> torch.Tensor:
        return weighted_rows_value(table, idx[c], weights[li][c])

    # the new corners are still zero: this is what the old corners give
    residual = targets.to(dev, torch.float32).clone()
    for li, lv in enumerate(tree.levels):
        if first_new[li] > 0:
            for c in chunks:
                residual[c] -= encode(li, lv.features.data, rows[li], c)
    total = 0
    for li in np.argsort(tree.cfg.levels):  # coarse first
        lv, base = tree.levels[li], first_new[li]
        n_new = len(lv.features) - base
        if n_new == 0:
            continue
        # local rows of the new corners; old corners -> the spare row n_new (weight 0)
        local = torch.where(rows[li] >= base, rows[li] - base, n_new)
        w_new = weights[li] * (rows[li] >= base)
        acc = torch.zeros((n_new + 1, m), device=dev)
        wsum = torch.zeros(n_new + 1, device=dev)
        for c in chunks:
            acc.index_add_(0, local[c].reshape(-1),
                           (residual[c][:, None, :] * w_new[c][..., None]).reshape(-1, m))
            wsum.index_add_(0, local[c].reshape(-1), w_new[c].reshape(-1))
        hit = wsum > 0
        hit[n_new] = False
        value = torch.where(hit[:, None], acc / wsum.clamp_min(1e-30)[:, None], 0.0)
        lv.features.data[base:] = value[:n_new]
        for c in chunks:
            residual[c] -= encode(li, value, local, c)
        total += int(hit.sum())
    return total
