"""The ablation's resumable results: ``OUTDIR/cells/<id>.json`` per finished cell."""

from __future__ import annotations

import json
from pathlib import Path

from ..fileio import write_text_atomic
from .grid import Grid
from .runs import CellResult


class ResultStore:
    """``OUTDIR/cells/<id>.json`` per finished cell (written atomically, after its map)."""

    def __init__(self, outdir: str | Path) -> None:
        self.outdir = Path(outdir)
        self.cells_dir = self.outdir / "cells"

    def json_path(self, cid: str) -> Path:
        return self.cells_dir / f"{cid}.json"

    def has(self, cid: str) -> bool:
        return self.json_path(cid).is_file()

    def load(self, cid: str) -> CellResult | None:
        p = self.json_path(cid)
        if not p.is_file():
            return None
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None  # unreadable: treat as not done, the cell runs again
        return CellResult.from_dict(data)

    def save(self, result: CellResult) -> None:
        write_text_atomic(self.json_path(result.cell_id),
                          json.dumps(result.to_dict(), indent=1, sort_keys=True) + "\n")

    def load_grid(self, grid: Grid) -> dict[str, CellResult]:
        out: dict[str, CellResult] = {}
        for cid in grid.cells:
            r = self.load(cid)
            if r is not None:
                out[cid] = r
        return out
