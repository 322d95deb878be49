"""ScanNet reader: labelled mesh (nyu40), exported frames, invalid poses, errors.

The ScanNet20 subset is a label set: tests/test_label_sets.py."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from fixtures_readers import (
    box_rects,
    distance_to_rects,
    rects_to_mesh,
    write_scannet_frames,
    write_scannet_labels_ply,
)
from lilmaps_cli.config import PrepareOptions
from lilmaps_cli.datasets import nyu40
from lilmaps_cli.datasets.meshsource import vertex_to_face_labels
from lilmaps_cli.datasets.scannet import load_scannet_mesh, load_scannet_source
from lilmaps_cli.datasets.source_options import ScannetOptions
from lilmaps_cli.errors import InputFormatError
from lilmaps_cli.geometry import backproject, look_at

W, H = 40, 30
K = np.array([[30.0, 0, 20.0], [0, 30.0, 15.0], [0, 0, 1]])


def scene_rects():
    """A ScanNet-like room (z up, floor at 0): wall 1, floor 2, ceiling 22, table 7, blinds 13."""
    lo, hi = (0.0, 0.0, 0.0), (4.0, 3.0, 2.6)
    sides = ("z0", "z1", "x0", "x1", "y0", "y1")
    rects = []
    for side, cat in zip(sides, (2, 22, 1, 1, 1, 13), strict=True):
        rects += box_rects(lo, hi, cat, skip=tuple(s for s in sides if s != side))
    rects += box_rects((1.5, 1.0, 0.0), (2.5, 2.0, 0.75), 7, skip=("z0",))
    return rects


def camera_poses():
    return [look_at(np.array([0.8, 0.7, 1.4]), np.array([2.0, 1.5, 0.6])),
            look_at(np.array([3.2, 2.4, 1.3]), np.array([2.0, 1.4, 0.5])),
            look_at(np.array([3.0, 0.6, 1.5]), np.array([1.0, 2.8, 1.2]))]


def ray_depth(mesh: trimesh.Trimesh, pose: np.ndarray):
    """OpenCV pinhole z-depth of ``mesh`` seen from ``pose`` (camera-to-world)."""
    rows, cols = np.mgrid[0:H, 0:W]
    d = np.stack([(cols.ravel() + 0.5 - K[0, 2]) / K[0, 0],
                  (rows.ravel() + 0.5 - K[1, 2]) / K[1, 1], np.ones(W * H)], 1)
    dirs = d @ pose[:3, :3].T
    loc, ray, tri = mesh.ray.intersects_location(np.tile(pose[:3, 3], (len(d), 1)), dirs,
                                                 multiple_hits=False)
    depth = np.zeros(W * H)
    hit = np.full(W * H, -1)
    depth[ray] = (loc - pose[:3, 3]) @ pose[:3, 2]
    hit[ray] = tri
    return depth.reshape(H, W), hit.reshape(H, W)


def write_scene(tmp_path: Path, frames: bool = True, binary: bool = True):
    rects = scene_rects()
    verts, faces, cats = rects_to_mesh(rects)
    # rects do not share vertices: every vertex carries its rect's nyu40 id
    vlabels = np.repeat(cats[::8], 9)  # 2x2 subdivision: 8 triangles / 9 vertices per rect
    root = tmp_path / "scene0000_00"
    write_scannet_labels_ply(root / "scene0000_00_vh_clean_2.labels.ply", verts, faces,
                             vlabels, binary=binary)
    hits = []
    if frames:
        tm = trimesh.Trimesh(verts, faces, process=False)
        poses = camera_poses()
        depths = []
        for p in poses:
            d, hit = ray_depth(tm, p)
            depths.append(d)
            hits.append(hit)
        write_scannet_frames(root, depths, poses, K)
    return root, rects, cats, hits


def test_frames_land_on_mesh_and_labels(tmp_path):
    root, rects, cats, hits = write_scene(tmp_path)
    src = load_scannet_source(root, PrepareOptions(density=300.0))
    assert src.label_names == ["wall", "floor", "table", "blinds", "ceiling"]
    assert (src.width, src.height, src.n_frames) == (W, H, 3)
    np.testing.assert_allclose(src.intrinsics, K)
    assert src.extra["skipped_invalid_poses"] == 0
    gt_d, gt_rect = distance_to_rects(src.gt_points, rects)
    assert gt_d.max() < 1e-4
    names = [src.label_names.index(nyu40.NYU40_NAMES[rects[r].category]) for r in gt_rect]
    assert np.mean(np.array(names) == src.gt_labels) > 0.999
    for k, fr in enumerate(src.frames()):
        pts, r, c = backproject(fr.depth, src.intrinsics, fr.pose)
        dist, _ = distance_to_rects(pts, rects)
        assert dist.max() < 0.01  # mm quantisation of the png only
        assert fr.rgb.shape == (H, W, 3)  # colour resized from 2x to the depth resolution
        expected = np.full((H, W), -1)
        ok = hits[k] >= 0
        expected[ok] = [src.label_names.index(nyu40.NYU40_NAMES[c]) for c in cats[hits[k][ok]]]
        agree = np.mean(fr.semantic == expected)
        assert agree > 0.97, agree  # rendered from the mesh: only edge pixels may differ


def test_nyu40_table():
    assert len(nyu40.NYU40_NAMES) == 40 and nyu40.NYU40_NAMES[40] == "other prop"
    names, lut = nyu40.label_set(np.array([0, 3, 13, 3, 39]))
    assert names == ["cabinet", "blinds", "other furniture"]
    assert lut[[0, 3, 13, 39, 22]].tolist() == [-1, 0, 1, 2, -1]


def test_ascii_ply_reads_like_binary(tmp_path):
    a, *_ = write_scene(tmp_path / "a", frames=False, binary=True)
    b, *_ = write_scene(tmp_path / "b", frames=False, binary=False)
    ma = load_scannet_mesh(a / "scene0000_00_vh_clean_2.labels.ply")
    mb = load_scannet_mesh(b / "scene0000_00_vh_clean_2.labels.ply")
    np.testing.assert_allclose(ma.vertices, mb.vertices, atol=1e-6)
    np.testing.assert_array_equal(ma.faces, mb.faces)
    np.testing.assert_array_equal(ma.face_labels, mb.face_labels)


def test_vertex_to_face_majority():
    vl = np.array([5, 5, 7, 7, 9])
    faces = np.array([[0, 1, 2], [2, 3, 0], [0, 2, 4], [2, 0, 1], [4, 2, 3]])
    # majority 5; majority 7; all differ -> first (5); majority 5; majority 7
    assert vertex_to_face_labels(vl, faces).tolist() == [5, 7, 5, 5, 7]


def test_invalid_poses_are_skipped_and_counted(tmp_path):
    root, *_ = write_scene(tmp_path)
    (root / "pose" / "1.txt").write_text("-inf -inf -inf -inf\n" * 4)
    src = load_scannet_source(root, PrepareOptions(density=50.0))
    assert src.n_frames == 2 and src.extra["skipped_invalid_poses"] == 1
    assert src.extra["frame_indices"] == [0, 2]
    assert len(list(src.frames())) == 2


def test_no_frames_needs_render(tmp_path):
    root, *_ = write_scene(tmp_path, frames=False)
    with pytest.raises(InputFormatError, match="--render") as info:
        load_scannet_source(root, PrepareOptions())
    assert info.value.field == "frames"
    src = load_scannet_source(root, PrepareOptions(render=True, frames=2, width=32, height=24,
                                                   density=50.0))
    assert src.n_frames == 2 and src.extra["rendered"]
    frames = list(src.frames())
    assert frames[0].depth.shape == (24, 32) and frames[0].semantic.shape == (24, 32)
    assert (frames[0].depth > 0).any()


def test_without_rgb_and_without_rendered_semantic(tmp_path):
    root, *_ = write_scene(tmp_path)
    src = load_scannet_source(root, PrepareOptions(with_rgb=False, density=50.0,
                                                   source=ScannetOptions(render_semantic=False)))
    assert not src.has_rgb and not src.has_semantic
    fr = next(iter(src.frames()))
    assert fr.rgb is None and fr.semantic is None


def _break(kind: str, root: Path):
    ply = root / "scene0000_00_vh_clean_2.labels.ply"
    if kind == "missing depth folder":
        for p in (root / "depth").iterdir():
            p.unlink()
        (root / "depth").rmdir()
        return root / "depth", None, "depth"
    if kind == "missing intrinsics":
        (root / "intrinsic" / "intrinsic_depth.txt").unlink()
        return root / "intrinsic" / "intrinsic_depth.txt", None, "intrinsic"
    if kind == "frame counts differ":  # the missing frame is named
        (root / "pose" / "2.txt").unlink()
        return root / "pose", 2, "pose"
    if kind == "non-rigid pose":
        m = np.loadtxt(root / "pose" / "1.txt")
        m[:3, :3] *= 2.0
        np.savetxt(root / "pose" / "1.txt", m)
        return root / "pose" / "1.txt", 1, "pose"
    if kind == "8-bit depth":
        cv2.imwrite(str(root / "depth" / "2.png"), np.zeros((H, W), np.uint8))
        return root / "depth" / "2.png", 2, "depth"
    if kind == "depth size differs":
        cv2.imwrite(str(root / "depth" / "1.png"), np.zeros((H + 2, W), np.uint16))
        return root / "depth" / "1.png", 1, "depth"
    verts, faces, _ = rects_to_mesh(scene_rects())
    if kind == "unknown label id":
        labels = np.full(len(verts), 1)
        labels[7] = 41
        write_scannet_labels_ply(ply, verts, faces, labels)
        return ply, None, "vertex.label"
    if kind == "empty mesh":
        write_scannet_labels_ply(ply, verts[:3], np.zeros((0, 3), int), np.ones(3))
        return ply, None, "face"
    if kind == "no mesh, no frames":  # without the labels ply, frames make a dataset w/o GT
        ply.unlink()
        for d in ("color", "depth", "pose"):
            shutil.rmtree(root / d)
        return root, None, "mesh"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["missing depth folder", "missing intrinsics",
                                  "frame counts differ", "non-rigid pose", "8-bit depth",
                                  "depth size differs", "unknown label id", "empty mesh",
                                  "no mesh, no frames"])
def test_bad_input_names_file_frame_field(tmp_path, kind):
    root, *_ = write_scene(tmp_path)
    where, frame, field = _break(kind, root)
    with pytest.raises(InputFormatError) as info:
        src = load_scannet_source(root, PrepareOptions(density=50.0))
        for _ in src.frames():
            pass
    err = info.value
    assert Path(err.path) == where, str(err)
    assert (err.frame, err.field) == (frame, field), str(err)
    assert str(where) in str(err)
