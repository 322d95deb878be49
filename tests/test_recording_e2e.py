"""End to end on an unlabelled recording: a TUM sequence rendered from synthetic:studio is
prepared (no GT), mapped from a per-pixel features file, and queried, by a label name and by
free text through the dataset's text encoder; the best cluster lies on the object in the
source scene. Everything that needs GT (eval, the ablation, --input gt / sem) refuses the
dataset with one error line."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from fixtures_recordings import studio_scene, write_tum
from lilmaps_cli.cli import app
from lilmaps_cli.labels import natural_name

FAST_MAP = ["--map-iters", "10", "--decoder-iters", "10", "--batch-size", "256", "--levels",
            "9,10", "--f-size", "64", "--device", "cpu", "--threads", "2"]
#: the features' grid: one cell per 4 x 4 pixels of the 64 x 48 frames
CELL = 4


def _cli(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(app, list(args), env={"LILMAPS_PROGRESS": "0", "COLUMNS": "100"})
    assert "Traceback" not in res.output, res.output
    return res.exit_code, res.output


def _refused(args: list[str], *names: str) -> None:
    code, output = _cli(*args)
    errors = [ln for ln in output.splitlines() if ln.startswith("error:")]
    assert code == 2 and len(errors) == 1, output
    for name in names:
        assert name in errors[0], (name, errors[0])


def write_features(path: Path, semantic: np.ndarray, embeddings: np.ndarray) -> None:
    """The features-file contract from semantic frames: each cell the embedding of the
    label at its top-left pixel, no feature where that pixel has no label."""
    sem = semantic[:, ::CELL, ::CELL]
    feats = np.where(sem[..., None] >= 0, embeddings[np.maximum(sem, 0)], 0.0)
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "lilmaps-features"
        f.attrs["version"] = 1
        f.attrs["encoder"] = "the source scene's semantic frames"
        f["features"] = feats.astype(np.float16)
        f["valid"] = sem >= 0


@pytest.mark.slow
def test_a_tum_recording_is_prepared_mapped_and_queried(tmp_path: Path) -> None:
    scene = studio_scene(frames=8)
    rec = write_tum(tmp_path / "tum", scene)
    names = [natural_name(n) for n in scene.label_names]
    ds, features, mp = tmp_path / "ds.h5", tmp_path / "features.h5", tmp_path / "map.h5"

    code, output = _cli("prepare", f"tum:{rec.root}", "--intrinsics", scene.fxfycxcy,
                        "--labels", ",".join(names), "-o", str(ds))
    assert code == 0, output
    assert "2 without colour within 20 ms, 1 without pose" in output
    code, output = _cli("info", str(ds))
    assert code == 0 and "none (an unlabelled recording)" in output, output

    with h5py.File(ds) as f:
        embeddings = f["labels/embeddings"][()]
        assert [n.decode() for n in f["labels/names"][()]] == names
    write_features(features, scene.semantic[rec.kept], embeddings)
    code, output = _cli("map", str(ds), "-o", str(mp), "--input", "encoder", "--encoder",
                        f"features:{features}", *FAST_MAP)
    assert code == 0, output

    door = scene.gt_points[scene.gt_labels == names.index("door")]
    for text, source in (("door", "label:door"), ("a door", "encoder:minilm")):
        js = tmp_path / "q.json"
        code, output = _cli("query", str(mp), text, "-o", str(tmp_path / "q.ply"),
                            "--json", str(js))
        assert code == 0, output
        res = json.loads(js.read_text())
        assert res["embedding_source"] == source and res["own_label"] == "door"
        best = res["clusters"][0]
        assert best["is_query"] and best["size"] >= 20, res["clusters"][:2]
        # the best cluster lies on a door of the source scene
        dist = np.linalg.norm(door - np.asarray(best["centroid"]), axis=1).min()
        assert dist < 0.1, (best, dist)

    _refused(["eval", str(mp), "--dataset", str(ds)], "ds.h5", "no ground truth", "eval")
    _refused(["eval", "--ablation", str(ds), "-o", str(tmp_path / "abl"), "--quick"],
             "ds.h5", "no ground truth", "--ablation")
    for variant in ("gt", "sem"):
        _refused(["map", str(ds), "-o", str(tmp_path / "x.h5"), "--input", variant],
                 "ds.h5", "no ground truth", f"--input {variant}")
    _refused(["map", str(ds), "-o", str(tmp_path / "x.h5"), "--input", "encoder",
              "--encoder", "simulated"], "ds.h5", "--encoder simulated")
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "abl").exists()
