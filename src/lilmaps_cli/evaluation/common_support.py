"""Common-support metrics of the ablation: A / mR / mP / mIoU of each map of
the quality table on the GT points that every compared map of the same scene and input
answers for.

A LiLMaps map is "inside" on its 0.2 m coarse voxels, the explicit baselines on their
0.05 m cells, so the plain accuracy also measures coverage (an unmapped point is wrong).
On the common support every map is judged where all of them answer. ``region="fine"``
restricts LiLMaps to its observed finest voxels (:data:`.metrics.REGIONS`).

Each evaluated cell keeps its per-point results in ``OUTDIR/cells/<id>.points.npz``
(:func:`save_points`: GT class and prediction as int16, the two inside masks), so the
common support is computed when the report is written, from finished cells only, and a
rerun with another region needs no new cell.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..fileio import atomic_path
from .grid import Grid
from .metrics import PointResults, subset_summary
from .runs import CellResult

#: keys added to a quality cell's metrics (fractions), next to the plain ones
COMMON_KEYS = ("accuracy_common", "mean_recall_common", "mean_precision_common",
               "miou_common", "common_coverage")


def points_path(workdir: str | Path, cid: str) -> Path:
    return Path(workdir) / "cells" / f"{cid}.points.npz"


def save_points(path: str | Path, points: PointResults) -> None:
    """Write a cell's per-point results (compressed, atomic)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, gt=points.gt, pred=points.pred, inside=points.inside,
                            observed=points.observed)


def load_points(path: str | Path) -> PointResults | None:
    """A cell's per-point results, None if the file is missing or unreadable."""
    try:
        with np.load(path, allow_pickle=False) as d:
            return PointResults(gt=d["gt"], pred=d["pred"], inside=d["inside"].astype(bool),
                                observed=d["observed"].astype(bool))
    except (OSError, KeyError, ValueError):
        return None


def common_support(grid: Grid, results: Mapping[str, CellResult], workdir: str | Path, *,
                   region: str = "support") -> dict[str, dict[str, float]]:
    """cell id -> its :data:`COMMON_KEYS` for every quality cell whose scene and input have
    at least two evaluated maps with per-point results (same GT points)."""
    groups: dict[tuple[str, str], list[str]] = {}
    for r in grid.rows_of("quality"):
        if r.cell_id in results and results[r.cell_id].metrics:
            ids = groups.setdefault((r.scene, r.input), [])
            if r.cell_id not in ids:
                ids.append(r.cell_id)
    out: dict[str, dict[str, float]] = {}
    for ids in groups.values():
        loaded = {cid: load_points(points_path(workdir, cid)) for cid in ids}
        pts = {cid: p for cid, p in loaded.items() if p is not None}
        if len(pts) < 2:
            continue
        first = next(iter(pts.values()))
        if any(len(p.gt) != len(first.gt) or not np.array_equal(p.gt, first.gt)
               for p in pts.values()):
            continue  # not the same GT points (should not happen within one scene)
        mask = np.logical_and.reduce([p.region(region) for p in pts.values()])
        first_metrics = results[ids[0]].metrics or {}
        labels = first_metrics.get("labels") or []
        # the protocol's classes out of the means (--exclude, --ignore-label)
        excluded = np.isin(np.asarray(labels, object), first_metrics.get("excluded") or [])
        n_classes = max([len(labels)] + [int(p.gt.max(initial=-1)) + 1 for p in pts.values()]
                        + [int(p.pred.max(initial=-1)) + 1 for p in pts.values()])
        for cid, p in pts.items():
            pred = np.where(p.region(region), p.pred.astype(np.int64), -1)
            out_of_means = np.zeros(n_classes, bool)
            out_of_means[:len(excluded)] = excluded
            s = subset_summary(p.gt.astype(np.int64), pred, n_classes, mask, out_of_means)
            out[cid] = {"accuracy_common": s["accuracy"],
                        "mean_recall_common": s["mean_recall"],
                        "mean_precision_common": s["mean_precision"],
                        "miou_common": s["miou"], "common_coverage": s["common_coverage"]}
    return out


def with_common_support(grid: Grid, results: Mapping[str, CellResult], workdir: str | Path,
                        *, region: str = "support") -> dict[str, CellResult]:
    """``results`` with the common-support keys added to each quality cell's metrics
    (copies; the stored cell results are not changed)."""
    import dataclasses

    extra = common_support(grid, results, workdir, region=region)
    out: dict[str, CellResult] = {}
    for cid, res in results.items():
        if cid in extra and res.metrics is not None:
            res = dataclasses.replace(res, metrics={**res.metrics, **extra[cid],
                                                    "region": region})
        out[cid] = res
    return out
