"""The errors of simulated semantic images: wrong labels on object edges and at depth jumps.

The paper (Sec. 4.1) notes that Habitat's semantic images "have incorrect labels due to
mesh discontinuities and on object edges". We reproduce that on a perfect ray-cast label
image: a *boundary pixel* is a labelled pixel with a differently labelled neighbour within
``radius`` pixels (Chebyshev). A fraction ``fraction`` of the boundary pixels, drawn
independently per frame, take the label of one of those neighbours across the boundary —
the label of the *background* (the farther surface) when the boundary is also a depth jump
(larger than ``jump_abs + jump_rel * depth``), as when an object's silhouette bleeds onto
what lies behind it, else of a random differing neighbour. Pixels away from boundaries are
never changed; ``fraction = 0`` returns the image unchanged. Deterministic per
``(seed, frame)``.
"""

from __future__ import annotations

import numpy as np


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
