"""Metrics against hand-computed confusion matrices, and evaluate_map on a written dataset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.errors import LilmapsError
from lilmaps_cli.evaluation.metrics import (
    class_metrics,
    confusion_matrix,
    evaluate_map,
    f1_histogram,
    summary_metrics,
)
from lilmaps_cli.mapheader import MapHeader

# 3 classes, 10 points; -1 = unmapped (outside the map)
GT = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 2])
PRED = np.array([0, 0, 1, -1, 1, 1, 0, 2, -1, 1])


def test_confusion_matrix_by_hand():
    cm = confusion_matrix(GT, PRED, 3)
    #                       pred 0  1  2  unmapped
    expected = np.array([[2, 1, 0, 1],   # gt 0
                         [1, 2, 0, 0],   # gt 1
                         [0, 1, 1, 1]])  # gt 2
    np.testing.assert_array_equal(cm, expected)


def test_class_metrics_by_hand():
    c = class_metrics(confusion_matrix(GT, PRED, 3))
    np.testing.assert_array_equal(c.tp, [2, 2, 1])
    np.testing.assert_array_equal(c.support, [4, 3, 3])
    np.testing.assert_array_equal(c.predicted, [3, 4, 1])  # unmapped predicts no class
    np.testing.assert_allclose(c.recall, [2 / 4, 2 / 3, 1 / 3])
    np.testing.assert_allclose(c.precision, [2 / 3, 2 / 4, 1 / 1])
    np.testing.assert_allclose(c.iou, [2 / 5, 2 / 5, 1 / 3])
    np.testing.assert_allclose(c.f1, [4 / 7, 4 / 7, 2 / 4])


def test_summary_by_hand():
    s = summary_metrics(confusion_matrix(GT, PRED, 3))
    assert s["accuracy"] == pytest.approx(5 / 10)
    assert s["mean_recall"] == pytest.approx((1 / 2 + 2 / 3 + 1 / 3) / 3)
    assert s["mean_precision"] == pytest.approx((2 / 3 + 1 / 2 + 1) / 3)
    assert s["miou"] == pytest.approx((2 / 5 + 2 / 5 + 1 / 3) / 3)
    assert s["mean_f1"] == pytest.approx((4 / 7 + 4 / 7 + 1 / 2) / 3)
    # every class is present: the label-set variant is the same
    assert s["miou_all"] == pytest.approx(s["miou"])
    assert s["n_classes_present"] == 3


def test_never_predicted_and_absent_classes():
    # label set of 5: class 2 present but never predicted, class 3 absent but predicted,
    # class 4 absent and never predicted
    gt = np.array([0, 0, 1, 1, 2, 2])
    pred = np.array([0, 3, 1, 1, 0, -1])
    cm = confusion_matrix(gt, pred, 5)
    c = class_metrics(cm)
    np.testing.assert_allclose(c.recall, [1 / 2, 1, 0, 0, 0])
    np.testing.assert_allclose(c.precision, [1 / 2, 1, 0, 0, 0])  # 0/0 -> 0 for class 2
    np.testing.assert_allclose(c.iou, [1 / 3, 1, 0, 0, 0])
    np.testing.assert_allclose(c.f1, [1 / 2, 1, 0, 0, 0])
    s = summary_metrics(cm)
    assert s["accuracy"] == pytest.approx(3 / 6)
    # means over the GT classes 0, 1, 2
    assert s["mean_recall"] == pytest.approx((0.5 + 1 + 0) / 3)
    assert s["mean_precision"] == pytest.approx((0.5 + 1 + 0) / 3)
    assert s["miou"] == pytest.approx((1 / 3 + 1 + 0) / 3)
    # label-set variant: class 3 (predicted, absent) counts as 0, class 4 is excluded
    assert s["n_classes_all"] == 4
    assert s["mean_recall_all"] == pytest.approx(1.5 / 4)
    assert s["mean_precision_all"] == pytest.approx(1.5 / 4)
    assert s["miou_all"] == pytest.approx((1 / 3 + 1) / 4)


def test_all_unmapped_and_empty():
    cm = confusion_matrix(np.array([0, 1]), np.array([-1, -1]), 2)
    s = summary_metrics(cm)
    assert s["accuracy"] == 0.0 and s["mean_precision"] == 0.0 and s["miou"] == 0.0
    s0 = summary_metrics(confusion_matrix(np.zeros(0, int), np.zeros(0, int), 2))
    assert s0["accuracy"] == 0.0 and s0["n_classes_present"] == 0


def test_confusion_matrix_rejects_bad_labels():
    with pytest.raises(ValueError):
        confusion_matrix(np.array([3]), np.array([0]), 3)
    with pytest.raises(ValueError):
        confusion_matrix(np.array([0]), np.array([-2]), 3)


def test_f1_histogram_edges():
    # F1 computed exactly as the metrics do: tp 9, support 10, predicted 10 -> 0.9
    c = class_metrics(np.array([[9, 1, 0], [1, 9, 0]]))
    assert c.f1[0] == pytest.approx(0.9)
    per_class = {
        "a": {"f1": 1.0, "support": 5}, "b": {"f1": float(c.f1[0]), "support": 10},
        "c": {"f1": 0.8999, "support": 3}, "d": {"f1": 0.8, "support": 3},
        "e": {"f1": 0.7, "support": 3}, "f": {"f1": 0.5, "support": 3},
        "g": {"f1": 0.49, "support": 3}, "h": {"f1": 0.0, "support": 3},
        "absent": {"f1": 0.0, "support": 0},
    }
    hist = f1_histogram(per_class)
    assert [(b["low"], b["high"]) for b in hist] == [
        (0.9, 1.0), (0.8, 0.9), (0.7, 0.8), (0.5, 0.7), (0.0, 0.5)]
    assert [b["count"] for b in hist] == [2, 2, 1, 1, 2]
    assert hist[0]["classes"] == ["a", "b"]
    assert hist[1]["classes"] == ["c", "d"]
    assert hist[4]["classes"] == ["g", "h"]  # 'absent' is not counted
    custom = f1_histogram(per_class, bins=((0.75, 1.0), (0.0, 0.75)))
    assert [b["count"] for b in custom] == [4, 4]


# -- evaluate_map on a dataset written by the store --------------------------------------
NAMES = ["floor", "wall", "chair"]


def _embeddings(d: int = 8) -> np.ndarray:
    e = np.zeros((3, d), np.float32)
    e[0, 0] = e[1, 1] = e[2, 2] = 1.0
    return e


def _write(path: Path, shift: float = 0.0) -> None:
    # 8 labelled points: x < 0 floor, 0 <= x < 1 wall, x >= 1 chair; one unlabelled;
    # z > 5 lies outside the fake map; ``shift``: metres added to every coordinate
    pts = np.array([[-1, 0, 0], [-2, 0, 0], [-3, 0, 9],   # floor (one outside)
                    [0.5, 0, 0], [0.6, 0, 0],              # wall
                    [1.5, 0, 0], [1.6, 0, 0], [1.7, 0, 9],  # chair (one outside)
                    [0.0, 0, 0]], np.float32) + np.float32(shift)
    labels = np.array([0, 0, 0, 1, 1, 2, 2, 2, -1], np.int32)
    header = DatasetHeader(source="test:metrics", label_names=NAMES,
                           label_embeddings=_embeddings(), gt_points=pts, gt_labels=labels,
                           intrinsics=np.eye(3), width=4, height=3)
    write_dataset(path, header, [Frame(0, np.eye(4), np.ones((3, 4), np.float32))])


class FakeMap:
    """Predicts 'floor' for x < 0.55 (so one wall point is wrong), 'chair' beyond; nothing
    above z = 5."""

    def __init__(self, d: int = 8) -> None:
        self.header = MapHeader(kind="fake", dataset_source="test:metrics", dataset_path="",
                                text_encoder="", prompt="{}", label_names=NAMES,
                                label_embeddings=_embeddings(d), config={"a": 1})
        self.d = d
        self.decode_calls = 0

    @property
    def embedding_dim(self) -> int:
        return self.d

    def inside(self, points):
        return points[:, 2] < 5

    def decode(self, points, batch_size=65536):
        self.decode_calls += 1
        out = np.zeros((len(points), self.d), np.float32)
        out[:, 0] = np.where(points[:, 0] < 0.55, 2.0, 0.0)  # unnormalised on purpose
        out[:, 2] = np.where(points[:, 0] >= 0.55, 0.5, 0.0)
        out[:, 1] = 0.1
        return out

    def occupied_points(self):
        return np.zeros((0, 3), np.float32)

    def nbytes(self):
        return 123


def test_evaluate_map_by_hand(tmp_path):
    ds = tmp_path / "scene.h5"
    _write(ds)
    fake = FakeMap()
    res = evaluate_map(fake, ds, batch_size=3)
    assert fake.decode_calls == 3  # 8 labelled points in batches of 3
    d = res.to_dict()
    # floor: 2 right, 1 unmapped; wall: 1 floor, 1 chair; chair: 2 right, 1 unmapped
    np.testing.assert_array_equal(res.confusion, [[2, 0, 0, 1], [1, 0, 1, 0], [0, 0, 2, 1]])
    assert d["n_points"] == 8 and d["n_unmapped"] == 2
    assert d["accuracy"] == pytest.approx(4 / 8)
    assert d["coverage"] == pytest.approx(6 / 8)
    assert d["mean_recall"] == pytest.approx((2 / 3 + 0 + 2 / 3) / 3)
    assert d["mean_precision"] == pytest.approx((2 / 3 + 0 + 2 / 3) / 3)
    assert d["miou"] == pytest.approx((2 / 4 + 0 + 2 / 4) / 3)
    assert d["per_class"]["wall"] == {"recall": 0.0, "precision": 0.0, "iou": 0.0, "f1": 0.0,
                                      "support": 2, "predicted": 0}
    assert d["per_class"]["floor"]["f1"] == pytest.approx(2 * 2 / (3 + 3))
    assert d["map_kind"] == "fake" and d["map_config"] == {"a": 1}
    assert d["dataset_source"] == "test:metrics" and d["map_bytes"] == 123
    for key in ("mean_recall_all", "mean_precision_all", "miou_all"):
        assert 0.0 <= d[key] <= 1.0


def test_evaluate_map_cautions_when_gt_lies_on_voxel_faces(tmp_path):
    """The fixture's GT lies on whole metres (every point on a 5 cm voxel face): the result
    carries the dataset caution, the same metrics, and off the grid no caution at all."""
    on_grid, off_grid = tmp_path / "on.h5", tmp_path / "off.h5"
    _write(on_grid)
    _write(off_grid, shift=0.0123)
    on, off = evaluate_map(FakeMap(), on_grid), evaluate_map(FakeMap(), off_grid)
    assert len(on.cautions) == 1 and on.cautions[0].startswith(f"{on_grid}: x 100.0 %")
    assert on.to_dict()["cautions"] == on.cautions
    assert off.cautions == [] and "cautions" not in off.to_dict()
    np.testing.assert_array_equal(on.confusion, off.confusion)


def test_evaluate_map_label_subset(tmp_path):
    ds = tmp_path / "scene.h5"
    _write(ds)
    res = evaluate_map(FakeMap(), ds, labels=["chair", "floor"])
    # wall points are ignored; classes are (chair, floor)
    assert res.label_names == ["chair", "floor"]
    np.testing.assert_array_equal(res.confusion, [[2, 0, 1], [0, 2, 1]])
    assert res.to_dict()["accuracy"] == pytest.approx(4 / 6)
    with pytest.raises(LilmapsError, match="sofa"):
        evaluate_map(FakeMap(), ds, labels=["sofa"])


def test_evaluate_map_dimension_mismatch(tmp_path):
    ds = tmp_path / "scene.h5"
    _write(ds)
    with pytest.raises(LilmapsError, match="dimension"):
        evaluate_map(FakeMap(d=16), ds)


class FineFakeMap(FakeMap):
    """FakeMap whose observed finest voxels hold only the points with x > 0."""

    def observed(self, points):
        return self.inside(points) & (points[:, 0] > 0)


class NarrowMap(FakeMap):
    """Another map that answers only for x >= 0.55 (it predicts like FakeMap there)."""

    def inside(self, points):
        return (points[:, 2] < 5) & (points[:, 0] >= 0.55)


def test_region_fine_counts_only_the_observed_finest_voxels(tmp_path):
    ds = tmp_path / "scene.h5"
    _write(ds)
    res = evaluate_map(FineFakeMap(), ds, region="fine")
    # the two inside floor points (x < 0) are no longer inside: unmapped
    np.testing.assert_array_equal(res.confusion, [[0, 0, 0, 3], [1, 0, 1, 0], [0, 0, 2, 1]])
    d = res.to_dict()
    assert d["region"] == "fine" and d["coverage"] == pytest.approx(4 / 8)
    assert d["accuracy"] == pytest.approx(2 / 8)
    # a map without an observed region (a baseline) keeps its inside
    same = evaluate_map(FakeMap(), ds, region="fine")
    np.testing.assert_array_equal(same.confusion, evaluate_map(FakeMap(), ds).confusion)
    with pytest.raises(LilmapsError, match="region"):
        evaluate_map(FakeMap(), ds, region="coarse")


def test_common_support_scores_only_where_both_maps_answer(tmp_path):
    ds = tmp_path / "scene.h5"
    _write(ds)
    res = evaluate_map(FakeMap(), ds, common_with=[NarrowMap()], keep_points=True)
    c = res.to_dict()["common"]
    # common support: the wall point at 0.6 (predicted chair: wrong) and the two inside
    # chair points (right): 3 of the 8 labelled points
    assert c["common_coverage"] == pytest.approx(3 / 8) and c["n_points"] == 3
    assert c["accuracy"] == pytest.approx(2 / 3)
    # classes present there: wall (IoU 0), chair (tp 2, support 2, predicted 3: 2/3)
    assert c["miou"] == pytest.approx((0 + 2 / 3) / 2)
    assert res.to_dict()["accuracy"] == pytest.approx(4 / 8)  # the plain numbers stay
    p = res.points
    assert p is not None
    np.testing.assert_array_equal(p.gt, [0, 0, 0, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(p.pred, [0, 0, -1, 0, 2, 2, 2, -1])
    np.testing.assert_array_equal(p.inside, [1, 1, 0, 1, 1, 1, 1, 0])
