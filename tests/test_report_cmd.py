"""``lilmaps report OUTDIR``: a finished ablation's tables again, from its stored cells,
computing nothing; readable at 80 columns."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lilmaps_cli.cli import app
from lilmaps_cli.evaluation import runs
from lilmaps_cli.evaluation.ablation import run_grid
from lilmaps_cli.evaluation.executors import SequentialExecutor
from lilmaps_cli.evaluation.grid import GridOptions, build_grid
from lilmaps_cli.evaluation.report import make_manifest, write_report
from lilmaps_cli.evaluation.stored import grid_from_dict, grid_to_dict, load_ablation
from test_ablation import fake_result, tiny_scene


@pytest.fixture()
def finished(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, object]:
    """A demo-like folder: a scene and one finished ablation folder beside it."""
    monkeypatch.setattr(runs, "run_cell", lambda cell, workdir, **kw: fake_result(cell, workdir))
    scene = tiny_scene(tmp_path / "demo" / "scene" / "apartment.h5")
    opts = GridOptions(taus=(0.01, 0.02), other_vocabularies=("scannet20", "nuscenes16"),
                       updates=("none", "ema"))
    grid = build_grid([scene], opts)
    out = tmp_path / "demo" / "ablation_quick_s0"
    res = run_grid(grid, out, SequentialExecutor())
    write_report(out, grid, res.results,
                 manifest=make_manifest(grid, opts, executor="local", argv=["lilmaps"]))
    return out, grid


def test_the_manifest_stores_the_grid_exactly(finished) -> None:
    out, grid = finished
    stored = json.loads((out / "manifest.json").read_text())["grid"]
    again = grid_from_dict(json.loads(json.dumps(stored)))
    assert again.rows == grid.rows and again.cells == grid.cells
    assert again.scenes == grid.scenes and again.n_classes == grid.n_classes
    assert grid_to_dict(again) == stored
    assert set(load_ablation(out).results) == set(grid.cells)


def test_report_reprints_every_table_at_80_columns(finished, monkeypatch) -> None:
    out, grid = finished
    monkeypatch.setenv("COLUMNS", "80")
    calls: list[object] = []
    monkeypatch.setattr(runs, "run_cell", lambda *a, **k: calls.append(a))
    (out / "map_quality.csv").unlink()
    before = (out / "cells").stat().st_mtime_ns
    res = CliRunner().invoke(app, ["report", str(out.parent)])
    assert res.exit_code == 0, res.output
    assert calls == [] and (out / "cells").stat().st_mtime_ns == before
    assert (out / "map_quality.csv").is_file()  # rewritten
    lines = res.stdout.splitlines()  # the tables (messages go to stderr)
    assert max(len(line) for line in lines) <= 80
    labels = {r.label for r in grid.rows if r.table in ("quality", "decoders")}
    assert "LiLMaps^simple_Pretrained[scannet20]" in labels
    for label in labels:
        assert any(label in line for line in lines), label
    for title in ("Map quality", "Decoders", "Stored features", "Cost per variant",
                  "Expected results"):
        assert title in res.output
    assert "tiny A" not in res.output  # one scene: no scene prefix


def test_missing_cells_show_as_dashes_and_no_write_writes_nothing(finished, monkeypatch):
    out, grid = finished
    monkeypatch.setenv("COLUMNS", "80")
    vl = next(r.cell_id for r in grid.rows if r.label == "VLMaps2D_GT")
    (out / "cells" / f"{vl}.json").unlink()
    stamp = {p: p.stat().st_mtime_ns for p in out.iterdir() if p.is_file()}
    res = CliRunner().invoke(app, ["report", str(out), "--no-write"])
    assert res.exit_code == 0, res.output
    assert "1 cell(s) have no result" in " ".join(res.output.split())
    row = next(line for line in res.output.splitlines() if "VLMaps2D_GT" in line)
    assert row.count(" - ") >= 4
    assert stamp == {p: p.stat().st_mtime_ns for p in out.iterdir() if p.is_file()}


def test_a_folder_that_is_not_an_ablation_is_one_error_line(tmp_path: Path) -> None:
    (tmp_path / "x").mkdir()
    res = CliRunner().invoke(app, ["report", str(tmp_path / "x")])
    assert res.exit_code == 3
    assert res.output.count("error:") == 1 and "not an ablation" in res.output
    (tmp_path / "x" / "manifest.json").write_text("{not json")
    res = CliRunner().invoke(app, ["report", str(tmp_path / "x")])
    assert res.exit_code == 3 and "unreadable manifest" in res.output


@pytest.mark.slow
def test_figures_hold_the_class_maps_and_report_draws_them_again(finished, monkeypatch):
    import numpy as np

    from lilmaps_cli.datasets.store import Dataset
    from lilmaps_cli.evaluation.common_support import points_path, save_points
    from lilmaps_cli.evaluation.metrics import PointResults

    out, grid = finished
    with Dataset(grid.scenes["apartment"]) as ds:
        gt = ds.gt_labels[ds.gt_labels >= 0].astype(np.int16)
    for r in grid.rows_of("quality"):
        pred = gt.copy() if r.method == "LiLMaps" else np.full_like(gt, -1)
        save_points(points_path(out, r.cell_id), PointResults(
            gt=gt, pred=pred, inside=pred >= 0, observed=pred >= 0))
    monkeypatch.setenv("COLUMNS", "80")
    res = CliRunner().invoke(app, ["report", str(out)])
    assert res.exit_code == 0, res.output
    figures = out / "figures"
    for name in ("fig3_update.png", "fig4_methods.png", "tau_sweep.png", "f1_per_class.png"):
        assert (figures / name).read_bytes()[:4] == b"\x89PNG", name
    md = (out / "report.md").read_text()
    assert "(figures/fig3_update.png)" in md and "(figures/fig4_methods.png)" in md
