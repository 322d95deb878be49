"""Common-support metrics of the ablation: each quality map scored on the GT points every
map of its scene and input answers for, from the per-point files of the cells."""

from __future__ import annotations

import numpy as np
import pytest

from lilmaps_cli.evaluation.common_support import (
    common_support,
    load_points,
    points_path,
    save_points,
    with_common_support,
)
from lilmaps_cli.evaluation.grid import Grid, RowRef
from lilmaps_cli.evaluation.metrics import PointResults
from lilmaps_cli.evaluation.runs import CellResult
from lilmaps_cli.evaluation.tables import quality_table

GT = np.array([0, 0, 1, 1, 2, 2], np.int16)


def _result(cid: str) -> CellResult:
    return CellResult(cell_id=cid, spec={}, map_file=f"cells/{cid}.h5",
                      metrics={"accuracy": 0.5, "mean_recall": 0.5, "mean_precision": 0.5,
                               "miou": 0.5, "coverage": 1.0, "labels": ["a", "b", "c"],
                               "per_class": {}},
                      summary={}, seconds=1.0, eval_seconds=0.1, frames=1, fps=1.0,
                      peak_rss_mb=1.0, rss_method="x", map_bytes=10, file_bytes=10,
                      known_features=None)


def _setup(tmp_path):
    # "lil": inside everywhere, observed (finest voxels) on the first four points, right
    # everywhere but point 5; "fu": inside on points 1-4 only, right there but point 2
    pts = {
        "lil": PointResults(gt=GT, pred=np.array([0, 0, 1, 1, 2, 0], np.int16),
                            inside=np.ones(6, bool),
                            observed=np.array([1, 1, 1, 1, 0, 0], bool)),
        "fu": PointResults(gt=GT, pred=np.array([-1, 0, 2, 1, 2, -1], np.int16),
                           inside=np.array([0, 1, 1, 1, 1, 0], bool),
                           observed=np.array([0, 1, 1, 1, 1, 0], bool)),
    }
    for cid, p in pts.items():
        save_points(points_path(tmp_path, cid), p)
    rows = [RowRef("quality", "s", "LiLMaps_GT", "", "lil", "LiLMaps", "GT"),
            RowRef("quality", "s", "Fusion3D_GT", "", "fu", "Fusion3D", "GT")]
    grid = Grid(scenes={"s": "s.h5"}, cells={}, rows=rows)
    return grid, {"lil": _result("lil"), "fu": _result("fu")}


def test_points_round_trip(tmp_path):
    p = PointResults(gt=GT, pred=GT.copy(), inside=np.ones(6, bool), observed=np.zeros(6, bool))
    save_points(tmp_path / "x.npz", p)
    q = load_points(tmp_path / "x.npz")
    assert q is not None
    np.testing.assert_array_equal(q.pred, GT)
    assert q.inside.all() and not q.observed.any()
    assert load_points(tmp_path / "missing.npz") is None


def test_common_support_by_hand(tmp_path):
    grid, results = _setup(tmp_path)
    cs = common_support(grid, results, tmp_path)
    # common support (support region): points 1, 2, 3, 4 (4 of 6)
    assert cs["lil"]["common_coverage"] == pytest.approx(4 / 6)
    assert cs["lil"]["accuracy_common"] == pytest.approx(4 / 4)
    assert cs["fu"]["accuracy_common"] == pytest.approx(3 / 4)
    # fu there: class a tp 1 (support 1, predicted 1) IoU 1; b tp 1, support 2, predicted 1:
    # 1/2; c tp 1, support 1, predicted 2: 1/2
    assert cs["fu"]["miou_common"] == pytest.approx((1 + 0.5 + 0.5) / 3)
    # fine region: LiLMaps only where observed -> points 1, 2, 3
    fine = common_support(grid, results, tmp_path, region="fine")
    assert fine["lil"]["common_coverage"] == pytest.approx(3 / 6)
    assert fine["fu"]["accuracy_common"] == pytest.approx(2 / 3)


def test_quality_table_shows_the_common_columns(tmp_path):
    grid, results = _setup(tmp_path)
    plain = quality_table(grid.rows, results)
    assert "A (common)" not in " ".join(plain.header())
    table = quality_table(grid.rows, with_common_support(grid, results, tmp_path))
    head = table.header()
    assert [h.split(" ", 1)[1] for h in head[-3:]] == ["A (common)", "mIoU (common)",
                                                      "Cov (common)"]
    assert table.frame.iloc[1, -3].mean == pytest.approx(0.75)  # Fusion3D_GT, A (common)
    assert table.frame.iloc[1, -3].n == 1
    assert any("(common)" in note for note in table.notes)
    assert results["fu"].metrics is not None and "accuracy_common" not in results["fu"].metrics
