"""Everything the ablation writes to OUTDIR from its cell results (all files atomic).

    report.md        all tables (markdown), the figures, notes, failed cells
    results.csv      long format, one line per cell (results.RESULT_COLUMNS)
    map_quality.csv, decoders.csv, tau_sweep.csv, cost.csv   one per table
    tables.tex       every table as a LaTeX booktabs table
    figures/         fig3_update.png (LiLMaps* | GT | LiLMaps per input), fig4_methods.png
                     (each map beside the GT), tau_sweep.png (the feature-count figure),
                     f1_per_class.png (the decoders' F1 per class); per scene with several
    manifest.json    versions, options, cell specs and ids, seeds, command line, host (its
                     CPU: model, SIMD flags, what `--precision auto` runs), each scene's
                     frames, GT points and content digest, the whole grid (``"grid"``,
                     :mod:`.stored`: what ``lilmaps report`` rebuilds it from)
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from ..device import cpu_description
from ..errors import LilmapsError
from ..fileio import write_text_atomic
from ..progress import ProgressCallback
from .claims import Check, expected_checks  # noqa: F401 (re-exported: the claims of the report)
from .common_support import with_common_support
from .figures import ablation_class_maps
from .grid import Grid, GridOptions
from .plots import f1_per_class_plot, tau_counts, tau_sweep_plot
from .results import results_csv
from .runs import CellResult
from .stored import grid_to_dict
from .tables import (
    Table,
    cost_table,
    decoders_table,
    mean_f1,
    quality_table,
    tau_table,
    to_csv,
    to_latex,
    to_markdown,
)
from .views import ViewStats, describe, sem_view_stats_of_grid

FIGURES = "figures"  # the folder of every figure, under OUTDIR
PACKAGES = ("lilmaps-cli", "torch", "numpy", "scipy", "h5py", "pandas", "matplotlib", "ray",
            "trimesh", "embreex")


@dataclass
class AblationReport:
    tables: list[Table]
    files: dict[str, Path] = field(default_factory=dict)  # what -> path
    notes: list[str] = field(default_factory=list)
    results: Mapping[str, CellResult] = field(default_factory=dict)  # with common support
    views: dict[str, ViewStats] = field(default_factory=dict)  # per scene, of its SEM input


def versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def scene_contents(path: str | Path) -> dict[str, Any]:
    """What a manifest says of a scene file beside its path: frames, image size, GT points
    and :meth:`Dataset.content_digest` (so that two reports can tell whether they
    evaluated the same scene); ``{"error": ...}`` where the file cannot be read."""
    from ..datasets.store import Dataset

    try:
        with Dataset(path) as ds:
            return {"frames": ds.n_frames, "width": ds.width, "height": ds.height,
                    "gt_points": int(len(ds.gt_labels)), "digest": ds.content_digest()}
    except (LilmapsError, OSError) as exc:
        return {"error": str(exc)}


def make_manifest(grid: Grid, opts: GridOptions, *, executor: str, argv: Sequence[str],
                  failed: Mapping[str, str] | None = None) -> dict[str, Any]:
    return {
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": list(argv),
        "versions": versions(),
        "host": {"name": platform.node(), "platform": platform.platform(),
                 "machine": platform.machine(), "cpus": os.cpu_count(),
                 "cpu": cpu_description()},
        "executor": executor,
        "seeds": [int(x) for x in opts.seeds],
        "options": opts.to_dict(),
        "scenes": grid.scenes,
        "scene_contents": {name: scene_contents(path) for name, path in grid.scenes.items()},
        "cells": {cid: spec.to_dict() for cid, spec in grid.cells.items()},
        "rows": [{"table": r.table, "scene": r.scene, "label": r.label, "cell_id": r.cell_id}
                 for r in grid.rows],
        "failed": dict(failed or {}),
        "notes": list(grid.notes),
        "grid": grid_to_dict(grid),  # what `lilmaps report` rebuilds the grid from
    }


def build_tables(grid: Grid, results: Mapping[str, CellResult], region: str = "support"
                 ) -> list[Table]:
    tables = [quality_table(grid.rows, results, region=region),
              decoders_table(grid.rows, results, region=region),
              tau_table(grid.rows, results, grid.n_classes, region=region),
              cost_table(grid.rows, results, region=region)]
    return [t for t in tables if t.n_rows]


def write_report(outdir: str | Path, grid: Grid, results: Mapping[str, CellResult], *,
                 manifest: Mapping[str, Any], failed: Mapping[str, str] | None = None,
                 region: str = "support", on_progress: ProgressCallback | None = None
                 ) -> AblationReport:
    """Render every table and figure from the results at hand (missing cells show as
    ``-``) and write them to ``outdir``. The quality cells get their common-support
    metrics (:mod:`.common_support`, LiLMaps inside at ``region``) from the per-point
    results in ``outdir/cells``; ``AblationReport.results`` holds them. ``on_progress``
    follows the frames read for the SEM views per voxel (:mod:`.views`; none when they
    are in ``outdir/views.json`` already)."""
    out = Path(outdir)
    results = with_common_support(grid, results, out, region=region)
    tables = build_tables(grid, results, region)
    report = AblationReport(tables=tables, notes=list(grid.notes), results=results)
    try:
        report.views = sem_view_stats_of_grid(grid, out / "views.json", on_progress)
        if report.views:
            report.files["views.json"] = out / "views.json"
    except (LilmapsError, OSError, ValueError) as exc:  # a moved scene: the rest still
        report.notes.append(f"SEM views per voxel not measured: {exc}")
    for t in tables:
        report.files[f"{t.name}.csv"] = out / f"{t.name}.csv"
        write_text_atomic(out / f"{t.name}.csv", to_csv(t))
    write_text_atomic(out / "results.csv", results_csv(grid.rows, results))
    report.files["results.csv"] = out / "results.csv"
    write_text_atomic(out / "tables.tex", "% lilmaps ablation tables (needs \\usepackage"
                      "{booktabs})\n\n" + "\n".join(to_latex(t) for t in tables))
    report.files["tables.tex"] = out / "tables.tex"

    figures: list[str] = []
    figdir = out / FIGURES
    figdir.mkdir(parents=True, exist_ok=True)
    class_maps, map_notes = ablation_class_maps(figdir, grid, results, out)
    report.notes += map_notes
    for f in class_maps:
        report.files[f.name] = f.path
        figures.append(f"![{f.caption}]({FIGURES}/{f.name})")
    counts = {s: c for s, c in tau_counts(grid.rows, results).items()
              if any(v is not None for per in c.values() for v in per.values())}
    if counts:
        tau_sweep_plot(counts, grid.n_classes, figdir / "tau_sweep.png")
        report.files["tau_sweep.png"] = figdir / "tau_sweep.png"
        figures.append(f"![Stored features per tau]({FIGURES}/tau_sweep.png)")
    scenes = list(dict.fromkeys(r.scene for r in grid.rows if r.table == "decoders"))
    for scene in scenes:
        runs: dict[str, dict[str, Any]] = {}  # label -> cell id -> per class, every seed
        for r in grid.rows:
            if r.table == "decoders" and r.scene == scene and r.cell_id in results \
                    and results[r.cell_id].metrics:
                runs.setdefault(r.label, {})[r.cell_id] = \
                    results[r.cell_id].metrics["per_class"]  # type: ignore[index]
        per_variant = {label: mean_f1(list(by_cell.values())) for label, by_cell in runs.items()}
        if not per_variant:
            continue
        name = "f1_per_class.png" if len(scenes) == 1 else f"f1_per_class_{scene}.png"
        f1_per_class_plot(per_variant, figdir / name,
                          title=f"F1 per class ({scene}, decoders)")
        report.files[name] = figdir / name
        figures.append(f"![F1 per class, {scene}]({FIGURES}/{name})")

    md = ["# lilmaps ablation", "",
          f"Scenes: {', '.join(f'{n} (`{p}`)' for n, p in grid.scenes.items())}.  ",
          f"Seeds: {', '.join(str(s) for s in grid.seeds)} (every cell once per seed; see "
          "the tables' notes for the cells that do not depend on it).  ",
          f"Cells: {len(results)} of {len(grid.cells)} finished. Created "
          f"{manifest.get('created', '')} with `{' '.join(manifest.get('command', []))}`.", ""]
    for t in tables:
        md += [to_markdown(t), ""]
    if figures:
        md += ["## Figures", ""] + [f + "\n" for f in figures]
    if report.views:
        md += ["## SEM input: views per voxel", "",
               "What fusing a voxel's views can gain (`evaluation/views.py`): with few "
               "views a disagreement has no majority, whatever the update rule.", ""]
        md += [f"- {scene}: {describe(v, coverage=True)}"
               for scene, v in report.views.items()] + [""]
    checks = expected_checks(grid, results, report.views)
    if checks:
        md += ["## Expected results", "",
               "Each claim is judged on the paired differences of its two rows' runs (same "
               "scene, same seed): pass where the 95 % interval lies on the claimed side, "
               "miss where it lies on the other, unresolved where it straddles the "
               "threshold (`evaluation/claims.py`).", ""] + [
            f"- {c.verdict if c.passed else '**' + c.verdict + '**'}: {c.name} "
            f"({c.detail}; n = {c.n})" for c in checks] + [""]
    if report.notes:
        md += ["## Notes", ""] + [f"- {n}" for n in report.notes] + [""]
    if failed:
        md += ["## Failed cells", ""] + [f"- `{k}`: {v}" for k, v in failed.items()] + [""]
    write_text_atomic(out / "report.md", "\n".join(md))
    report.files["report.md"] = out / "report.md"
    write_text_atomic(out / "manifest.json", json.dumps(manifest, indent=1, sort_keys=True))
    report.files["manifest.json"] = out / "manifest.json"
    return report
