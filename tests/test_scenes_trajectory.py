"""Trajectories: collision-free, at camera height, through every room, seeded."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lilmaps_cli.errors import LilmapsError
from lilmaps_cli.geometry import is_rigid
from lilmaps_cli.scenes.apartment import build_apartment
from lilmaps_cli.scenes.primitives import MeshBuilder
from lilmaps_cli.scenes.sampling import sample_surface_points
from lilmaps_cli.scenes.trajectory import floor_height, free_space, generate_trajectory


@pytest.fixture(scope="module")
def scene():
    return build_apartment("apartment")


@pytest.fixture(scope="module")
def surface_tree(scene):
    pts, _ = sample_surface_points(scene.mesh, 2500.0, seed=0)  # 2 cm spacing
    return cKDTree(pts)


def tour(scene, n, seed):
    return generate_trajectory(scene.mesh, n, seed,
                               waypoints=np.array([r.viewpoint for r in scene.rooms]),
                               start=scene.start)


def test_apartment_tour_is_collision_free_level_and_visits_every_room(scene, surface_tree):
    poses = tour(scene, 300, seed=0)
    assert poses.shape == (300, 4, 4) and poses.dtype == np.float64
    assert all(is_rigid(p) for p in poses)
    np.testing.assert_allclose(poses[:, 2, 3], 1.5, atol=1e-9)
    # >= 0.3 m from every surface: the nearest 2 cm-spaced sample is an upper bound on the
    # distance that overestimates it by < 1.5 cm, so demand 0.315 m of it
    d, _ = surface_tree.query(poses[:, :3, 3])
    assert d.min() >= 0.315, d.min()
    rooms = scene.room_of(poses[:, :2, 3])
    per_room = np.bincount(rooms[rooms >= 0], minlength=len(scene.rooms))
    assert (per_room >= 10).all(), dict(zip([r.name for r in scene.rooms], per_room,
                                            strict=True))
    # smooth motion: a frame moves at most ~ speed x dt and turns at most ~ rate x dt
    step = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1)
    assert step.max() < 0.5
    # cameras look level-ish (10 degrees down), never straight at the floor
    assert np.allclose(poses[:, 2, 2], np.sin(np.deg2rad(-10.0)))


def test_tours_are_seeded(scene):
    a, b, c = tour(scene, 40, seed=1), tour(scene, 40, seed=1), tour(scene, 40, seed=2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_generic_mesh_without_waypoints(surface_tree):
    """A plain 6 m x 4 m room with a table: the trajectory comes from the mesh alone."""
    b = MeshBuilder()
    b.box([0, 0, -0.1], [6, 4, 0], 0, [1, 1, 1], skip=["-z"])  # floor slab
    b.box([0, 0, 2.5], [6, 4, 2.6], 1, [1, 1, 1])  # ceiling
    for lo, hi in (([-0.1, 0, 0], [0, 4, 2.5]), ([6, 0, 0], [6.1, 4, 2.5]),
                   ([0, -0.1, 0], [6, 0, 2.5]), ([0, 4, 0], [6, 4.1, 2.5])):
        b.box(lo, hi, 1, [1, 1, 1])
    b.box([2.5, 1.5, 0], [3.5, 2.5, 0.75], 2, [1, 1, 1])  # a table in the middle
    mesh = b.build([0, 1, 2], ["floor", "wall", "table"])
    assert floor_height(mesh) == pytest.approx(0.0)
    poses = generate_trajectory(mesh, 50, seed=0, camera_height=1.2)
    np.testing.assert_allclose(poses[:, 2, 3], 1.2)
    xy = poses[:, :2, 3]
    assert np.all((xy > 0.3) & (xy < np.array([6, 4]) - 0.3))
    on_table = np.all((xy > [2.5 - 0.3, 1.5 - 0.3]) & (xy < [3.5 + 0.3, 2.5 + 0.3]), axis=1)
    assert not on_table.any()
    assert np.ptp(xy[:, 0]) > 1.0  # it moves between several waypoints
    fs = free_space(mesh, 1.2)
    assert fs.free.any() and not fs.is_free(np.array([[3.0, 2.0]]))[0]


def test_meshes_without_floor_or_space_are_errors():
    b = MeshBuilder()
    b.box([0, 0, 0], [1, 1, 0.01], 0, [1, 1, 1], skip=["+z"])  # only a downward face
    with pytest.raises(LilmapsError):
        generate_trajectory(b.build([0], ["x"]), 10, seed=0)
    b = MeshBuilder()
    b.box([0, 0, -0.1], [1.2, 1.2, 0], 0, [1, 1, 1])
    b.box([0, 0, 0], [1.2, 1.2, 2.0], 1, [1, 1, 1], skip=["-z", "+z"])  # a 1.2 m closet
    b.box([0.4, 0.4, 0], [0.8, 0.8, 1.0], 1, [1, 1, 1])  # with a box in the middle
    closet = b.build([0, 1], ["floor", "wall"])
    with pytest.raises(LilmapsError, match="no free space"):
        generate_trajectory(closet, 10, seed=0)
    with pytest.raises(LilmapsError):
        generate_trajectory(closet, 0, seed=0)
