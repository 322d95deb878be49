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

import numpy as np

from ..device import cpu_description
from ..errors import LilmapsError
from ..fileio import write_text_atomic
from ..progress import ProgressCallback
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


@dataclass
class Check:
    """One of the expected results (a claim of the paper), on one scene."""

    name: str
    passed: bool
    detail: str


COMPARABLE_ACCURACY = 0.05  # "comparable accuracy": within 5 points of Fusion3D's
GT_ACCURACY = 0.95  # LiLMaps_GT's accuracy (the paper: 95-98)
UPDATE_GAIN = 0.04  # the measurement update's gain in A on SEM (the paper: +4 to +7)
_KEYS = (("accuracy", "A"), ("mean_recall", "mR"), ("mean_precision", "mP"), ("miou", "mIoU"))
_A_MIOU = (_KEYS[0], _KEYS[3])  # the decoder claims' two metrics


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def expected_checks(grid: Grid, results: Mapping[str, CellResult],
                    views: Mapping[str, ViewStats] | None = None) -> list[Check]:
    """The paper's claims on a scene, each with its numbers:

    - LiLMaps_GT accuracy >= 95 %;
    - the measurement update: LiLMaps_SEM >= LiLMaps*_SEM + 4 A, and better in mIoU;
    - LiLMaps beats VLMaps2D on A, mR, mP and mIoU, for every input;
    - the adaptive decoder >= every decoder pretrained on another vocabulary (A and mIoU);
    - the full decoder >= the simple one at the same settings (LiLMaps_GT against
      LiLMaps^simple_Adaptive, both GT input and the ema update: A and mIoU);
    - the tau sweep's shape: stored features never grow with tau, and GT input stores at
      most its classes;
    - the LiLMaps map needs >= 10x fewer bytes than Fusion3D's at comparable accuracy (at
      most 5 points lower; on the common support where it was computed, else plain A).

    Checks whose cells are missing are left out; a check that misses is reported. With
    ``views`` (per scene, :mod:`.views`) the update's check also says how many views a
    voxel has and what fusing them can gain."""
    checks: list[Check] = []
    for scene in grid.scenes:
        cell: dict[str, CellResult] = {}
        for r in grid.rows:
            if (r.scene == scene and r.table in ("quality", "decoders")
                    and r.cell_id in results and results[r.cell_id].metrics):
                cell.setdefault(r.label, results[r.cell_id])
        pre = f"{scene}: " if len(grid.scenes) > 1 else ""

        def m(label: str, key: str, _cell: dict[str, CellResult] = cell) -> float:
            return float(_cell[label].metrics.get(key, float("nan")))  # type: ignore[union-attr]

        if "LiLMaps_GT" in cell:
            a = m("LiLMaps_GT", "accuracy")
            checks.append(Check(f"{pre}LiLMaps_GT accuracy >= {100 * GT_ACCURACY:.0f} %",
                                a >= GT_ACCURACY, f"A {_pct(a)}"))
        if "LiLMaps_SEM" in cell and "LiLMaps*_SEM" in cell:
            da = m("LiLMaps_SEM", "accuracy") - m("LiLMaps*_SEM", "accuracy")
            checks.append(Check(
                f"{pre}measurement update >= +{100 * UPDATE_GAIN:.0f} A on SEM "
                "(LiLMaps_SEM vs LiLMaps*_SEM)", da >= UPDATE_GAIN,
                f"A {_pct(m('LiLMaps_SEM', 'accuracy'))} vs {_pct(m('LiLMaps*_SEM', 'accuracy'))}"
                f" ({100 * da:+.1f})"
                + (f"; SEM {describe(views[scene])}" if views and scene in views else "")))
            a, b = m("LiLMaps_SEM", "miou"), m("LiLMaps*_SEM", "miou")
            checks.append(Check(f"{pre}LiLMaps_SEM beats LiLMaps*_SEM in mIoU", a > b,
                                f"mIoU {_pct(a)} vs {_pct(b)}"))
        for inp in ("GT", "SEM", "ENC"):
            ours, vl = f"LiLMaps_{inp}", f"VLMaps2D_{inp}"
            if ours in cell and vl in cell:
                worse = [n for k, n in _KEYS if not m(ours, k) > m(vl, k)]  # NaN: worse
                detail = ", ".join(f"{n} {_pct(m(ours, k))} vs {_pct(m(vl, k))}"
                                   for k, n in _KEYS)
                checks.append(Check(f"{pre}{ours} beats {vl} on every metric", not worse,
                                    detail))
        adaptive = "LiLMaps^simple_Adaptive"
        others = [r.label for r in grid.rows_of("decoders") if r.scene == scene
                  and r.decoder_init not in ("adaptive", "pretrained") and r.label in cell]
        if adaptive in cell and others:
            worse = [o for o in others for k, _ in _A_MIOU if not m(adaptive, k) >= m(o, k)]
            detail = "; ".join(f"{o.split('_', 1)[1]} A {_pct(m(o, 'accuracy'))} mIoU "
                               f"{_pct(m(o, 'miou'))}" for o in others)
            checks.append(Check(
                f"{pre}adaptive decoder >= decoders pretrained on other vocabularies",
                not worse, f"Adaptive A {_pct(m(adaptive, 'accuracy'))} mIoU "
                           f"{_pct(m(adaptive, 'miou'))}; {detail}"))
        if "LiLMaps_GT" in cell and adaptive in cell:  # two decimals: they lie close
            pairs = [(n, m("LiLMaps_GT", k), m(adaptive, k)) for k, n in _A_MIOU]
            checks.append(Check(
                f"{pre}full decoder >= simple decoder at the same settings (GT)",
                all(full >= simple for _, full, simple in pairs),
                ", ".join(f"{n} {100 * full:.2f} vs {100 * simple:.2f}"
                          for n, full, simple in pairs)))
        checks += _tau_checks(grid, results, scene, pre)
        for inp in ("GT", "SEM", "ENC"):
            ours, fu = f"LiLMaps_{inp}", f"Fusion3D_{inp}"
            if ours in cell and fu in cell:
                ratio = cell[fu].map_bytes / max(1, cell[ours].map_bytes)
                common = all(not np.isnan(m(x, "accuracy_common")) for x in (ours, fu))
                key = "accuracy_common" if common else "accuracy"
                da = m(fu, key) - m(ours, key)
                ok = ratio >= 10 and da <= COMPARABLE_ACCURACY
                checks.append(Check(
                    f"{pre}{ours} map >= 10x smaller than {fu} at comparable accuracy", ok,
                    f"{ratio:.1f}x smaller; A{' (common support)' if common else ''} "
                    f"{_pct(m(ours, key))} vs {_pct(m(fu, key))}"))
    return checks


