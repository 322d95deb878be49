"""Simulated semantic errors: only boundary pixels, the right fraction, background labels."""

from __future__ import annotations

import numpy as np
import pytest

from lilmaps_cli.scenes.semnoise import add_semantic_noise, boundary_mask


def square_scene(h: int = 120, w: int = 160) -> tuple[np.ndarray, np.ndarray]:
    """Background label 0 at 3 m, a square of label 1 at 1 m, a same-depth stripe of label 2."""
    sem = np.zeros((h, w), np.int32)
    depth = np.full((h, w), 3.0, np.float32)
    sem[40:80, 50:90] = 1
    depth[40:80, 50:90] = 1.0
    sem[:, 130:] = 2
    sem[0:5, 0:5] = -1  # a miss
    depth[0:5, 0:5] = 0.0
    return sem, depth


def test_zero_fraction_is_identity():
    sem, depth = square_scene()
    out = add_semantic_noise(sem, depth, 0.0, seed=0, frame=0)
    np.testing.assert_array_equal(out, sem)
    assert out is not sem


def test_boundary_mask_by_hand():
    sem = np.zeros((5, 6), np.int32)
    sem[:, 3:] = 1
    m = boundary_mask(sem, radius=1)
    expected = np.zeros((5, 6), bool)
    expected[:, 2:4] = True
    np.testing.assert_array_equal(m, expected)
    assert boundary_mask(sem, radius=2)[:, 1:5].all() and not boundary_mask(sem, 2)[:, 0].any()


@pytest.mark.parametrize("fraction", [0.1, 0.5, 1.0])
def test_only_boundary_pixels_change_at_the_right_rate(fraction):
    sem, depth = square_scene()
    out = add_semantic_noise(sem, depth, fraction, seed=3, frame=7, radius=1)
    changed = out != sem
    boundary = boundary_mask(sem, radius=1)
    assert not (changed & ~boundary).any()
    assert changed.sum() / boundary.sum() == pytest.approx(fraction, abs=0.05)
    assert (out[0:5, 0:5] == -1).all()  # misses stay misses, no -1 is spread
    assert (out >= 0).sum() == (sem >= 0).sum()


def test_depth_jumps_take_the_background_label():
    sem, depth = square_scene()
    out = add_semantic_noise(sem, depth, 1.0, seed=0, frame=0, radius=1)
    edge_of_square = boundary_mask(sem, 1) & (sem == 1)
    assert (out[edge_of_square] == 0).all()  # the foreground edge bleeds into the background
    # a same-depth boundary takes the neighbour across it
    stripe_edge = boundary_mask(sem, 1) & (sem == 2)
    assert (out[stripe_edge] == 0).all()


def test_deterministic_per_seed_and_frame():
    sem, depth = square_scene()
    a = add_semantic_noise(sem, depth, 0.3, seed=1, frame=2)
    b = add_semantic_noise(sem, depth, 0.3, seed=1, frame=2)
    c = add_semantic_noise(sem, depth, 0.3, seed=1, frame=3)
    d = add_semantic_noise(sem, depth, 0.3, seed=2, frame=2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c) and not np.array_equal(a, d)
    with pytest.raises(ValueError):
        add_semantic_noise(sem, depth, 1.5, seed=0, frame=0)
