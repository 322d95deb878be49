"""Segments of a label image: connected regions of one label, what a segmentation network
reads as one object. Shared by the simulated semantic images (``scenes/semnoise.py``) and
the simulated per-pixel encoder (``encoders/simulated.py``)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def label_segments(labels: np.ndarray, *, connectivity: int = 4
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Connected regions of one label (``connectivity`` 4 or 8 neighbours; negative labels
    belong to none): ``(segment id per pixel (h, w), -1 = none; label of each segment (S,))``."""
    if connectivity not in (4, 8):
        raise ValueError(f"connectivity must be 4 or 8, got {connectivity}")
    structure = None if connectivity == 4 else np.ones((3, 3), bool)
    segment = np.full(labels.shape, -1, dtype=np.int64)
    seg_label: list[np.ndarray] = []
    offset = 0
    for lab in np.unique(labels[labels >= 0]):  # a loop over labels, not pixels
        comp, n = ndimage.label(labels == lab, structure=structure)
        inside = comp > 0
        segment[inside] = comp[inside] + offset - 1
        seg_label.append(np.full(n, lab, dtype=np.int64))
        offset += n
    out = np.concatenate(seg_label) if seg_label else np.zeros(0, dtype=np.int64)
    return segment, out


def touches_border(segment: np.ndarray, n_seg: int) -> np.ndarray:
    """(n_seg,) bool: the segments with a pixel on the image border."""
    edge = np.concatenate([segment[0], segment[-1], segment[:, 0], segment[:, -1]])
    border = np.zeros(n_seg, dtype=bool)
    border[edge[edge >= 0]] = True
    return border


def dominant_neighbour(segment: np.ndarray, n_seg: int) -> np.ndarray:
    """For each segment the one it shares the longest border with (-1 = none)."""
    pairs = []
    for a, b in ((segment[:, :-1], segment[:, 1:]), (segment[:-1], segment[1:])):
        m = (a != b) & (a >= 0) & (b >= 0)
        pairs += [np.stack([a[m], b[m]], 1), np.stack([b[m], a[m]], 1)]
    nb = np.full(n_seg, -1, dtype=np.int64)
    edges = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)
    if not len(edges):
        return nb
    keys, counts = np.unique(edges[:, 0] * n_seg + edges[:, 1], return_counts=True)
    src, dst = keys // n_seg, keys % n_seg
    order = np.lexsort((-counts, src))
    src, dst = src[order], dst[order]
    first = np.r_[True, src[1:] != src[:-1]]
    nb[src[first]] = dst[first]
    return nb
