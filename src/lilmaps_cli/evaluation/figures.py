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
#: pixels across a panel at most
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
                  max_pixels: int = MAX_PIXELS, fill: int = 3) -> TopDown:
    """Rasterise ``points`` (N, 3) from above: per pixel of ``cell`` metres (default: the
    scene's span over ``max_pixels``, at least 2.2 point spacings) the highest point;
    ``fill`` passes of :func:`fill_holes` close the gaps between a surface's points."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] == 0:
        return TopDown(np.full((1, 1), -1, dtype=np.int64), (0.0, 1.0, 0.0, 1.0))
    lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
    span = float(max(hi - lo)) or 1.0
    if cell is None:
        from ..query import point_spacing

        cell = max(span / max_pixels, 2.2 * point_spacing(pts))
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
    index = index.reshape(nrow, ncol)
    for _ in range(fill):
        index = fill_holes(index, pts[:, 2])
    return TopDown(index, extent)


def fill_holes(index: np.ndarray, z: np.ndarray, *, min_neighbours: int = 4) -> np.ndarray:
    """An empty pixel with at least ``min_neighbours`` of its 8 neighbours holding a point
    shows the highest of them: sampled surfaces leave gaps between their points, a
    room's outside has no such neighbours."""
    h, w = index.shape
    pad = np.pad(index, 1, constant_values=-1)
    shifts = np.stack([pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                       for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])
    height = np.where(shifts >= 0, z[np.maximum(shifts, 0)], -np.inf)
    best = np.take_along_axis(shifts, height.argmax(axis=0)[None], axis=0)[0]
    fill = (index < 0) & ((shifts >= 0).sum(axis=0) >= min_neighbours)
    return np.where(fill, best, index)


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
    under ``title``, a 1 m scale bar in the first panel and a legend of coloured squares
    below. The panels are put together as one image (one axes: quick to draw)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    n_rows = max(1, len(rows))
    n_cols = max([len(r) for r in rows] + [1])
    h, w = view.index.shape
    px_per_inch = w / panel_inches
    gap, band = max(2, w // 40), int(0.3 * px_per_inch)  # between panels; a title's band
    canvas = np.full((n_rows * (h + band + gap), n_cols * (w + gap), 3), 255, dtype=np.uint8)
    labels: list[tuple[float, float, str, bool]] = []  # x, y, text, empty panel
    for r, row in enumerate(rows):
        for c, panel in enumerate(row):
            y0, x0 = r * (h + band + gap) + band, c * (w + gap)
            if panel.colors is None:
                canvas[y0:y0 + h, x0:x0 + w] = 245
                labels.append((x0 + w / 2, y0 + h / 2, "no result", True))
            else:
                canvas[y0:y0 + h, x0:x0 + w] = view.image(panel.colors)
            labels.append((x0 + w / 2, y0 - band * 0.3, panel.title, False))
    legend_rows = int(np.ceil(len(legend) / 6)) if legend else 0
    top, bottom = 0.45, 0.25 * legend_rows + 0.1  # inches: the title, the legend
    fig_w = canvas.shape[1] / px_per_inch
    fig_h = canvas.shape[0] / px_per_inch + top + bottom
    fig = Figure(figsize=(fig_w, fig_h), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, bottom / fig_h, 1, 1 - (top + bottom) / fig_h))
    ax.imshow(canvas, interpolation="nearest")
    ax.set_axis_off()
    for x, y, text, empty in labels:
        ax.text(x, y, text, ha="center", va="center" if empty else "bottom", fontsize=8,
                color="gray" if empty else "black")
    metre = w / max(view.extent[1] - view.extent[0], 1e-9)  # pixels per metre
    if metre < 0.8 * w:
        y = band + h - gap
        ax.plot([gap, gap + metre], [y, y], color="black", linewidth=2)
        ax.text(gap + metre / 2, y - gap, "1 m", ha="center", va="bottom", fontsize=7)
    fig.suptitle(title, fontsize=10, y=1 - 0.12 / fig_h, va="top")
    if legend:
        handles = [Patch(facecolor=np.asarray(rgb) / 255.0, edgecolor="none", label=name)
                   for name, rgb in legend]
        fig.legend(handles=handles, loc="lower center", ncol=min(6, len(handles)),
                   fontsize=7, frameon=False, borderaxespad=0.2)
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


