"""Figures of the ablation (matplotlib, Agg backend, written atomically as PNG).

- :func:`tau_sweep_plot`: the paper's feature-count figure — grouped bars (one colour per
  input) of the features stored at the end of mapping per tau, a red line at the number of
  GT classes present, one panel per scene; log y when the counts span a wide range.
- :func:`f1_per_class_plot`: per-class F1 of a few map variants as grouped horizontal bars.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..fileio import atomic_path
from .grid import RowRef
from .runs import CellResult

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:gray")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, out_png: str | Path) -> Path:
    """Lay out ``fig``, write it as PNG atomically and close it."""
    fig.tight_layout()
    out = Path(out_png)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return out


def tau_sweep_plot(counts: Mapping[str, Mapping[str, Mapping[float, float | None]]],
                   n_classes: Mapping[str, int], out_png: str | Path, *,
                   log_ratio: float = 30.0) -> Path:
    """``counts[scene][input][tau]`` = stored features (None: missing). Writes ``out_png``.

    The y axis is logarithmic when the largest count exceeds ``log_ratio`` times the
    smallest positive one (or the class line)."""
    plt = _pyplot()
    scenes = list(counts)
    if not scenes:
        raise ValueError("no tau-sweep results to plot")
    fig, axes = plt.subplots(1, len(scenes), figsize=(max(5.0, 4.5 * len(scenes)), 3.6),
                             squeeze=False)
    for ax, scene in zip(axes[0], scenes, strict=True):
        by_input = counts[scene]
        inputs = list(by_input)
        taus = sorted({t for per in by_input.values() for t in per})
        x = np.arange(len(taus), dtype=float)
        width = 0.8 / max(1, len(inputs))
        values = [v for per in by_input.values() for v in per.values() if v]
        ref = n_classes.get(scene)
        positive = [float(v) for v in values] + ([float(ref)] if ref else [])
        log = bool(positive) and max(positive) > log_ratio * min(positive)
        for k, name in enumerate(inputs):
            ys = [by_input[name].get(t) for t in taus]
            h = np.array([np.nan if y is None else float(y) for y in ys])
            bars = ax.bar(x + (k - (len(inputs) - 1) / 2) * width, h, width,
                          label=name, color=COLOURS[k % len(COLOURS)])
            ax.bar_label(bars, labels=["" if y is None else str(int(y)) for y in ys],
                         fontsize=7, padding=1)
        if ref:
            ax.axhline(ref, color="red", linewidth=1.5, label=f"GT classes ({ref})")
        if log:
            ax.set_yscale("log")
            ax.set_ylim(bottom=1)
        ax.set_xticks(x, [f"{t:g}" for t in taus])
        ax.set_xlabel("tau (cosine distance)")
        ax.set_ylabel("stored features")
        ax.set_title(scene)
        ax.legend(fontsize=8)
    return _save(plt, fig, out_png)


def f1_per_class_plot(per_variant: Mapping[str, Mapping[str, Mapping[str, float]]],
                      out_png: str | Path, *, title: str = "F1 per class") -> Path:
    """``per_variant[variant][class] = {"f1", "support", ...}``: grouped horizontal bars of
    F1 for the classes present in the GT (support > 0), sorted by the first variant's F1."""
    plt = _pyplot()
    variants = list(per_variant)
    if not variants:
        raise ValueError("no per-class results to plot")
    first = per_variant[variants[0]]
    classes = [c for c, m in first.items() if int(m.get("support", 1)) > 0]
    classes.sort(key=lambda c: float(first[c]["f1"]))
    y = np.arange(len(classes), dtype=float)
    height = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(6.5, max(3.0, 1.0 + 0.09 * len(classes) * len(variants))))
    for k, v in enumerate(variants):
        f1 = [100 * float(per_variant[v].get(c, {}).get("f1", 0.0)) for c in classes]
        ax.barh(y + (k - (len(variants) - 1) / 2) * height, f1, height, label=v,
                color=COLOURS[k % len(COLOURS)])
    ax.set_yticks(y, classes, fontsize=7)
    ax.set_xlim(0, 100)
    ax.set_xlabel("F1 (%)")
    ax.set_title(title)
    ax.legend(fontsize=7, loc="lower right")
    return _save(plt, fig, out_png)


def tau_counts(rows: Sequence[RowRef], results: Mapping[str, CellResult]
               ) -> dict[str, dict[str, dict[float, float | None]]]:
    """``counts[scene][input][tau]`` from the tau rows of a grid and the cell results: the
    mean over the seeds' runs (None where none finished)."""
    runs: dict[str, dict[str, dict[float, dict[str, int | None]]]] = {}
    for r in rows:
        if r.table != "tau":
            continue
        res = results.get(r.cell_id)
        value = None if res is None else res.known_features
        runs.setdefault(r.scene, {}).setdefault(r.input, {}).setdefault(
            float(r.tau or 0.0), {})[r.cell_id] = value
    return {scene: {inp: {tau: _mean([v for v in by_cell.values() if v is not None])
                          for tau, by_cell in per_tau.items()}
                    for inp, per_tau in per_input.items()}
            for scene, per_input in runs.items()}


def _mean(values: Sequence[int]) -> float | None:
    return float(sum(values)) / len(values) if values else None
