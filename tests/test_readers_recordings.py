"""Unlabelled RGB-D recordings: the TUM, Replica (NICE-SLAM) and ScanNet-without-labels
readers against files written in their real layouts from a built-in scene, the dataset
without GT they prepare, and their bad inputs (one error line, exit 3)."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from fixtures_recordings import (
    Scene,
    studio_scene,
    write_replica,
    write_scannet_export,
    write_tum,
)
from lilmaps_cli.cli import app
from lilmaps_cli.config import PrepareOptions
from lilmaps_cli.datasets.label_sets import load_label_set
from lilmaps_cli.datasets.prepare import prepare_dataset
from lilmaps_cli.datasets.source_options import TumOptions
from lilmaps_cli.datasets.store import Dataset
from lilmaps_cli.datasets.tum import nearest_within
from lilmaps_cli.errors import InputFormatError, LilmapsError

#: a built-in CLIP table: the default vocabulary (matterport21) embeds without a model
TABLE = "clip:matterport21-vitb32"


@pytest.fixture(scope="module")
def scene() -> Scene:
    return studio_scene(frames=8)


def _opts(scene: Scene, **kw) -> PrepareOptions:
    k = scene.intrinsics
    return PrepareOptions(text_encoder=TABLE, intrinsics=(k[0, 0], k[1, 1], k[0, 2], k[1, 2]),
                          **kw)


def _assert_frames(ds: Dataset, scene: Scene, kept: list[int], depth_step: float) -> None:
    assert ds.n_frames == len(kept)
    for n, i in enumerate(kept):
        f = ds.frame(n)
        # 16-bit quantisation: half a step (and float32 rounding)
        assert np.abs(f.depth - scene.depth[i]).max() <= depth_step / 2 + 1e-6
        assert np.array_equal(f.depth == 0, scene.depth[i] == 0)
        assert np.abs(f.pose - scene.poses[i]).max() < 1e-6
        assert f.semantic is None


def test_nearest_within_picks_the_nearest_time_or_none() -> None:
    times = np.array([0.30, 0.10, 0.20])  # unsorted on purpose
    got = nearest_within(np.array([0.09, 0.16, 0.24, 0.5, 0.15]), times, 0.05)
    assert got.tolist() == [1, 2, 2, -1, 1]  # 0.15: a tie goes to the earlier time


def test_tum_frames_skips_and_camera(scene: Scene, tmp_path: Path) -> None:
    rec = write_tum(tmp_path / "tum", scene)
    assert rec.no_colour == [2, 5] and rec.no_pose == [4]
    out = tmp_path / "ds.h5"
    summary = prepare_dataset(f"tum:{rec.root}", out, _opts(scene))
    assert summary.frames == len(rec.kept) == 5
    assert summary.notes == {"skipped": "2 without colour within 20 ms, 1 without pose"}
    assert not summary.has_gt and summary.n_gt_points == 0
    with Dataset(out) as ds:
        assert not ds.has_gt
        _assert_frames(ds, scene, rec.kept, 1 / 5000)
        for n, i in enumerate(rec.kept):  # PNG colour is lossless
            assert np.array_equal(ds.frame(n).rgb, scene.rgb[i])
        assert np.allclose(ds.intrinsics, scene.intrinsics, atol=1e-12)
        assert ds.label_names == list(load_label_set("matterport21").classes)
        assert ds.label_set == "matterport21"
        assert ds.extra["association"]["skipped_without_colour"] == 2
        assert ds.extra["association"]["skipped_without_pose"] == 1
        with pytest.raises(LilmapsError, match="no ground truth") as info:
            ds.gt_points  # noqa: B018
        assert info.value.exit_code == 2
    with h5py.File(out) as f:
        assert "gt" not in f and not f.attrs["has_gt"]
    res = CliRunner().invoke(app, ["info", str(out), "--json"])
    info_json = json.loads(res.output)
    assert res.exit_code == 0 and info_json["has_gt"] is False
    assert info_json["gt_points"] == 0 and info_json["cautions"] == []


def test_tum_max_dt_and_depth_scale(scene: Scene, tmp_path: Path) -> None:
    """--max-dt 25 ms takes the colour image 22 ms late (frame 5), not those 28+ ms away
    (frame 2 has none); --depth-scale reads the same PNGs at another scale."""
    rec = write_tum(tmp_path / "tum", scene)
    out = tmp_path / "ds.h5"
    summary = prepare_dataset(f"tum:{rec.root}", out, _opts(
        scene, source=TumOptions(max_dt=0.025, depth_scale=2500.0)))
    assert summary.frames == 6
    assert summary.notes == {"skipped": "1 without colour within 25 ms, 1 without pose"}
    with Dataset(out) as ds:
        assert np.abs(ds.frame(3).pose - scene.poses[5]).max() < 1e-6
        assert np.abs(ds.frame(0).depth - 2 * scene.depth[0]).max() <= 1 / 2500


def test_vocabulary_of_a_recording(scene: Scene, tmp_path: Path) -> None:
    rec = write_tum(tmp_path / "tum", scene)
    scannet20 = list(load_label_set("scannet20").classes)
    s = prepare_dataset(f"tum:{rec.root}", tmp_path / "a.h5",
                        replace(_opts(scene), text_encoder="clip:scannet20-vitb32"))
    assert s.labels == scannet20 and s.label_set == "scannet20"  # the table's labels
    s = prepare_dataset(f"tum:{rec.root}", tmp_path / "a.h5",
                        replace(_opts(scene), label_set="scannet20"))
    assert s.labels == scannet20 and s.label_set == "scannet20"  # the label set's classes
    s = prepare_dataset(f"tum:{rec.root}", tmp_path / "b.h5", replace(
        _opts(scene), labels=("sofa", " bed", "shower_curtain")))
    assert s.labels == ["sofa", "bed", "shower curtain"] and s.label_set == ""
    with pytest.raises(LilmapsError, match="Bed twice"):
        prepare_dataset(f"tum:{rec.root}", tmp_path / "b.h5",
                        replace(_opts(scene), labels=("bed", "Bed ")))
    with pytest.raises(LilmapsError, match="own labels"):
        prepare_dataset("synthetic:studio", tmp_path / "c.h5",
                        PrepareOptions(frames=2, width=32, height=24, density=50.0, text_encoder=TABLE,
                                       labels=("sofa",)))
    with pytest.raises(LilmapsError, match="needs ground truth"):
        prepare_dataset(f"tum:{rec.root}", tmp_path / "d.h5",
                        replace(_opts(scene), gt_region="observed"))
    with pytest.raises(LilmapsError, match="need --intrinsics") as info:
        prepare_dataset(f"tum:{rec.root}", tmp_path / "e.h5",
                        PrepareOptions(text_encoder=TABLE))
    assert info.value.exit_code == 2 and "fr1" in str(info.value)
    assert not (tmp_path / "d.h5").exists() and not (tmp_path / "e.h5").exists()


def test_replica_layout(scene: Scene, tmp_path: Path) -> None:
    root = write_replica(tmp_path / "room0", scene)
    out = tmp_path / "ds.h5"
    summary = prepare_dataset(f"replica:{root}", out, _opts(scene))
    assert summary.frames == len(scene.depth) and not summary.has_gt
    with Dataset(out) as ds:
        _assert_frames(ds, scene, list(range(len(scene.depth))), 1 / 6553.5)
        assert np.abs(ds.frame(0).rgb.astype(int) - scene.rgb[0]).mean() < 8  # JPEG
        assert np.allclose(ds.intrinsics, scene.intrinsics)
    with pytest.raises(LilmapsError, match="need --intrinsics"):  # 64x48: no default
        prepare_dataset(f"replica:{root}", tmp_path / "x.h5", PrepareOptions(text_encoder=TABLE))


def test_replica_default_camera_at_nice_slams_size(tmp_path: Path) -> None:
    root = tmp_path / "office0"
    (root / "results").mkdir(parents=True)
    for k in range(2):
        cv2.imwrite(str(root / "results" / f"frame{k:06d}.jpg"), np.zeros((680, 1200, 3),
                                                                           np.uint8))
        cv2.imwrite(str(root / "results" / f"depth{k:06d}.png"),
                    np.full((680, 1200), 6553, np.uint16))
    (root / "traj.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n" * 2)
    out = tmp_path / "ds.h5"
    prepare_dataset(f"replica:{root}", out, PrepareOptions(text_encoder=TABLE, with_rgb=False))
    with Dataset(out) as ds:
        k = ds.intrinsics
        assert (k[0, 0], k[1, 1], k[0, 2], k[1, 2]) == (600.0, 600.0, 599.5, 339.5)
        assert abs(float(ds.frame(1).depth[0, 0]) - 6553 / 6553.5) < 1e-6


def test_scannet_export_without_labels_ply(scene: Scene, tmp_path: Path) -> None:
    root = write_scannet_export(tmp_path / "scene0000_00", scene)
    out = tmp_path / "ds.h5"
    summary = prepare_dataset(f"scannet:{root}", out, PrepareOptions(text_encoder=TABLE))
    assert not summary.has_gt and "labels.ply" in summary.notes["ground truth"]
    with Dataset(out) as ds:
        assert not ds.has_gt and not ds.has_semantic
        _assert_frames(ds, scene, list(range(len(scene.depth))), 1 / 1000)
        assert np.allclose(ds.intrinsics, scene.intrinsics, atol=1e-6)


def test_scannet_without_labels_ply_cannot_render(scene: Scene, tmp_path: Path) -> None:
    root = write_scannet_export(tmp_path / "scene0000_00", scene)
    _one_error_line(["prepare", f"scannet:{root}", "--render", "--text-encoder", TABLE, "-o",
                     str(tmp_path / "ds.h5")], 3, ("scene0000_00", "_vh_clean_2.labels.ply",
                                                   "--render"))


def test_the_validator_ties_gt_to_has_gt(scene: Scene, tmp_path: Path) -> None:
    rec = write_tum(tmp_path / "tum", scene)
    out = tmp_path / "ds.h5"
    prepare_dataset(f"tum:{rec.root}", out, _opts(scene))
    with h5py.File(out, "a") as f:
        f["gt/points"] = np.zeros((2, 3), np.float32)
        f["gt/labels"] = np.zeros(2, np.int32)
    with pytest.raises(InputFormatError, match="has_gt.*false") as info:
        Dataset(out)
    assert info.value.field == "gt/points"
    with h5py.File(out, "a") as f:
        f.attrs["has_gt"] = True
        del f["gt/labels"]
    with pytest.raises(InputFormatError, match="missing dataset array") as info:
        Dataset(out)
    assert info.value.field == "gt/labels"


# -- bad inputs through the CLI: one error line, exit 3, the file (and line) named -------------

def _break_tum(kind: str, root: Path) -> tuple[str, ...]:
    if kind == "missing rgb.txt":
        (root / "rgb.txt").unlink()
        return ("rgb.txt", "missing rgb.txt")
    if kind == "malformed groundtruth line":
        lines = (root / "groundtruth.txt").read_text().splitlines()
        lines[5] = lines[5].rsplit(" ", 1)[0]  # 7 fields
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
        return ("groundtruth.txt", "line 6", "8 numbers")
    if kind == "not a number in groundtruth":
        lines = (root / "groundtruth.txt").read_text().splitlines()
        lines[4] = lines[4].replace(" ", " x", 1)
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
        return ("groundtruth.txt", "line 5")
    if kind == "8-bit depth png":
        first = (root / "depth.txt").read_text().splitlines()[3].split()[1]
        cv2.imwrite(str(root / first), np.zeros((48, 64), np.uint8))
        return (first.split("/")[1], "16-bit")
    if kind == "listed depth file missing":
        first = (root / "depth.txt").read_text().splitlines()[3].split()[1]
        (root / first).unlink()
        return (first.split("/")[1], "line 4 of depth.txt")
    if kind == "malformed rgb.txt line":
        with open(root / "rgb.txt", "a") as fh:
            fh.write("1305031103.0\n")
        return ("rgb.txt", "timestamp filename")
    raise AssertionError(kind)


@pytest.fixture(scope="module")
def tum_root(scene: Scene, tmp_path_factory) -> Path:
    return write_tum(tmp_path_factory.mktemp("tum") / "seq", scene).root


@pytest.mark.parametrize("kind", ["missing rgb.txt", "malformed groundtruth line",
                                  "not a number in groundtruth", "8-bit depth png",
                                  "listed depth file missing", "malformed rgb.txt line"])
def test_bad_tum_input_is_one_line_exit_3(kind: str, tum_root: Path, scene: Scene,
                                          tmp_path: Path) -> None:
    root = tmp_path / "seq"
    shutil.copytree(tum_root, root)
    names = _break_tum(kind, root)
    _one_error_line(["prepare", f"tum:{root}", "--intrinsics", scene.fxfycxcy,
                     "--text-encoder", TABLE, "-o", str(tmp_path / "ds.h5")], 3, names)
    assert not (tmp_path / "ds.h5").exists()


@pytest.mark.parametrize("kind", ["missing traj.txt", "traj line of 12 numbers",
                                  "a depth image without its frame"])
def test_bad_replica_input_is_one_line_exit_3(kind: str, scene: Scene, tmp_path: Path) -> None:
    root = write_replica(tmp_path / "room0", replace(scene, depth=scene.depth[:3]))
    if kind == "missing traj.txt":
        (root / "traj.txt").unlink()
        names: tuple[str, ...] = ("traj.txt", "missing")
    elif kind == "traj line of 12 numbers":
        lines = (root / "traj.txt").read_text().splitlines()
        lines[1] = " ".join(lines[1].split()[:12])
        (root / "traj.txt").write_text("\n".join(lines) + "\n")
        names = ("traj.txt", "line 2", "16 numbers")
    else:
        (root / "results" / "frame000002.jpg").unlink()
        names = ("results", "depth2 has no frame2")
    _one_error_line(["prepare", f"replica:{root}", "--intrinsics", scene.fxfycxcy,
                     "--text-encoder", TABLE, "-o", str(tmp_path / "ds.h5")], 3, names)


def test_tum_options_are_checked(tum_root: Path, tmp_path: Path) -> None:
    base = ["prepare", f"tum:{tum_root}", "--text-encoder", TABLE, "-o", str(tmp_path / "x.h5")]
    _one_error_line(base, 2, ("--intrinsics", "fr1|fr2|fr3"))
    _one_error_line([*base, "--intrinsics", "fr9"], 2, ("--intrinsics", "fr9"))
    _one_error_line([*base, "--intrinsics", "fr1", "--max-dt", "-1"], 2, ("--max-dt",))
    _one_error_line(["prepare", "synthetic:studio", "--max-dt", "0.1", "-o",
                     str(tmp_path / "y.h5")], 2, ("--max-dt", "synthetic"))


def _one_error_line(args: list[str], code: int, names: tuple[str, ...]) -> None:
    res = CliRunner().invoke(app, args, env={"LILMAPS_PROGRESS": "0"})
    assert "Traceback" not in res.output, res.output
    assert res.exit_code == code, res.output
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, res.output
    for name in names:
        assert name in errors[0], (name, errors[0])
