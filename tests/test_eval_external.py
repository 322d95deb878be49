"""External predictions scored as maps are: planted predictions with a known accuracy in
every format (PLY labels / features, NPZ labels / features, an OpenScene .pt/.pth pair
written the way OpenScene writes it), the association distance, label names, the world
offset, and the protocol's metrics (mF1, fmIoU, --exclude, --ignore-label) by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lilmaps_cli.cli import app
from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.errors import InputFormatError, LilmapsError
from lilmaps_cli.evaluation.external import associate, evaluate_external
from lilmaps_cli.evaluation.metrics import (
    confusion_matrix,
    evaluate_map,
    summary_metrics,
)
from lilmaps_cli.plyio import write_ply

NAMES = ["wall", "floor", "chair", "table"]
K, D = len(NAMES), 8
OFFSET = np.array([0.013, -0.021, 2.0037])  # the dataset's frame = the source's + this
N = 500  # a 10 x 10 x 5 grid, 10 cm apart


def _gt() -> tuple[np.ndarray, np.ndarray]:
    g = np.stack(np.meshgrid(np.arange(10), np.arange(10), np.arange(5), indexing="ij"),
                 axis=-1).reshape(-1, 3) * 0.1
    labels = (np.arange(N) % K).astype(np.int32)
    return g.astype(np.float64), labels


def _embeddings() -> np.ndarray:
    e = np.zeros((K, D), np.float32)
    e[np.arange(K), np.arange(K)] = 1.0
    return e


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ext") / "scene.h5"
    pts, labels = _gt()
    header = DatasetHeader(source="test:external", label_names=NAMES,
                           label_embeddings=_embeddings(),
                           gt_points=(pts + OFFSET).astype(np.float32), gt_labels=labels,
                           intrinsics=np.eye(3), width=4, height=3,
                           extra={"world_offset": OFFSET.tolist()})
    write_dataset(path, header, [Frame(0, np.eye(4), np.ones((3, 4), np.float32))])
    return path


def planted() -> tuple[np.ndarray, np.ndarray]:
    """GT points in the source frame and labels with exactly 20 % flipped to another
    class (fixed seed)."""
    pts, labels = _gt()
    rng = np.random.default_rng(7)
    flip = rng.choice(N, N // 5, replace=False)
    pred = labels.astype(np.int64).copy()
    pred[flip] = (pred[flip] + rng.integers(1, K, flip.size)) % K
    return pts, pred


def features_of(labels: np.ndarray) -> np.ndarray:
    """A feature per point whose cosine argmax is its label (scaled, not unit)."""
    return (_embeddings()[labels] * 2.5 + 0.01).astype(np.float32)


def write_ply_labels(path: Path, pts: np.ndarray, labels: np.ndarray) -> Path:
    write_ply(path, pts, None, vertex_properties={"label": labels.astype(np.int32)})
    return path


def write_ply_features(path: Path, pts: np.ndarray, feats: np.ndarray) -> Path:
    write_ply(path, pts, None, vertex_properties={f"f_{i}": feats[:, i]
                                                  for i in range(feats.shape[1])})
    return path


def write_openscene(folder: Path, pts: np.ndarray, labels: np.ndarray) -> tuple[Path, Path]:
    """As OpenScene writes them: its preprocessing ``torch.save((coords, colors, labels))``
    of numpy arrays, its fusion ``torch.save({"feat": half tensor, "mask_full": bool
    tensor})``; 50 extra points (far from the GT) without features."""
    extra = np.full((50, 3), 9.0) + np.arange(50)[:, None] * 0.2
    coords = np.concatenate([pts, extra]).astype(np.float32)
    colors = np.zeros_like(coords)
    gt_ids = np.zeros(len(coords), np.int64)
    pth = folder / "scene0000_00.pth"
    torch.save((coords, colors, gt_ids), pth)
    mask = torch.zeros(len(coords), dtype=torch.bool)
    mask[:len(pts)] = True
    feat = torch.from_numpy(features_of(labels)).half()
    pt = folder / "scene0000_00_0.pt"
    torch.save({"feat": feat, "mask_full": mask}, pt)
    return pt, pth


FORMATS = ("ply-labels", "ply-features", "npz-labels", "npz-features", "openscene")


def write_format(kind: str, folder: Path, pts: np.ndarray, labels: np.ndarray
                 ) -> tuple[Path, Path | None]:
    if kind == "ply-labels":
        return write_ply_labels(folder / "p.ply", pts, labels), None
    if kind == "ply-features":
        return write_ply_features(folder / "p.ply", pts, features_of(labels)), None
    if kind == "npz-labels":
        np.savez(folder / "p.npz", points=pts, labels=labels)
        return folder / "p.npz", None
    if kind == "npz-features":
        np.savez(folder / "p.npz", points=pts.astype(np.float32), features=features_of(labels))
        return folder / "p.npz", None
    return write_openscene(folder, pts, labels)


@pytest.mark.parametrize("kind", FORMATS)
def test_planted_accuracy_in_every_format(kind: str, scene: Path, tmp_path: Path) -> None:
    pts, pred = planted()
    path, points = write_format(kind, tmp_path, pts, pred)
    res = evaluate_external(path, scene, points=points)
    d = res.to_dict()
    assert d["accuracy"] == pytest.approx(0.8, abs=1e-12)
    assert d["coverage"] == 1.0 and d["n_points"] == N and d["n_unmapped"] == 0
    gt = _gt()[1]
    np.testing.assert_array_equal(res.confusion, confusion_matrix(gt, pred, K))
    assert d["protocol"]["association"] == "nearest predicted point within d"
    assert d["protocol"]["max_distance"] == 0.05


def test_the_cli_scores_a_ply_and_writes_the_protocol(scene: Path, tmp_path: Path) -> None:
    pts, pred = planted()
    ply = write_ply_labels(tmp_path / "p.ply", pts, pred)
    out = tmp_path / "m.json"
    res = CliRunner().invoke(app, ["eval", str(ply), "--dataset", str(scene), "--json",
                                   str(out), "--exclude", "wall"],
                             env={"COLUMNS": "80", "LILMAPS_PROGRESS": "0"})
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["accuracy"] == pytest.approx(0.8)
    assert d["protocol"]["excluded"] == ["wall"] and d["excluded"] == ["wall"]
    assert "nearest predicted point within 5 cm" in " ".join(res.output.split())
    assert max(len(line) for line in res.output.splitlines()) <= 80


def test_max_distance_moves_points_out(scene: Path, tmp_path: Path) -> None:
    pts, labels = _gt()
    moved = pts + np.array([0.03, 0.0, 0.0])
    ply = write_ply_labels(tmp_path / "p.ply", moved, labels.astype(np.int64))
    at5 = evaluate_external(ply, scene).to_dict()
    assert at5["accuracy"] == 1.0 and at5["coverage"] == 1.0
    at2 = evaluate_external(ply, scene, max_distance=0.02).to_dict()
    assert at2["coverage"] == 0.0 and at2["accuracy"] == 0.0 and at2["n_unmapped"] == N


def test_associate_is_inclusive_and_nearest() -> None:
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    pred = np.array([[0.05, 0, 0], [0.9, 0, 0], [1.02, 0, 0]])
    index, covered = associate(gt, pred, 0.05)
    np.testing.assert_array_equal(covered, [True, True, False])
    np.testing.assert_array_equal(index[:2], [0, 2])


def test_label_names_map_the_predictions_ids(scene: Path, tmp_path: Path) -> None:
    pts, pred = planted()
    own = ["table", "chair", "floor", "wall", "sofa"]  # the prediction's own order
    to_own = {n: i for i, n in enumerate(own)}
    ids = np.array([to_own[NAMES[c]] for c in pred], np.int64)
    ids[:5] = 4  # "sofa": not in the dataset: answers, but no class (wrong)
    ply = write_ply_labels(tmp_path / "p.ply", pts, ids)
    names = tmp_path / "names.txt"
    names.write_text("\n".join(own) + "\n")
    res = evaluate_external(ply, scene, label_names=names)
    gt = _gt()[1]
    right = (pred == gt)
    right[:5] = False
    assert res.accuracy == pytest.approx(right.mean())
    assert res.coverage == 1.0  # the sofa points answered
    assert any("sofa" in c for c in res.cautions)
    with pytest.raises(InputFormatError, match="out of range"):
        evaluate_external(write_ply_labels(tmp_path / "q.ply", pts, np.full(N, 5)), scene,
                          label_names=names)


def test_world_offset_is_applied_to_source_frame_points(scene: Path, tmp_path: Path) -> None:
    pts, labels = _gt()
    in_dataset = write_ply_labels(tmp_path / "d.ply", pts + OFFSET, labels.astype(np.int64))
    assert evaluate_external(in_dataset, scene, frame="dataset").accuracy == 1.0
    # read as source-frame points they are moved by the offset again: nothing is covered
    assert evaluate_external(in_dataset, scene).coverage == 0.0
    with pytest.raises(LilmapsError, match="--frame"):
        evaluate_external(in_dataset, scene, frame="world")


def test_labels_of_no_prediction_are_dropped(scene: Path, tmp_path: Path) -> None:
    pts, labels = _gt()
    lab = labels.astype(np.int64).copy()
    lab[:100] = -1  # no prediction there: those GT points are uncovered (10 cm apart)
    res = evaluate_external(write_ply_labels(tmp_path / "p.ply", pts, lab), scene).to_dict()
    assert res["coverage"] == pytest.approx(0.8) and res["accuracy"] == pytest.approx(0.8)


def test_a_ply_and_a_map_holding_the_same_predictions_score_the_same(tmp_path: Path) -> None:
    from fuzz_fixtures import make_dataset, make_lilmaps_map
    from lilmaps_cli.datasets.store import Dataset
    from lilmaps_cli.maps import load_map

    ds = make_dataset(tmp_path / "ds.h5")
    m = make_lilmaps_map(ds, tmp_path / "map.h5")
    with Dataset(ds) as d:
        pts = d.gt_points
    sm = load_map(m)
    inside = np.asarray(sm.inside(pts), bool)
    feats = sm.decode(pts[inside])
    assert 0 < inside.sum() < len(pts)  # some GT points lie outside the map
    ply = write_ply_features(tmp_path / "p.ply", pts[inside].astype(np.float64), feats)
    np.savez(tmp_path / "p.npz", points=pts[inside], features=feats)
    of_map = evaluate_map(m, ds)
    for path in (ply, tmp_path / "p.npz"):
        ext = evaluate_external(path, ds, frame="dataset")
        np.testing.assert_array_equal(ext.confusion, of_map.confusion)
        a, b = ext.to_dict(), of_map.to_dict()
        for key in ("accuracy", "mean_recall", "mean_precision", "miou", "mean_f1", "fmiou",
                    "coverage", "miou_all"):
            assert a[key] == b[key], key


# -- the protocol's metrics, by hand -------------------------------------------------------

# 3 classes, 10 points; -1 = unmapped
GT = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 2])
PRED = np.array([0, 0, 1, -1, 1, 1, 0, 2, -1, 1])


def test_mf1_and_fmiou_by_hand() -> None:
    # cm: gt0 [2 1 0 | 1], gt1 [1 2 0 | 0], gt2 [0 1 1 | 1]
    s = summary_metrics(confusion_matrix(GT, PRED, 3))
    # F1 = 2 tp / (support + predicted): 4/7, 4/7, 2/4
    assert s["mean_f1"] == pytest.approx((4 / 7 + 4 / 7 + 2 / 4) / 3)
    # IoU 2/5, 2/5, 1/3 weighted by support 4, 3, 3 of 10
    assert s["fmiou"] == pytest.approx(0.4 * 2 / 5 + 0.3 * 2 / 5 + 0.3 * 1 / 3)


def test_exclude_leaves_the_accuracy_and_drops_the_class_from_the_means() -> None:
    cm = confusion_matrix(GT, PRED, 3)
    s = summary_metrics(cm, excluded=np.array([True, False, False]))
    assert s["accuracy"] == pytest.approx(5 / 10)  # class 0's points still count
    assert s["miou"] == pytest.approx((2 / 5 + 1 / 3) / 2)
    assert s["mean_recall"] == pytest.approx((2 / 3 + 1 / 3) / 2)
    assert s["mean_precision"] == pytest.approx((2 / 4 + 1 / 1) / 2)
    assert s["fmiou"] == pytest.approx(0.5 * 2 / 5 + 0.5 * 1 / 3)  # weights 3/6, 3/6
    assert s["n_classes_present"] == 2


def test_ignore_label_drops_its_gt_points(scene: Path, tmp_path: Path) -> None:
    pts, pred = planted()
    ply = write_ply_labels(tmp_path / "p.ply", pts, pred)
    gt = _gt()[1]
    res = evaluate_external(ply, scene, ignore_label="floor")
    keep = gt != 1
    assert res.n_points == int(keep.sum())
    assert res.accuracy == pytest.approx((pred[keep] == gt[keep]).mean())
    # floor stays a possible prediction: a point predicted floor is wrong, floor is no mean
    np.testing.assert_array_equal(res.confusion, confusion_matrix(gt[keep], pred[keep], K))
    d = res.to_dict()
    assert d["protocol"]["ignore_label"] == "floor" and "floor" in d["excluded"]
    assert d["n_classes_present"] == 3
    by_hand = summary_metrics(res.confusion, np.array([False, True, False, False]))
    assert d["miou"] == by_hand["miou"]


# -- in the ablation ------------------------------------------------------------------------

def test_external_rows_in_a_tiny_ablation(scene: Path, tmp_path: Path) -> None:
    """A grid of external cells only: each is scored, cached in the output folder, a row
    of the quality table and of results.csv; a rerun reuses it."""
    import pandas as pd

    from lilmaps_cli.commands.evaluate import parse_externals, run_ablation_cli
    from lilmaps_cli.evaluation.grid import GridOptions

    pts, pred = planted()
    ply = write_ply_labels(tmp_path / "p.ply", pts, pred)
    pt, pth = write_openscene(tmp_path, pts, pred)
    externals = parse_externals([f"Flipped={ply}", f"scene/OpenScene={pt}:{pth}"], [scene])
    opts = GridOptions(inputs=(), baselines=(), sweep_inputs=(), decoders=False,
                       externals=externals)
    out = tmp_path / "out"
    grid, outcome, report = run_ablation_cli([scene], out, opts, print_tables=False)
    assert not outcome.failed and len(grid.cells) == 2
    csv = pd.read_csv(out / "results.csv")
    assert sorted(csv["label"]) == ["Flipped", "OpenScene"]
    assert set(csv["method"]) == {"external"} and set(csv["input"]) == {"EXT"}
    assert csv["accuracy"].tolist() == pytest.approx([0.8, 0.8])
    quality = next(t for t in report.tables if t.name == "map_quality")
    assert list(quality.frame[("", "Method")]) == ["Flipped", "OpenScene"]
    assert any("nearest predicted point within 5 cm" in n for n in quality.notes)
    assert csv["fmiou"].notna().all() and csv["mean_f1"].notna().all()
    stamps = {p: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    run_ablation_cli([scene], out, opts, print_tables=False)
    assert {p: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")} == stamps
    (out / "results.csv").unlink()  # read back from the cells alone
    from lilmaps_cli.evaluation import load_results

    again = load_results(out)
    assert sorted(again["label"]) == ["Flipped", "OpenScene"]
    assert set(again["input"]) == {"EXT"}


def test_external_entries_name_their_scene(tmp_path: Path) -> None:
    from lilmaps_cli.commands.evaluate import parse_externals

    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    (e,) = parse_externals(["X=p.ply"], [a])
    assert e["scene"] == "a" and e["name"] == "X" and e["points"] is None
    (e,) = parse_externals(["b/X=s.pt:s.pth"], [a, b])
    assert e["scene"] == "b" and e["points"].endswith("s.pth")
    for bad, match in (("X=p.ply", "say which"), ("c/X=p.ply", "no scene"),
                       ("p.ply", "NAME=PRED"), ("a/=p.ply", "NAME")):
        with pytest.raises(LilmapsError, match=match):
            parse_externals([bad], [a, b])
    with pytest.raises(LilmapsError, match="unique"):
        parse_externals(["X=p.ply", "X=q.ply"], [a])


# -- the options on the command line --------------------------------------------------------

def _eval(*args: object) -> object:
    return CliRunner().invoke(app, ["eval", *map(str, args)],
                              env={"COLUMNS": "80", "LILMAPS_PROGRESS": "0"})


def test_ignore_label_by_index_and_bad_protocol_options(scene: Path, tmp_path: Path) -> None:
    pts, pred = planted()
    ply = write_ply_labels(tmp_path / "p.ply", pts, pred)
    by_index, by_name = tmp_path / "i.json", tmp_path / "n.json"
    assert _eval(ply, "--dataset", scene, "--ignore-label", "1", "--json", by_index
                 ).exit_code == 0
    assert _eval(ply, "--dataset", scene, "--ignore-label", "floor", "--json", by_name
                 ).exit_code == 0
    a, b = json.loads(by_index.read_text()), json.loads(by_name.read_text())
    assert a["protocol"]["ignore_label"] == "floor" and a["accuracy"] == b["accuracy"]
    assert a["n_points"] == N - N // K
    for args, match in ((("--exclude", "sofa"), "sofa"), (("--ignore-label", "7"), "range"),
                        (("--max-distance", "0"), "--max-distance"),
                        (("--frame", "world"), "--frame"), (("--region", "fine"), "--region"),
                        (("--points", ply), "--points")):
        res = _eval(ply, "--dataset", scene, *args)
        assert res.exit_code == 2, res.output
        assert match in res.output
    assert not list(tmp_path.glob("*.json"))[2:]  # only the two written above


def test_a_map_states_its_protocol(tmp_path: Path) -> None:
    from fuzz_fixtures import make_dataset, make_lilmaps_map

    ds = make_dataset(tmp_path / "ds.h5")
    m = make_lilmaps_map(ds, tmp_path / "map.h5")
    out = tmp_path / "m.json"
    res = _eval(m, "--dataset", ds, "--json", out, "--exclude", "wall")
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["protocol"]["association"] == "decoded at GT points"
    assert d["protocol"]["excluded"] == ["wall"] and d["protocol"]["region"] == "support"
    assert "decoded at GT points" in " ".join(res.output.split())
    tables = [ln for ln in res.output.splitlines()
              if not ln.startswith(("caution:", "note:"))]  # one-line messages, not tables
    assert max(len(line) for line in tables) <= 80
    res = _eval(m, "--dataset", ds, "--max-distance", "0.1")
    assert res.exit_code == 2 and "prediction file" in res.output


def test_a_bad_external_file_stops_the_ablation_before_anything_is_written(
        scene: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    np.savez(bad, points=np.zeros((3, 2)), labels=np.zeros(3, np.int64))
    out = tmp_path / "out"
    res = _eval("--ablation", scene, "-o", out, "--quick", "--external", f"X={bad}")
    assert res.exit_code == 3, res.output
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "bad.npz" in errors[0] and "points" in errors[0]
    assert not out.exists()


def test_exclude_applies_to_the_common_support_too(tmp_path: Path) -> None:
    from test_eval_metrics import FakeMap, NarrowMap, _write

    ds = tmp_path / "scene.h5"
    _write(ds)
    res = evaluate_map(FakeMap(), ds, common_with=[NarrowMap()], excluded=["wall"]).to_dict()
    # common support: one wall point (wrong) and two chair points (right); wall is out of
    # the means, so only chair's IoU (tp 2, support 2, predicted 3) is averaged
    assert res["common"]["accuracy"] == pytest.approx(2 / 3)
    assert res["common"]["miou"] == pytest.approx(2 / 3)
    assert res["accuracy"] == pytest.approx(4 / 8)  # A keeps the wall points
    assert res["miou"] == pytest.approx((2 / 4 + 2 / 4) / 2)  # floor and chair


def test_openscene_points_pickled_by_numpy_1_load(scene: Path, tmp_path: Path) -> None:
    """OpenScene's files were written with numpy 1, whose pickles name the array
    constructor numpy.core.multiarray._reconstruct (numpy 2: numpy._core...)."""
    import zipfile

    pts, pred = planted()
    pt, pth = write_openscene(tmp_path, pts, pred)
    old = tmp_path / "old.pth"
    with zipfile.ZipFile(pth) as zin, zipfile.ZipFile(old, "w") as zout:
        for name in zin.namelist():
            data = zin.read(name)
            if name.endswith("data.pkl"):
                assert b"numpy._core.multiarray" in data or b"numpy.core.multiarray" in data
                data = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
            zout.writestr(name, data)
    assert evaluate_external(pt, scene, points=old).accuracy == pytest.approx(0.8)


def test_protocol_notes_give_one_line_per_protocol_whatever_the_seeds() -> None:
    from types import SimpleNamespace

    from lilmaps_cli.evaluation.protocol import NEAREST, Protocol
    from lilmaps_cli.evaluation.tables import protocol_notes

    base = Protocol(classes=("a", "b"), excluded=("a",))
    cells = [SimpleNamespace(metrics={"protocol": Protocol(**{**base.__dict__, "seeds": (s,)})
                                      .to_dict()}) for s in (1, 0, 1)]
    ext = Protocol(classes=("a", "b"), association=NEAREST, max_distance=0.02)
    cells += [SimpleNamespace(metrics={"protocol": ext.to_dict()}), SimpleNamespace(metrics=None)]
    assert protocol_notes(cells) == [  # the seeds are in the table's region/seeds line
        "Protocol: 2 classes (means excl. a), region support, decoded at GT points.",
        "Protocol: 2 classes, nearest predicted point within 2 cm."]
    assert Protocol.from_dict(ext.to_dict()) == ext