def _tau_checks(grid: Grid, results: Mapping[str, CellResult], scene: str, pre: str
                ) -> list[Check]:
    """The tau sweep's shape per input: counts never grow with tau; GT <= its classes."""
    per_input: dict[str, list[tuple[float, int]]] = {}
    for r in grid.rows_of("tau"):
        res = results.get(r.cell_id)
        if r.scene == scene and res is not None and res.known_features is not None \
                and r.tau is not None:
            per_input.setdefault(r.input, []).append((float(r.tau), int(res.known_features)))
    if not per_input or all(len(v) < 2 for v in per_input.values()):
        return []
    bad, parts = [], []
    n_classes = grid.n_classes.get(scene)
    for inp, pairs in per_input.items():
        counts = [c for _, c in sorted(pairs)]
        parts.append(f"{inp} {' / '.join(str(c) for c in counts)}")
        if any(b > a for a, b in zip(counts, counts[1:], strict=False)):
            bad.append(inp)
        if inp == "GT" and n_classes is not None and max(counts) > n_classes:
            bad.append("GT > classes")
    taus = sorted({t for pairs in per_input.values() for t, _ in pairs})
    detail = (f"tau {' / '.join(f'{t:g}' for t in taus)}: " + "; ".join(parts)
              + (f" (GT classes {n_classes})" if n_classes is not None else ""))
    return [Check(f"{pre}tau sweep: features fall as tau grows, GT stores its classes",
                  not bad, detail)]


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
        "seed": opts.seed,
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


def build_tables(grid: Grid, results: Mapping[str, CellResult]) -> list[Table]:
    tables = [quality_table(grid.rows, results), decoders_table(grid.rows, results),
              tau_table(grid.rows, results, grid.n_classes), cost_table(grid.rows, results)]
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
    tables = build_tables(grid, results)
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
        per_variant = {r.label: results[r.cell_id].metrics["per_class"]  # type: ignore[index]
                       for r in grid.rows if r.table == "decoders" and r.scene == scene
                       and r.cell_id in results and results[r.cell_id].metrics}
        if not per_variant:
            continue
        name = "f1_per_class.png" if len(scenes) == 1 else f"f1_per_class_{scene}.png"
        f1_per_class_plot(per_variant, figdir / name,
                          title=f"F1 per class ({scene}, decoders)")
        report.files[name] = figdir / name
        figures.append(f"![F1 per class, {scene}]({FIGURES}/{name})")

    md = ["# lilmaps ablation", "",
          f"Scenes: {', '.join(f'{n} (`{p}`)' for n, p in grid.scenes.items())}.  ",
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
        md += ["## Expected results", ""] + [
            f"- {'pass' if c.passed else '**FAIL**'}: {c.name} ({c.detail})" for c in checks
        ] + [""]
    if report.notes:
        md += ["## Notes", ""] + [f"- {n}" for n in report.notes] + [""]
    if failed:
        md += ["## Failed cells", ""] + [f"- `{k}`: {v}" for k, v in failed.items()] + [""]
    write_text_atomic(out / "report.md", "\n".join(md))
    report.files["report.md"] = out / "report.md"
    write_text_atomic(out / "manifest.json", json.dumps(manifest, indent=1, sort_keys=True))
    report.files["manifest.json"] = out / "manifest.json"
    return report
