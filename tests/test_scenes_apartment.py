"""The procedural apartments: categories, rooms, determinism, furniture placement."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from lilmaps_cli.labels import MPCAT40, MPCAT40_INDEX, mpcat40_index, natural_name
from lilmaps_cli.scenes.apartment import build_apartment
from lilmaps_cli.scenes.layout import WALL_T
from lilmaps_cli.scenes.presets import PRESETS
from lilmaps_cli.scenes.primitives import box_triangles, cylinder_triangles

HARD = ["picture", "tv_monitor", "appliances", "stool", "towel", "shelving", "objects"]
REQUIRED = HARD + ["bed", "sofa", "chair", "table", "cabinet", "cushion", "curtain", "plant",
                   "sink", "toilet", "bathtub", "counter", "mirror", "lighting", "wall",
                   "floor", "ceiling", "door", "window"]


@pytest.fixture(scope="module")
def apartment():
    return build_apartment("apartment")


def test_mpcat40_vocabulary_order():
    assert len(MPCAT40) == 42
    assert MPCAT40[0] == "void" and MPCAT40[41] == "unlabeled" and MPCAT40[40] == "misc"
    assert [MPCAT40_INDEX[n] for n in ("wall", "floor", "chair", "tv_monitor", "objects")] == [
        1, 2, 3, 22, 39]
    assert natural_name("tv_monitor") == "tv monitor"
    assert natural_name("chest_of_drawers") == "chest of drawers"
    assert mpcat40_index("tv monitor") == 22 == mpcat40_index("tv_monitor")


def test_apartment_has_the_required_categories(apartment):
    names = apartment.mpcat40_names
    assert len(names) >= 20
    assert set(REQUIRED) <= set(names), set(REQUIRED) - set(names)
    # labels are stored in mpcat40 order, in natural text; every label has faces
    assert apartment.mpcat40_ids == sorted(apartment.mpcat40_ids)
    assert apartment.mesh.label_names == [natural_name(n) for n in names]
    assert "tv monitor" in apartment.mesh.label_names
    counts = np.bincount(apartment.mesh.face_labels, minlength=len(names))
    assert counts.min() > 0 and (apartment.mesh.face_labels >= 0).all()
    assert apartment.mesh.face_colors.shape == (apartment.mesh.n_faces, 3)


def test_apartment_room_types(apartment):
    kinds = {r.kind for r in apartment.rooms}
    assert {"bedroom", "living", "kitchen", "bathroom", "hallway"} <= kinds
    doors = [o for w in apartment.plan.walls for o in w.openings if o.kind == "door"]
    windows = [o for w in apartment.plan.walls for o in w.openings if o.kind == "window"]
    assert len(doors) == len(apartment.rooms) - 1  # every room opens onto the hallway
    assert len(windows) >= 5
    assert any(o.kind == "entrance" for w in apartment.plan.walls for o in w.openings)


def test_presets_and_random_layouts_build():
    for name in ("studio", "large-house"):
        sc = build_apartment(name)
        assert sc.name == name and len(sc.mpcat40_ids) >= 20
    large = build_apartment("large-house")
    assert {"fireplace", "shower", "gym_equipment"} <= set(large.mpcat40_names)
    assert large.height == PRESETS["large-house"].height == 2.8
    a, b = build_apartment("random", seed=3), build_apartment("random", seed=4)
    assert a.name == "random-3" and b.name == "random-4"
    assert a.mesh.n_faces != b.mesh.n_faces or not np.allclose(a.plan.bounds, b.plan.bounds)
    assert {"bedroom", "living", "kitchen", "bathroom", "hallway"} <= {r.kind for r in a.rooms}
    assert set(HARD) - {"tv_monitor", "shelving"} <= set(a.mpcat40_names)


def test_determinism_and_preset_ignores_seed(apartment):
    again = build_apartment("apartment", seed=123)  # presets are fixed layouts
    np.testing.assert_array_equal(again.mesh.vertices, apartment.mesh.vertices)
    np.testing.assert_array_equal(again.mesh.face_labels, apartment.mesh.face_labels)
    r1, r2 = build_apartment("random", seed=7), build_apartment("random-7")
    np.testing.assert_array_equal(r1.mesh.vertices, r2.mesh.vertices)
    with pytest.raises(KeyError):
        build_apartment("castle")


@pytest.mark.parametrize("name", ["apartment", "studio", "large-house", "random-5"])
def test_furniture_inside_rooms_and_not_overlapping(name):
    sc = build_apartment(name)
    by_room = {r.name: r for r in sc.rooms}
    for it in sc.items:
        r = by_room[it.room]
        assert np.all(it.lo[:2] >= r.lo - 1e-6) and np.all(it.hi[:2] <= r.hi + 1e-6), it
        assert it.lo[2] >= -1e-9 and it.hi[2] <= sc.height + 1e-9, it
    for a, b in itertools.combinations(sc.items, 2):
        overlap = np.all(a.lo < b.hi - 1e-6) and np.all(b.lo < a.hi - 1e-6)
        assert not overlap, (a, b)
    # the whole room interior is clear of walls: walls only live on the centre lines
    for w in sc.plan.walls:
        for r in sc.rooms:
            lo = np.array([w.lo, w.line - WALL_T / 2]) if w.along == 0 else np.array(
                [w.line - WALL_T / 2, w.lo])
            hi = np.array([w.hi, w.line + WALL_T / 2]) if w.along == 0 else np.array(
                [w.line + WALL_T / 2, w.hi])
            inner = np.all(lo < r.hi - 1e-6) and np.all(r.lo < hi - 1e-6)
            assert not inner, (w, r.name)


def test_furniture_geometry_stays_in_its_rooms(apartment):
    """Every non-structural triangle lies inside some room's interior box."""
    m = apartment.mesh
    structural = {m.label_names.index(n) for n in ("wall", "floor", "ceiling", "window")}
    tri = m.vertices[m.faces[~np.isin(m.face_labels, list(structural))]]
    inside = np.zeros(len(tri), bool)
    for r in apartment.rooms:
        ok = np.all((tri[:, :, :2] >= r.lo - 0.005) & (tri[:, :, :2] <= r.hi + 0.005), axis=(1, 2))
        inside |= ok
    # door leaves and thresholds sit in the wall openings: allow those only
    door = m.label_names.index("door")
    lab = m.face_labels[~np.isin(m.face_labels, list(structural))]
    assert inside[lab != door].all()


def test_box_and_cylinder_primitives_are_closed_and_outward():
    v, f = box_triangles([0, 0, 0], [1, 2, 3])
    assert f.shape == (12, 3)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = np.einsum("ij,ij->i", n, tri.mean(1) - [0.5, 1, 1.5])
    assert (outward > 0).all()
    area = 0.5 * np.linalg.norm(n, axis=1).sum()
    assert area == pytest.approx(2 * (1 * 2 + 2 * 3 + 1 * 3))
    v, f = box_triangles([0, 0, 0], [1, 1, 1], skip=["-z", "+x"])
    assert f.shape == (8, 3)
    v, f = cylinder_triangles([0, 0], 0.5, 0.0, 2.0, sections=64)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    c = tri.mean(1) - [0, 0, 1.0]
    assert (np.einsum("ij,ij->i", n, c) > 0).all()
    area = 0.5 * np.linalg.norm(n, axis=1).sum()
    assert area == pytest.approx(2 * np.pi * 0.5 * 2 + 2 * np.pi * 0.25, rel=0.01)
