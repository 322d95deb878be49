"""``lilmaps view`` without a browser: the scene's points, colours, legend, errors view,
frustums and query on a planted room (tests/viewer_fixtures.py), the viser glue on a real
server, and the command's one-line errors."""

from __future__ import annotations

import socket

import numpy as np
import pytest
from typer.testing import CliRunner

from lilmaps_cli.colors import CORRECT, NO_PREDICTION, WRONG, class_palette, cosine_colors
from lilmaps_cli.datasets.store import Dataset
from lilmaps_cli.errors import LilmapsError
from lilmaps_cli.maps import load_map
from lilmaps_cli.viewer import (
    Box,
    ViewOptions,
    box_edges,
    build_scene,
    camera_fov,
    camera_frustums,
    check_can_listen,
    error_colors,
    legend_entries,
    legend_html,
    query_view,
    subsample,
)
from viewer_fixtures import (
    ViewerProcess,
    camera_poses,
    make_dataset,
    make_map,
    room_cells,
    unmapped,
    wrong_floor,
)


@pytest.fixture()
def room(tmp_path):
    return make_map(tmp_path / "map.h5"), make_dataset(tmp_path / "room.h5")


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def test_subsample_is_fixed_and_bounded():
    np.testing.assert_array_equal(subsample(5, 10), np.arange(5))
    a = subsample(1000, 100, seed=3)
    assert a.shape == (100,) and np.all(np.diff(a) > 0) and a.max() < 1000
    np.testing.assert_array_equal(a, subsample(1000, 100, seed=3))
    assert not np.array_equal(a, subsample(1000, 100, seed=4))
    with pytest.raises(LilmapsError, match="--max-points"):
        subsample(10, 0)


def test_error_colors_wrong_right_uncovered():
    gt = np.array([0, 1, 2, 1, -1])
    pred = np.array([0, 2, -1, 1, 0])
    c = error_colors(gt, pred)
    np.testing.assert_array_equal(c, [CORRECT, WRONG, NO_PREDICTION, CORRECT, NO_PREDICTION])


def test_legend_lists_present_classes_most_first_with_palette_colours():
    names = ["a", "b<i>", "c", "d"]
    entries = legend_entries(np.array([2, 1, 2, -1, 1, 2, 0]), names)
    assert [(e.name, e.count) for e in entries] == [("c", 3), ("b<i>", 2), ("a", 1)]
    pal = class_palette(4)
    assert [e.color for e in entries] == [tuple(pal[2]), tuple(pal[1]), tuple(pal[0])]
    html = legend_html(entries, n_unmapped=1)
    assert "b&lt;i&gt;" in html and "<i>" not in html  # names are escaped
    r, g, b = pal[2]
    assert f"#{r:02x}{g:02x}{b:02x}" in html and "not in the map" in html


def test_frustums_subsample_evenly_and_keep_the_poses():
    poses = camera_poses()
    fr = camera_frustums(poses, max_frustums=3)
    assert len(fr) == 3
    from scipy.spatial.transform import Rotation

    for f, i in zip(fr, (0, 2, 4), strict=True):
        np.testing.assert_allclose(f.position, poses[i, :3, 3])
        w, x, y, z = f.wxyz
        np.testing.assert_allclose(Rotation.from_quat([x, y, z, w]).as_matrix(),
                                   poses[i, :3, :3], atol=1e-9)
    assert len(camera_frustums(poses, 100)) == len(poses)
    assert camera_frustums(poses[:0]) == []


def test_camera_fov():
    k = np.array([[8.0, 0, 8], [0, 8.0, 6], [0, 0, 1]])
    fov, aspect = camera_fov(k, 16, 12)
    assert fov == pytest.approx(2 * np.arctan(12 / 16)) and aspect == pytest.approx(4 / 3)


def test_box_edges_are_the_twelve_edges_of_each_box():
    boxes = [Box(np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0]), 1, True),
             Box(np.zeros(3), np.ones(3), 2, False)]
    segs, cols = box_edges(boxes)
    assert segs.shape == (24, 2, 3) and cols.shape == (24, 2, 3)
    first = segs[:12]
    lengths = np.linalg.norm(first[:, 1] - first[:, 0], axis=1)
    assert sorted(lengths.tolist()) == [2.0] * 4 + [4.0] * 4 + [6.0] * 4
    corners = np.unique(first.reshape(-1, 3), axis=0)
    assert len(corners) == 8 and corners.min(0).tolist() == [0, 0, 0]
    assert corners.max(0).tolist() == [2, 4, 6]
    assert (cols[:12] == (220, 20, 60)).all() and (cols[12:] == (60, 60, 60)).all()
    assert box_edges([])[0].shape == (0, 2, 3)


def test_scene_on_gt_points_prediction_gt_and_errors(room):
    mp, ds = room
    m = load_map(mp)
    with Dataset(ds) as d:
        scene = build_scene(m, d)
    coords, labels = room_cells()
    assert scene.source == "gt" and scene.n_total == len(labels) == scene.points.shape[0]
    assert scene.modes == ("prediction", "GT", "errors")
    np.testing.assert_array_equal(scene.gt, labels)
    want = labels.copy()
    want[wrong_floor(coords, labels)] = 1
    want[unmapped(coords)] = -1
    np.testing.assert_array_equal(scene.pred, want)
    err = scene.colors("errors")
    n_wrong = int(wrong_floor(coords, labels).sum())
    assert (err == WRONG).all(1).sum() == n_wrong == 25
    assert (err == NO_PREDICTION).all(1).sum() == int(unmapped(coords).sum()) == 30
    assert (err == CORRECT).all(1).sum() == len(labels) - 25 - 30
    np.testing.assert_array_equal(scene.colors("GT"), class_palette(3)[labels])
    legend = scene.legend("prediction")
    assert [(e.name, e.count) for e in legend] == [("floor", 600 - 55), ("wall", 392 + 25),
                                                   ("table", 24)]
    assert len(scene.frustums) == 5 and scene.aspect == pytest.approx(4 / 3)
    assert scene.spacing == pytest.approx(0.1, rel=1e-4)


