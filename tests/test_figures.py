"""Class maps from above and class PLYs (evaluation/figures.py), and ``eval --png/--ply``."""

import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from lilmaps_cli.colors import CORRECT, WRONG, class_palette
from lilmaps_cli.evaluation.figures import (
    UNCOVERED,
    class_legend,
    class_ply,
    drop_ceiling,
    error_colors,
    eval_png,
    topdown_index,
)
from lilmaps_cli.plyio import read_plydata
from test_ablation import tiny_scene


def test_the_ceiling_goes_by_its_label_else_by_height():
    pts = np.array([[0, 0, 0.0], [0, 0, 1.0], [0, 0, 2.5], [0, 0, 2.5]])
    gt = np.array([0, 1, 2, 2])
    assert drop_ceiling(pts, gt, ["floor", "table", "Ceiling"]).tolist() == [
        True, True, False, False]
    assert drop_ceiling(pts, gt, ["floor", "table", "roof"]).tolist() == [
        True, True, False, False]  # the top 0.15 m of the scene's height


def test_each_pixel_shows_its_highest_point():
    pts = np.array([[0.01, 0.01, 0.0], [0.02, 0.02, 1.0], [0.01, 0.02, 0.5],
                    [0.95, 0.01, 0.2], [0.01, 0.95, 0.3]])
    view = topdown_index(pts, cell=0.1, fill=0)
    assert view.index.shape == (10, 10)
    assert view.index[-1, 0] == 1  # the bottom-left pixel: the highest of three points
    assert view.index[-1, 9] == 3 and view.index[0, 0] == 4  # row 0 is the largest y
    assert (view.index >= 0).sum() == 3
    img = view.image(np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4], [5, 5, 5]]))
    assert img[-1, 0].tolist() == [2, 2, 2] and img[5, 5].tolist() == [255, 255, 255]


def test_error_colours_and_legend():
    colors = error_colors(np.array([0, 1, 2]), np.array([0, 2, -1]))
    assert colors.tolist() == [CORRECT.tolist(), WRONG.tolist(), UNCOVERED.tolist()]
    legend = class_legend(["wall", "floor", "sofa"], np.array([2, 0]), np.array([-1, 0]))
    assert [n for n, _ in legend] == ["wall", "sofa"]
    assert legend[1][1].tolist() == class_palette(3)[2].tolist()


def test_class_ply_has_int_labels(tmp_path: Path):
    pts = np.random.default_rng(0).uniform(0, 1, (5, 3))
    class_ply(tmp_path / "c.ply", pts, np.array([0, 1, 1, 2, 0]), np.array([0, 1, -1, 2, 2]), 3)
    v = read_plydata(tmp_path / "c.ply")["vertex"]
    assert v["label"].tolist() == [0, 1, -1, 2, 2] and v["gt_label"].tolist() == [0, 1, 1, 2, 0]
    assert v["label"].dtype.kind == "i"
    assert [v["red"][1], v["green"][1], v["blue"][1]] == class_palette(3)[1].tolist()
    assert np.allclose(np.c_[v["x"], v["y"], v["z"]], pts, atol=1e-6)


def test_eval_png_is_a_picture(tmp_path: Path):
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 3, (2000, 3))
    gt = rng.integers(0, 3, 2000)
    pred = np.where(rng.uniform(size=2000) < 0.2, -1, gt)
    eval_png(tmp_path / "e.png", pts, gt, pred, ["wall", "floor", "ceiling"], title="t [x]")
    assert (tmp_path / "e.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_cli_writes_png_and_ply_and_says_why_a_is_low(tmp_path: Path) -> None:
    from lilmaps_cli.baselines.build import build_baseline
    from lilmaps_cli.cli import app
    from lilmaps_cli.config import BaselineConfig, InputConfig

    scene = tiny_scene(tmp_path / "tiny.h5")
    m = tmp_path / "fusion[sem].h5"  # a bracketed name prints as it is
    build_baseline("fusion3d", scene, m, BaselineConfig(inputs=InputConfig(
        variant="sem", pixel_stride=1)))
    png, ply, js = tmp_path / "e.png", tmp_path / "e.ply", tmp_path / "e.json"
    res = CliRunner().invoke(app, ["eval", str(m), "--dataset", str(scene), "--png", str(png),
                                   "--ply", str(ply), "--json", str(js)])
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(js.read_text())
    v = read_plydata(ply)["vertex"]
    assert len(v["label"]) == data["n_points"] == 24  # the tiny scene's labelled points
    assert (v["label"] == -1).sum() == data["n_unmapped"]
    text = " ".join(res.output.split())
    assert "fusion[sem].h5 (fusion3d) on tiny.h5" in text
    assert data["coverage"] < 0.8  # two frames see little of the cube of GT points
    assert f"note: coverage {100 * data['coverage']:.1f} %" in text
    assert "count as wrong in A and mR" in text and "--gt-region observed" in text

    res = CliRunner().invoke(app, ["eval", str(m), "--dataset", str(scene), "--png", str(m)])
    assert res.exit_code == 2  # an output that would overwrite an input


def test_coverage_note_names_the_accuracy_on_the_covered_points() -> None:
    from lilmaps_cli.commands.evaluate import coverage_note

    note = coverage_note({"coverage": 0.4, "n_points": 100, "n_unmapped": 60,
                          "accuracy": 0.36})
    assert note is not None and note.startswith("coverage 40.0 %")
    assert "A on the covered points is 90.0" in note
    assert "--region fine" in coverage_note({"coverage": 0.4, "n_points": 100, "region": "fine",
                                            "n_unmapped": 60, "accuracy": 0.36})
    assert coverage_note({"coverage": 0.85, "n_points": 100, "n_unmapped": 15,
                          "accuracy": 0.8}) is None
