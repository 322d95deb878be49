"""``lilmaps info`` and ``lilmaps query`` through typer's CliRunner."""

from __future__ import annotations

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from lilmaps_cli.baselines.build import build_baseline
from lilmaps_cli.commands.info import info_command
from lilmaps_cli.commands.query import query_command
from lilmaps_cli.config import BaselineConfig, InputConfig
from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.geometry import intrinsics_from_hfov, look_at
from lilmaps_cli.vectors import normalize_rows

NAMES = ["floor", "table", "lamp"]


def _app() -> typer.Typer:
    app = typer.Typer(pretty_exceptions_enable=False)
    app.command("info")(info_command)
    app.command("query")(query_command)
    return app


@pytest.fixture()
def scene(tmp_path):
    w, h, d = 8, 6, 12
    k = intrinsics_from_hfov(w, h, 90.0)
    pose = look_at(np.array([0.0, 0.0, 2.025]), np.array([0.0, 0.0, 0.025]))
    sem = np.zeros((h, w), np.int32)
    sem[:, 4:] = 1  # right half: table
    emb = normalize_rows(np.random.default_rng(0).normal(size=(3, d)))
    gt_pts = np.array([[0, 0, 0.025], [1, 0, 0.025], [2, 0, 0.025], [3, 0, 0.0], [4, 0, 0]],
                      np.float32)
    header = DatasetHeader(source="synthetic:test", label_names=NAMES, label_embeddings=emb,
                           gt_points=gt_pts, gt_labels=np.array([0, 0, 1, -1, 0], np.int32),
                           intrinsics=k, width=w, height=h, text_encoder="table:/gone.npz",
                           extra={"seed": 3})
    ds = tmp_path / "scene.h5"
    write_dataset(ds, header, [Frame(0, pose, np.full((h, w), 2.0, np.float32), semantic=sem)])
    mp = tmp_path / "map.h5"
    build_baseline("fusion3d", ds, mp, BaselineConfig(inputs=InputConfig("sem", pixel_stride=1)))
    return ds, mp


def test_info_dataset(scene):
    ds, _ = scene
    r = CliRunner().invoke(_app(), ["info", str(ds)])
    assert r.exit_code == 0, r.output
    for text in ("synthetic:test", "1 at 8 x 6", "table:/gone.npz", "depth + semantic",
                 "(1 unlabelled)", '"seed": 3'):
        assert text in r.output
    # label table: floor has 3 GT points, table 1, lamp 0
    rows = {line.split("│")[2].strip(): line.split("│")[3].strip()
            for line in r.output.splitlines() if line.count("│") == 5}
    assert rows == {"floor": "3", "table": "1", "lamp": "0"}
    flat = " ".join(r.output.replace("│", " ").split())
    assert "GT on voxel faces x 100.0 %, y 100.0 %, z 40.0 %" in flat
    assert "caution:" in flat  # then the file's path, which rich may fold
    assert (": x 100.0 %, y 100.0 %, z 40.0 % of the GT points lie on 5 cm "
            "voxel faces (a plane on the grid), so a map's coverage there follows the "
            "depth's rounding; prepare the scene again with --world-offset "
            "0.0123,0.0123,0.0123") in flat
    r = CliRunner().invoke(_app(), ["info", str(ds), "--json"])
    d = json.loads(r.stdout)
    assert d["type"] == "dataset" and d["labels"] == {"floor": 3, "table": 1, "lamp": 0}
    assert d["frames"] == 1 and d["width"] == 8 and d["hfov_deg"] == pytest.approx(90.0)
    assert d["has_semantic"] and not d["has_rgb"]
    # the fixture's GT points lie on whole metres in x, at y = 0 and two of five at z = 0
    assert d["gt_on_voxel_faces"] == pytest.approx([1.0, 1.0, 0.4])
    assert len(d["cautions"]) == 1 and "--world-offset" in d["cautions"][0]


def test_info_dataset_views(scene):
    """--views: the SEM images' views per voxel; one frame gives one view a voxel, so its
    majority, first and last views agree (no headroom)."""
    ds, mp = scene
    r = CliRunner().invoke(_app(), ["info", str(ds), "--views", "--pixel-stride", "1"])
    assert r.exit_code == 0, r.output
    assert "SEM views" in r.output and "median 1 (mean 1.0, 1 frame)" in r.output
    d = json.loads(CliRunner().invoke(_app(), ["info", str(ds), "--views", "--json"]).stdout)
    v = d["sem_views"]
    assert v["frames"] == 1 and v["views_median"] == 1 and v["voxel_size"] == 0.05
    assert v["majority"] == v["first"] == v["last"]
    r = CliRunner().invoke(_app(), ["info", str(mp), "--views"])  # a map: no frames
    assert r.exit_code == 3 and "--views needs a dataset with semantic images" in r.output


