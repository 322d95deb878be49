"""The ray-cast renderer: exact z-depth, labels, RGB, and agreement with the GT points."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lilmaps_cli.geometry import backproject, intrinsics_from_hfov, look_at
from lilmaps_cli.scenes.apartment import build_apartment
from lilmaps_cli.scenes.mesh import LabelledMesh
from lilmaps_cli.scenes.primitives import MeshBuilder
from lilmaps_cli.scenes.render import MeshRenderer, has_embree
from lilmaps_cli.scenes.sampling import sample_surface_points


def wall_scene() -> LabelledMesh:
    """A 20 m x 20 m wall in the plane x = 4: left half (y > 0) label 0, right half label 1."""
    b = MeshBuilder()
    b.box([4, 0, -10], [4.1, 10, 10], 0, [200, 100, 50], skip=["+x"])
    b.box([4, -10, -10], [4.1, 0, 10], 1, [50, 100, 200], skip=["+x"])
    return b.build([0, 1], ["left", "right"])


def test_depth_is_z_distance_facing_a_plane():
    r = MeshRenderer(wall_scene())
    k = intrinsics_from_hfov(64, 48, 90.0)
    pose = look_at(np.array([1.5, 0.0, 0.0]), np.array([2.5, 0.0, 0.0]))
    view = r.render(pose, k, 64, 48)
    assert view.depth.shape == (48, 64) and view.depth.dtype == np.float32
    np.testing.assert_allclose(view.depth, 2.5, atol=1e-5)  # z-depth, not ray length
    # camera x axis points to world -y: the left image half sees y > 0 (label 0)
    assert (view.semantic[:, :32] == 0).all() and (view.semantic[:, 32:] == 1).all()
    assert (view.face_ids >= 0).all() and view.rgb.dtype == np.uint8
    assert view.rgb[:, :32, 0].mean() > view.rgb[:, :32, 2].mean()  # albedo shows


def test_tilted_camera_depth_is_exact():
    """A camera yawed and pitched against the plane: back-projected pixels land on it."""
    r = MeshRenderer(wall_scene())
    k = intrinsics_from_hfov(80, 60, 70.0)
    eye = np.array([1.0, 0.3, 0.2])
    pose = look_at(eye, eye + np.array([1.0, 0.4, -0.25]))
    view = r.render(pose, k, 80, 60)
    assert (view.depth > 0).all()
    pts, _, _ = backproject(view.depth, k, pose)
    np.testing.assert_allclose(pts[:, 0], 4.0, atol=2e-5)
    # analytic z-depth of pixel centres: ray (R d) hits x = 4 at t = (4 - ex) / (R d)_x
    rows, cols = np.mgrid[0:60, 0:80]
    d = np.stack([(cols + 0.5 - k[0, 2]) / k[0, 0], (rows + 0.5 - k[1, 2]) / k[1, 1],
                  np.ones((60, 80))], -1) @ pose[:3, :3].T
    np.testing.assert_allclose(view.depth, (4.0 - eye[0]) / d[..., 0], rtol=1e-5)


def test_misses_are_zero_depth_and_minus_one():
    r = MeshRenderer(wall_scene())
    k = intrinsics_from_hfov(32, 24, 90.0)
    pose = look_at(np.array([1.5, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]))  # looking away
    view = r.render(pose, k, 32, 24)
    assert (view.depth == 0).all() and (view.semantic == -1).all() and (view.face_ids == -1).all()
    assert (view.rgb == 0).all()


@pytest.mark.skipif(not has_embree(), reason="needs embreex to compare against")
def test_trimesh_fallback_agrees_with_embree():
    mesh = wall_scene()
    k = intrinsics_from_hfov(24, 18, 80.0)
    eye = np.array([1.0, 0.5, 0.1])
    pose = look_at(eye, eye + np.array([1.0, -0.6, 0.2]))
    a = MeshRenderer(mesh).render(pose, k, 24, 18)
    b = MeshRenderer(mesh, use_embree=False).render(pose, k, 24, 18)
    np.testing.assert_allclose(a.depth, b.depth, rtol=1e-5)
    np.testing.assert_array_equal(a.semantic, b.semantic)


def test_semantic_images_agree_with_gt_points():
    """Back-projected pixels take the label of the nearest GT point in >= 98 % of cases."""
    scene = build_apartment("apartment")
    pts, lab = sample_surface_points(scene.mesh, 2500.0, seed=0)
    tree = cKDTree(pts)
    r = MeshRenderer(scene.mesh)
    k = intrinsics_from_hfov(160, 120, 90.0)
    agree, total = 0, 0
    for room in scene.rooms:
        eye = np.r_[room.viewpoint, 1.5]
        for yaw in (0.3, 2.0, 4.1):
            pose = look_at(eye, eye + np.array([np.cos(yaw), np.sin(yaw), -0.3]))
            view = r.render(pose, k, 160, 120)
            p, rows, cols = backproject(view.depth, k, pose)
            _, nn = tree.query(p)
            agree += int((lab[nn] == view.semantic[rows, cols]).sum())
            total += len(p)
    assert total > 0.99 * 160 * 120 * 3 * len(scene.rooms)  # closed rooms: no misses
    assert agree / total >= 0.98
