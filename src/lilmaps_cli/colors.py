"""The colours every picture shares: one fixed palette per label set, and one absolute
colour scale for cosine similarities.

- Classes are coloured by their index in the label set, from one fixed table of distinct
  colours, so the same dataset is drawn in the same colours in every figure, PLY and the
  browser view (a label set is fixed by its names, in order).
- Cosines are drawn on a fixed range (:data:`COSINE_RANGE`), never stretched to a map's own
  minimum and maximum: a flat with nothing that answers the query stays cold. Points below
  a threshold are grey.
"""

from __future__ import annotations

import numpy as np

#: distinct colours (RGB) for class indices 0, 1, ...; past its end the table repeats darker
CLASS_TABLE = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
    (174, 199, 232), (255, 187, 120), (152, 223, 138), (255, 152, 150), (197, 176, 213),
    (196, 156, 148), (247, 182, 210), (219, 219, 141), (158, 218, 229), (57, 59, 121),
    (82, 84, 163), (107, 110, 207), (99, 121, 57), (140, 162, 82), (181, 207, 107),
    (140, 109, 49), (189, 158, 57), (231, 186, 82), (132, 60, 57), (173, 73, 74),
    (214, 97, 107), (123, 65, 115), (165, 81, 148), (206, 109, 189), (0, 0, 128),
    (0, 128, 128), (128, 0, 0), (128, 128, 0), (0, 100, 0), (75, 0, 130),
], dtype=np.uint8)
#: points without a prediction (outside the map) and below a query's threshold
NO_PREDICTION = np.array((200, 200, 200), dtype=np.uint8)
CORRECT = np.array((190, 190, 190), dtype=np.uint8)
WRONG = np.array((220, 20, 60), dtype=np.uint8)
#: the absolute cosine range of every relevancy picture (colour map :data:`COSINE_CMAP`)
COSINE_RANGE = (0.0, 1.0)
COSINE_CMAP = "turbo"


def class_palette(n_classes: int) -> np.ndarray:
    """(n_classes, 3) uint8: the colour of each class index of a label set."""
    if n_classes < 0:
        raise ValueError(f"n_classes must be >= 0, got {n_classes}")
    idx = np.arange(n_classes)
    base = CLASS_TABLE[idx % len(CLASS_TABLE)].astype(np.float64)
    shade = 0.75 ** (idx // len(CLASS_TABLE))  # a second lap is darker, not identical
    return np.round(base * shade[:, None]).astype(np.uint8)


def label_colors(labels: np.ndarray, n_classes: int) -> np.ndarray:
    """(N, 3) uint8 for class indices; -1 (no prediction) is :data:`NO_PREDICTION`."""
    labels = np.asarray(labels, dtype=np.int64)
    out = np.empty((labels.shape[0], 3), dtype=np.uint8)
    known = labels >= 0
    out[known] = class_palette(n_classes)[labels[known]]
    out[~known] = NO_PREDICTION
    return out


def cosine_colors(cosine: np.ndarray, threshold: float | None = None) -> np.ndarray:
    """(N, 3) uint8 on the fixed :data:`COSINE_RANGE`; below ``threshold`` (and non-finite
    values) grey."""
    from matplotlib import colormaps

    c = np.asarray(cosine, dtype=np.float64)
    lo, hi = COSINE_RANGE
    t = np.clip((np.nan_to_num(c, nan=lo) - lo) / (hi - lo), 0.0, 1.0)
    out = np.round(colormaps[COSINE_CMAP](t)[:, :3] * 255).astype(np.uint8)
    grey = ~np.isfinite(c)
    if threshold is not None:
        grey |= c < threshold
    out[grey] = NO_PREDICTION
    return out
