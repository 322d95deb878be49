"""The errors of simulated semantic images, drawn independently per frame.

The paper (Sec. 4.1) notes that Habitat's semantic images "have incorrect labels due to
mesh discontinuities and on object edges", and (Sec. 1) that a view's features are wrong in
view-dependent ways: "a painting can be recognized as a wall from a greater distance; a bed
object can be misclassified as a sofa at different angles of view; objects on image borders
and occluded objects might not be visible enough". Two error sources, applied in this order
to a perfect ray-cast label image, reproduce both:

1. :func:`confuse_segments` — whole-segment confusions. A *segment* is a connected region of
one label in the image (a visible part of an object). Each segment is relabelled with a
probability that grows with its distance from the camera and when it is cut by the image
border or small in the image, and shrinks for large segments (a wall filling the view);
it takes the label that surrounds it (the painting read as the wall) or another label of
the view (the bed read as the sofa). The same surface is thus right in some views and wrong
in others, the inconsistency the measurement update (Sec. 3.3) is there to absorb.

2. :func:`add_semantic_noise` — edge errors. A *boundary pixel* is a labelled pixel with a differently labelled neighbour within
``radius`` pixels (Chebyshev). A fraction ``fraction`` of the boundary pixels, drawn
independently per frame, take the label of one of those neighbours across the boundary —
the label of the *background* (the farther surface) when the boundary is also a depth jump
(larger than ``jump_abs + jump_rel * depth``), as when an object's silhouette bleeds onto
what lies behind it, else of a random differing neighbour. Pixels away from boundaries are
never changed; ``fraction = 0`` returns the image unchanged.

Both are deterministic per ``(seed, frame)``; :func:`simulate_semantic_errors` applies both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..segments import label_segments, touches_border


def _shifted(a: np.ndarray, dy: int, dx: int, fill: float | int) -> np.ndarray:
    """``out[y, x] = a[y + dy, x + dx]`` (``fill`` outside the image)."""
    out = np.full_like(a, fill)
    h, w = a.shape
    ys, yd = slice(max(dy, 0), h + min(dy, 0)), slice(max(-dy, 0), h + min(-dy, 0))
    xs, xd = slice(max(dx, 0), w + min(dx, 0)), slice(max(-dx, 0), w + min(-dx, 0))
    out[yd, xd] = a[ys, xs]
    return out


def _offsets(radius: int) -> list[tuple[int, int]]:
    return [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)
            if (dy, dx) != (0, 0)]


def boundary_mask(semantic: np.ndarray, radius: int = 1) -> np.ndarray:
    """Labelled pixels with a differently labelled (valid) neighbour within ``radius``."""
    sem = np.asarray(semantic)
    mask = np.zeros(sem.shape, bool)
    for dy, dx in _offsets(radius):
        nb = _shifted(sem, dy, dx, -1)
        mask |= (nb != sem) & (nb >= 0)
    return mask & (sem >= 0)


def default_radius(width: int) -> int:
    """Boundary width in pixels: 1 px at 320 px wide images, 2 px at 640, ..."""
    return max(1, int(round(width / 320)))


def add_semantic_noise(semantic: np.ndarray, depth: np.ndarray, fraction: float, seed: int,
                       frame: int, *, radius: int | None = None, jump_abs: float = 0.05,
                       jump_rel: float = 0.03) -> np.ndarray:
    """A copy of ``semantic`` with ``fraction`` of its boundary pixels relabelled."""
    sem = np.asarray(semantic, np.int32)
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"semantic noise fraction must be within 0..1, got {fraction}")
    if fraction == 0.0:
        return sem.copy()
    radius = default_radius(sem.shape[1]) if radius is None else radius
    rng = np.random.default_rng([seed, frame, 0x53454D])
    ys, xs = np.nonzero(boundary_mask(sem, radius))
    pick = rng.random(len(ys)) < fraction
    ys, xs = ys[pick], xs[pick]
    out = sem.copy()
    if len(ys) == 0:
        return out
    # neighbours of the flipped pixels only: (offsets, n) labels and depths
    offs = np.array(_offsets(radius))
    sem_p = np.pad(sem, radius, constant_values=-1)
    d_p = np.pad(np.asarray(depth, np.float32), radius, constant_values=0.0)
    ny = ys[None, :] + radius + offs[:, :1]
    nx = xs[None, :] + radius + offs[:, 1:]
    nb = sem_p[ny, nx]
    nd = d_p[ny, nx]
    own = sem[ys, xs]
    d = d_p[ys + radius, xs + radius]
    differs = (nb != own) & (nb >= 0)
    background = differs & (nd > d + jump_abs + jump_rel * d)
    # random preference among the differing neighbours, background ones first
    score = np.where(differs, rng.random(nb.shape) + 2.0 * background, -1.0)
    out[ys, xs] = nb[np.argmax(score, axis=0), np.arange(len(ys))]
    return out


@dataclass(frozen=True)
class SegmentConfusion:
    """Probability model of :func:`confuse_segments` (a segment's flip probability is
    ``rate`` times the product of the factors that apply, capped at ``max_probability``)."""

    rate: float = 0.3  # at ``reference_depth``, for a segment neither cut, small nor large
    reference_depth: float = 3.0  # m: the distance factor is median depth / this
    min_distance_factor: float = 0.25
    max_distance_factor: float = 2.0
    border_factor: float = 1.5  # the segment touches the image border
    small_fraction: float = 0.005  # segments below this fraction of the image are small
    small_factor: float = 1.5
    large_fraction: float = 0.15  # segments above this fraction of the image are large
    large_factor: float = 0.1
    max_probability: float = 0.8
    surround_probability: float = 0.6  # take the surrounding label (else another of the view)
    min_pixels: int = 4  # smaller specks are left to the edge model


def segment_probabilities(area: np.ndarray, depth: np.ndarray, on_border: np.ndarray,
                          image_pixels: int, model: SegmentConfusion) -> np.ndarray:
    """Flip probability of segments with pixel ``area``, median ``depth`` (m) and
    ``on_border`` (all (n,)), per ``model``."""
    dist = np.clip(np.asarray(depth, np.float64) / model.reference_depth,
                   model.min_distance_factor, model.max_distance_factor)
    frac = np.asarray(area, np.float64) / float(image_pixels)
    p = model.rate * dist
    p = np.where(on_border, p * model.border_factor, p)
    p = np.where(frac < model.small_fraction, p * model.small_factor, p)
    p = np.where(frac > model.large_fraction, p * model.large_factor, p)
    return np.clip(p, 0.0, model.max_probability)


def confuse_segments(semantic: np.ndarray, depth: np.ndarray, seed: int, frame: int,
                     model: SegmentConfusion = SegmentConfusion()) -> np.ndarray:
    """A copy of ``semantic`` in which whole segments carry a wrong label (see the module
    docstring); ``model.rate = 0`` returns it unchanged."""
    from scipy import ndimage

    sem = np.asarray(semantic, np.int32)
    out = sem.copy()
    if model.rate < 0:
        raise ValueError(f"segment confusion rate must be >= 0, got {model.rate}")
    if model.rate == 0 or not (sem >= 0).any():
        return out
    rng = np.random.default_rng([seed, frame, 0x534547])
    seg, seg_label = label_segments(sem, connectivity=8)
    n = len(seg_label)
    flat = seg.ravel()
    valid = flat >= 0
    area = np.bincount(flat[valid], minlength=n)
    d = np.asarray(depth, np.float64).ravel()
    # median depth per segment: sort pixels by (segment, depth), take the middle one
    order = np.lexsort((d[valid], flat[valid]))
    starts = np.concatenate([[0], np.cumsum(area)[:-1]])
    median_depth = d[valid][order][starts + area // 2]
    p = segment_probabilities(area, median_depth, touches_border(seg, n), sem.size, model)
    flip = (rng.random(n) < p) & (area >= model.min_pixels)
    present = np.unique(seg_label)
    boxes = ndimage.find_objects(seg + 1)  # bounding slices of segment s at boxes[s]
    h, w = sem.shape
    for s in np.nonzero(flip)[0]:
        ys, xs = boxes[s]
        ys = slice(max(ys.start - 2, 0), min(ys.stop + 2, h))
        xs = slice(max(xs.start - 2, 0), min(xs.stop + 2, w))
        mask = seg[ys, xs] == s
        own = seg_label[s]
        local = sem[ys, xs]
        ring = ndimage.binary_dilation(mask, iterations=2) & (local >= 0) & (local != own)
        others = present[present != own]
        if ring.any() and (rng.random() < model.surround_probability or len(others) == 0):
            vals, counts = np.unique(local[ring], return_counts=True)
            new = vals[np.argmax(counts)]
        elif len(others):
            new = others[rng.integers(len(others))]
        else:
            continue  # a view of one label: nothing to confuse it with
        out[ys, xs][mask] = new
    return out


def simulate_semantic_errors(semantic: np.ndarray, depth: np.ndarray, *, edge_fraction: float,
                             segment_rate: float, seed: int, frame: int) -> np.ndarray:
    """The simulated semantic image of a frame: segment confusions, then edge errors."""
    sem = confuse_segments(semantic, depth, seed, frame, SegmentConfusion(rate=segment_rate))
    return add_semantic_noise(sem, depth, edge_fraction, seed, frame)
