"""``lilmaps report OUTDIR``: the tables, figures and claims of a finished ablation or demo
folder again, from its stored cells (no mapping, no evaluation)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape

from .common import console, guarded, out, progress_task


@guarded
def report_command(
    outdir: Path = typer.Argument(
        ..., help="A finished ablation folder (eval --ablation -o OUTDIR) or a demo folder "
        "(demo -o OUTDIR: every ablation in it).", show_default=False),
    write: bool = typer.Option(
        True, "--write/--no-write",
        help="Rewrite the tables (CSV, LaTeX), figures/ and report.md in place, or only "
        "print them."),
) -> None:
    """Print the tables and the expected results of a finished ablation again, and write
    its tables, figures and report.md again, from the cells it stores. Cells with no
    result show as -."""
    from ..evaluation.report import expected_checks
    from ..evaluation.stored import ablation_folders, load_ablation, rewrite_report
    from ..evaluation.tables import checks_table, to_rich

    for folder in ablation_folders(outdir):
        stored = load_ablation(folder)
        missing = stored.missing()
        console.print(escape(f"{folder}: {len(stored.results)} of {len(stored.grid.cells)} "
                             "cells finished"), highlight=False)
        with progress_task("SEM views per voxel", unit="frames", lazy=True) as on_views:
            report = rewrite_report(stored, write=write, on_progress=on_views)
        for t in report.tables:
            out.print(to_rich(t))
        checks = expected_checks(stored.grid, report.results, report.views or None)
        if checks:
            out.print(to_rich(checks_table(checks)))
        for note in report.notes:
            console.print(f"[yellow]note:[/] {escape(note)}", highlight=False)
        if missing:
            console.print(f"[yellow]note:[/] {len(missing)} cell(s) have no result (not run "
                          "or failed; rerun the ablation's command to compute them): their "
                          "values show as -", highlight=False)
        if write:
            console.print(escape(f"wrote {folder}/: " + ", ".join(
                sorted(str(p.relative_to(folder)) for p in report.files.values()))),
                highlight=False)