def test_info_map(scene):
    _, mp = scene
    r = CliRunner().invoke(_app(), ["info", str(mp)])
    assert r.exit_code == 0, r.output
    for text in ("fusion3d", "synthetic:test", "floor, table, lamp", "map size",
                 "stats.frames", "cell_size"):
        assert text in r.output
    d = json.loads(CliRunner().invoke(_app(), ["info", str(mp), "--json"]).stdout)
    assert d["kind"] == "fusion3d" and d["labels"] == 3 and d["embedding_dim"] == 12
    assert d["map_bytes"] == 48 * (8 + 8 + 4 * 12)


def test_info_map_size_without_stats(scene, tmp_path):
    from lilmaps_cli.maps import load_map

    _, mp = scene
    m = load_map(mp)
    m.header.stats = {}
    m.save(tmp_path / "bare.h5")
    d = json.loads(CliRunner().invoke(_app(), ["info", str(tmp_path / "bare.h5"),
                                               "--json"]).stdout)
    assert d["map_bytes"] == m.nbytes() and d["stats"] == {}


def test_info_unknown_files(tmp_path):
    junk = tmp_path / "notes.txt"
    junk.write_text("hello")
    for target in (junk, tmp_path / "missing.h5", tmp_path):
        r = CliRunner().invoke(_app(), ["info", str(target)])
        assert r.exit_code == 3
        lines = [ln for ln in r.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:")
    import h5py

    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format"] = "something"
    r = CliRunner().invoke(_app(), ["info", str(tmp_path / "other.h5")])
    assert r.exit_code == 3 and "not a lilmaps dataset or map" in r.output


def test_query_command(scene, tmp_path):
    _, mp = scene
    out = tmp_path / "q.ply"
    r = CliRunner().invoke(_app(), ["query", str(mp), "table", "-o", str(out), "--top", "24",
                                    "--png", str(tmp_path / "q.png")])
    assert r.exit_code == 0, r.output
    assert out.exists() and (tmp_path / "q.png").exists()
    assert "best clusters" in r.output and "label:table" in r.output
    # the right half of the image: one cluster of 24 voxels
    row = [ln for ln in r.output.splitlines() if ln.count("│") >= 7][0]
    assert row.split("│")[1].strip() == "1" and row.split("│")[2].strip() == "24"
    # free text needs the dataset's table encoder, whose file is gone: one clear line, exit 3
    r = CliRunner().invoke(_app(), ["query", str(mp), "a desk lamp", "-o", str(out)])
    assert r.exit_code == 3
    assert "not one of the map's labels" in r.output and "table:/gone.npz" in r.output


def test_eval_cautions_about_gt_on_voxel_faces(scene, tmp_path):
    """The fixture's GT lies on the grid: eval still scores it (exit 0) and says once, after
    the tables, that its coverage there follows rounding; the JSON carries the caution."""
    from lilmaps_cli.cli import app

    ds, mp = scene
    js = tmp_path / "m.json"
    r = CliRunner().invoke(app, ["eval", str(mp), "--dataset", str(ds), "--json", str(js)])
    assert r.exit_code == 0, r.output
    flat = " ".join(r.output.replace("│", " ").split())
    assert flat.count("caution:") == 1
    assert "of the GT points lie on 5 cm voxel faces (a plane on the grid)" in flat
    assert flat.index("caution:") > flat.index("per class (%)")  # after the tables
    assert "--world-offset" in json.loads(js.read_text())["cautions"][0]


@pytest.mark.parametrize("floor_z, cautioned", [(0.0, True), (0.025, False)])
def test_map_cautions_when_a_frame_sees_a_plane_on_voxel_faces(tmp_path, floor_z, cautioned):
    """A camera 2 m above a floor at z = 0 back-projects every depth point onto a voxel
    face (z, to rounding): ``map`` still maps it and prints one caution naming the dataset
    and the frame; the same floor at z = 0.025, mid-voxel, gets none."""
    from lilmaps_cli.cli import app

    w, h = 8, 6
    emb = normalize_rows(np.random.default_rng(0).normal(size=(3, 12)))
    # x, y off the grid: pixels 0.5 m apart from a camera at 0.3123, 0.2071
    pose = look_at(np.array([0.3123, 0.2071, floor_z + 2.0]),
                   np.array([0.3123, 0.2071, floor_z]))
    header = DatasetHeader(source="synthetic:test", label_names=NAMES, label_embeddings=emb,
                           gt_points=np.array([[0.31, 0.2, floor_z]], np.float32),
                           gt_labels=np.array([0], np.int32),
                           intrinsics=intrinsics_from_hfov(w, h, 90.0), width=w, height=h)
    ds = tmp_path / "floor.h5"
    write_dataset(ds, header, [Frame(0, pose, np.full((h, w), 2.0, np.float32),
                                     semantic=np.zeros((h, w), np.int32))])
    r = CliRunner().invoke(app, ["map", str(ds), "-o", str(tmp_path / "m.h5"), "--input",
                                 "sem", "--map-iters", "2", "--decoder-iters", "2"])
    assert r.exit_code == 0, r.output
    flat = " ".join(r.output.replace("│", " ").split())
    assert ("caution:" in flat) == cautioned, flat
    if cautioned:
        assert flat.count("caution:") == 1
        assert ", frame 0: z 100.0 % of its depth points lie on 5 cm voxel faces" in flat
