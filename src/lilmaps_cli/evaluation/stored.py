"""A finished ablation folder, read back: its grid, cell results and manifest, so that its
tables, figures and claims can be written again without mapping or evaluating anything.

The grid is stored whole in ``manifest.json`` under ``"grid"`` (:func:`grid_to_dict`: the
scenes, every cell spec, every row with all its fields, the notes and the GT classes per
scene), so a grid that no command line expresses (the demo's) is rebuilt exactly. A
manifest without it is rebuilt from its ``"options"`` and scenes with :func:`.build_grid`,
which needs the scene files unchanged.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import InputFormatError
from .grid import Grid, GridOptions, RowRef, build_grid
from .result_store import ResultStore
from .runs import CellResult, CellSpec

MANIFEST = "manifest.json"


def grid_to_dict(grid: Grid) -> dict[str, Any]:
    """Plain JSON data that :func:`grid_from_dict` turns back into the same grid."""
    return {"scenes": dict(grid.scenes),
            "cells": {cid: spec.to_dict() for cid, spec in grid.cells.items()},
            "rows": [dataclasses.asdict(r) for r in grid.rows],
            "notes": list(grid.notes), "n_classes": dict(grid.n_classes)}


def grid_from_dict(data: dict[str, Any]) -> Grid:
    fields = {f.name for f in dataclasses.fields(RowRef)}
    return Grid(scenes={str(k): str(v) for k, v in data["scenes"].items()},
                cells={cid: CellSpec.from_dict(s) for cid, s in data["cells"].items()},
                rows=[RowRef(**{k: v for k, v in r.items() if k in fields})
                      for r in data["rows"]],
                notes=[str(n) for n in data.get("notes", [])],
                n_classes={str(k): int(v) for k, v in data.get("n_classes", {}).items()})


def options_from_dict(data: dict[str, Any]) -> GridOptions:
    """:meth:`GridOptions.to_dict` back (lists as tuples; unknown keys ignored)."""
    from ..config import BaselineConfig, MappingConfig, from_dict

    known = {f.name: f for f in dataclasses.fields(GridOptions)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            continue
        if key == "base":
            value = from_dict(MappingConfig, value)
        elif key == "baseline_base":
            value = from_dict(BaselineConfig, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return GridOptions(**kwargs)


@dataclass
class StoredAblation:
    outdir: Path
    grid: Grid
    results: dict[str, CellResult]
    manifest: dict[str, Any]

    @property
    def failed(self) -> dict[str, str]:
        return dict(self.manifest.get("failed") or {})

    @property
    def region(self) -> str:
        return str((self.manifest.get("options") or {}).get("region", "support"))

    def missing(self) -> list[str]:
        """Cells of the grid with no stored result."""
        return [cid for cid in self.grid.cells if cid not in self.results]


def ablation_folders(folder: str | Path) -> list[Path]:
    """The ablation folders in ``folder``: itself when it holds a manifest, else its
    subfolders that do (a demo folder holds one per size and seed)."""
    root = Path(folder)
    if not root.is_dir():
        raise InputFormatError("no such folder", path=root)
    if (root / MANIFEST).is_file():
        return [root]
    found = sorted(p.parent for p in root.glob(f"*/{MANIFEST}"))
    if not found:
        raise InputFormatError(f"not an ablation or demo folder (no {MANIFEST} in it or in "
                               "a subfolder; eval --ablation -o and demo -o write one)",
                               path=root)
    return found


def load_ablation(outdir: str | Path) -> StoredAblation:
    """The grid, stored cell results and manifest of an ablation folder; an
    :class:`InputFormatError` when it is not one."""
    out = Path(outdir)
    path = out / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputFormatError("not an ablation folder (no manifest.json)", path=out) from None
    except (OSError, ValueError) as exc:
        raise InputFormatError(f"unreadable manifest: {exc}", path=path) from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("cells"), dict):
        raise InputFormatError("not an ablation manifest (no cells)", path=path)
    try:
        if isinstance(manifest.get("grid"), dict):
            grid = grid_from_dict(manifest["grid"])
        else:
            grid = build_grid(list(manifest["scenes"].values()),
                              options_from_dict(manifest.get("options") or {}))
            if set(grid.cells) != set(manifest["cells"]):
                raise InputFormatError(
                    "the manifest stores no grid, and its options and scenes give other "
                    "cells (a scene file changed since)", path=path, field="grid")
    except (KeyError, TypeError, ValueError) as exc:
        raise InputFormatError(f"the manifest's grid cannot be read: {exc}", path=path,
                               field="grid") from None
    return StoredAblation(outdir=out, grid=grid, results=ResultStore(out).load_grid(grid),
                          manifest=manifest)


def rewrite_report(stored: StoredAblation, *, write: bool = True,
                   on_progress: Any = None) -> Any:
    """The :class:`.report.AblationReport` of a stored ablation: with ``write`` every table,
    figure, report.md and the manifest written again in place (:func:`.write_report`),
    else only computed (tables with their common support; no file touched)."""
    from .common_support import with_common_support
    from .report import AblationReport, build_tables, write_report

    if write:
        return write_report(stored.outdir, stored.grid, stored.results,
                            manifest=stored.manifest, failed=stored.failed,
                            region=stored.region, on_progress=on_progress)
    results = with_common_support(stored.grid, stored.results, stored.outdir,
                                  region=stored.region)
    return AblationReport(tables=build_tables(stored.grid, results),
                          notes=list(stored.grid.notes), results=results)
