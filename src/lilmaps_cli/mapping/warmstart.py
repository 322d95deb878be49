"""Warm start of new corner features: the encoding a point starts from (issue 11, §1).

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
Sharing the residual equally among the levels instead gave 94.3 A / 85.5 mIoU against this
order's 94.8 / 88.1 on the demo's GT input (README, "Convergence").
"""

from __future__ import annotations

import numpy as np
import torch

from .adaptive import AdaptiveMemory
from .octree import SparseOctree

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


def init_new_corners(tree: SparseOctree, points: np.ndarray, vidx: np.ndarray,
                     first_new: list[int], targets: torch.Tensor) -> int:
    """Set the features of every level's corners with row >= ``first_new[level]`` (the
    corners allocated for this frame) so that ``points`` (voxel indices ``vidx``, every
    level allocated) start near ``targets`` (N, m), coarse level first: each new corner
    takes the trilinear-weighted mean, over the points around it, of what the levels set so
    far (and the old corners) leave of the target. Returns the number of corners set."""
    n, dev = len(points), tree.device
    if n == 0:
        return 0
    rows = [torch.from_numpy(lv.voxel_corners.data[vidx[:, li]]).to(dev)
            for li, lv in enumerate(tree.levels)]
    weights = [torch.from_numpy(lv.trilinear_weights(points)).to(dev) for lv in tree.levels]

    def contribution(li: int, mask: torch.Tensor | None = None) -> torch.Tensor:
        w = weights[li] if mask is None else weights[li] * mask
        feats = tree.levels[li].features.data
        return (feats.index_select(0, rows[li].reshape(-1)).view(n, 8, -1)
                * w[..., None]).sum(dim=1)

    # the new corners are still zero: this is what the old corners give
    residual = targets.to(dev, torch.float32) - sum(contribution(li)
                                                    for li in range(len(tree.levels)))
    total = 0
    for li in np.argsort(tree.cfg.levels):  # coarse first
        lv, base = tree.levels[li], first_new[li]
        new = rows[li] >= base
        if not bool(new.any()):
            continue
        local = rows[li][new] - base
        w = weights[li][new]
        point = new.nonzero()[:, 0]
        n_new = len(lv.features) - base
        acc = torch.zeros((n_new, tree.feature_size), device=dev).index_add_(
            0, local, residual[point] * w[:, None])
        wsum = torch.zeros(n_new, device=dev).index_add_(0, local, w)
        hit = wsum > 0
        lv.features.data[base + hit.nonzero()[:, 0]] = acc[hit] / wsum[hit][:, None]
        residual = residual - contribution(li, new.float())
        total += int(hit.sum())
    return total
