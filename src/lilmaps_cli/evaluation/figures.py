"""Class maps seen from above (the paper's Figures 3 and 4, VLMaps' convention) and class
PLYs (OpenScene's), as pure functions of arrays that write PNG or PLY files atomically.

- The ceiling is removed first (:func:`drop_ceiling`): by its label where the label set has
  one, else every point in the top ``margin`` metres of the scene's height.
- A panel is rasterised, not scattered: each pixel shows the highest point that falls in it
  (:func:`topdown_index`), so the top surface shows (a table over the floor) and a million
  points draw in a blink; every panel of a figure uses the same pixels.
- Classes are coloured by :func:`..colors.class_palette` (one fixed palette per label set)
  and the legend names the classes present; the error panel draws correct points grey,
  wrong ones red and GT points no map answers for (uncovered) in a third colour.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..colors import CORRECT, NO_PREDICTION, WRONG, class_palette, label_colors
from ..fileio import atomic_path

#: the error panel's colour of GT points outside the map (they count as wrong in A)
UNCOVERED = np.array((255, 170, 0), dtype=np.uint8)
BACKGROUND = np.array((255, 255, 255), dtype=np.uint8)
CEILING = "ceiling"
#: pixels across a panel at most; a pixel is never finer than twice the points' spacing
MAX_PIXELS = 700


def drop_ceiling(points: np.ndarray, gt: np.ndarray, label_names: Sequence[str], *,
                 margin: float = 0.15, quantile: float = 0.995) -> np.ndarray:
    """(N,) bool: the points to draw. With a ``ceiling`` label, every point not labelled
    so; else the points below the scene's top (its ``quantile`` height) minus ``margin``."""
    names = [n.strip().lower() for n in label_names]
    if CEILING in names:
        return np.asarray(gt) != names.index(CEILING)
    z = np.asarray(points, dtype=np.float64)[:, 2]
    if z.size == 0:
        return np.zeros(0, dtype=bool)
    return z < float(np.quantile(z, quantile)) - margin