def test_scene_without_dataset_shows_the_map_cells_subsampled(room):
    mp, _ = room
    m = load_map(mp)
    scene = build_scene(m, None, ViewOptions(max_points=100))
    assert scene.source == "map" and scene.gt is None and scene.modes == ("prediction",)
    assert scene.n_total == 1016 - 30 and scene.points.shape == (100, 3)
    assert scene.frustums == []
    with pytest.raises(LilmapsError, match="no view 'GT'"):
        scene.colors("GT")


def test_query_table_colours_its_cells_on_the_fixed_scale_and_boxes_them(room):
    mp, _ = room
    m = load_map(mp)
    points = m.occupied_points()
    view = query_view(m, m.header, points, "table")
    is_table = np.isclose(points[:, 2], 0.55) & (points[:, 0] < 2.5) & (points[:, 1] < 1.5)
    assert view.source == "label:table" and view.own_label == "table"
    assert view.n_region == 24 and view.threshold == pytest.approx(1.0)
    np.testing.assert_array_equal(view.colors[is_table],
                                  np.tile(cosine_colors(np.array([1.0]))[0], (24, 1)))
    assert (view.colors[~is_table] == NO_PREDICTION).all()
    (box,) = view.boxes
    assert box.is_query and box.rank == 1
    np.testing.assert_allclose(box.center, [1.5, 1.0, 0.55], atol=1e-6)
    np.testing.assert_allclose(box.dimensions, [0.6, 0.4, 0.1], atol=1e-5)
    with pytest.raises(LilmapsError):  # free text, and the map's text encoder is gone
        query_view(m, m.header, points, "a place to eat")


def test_map_viewer_pushes_colours_and_boxes_into_viser(room):
    pytest.importorskip("viser")
    from lilmaps_cli.viewer import MapViewer, make_server

    mp, ds = room
    m = load_map(mp)
    with Dataset(ds) as d:
        scene = build_scene(m, d)
    server = make_server("127.0.0.1", 0)
    try:
        v = MapViewer(server, m, scene, "map.h5")
        np.testing.assert_array_equal(v._cloud.colors, scene.colors("prediction"))
        view = v.run_query("table")
        assert view is not None and len(v._boxes) == 1
        np.testing.assert_array_equal(v._cloud.colors, view.colors)
        assert "cosine to the query" in v._legend.content
        assert v.run_query("a place to eat") is None and "error:" in v._status.content
        v._mode.value = "errors"
        v.clear_query()
        assert v._boxes == [] and "wrong class" in v._legend.content
        np.testing.assert_array_equal(v._cloud.colors, scene.colors("errors"))
    finally:
        server.stop()


# -- the command -----------------------------------------------------------------------------
def _view(*args: str):
    from lilmaps_cli.cli import app

    return CliRunner().invoke(app, ["view", *args])


def _one_error_line(r, code: int, text: str) -> None:
    assert r.exit_code == code, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and text in lines[0], r.output


def test_cli_bad_files_and_options_are_one_error_line(room, tmp_path):
    mp, ds = room
    _one_error_line(_view(str(tmp_path / "nope.h5")), 3, "no such map file")
    _one_error_line(_view(str(ds)), 3, "not a lilmaps map")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5")
    _one_error_line(_view(str(mp), "--dataset", str(junk)), 3, "not an HDF5 file")
    _one_error_line(_view(str(mp), "--host", "no-such-host.invalid"), 2, "does not resolve")
    _one_error_line(_view(str(mp), "--host", "192.0.2.1"), 2, "address of this machine")
    _one_error_line(_view(str(mp), "--max-points", "0"), 2, "--max-points")
    _one_error_line(_view(str(mp), "--port", "70000"), 2, "--port")


def test_cli_busy_port_is_one_error_line(room):
    mp, _ = room
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        _one_error_line(_view(str(mp), "--port", str(port)), 2, "in use")
        with pytest.raises(LilmapsError, match="in use"):
            check_can_listen("127.0.0.1", port)


def test_cli_refuses_another_dataset(room, tmp_path):
    import h5py

    mp, ds = room
    with h5py.File(ds, "r+") as f:
        f.attrs["source"] = "test:other"
    _one_error_line(_view(str(mp), "--dataset", str(ds)), 2, "--allow-other-dataset")


@pytest.mark.slow
def test_cli_serves_the_page_on_loopback_and_ctrl_c_exits_130(room):
    import urllib.request

    pytest.importorskip("viser")
    mp, ds = room
    viewer = ViewerProcess(str(mp), "--dataset", str(ds), "--port", "0")
    try:
        url = viewer.url()
        with urllib.request.urlopen(url, timeout=30) as r:  # the prebuilt client, offline
            assert r.status == 200 and b"<html" in r.read(4096).lower()
    finally:
        rc, err = viewer.interrupt()
        viewer.kill()
    assert rc == 130 and err.splitlines()[-1] == "interrupted", err
    assert f"viewing {mp} at {url} (Ctrl-C to stop)" in err and "Traceback" not in err


def test_cli_without_viser_is_exit_4_before_decoding(room, monkeypatch):
    import sys

    mp, _ = room
    monkeypatch.setitem(sys.modules, "viser", None)  # import viser raises ImportError
    _one_error_line(_view(str(mp), "--port", "0"), 4, "pip install 'viser>=1.0'")