def evaluated_points(dataset_path: str | Path, labels: Sequence[str] | None = None, *,
                     ignore_label: str | None = None) -> np.ndarray:
    """(N, 3) the GT points the metrics evaluate, in their order (the same selection:
    :func:`.metrics.load_ground_truth`)."""
    from .metrics import load_ground_truth

    gt = load_ground_truth(dataset_path, labels=labels, ignore_label=ignore_label)
    return np.asarray(gt.points, dtype=np.float32)


# -- the ablation's class maps --------------------------------------------------------------

@dataclass
class Figure:
    name: str  # file name under figures/
    caption: str
    path: Path


def _panel_title(label: str, metrics: dict | None) -> str:
    if not metrics:
        return label
    return f"{label}: A {100 * metrics['accuracy']:.1f}, mIoU {100 * metrics['miou']:.1f}"


def ablation_class_maps(figdir: str | Path, grid, results, workdir: str | Path
                        ) -> tuple[list[Figure], list[str]]:
    """The paper's Figures 3 and 4 per scene, from the cells' per-point results
    (:mod:`.common_support`) and the scene's GT points: ``fig3_update`` (per input:
    LiLMaps* | GT | LiLMaps) and ``fig4_methods`` (per input: GT and every map of the
    quality table). Returns the figures written and notes on what could not be drawn."""
    from ..errors import LilmapsError
    from .common_support import load_points, points_path

    figdir = Path(figdir)
    figures: list[Figure] = []
    notes: list[str] = []
    scenes = list(dict.fromkeys(r.scene for r in grid.rows_of("quality")))
    for scene in scenes:
        rows = [r for r in grid.rows_of("quality") if r.scene == scene]
        preds: dict[str, np.ndarray] = {}
        gt: np.ndarray | None = None
        names: list[str] = []
        for r in rows:
            res = results.get(r.cell_id)
            pts = load_points(points_path(workdir, r.cell_id)) if res is not None else None
            if pts is None or not res.metrics:
                continue
            gt = pts.gt.astype(np.int64) if gt is None else gt
            if len(pts.gt) != len(gt):
                continue
            preds[r.cell_id] = np.where(pts.inside, pts.pred, -1).astype(np.int64)
            names = names or list(res.metrics.get("labels") or [])
        if gt is None:
            continue
        try:
            points = evaluated_points(grid.scenes[scene])
        except (LilmapsError, OSError) as exc:
            notes.append(f"{scene}: class maps not drawn: {exc}")
            continue
        if len(points) != len(gt):
            notes.append(f"{scene}: class maps not drawn: the scene's GT points are not "
                         "those the cells were evaluated on (the scene file changed)")
            continue
        k = max(len(names), int(gt.max(initial=-1)) + 1)
        names = names + [f"class {i}" for i in range(len(names), k)]
        keep = drop_ceiling(points, gt, names)
        view = topdown_index(points[keep])
        g = gt[keep]
        gt_panel = Panel("GT", label_colors(g, k))

        def panel(r, _keep=keep, _k=k, _preds=preds) -> Panel:
            p = _preds.get(r.cell_id)
            m = results[r.cell_id].metrics if r.cell_id in results else None
            return Panel(_panel_title(r.label, m),
                         None if p is None else label_colors(p[_keep], _k))

        inputs = list(dict.fromkeys(r.input for r in rows))
        fig3, fig4 = [], []
        for inp in inputs:
            of = {r.label: r for r in rows if r.input == inp}
            star, ema = of.get(f"LiLMaps*_{inp}"), of.get(f"LiLMaps_{inp}")
            if star is not None or ema is not None:
                fig3.append([panel(star) if star else Panel(f"LiLMaps*_{inp}", None),
                             gt_panel,
                             panel(ema) if ema else Panel(f"LiLMaps_{inp}", None)])
            fig4.append([gt_panel] + [panel(r) for r in of.values()])
        legend = class_legend(names, g, *[p[keep] for p in preds.values()])
        if any((p[keep] < 0).any() for p in preds.values()):
            legend.append(("no prediction (outside the map)", NO_PREDICTION))
        tail = "" if len(scenes) == 1 else f"_{scene}"
        for stem, panels, caption in (
                ("fig3_update", fig3, f"{scene}: without (LiLMaps*) and with (LiLMaps) the "
                                      "measurement update, beside the GT"),
                ("fig4_methods", fig4, f"{scene}: each method's map beside the GT")):
            if not panels:
                continue
            name = f"{stem}{tail}.png"
            path = panels_png(figdir / name, view, panels, title=caption, legend=legend,
                              panel_inches=3.2)
            figures.append(Figure(name, caption, path))
    return figures, notes