@dataclass
class TopDown:
    """Which point each pixel shows: ``index[row, col]`` (-1: none), row 0 at the top (the
    largest y), and the panel's ``extent`` (xmin, xmax, ymin, ymax) in metres."""

    index: np.ndarray
    extent: tuple[float, float, float, float]

    def image(self, colors: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8: each pixel the colour of its point, else white."""
        img = np.empty((*self.index.shape, 3), dtype=np.uint8)
        img[:] = BACKGROUND
        hit = self.index >= 0
        img[hit] = np.asarray(colors, dtype=np.uint8)[self.index[hit]]
        return img


def topdown_index(points: np.ndarray, *, cell: float | None = None,
                  max_pixels: int = MAX_PIXELS) -> TopDown:
    """Rasterise ``points`` (N, 3) from above: per pixel of ``cell`` metres (default: the
    scene's span over ``max_pixels``, at least the points' spacing) the highest point."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] == 0:
        return TopDown(np.full((1, 1), -1, dtype=np.int64), (0.0, 1.0, 0.0, 1.0))
    lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
    span = float(max(hi - lo)) or 1.0
    if cell is None:
        from ..query import point_spacing

        # two nearest-neighbour spacings: a surface's pixels all hold a point, no speckle
        cell = max(span / max_pixels, 2.0 * point_spacing(pts))
    ncol = int(np.floor((hi[0] - lo[0]) / cell)) + 1
    nrow = int(np.floor((hi[1] - lo[1]) / cell)) + 1
    col = np.minimum(((pts[:, 0] - lo[0]) / cell).astype(np.int64), ncol - 1)
    row = nrow - 1 - np.minimum(((pts[:, 1] - lo[1]) / cell).astype(np.int64), nrow - 1)
    flat = row * ncol + col
    order = np.lexsort((pts[:, 2], flat))  # by pixel, then height: a pixel's last is highest
    last = np.r_[flat[order][1:] != flat[order][:-1], True]
    index = np.full(nrow * ncol, -1, dtype=np.int64)
    index[flat[order][last]] = order[last]
    extent = (float(lo[0]), float(lo[0] + ncol * cell), float(lo[1]),
              float(lo[1] + nrow * cell))
    return TopDown(index.reshape(nrow, ncol), extent)


def error_colors(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: correct grey, wrong red, uncovered (``pred`` -1) :data:`UNCOVERED`."""
    gt, pred = np.asarray(gt), np.asarray(pred)
    out = np.empty((gt.shape[0], 3), dtype=np.uint8)
    out[:] = CORRECT
    out[(pred != gt) & (pred >= 0)] = WRONG
    out[pred < 0] = UNCOVERED
    return out


@dataclass
class Panel:
    title: str
    colors: np.ndarray | None  # (N, 3) uint8 per point; None: no result (an empty panel)


def class_legend(label_names: Sequence[str], *labels: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """(name, colour) of every class present in any of ``labels`` (-1 ignored)."""
    present = np.unique(np.concatenate([np.asarray(x).ravel() for x in labels] or [[]]))
    palette = class_palette(len(label_names))
    return [(label_names[int(i)], palette[int(i)]) for i in present
            if 0 <= int(i) < len(label_names)]


def panels_png(out_png: str | Path, view: TopDown, rows: Sequence[Sequence[Panel]], *,
               title: str, legend: Sequence[tuple[str, np.ndarray]] = (),
               panel_inches: float = 4.0) -> Path:
    """A grid of top-down panels (``rows`` of :class:`Panel`, all on ``view``'s pixels)
    under ``title``, with a legend of coloured squares below; axes in metres."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    n_rows = max(1, len(rows))
    n_cols = max([len(r) for r in rows] + [1])
    x0, x1, y0, y1 = view.extent
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    legend_rows = int(np.ceil(len(legend) / 6)) if legend else 0
    fig = Figure(figsize=(panel_inches * n_cols,
                          panel_inches * aspect * n_rows + 0.8 + 0.3 * legend_rows), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for r in range(n_rows):
        for c in range(n_cols):
            ax = axes[r][c]
            panel = rows[r][c] if r < len(rows) and c < len(rows[r]) else None
            if panel is None:
                ax.set_axis_off()
                continue
            if panel.colors is None:
                ax.text(0.5, 0.5, "no result", ha="center", va="center",
                        transform=ax.transAxes, color="gray")
                ax.set_xticks([])
                ax.set_yticks([])
            else:
                ax.imshow(view.image(panel.colors), extent=view.extent, interpolation="nearest")
                ax.tick_params(labelsize=7)
            ax.set_title(panel.title, fontsize=9)
            ax.set_aspect("equal")
    fig.suptitle(title, fontsize=11)
    if legend:
        handles = [Patch(facecolor=np.asarray(rgb) / 255.0, edgecolor="none", label=name)
                   for name, rgb in legend]
        fig.legend(handles=handles, loc="lower center", ncol=min(6, len(handles)),
                   fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.3 * legend_rows / fig.get_figheight() + 0.02, 1, 0.95))
    out = Path(out_png)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png")
    return out


ERROR_LEGEND = (("correct", CORRECT), ("wrong", WRONG), ("not in the map (wrong)", UNCOVERED))


def eval_png(out_png: str | Path, points: np.ndarray, gt: np.ndarray, pred: np.ndarray,
             label_names: Sequence[str], *, title: str) -> Path:
    """GT | prediction | errors of one map, ceiling removed, from above."""
    keep = drop_ceiling(points, gt, label_names)
    pts, g, p = points[keep], np.asarray(gt)[keep], np.asarray(pred)[keep]
    k = len(label_names)
    view = topdown_index(pts)
    panels = [Panel("ground truth", label_colors(g, k)),
              Panel("prediction", label_colors(p, k)), Panel("errors", error_colors(g, p))]
    legend = class_legend(label_names, g, p) + [(n, c) for n, c in ERROR_LEGEND]
    if (p < 0).any():
        legend.insert(len(legend) - 3, ("no prediction", NO_PREDICTION))
    return panels_png(out_png, view, [panels], title=title, legend=legend)


def class_ply(out_ply: str | Path, points: np.ndarray, gt: np.ndarray, pred: np.ndarray,
              n_classes: int) -> Path:
    """The GT points coloured by their predicted class, with int ``label`` (the
    prediction, -1 outside the map) and ``gt_label`` properties (MeshLab, CloudCompare)."""
    from ..plyio import write_ply

    pred = np.asarray(pred, dtype=np.int32)
    rgb = label_colors(pred, n_classes)
    write_ply(out_ply, np.asarray(points, dtype=np.float32), None,
              vertex_properties={"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2],
                                 "label": pred, "gt_label": np.asarray(gt, dtype=np.int32)},
              comments=("written by lilmaps: GT points coloured by the predicted class",))
    return Path(out_ply)


def evaluated_points(dataset_path: str | Path, labels: Sequence[str] | None = None
                     ) -> np.ndarray:
    """(N, 3) the GT points :func:`.metrics.evaluate_map` evaluates, in its order: the
    labelled ones (of ``labels`` only, when given)."""
    from ..datasets.store import Dataset

    with Dataset(dataset_path) as ds:
        names = list(ds.label_names)
        gt = ds.gt_labels.astype(np.int64)
        keep = gt >= 0
        if labels is not None:
            chosen = np.isin(np.array(names, dtype=object), list(labels))
            keep[keep] = chosen[gt[keep]]
        return np.asarray(ds.gt_points[keep], dtype=np.float32)
