"""Ground-truth sampling: uniform by area, exact counts, labels of the face hit."""

from __future__ import annotations

import numpy as np
import pytest

from lilmaps_cli.scenes.mesh import LabelledMesh
from lilmaps_cli.scenes.primitives import MeshBuilder
from lilmaps_cli.scenes.sampling import points_per_face, sample_surface_points


def two_planes() -> LabelledMesh:
    """A 2 m x 1 m floor (label 0) at z = 0 and a 1 m x 0.5 m panel (label 1) at x = 3."""
    b = MeshBuilder()
    b.box([0, 0, -0.1], [2, 1, 0], 0, [200, 0, 0], skip=["-x", "+x", "-y", "+y", "-z"])
    b.box([3, 0, 0], [3.1, 1, 0.5], 1, [0, 200, 0], skip=["+x", "-y", "+y", "-z", "+z"])
    return b.build([0, 1], ["floor", "panel"])


def test_counts_follow_area_exactly():
    rng = np.random.default_rng(0)
    areas = np.array([0.1, 0.0004, 2.5, 0.0, 1e-5, 0.3])
    counts = points_per_face(areas, 2500.0, rng)
    assert counts.sum() == pytest.approx(areas.sum() * 2500, abs=1)
    assert np.all(np.abs(counts - areas * 2500) < 1.0 + 1e-9)
    assert counts[3] == 0


def test_density_and_labels_match_the_faces():
    mesh = two_planes()
    pts, lab = sample_surface_points(mesh, density=2500.0, seed=1)
    assert pts.dtype == np.float32 and lab.dtype == np.int32
    assert len(pts) == pytest.approx(2500 * (2.0 + 0.5), abs=1)
    floor, panel = lab == 0, lab == 1
    assert floor.sum() == pytest.approx(5000, abs=1) and panel.sum() == pytest.approx(1250, abs=1)
    # each point lies on the face its label came from
    np.testing.assert_allclose(pts[floor, 2], 0.0, atol=1e-6)
    assert np.all((pts[floor, 0] >= 0) & (pts[floor, 0] <= 2) & (pts[floor, 1] <= 1))
    np.testing.assert_allclose(pts[panel, 0], 3.0, atol=1e-6)
    assert np.all((pts[panel, 2] >= 0) & (pts[panel, 2] <= 0.5))
    # uniform: equal counts in the halves of the floor (each triangle covers a diagonal half)
    cells = np.histogram2d(pts[floor, 0], pts[floor, 1], bins=[4, 2], range=[[0, 2], [0, 1]])[0]
    assert cells.min() > 0.85 * cells.mean() and cells.max() < 1.15 * cells.mean()


def test_sampling_is_seeded():
    mesh = two_planes()
    a = sample_surface_points(mesh, 400.0, seed=3)
    b = sample_surface_points(mesh, 400.0, seed=3)
    c = sample_surface_points(mesh, 400.0, seed=4)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])
    with pytest.raises(ValueError):
        sample_surface_points(mesh, 0.0)


def test_unlabelled_faces_give_unlabelled_points():
    b = MeshBuilder()
    b.box([0, 0, -0.1], [1, 1, 0], 5, [1, 1, 1], skip=["-x", "+x", "-y", "+y", "-z"])
    mesh = b.build([], [])
    _, lab = sample_surface_points(mesh, 100.0)
    assert len(lab) == 100 and (lab == -1).all()
