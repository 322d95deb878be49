"""Warm start of new corners (mapping/warmstart.py): points start at the replay encoding of
the nearest known feature, the coarse level first, old corners untouched."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lilmaps_cli.config import OctreeConfig
from lilmaps_cli.mapping.adaptive import AdaptiveMemory
from lilmaps_cli.mapping.octree import SparseOctree
from lilmaps_cli.mapping.warmstart import init_new_corners, nearest_known, point_targets

CFG = OctreeConfig(levels=(8, 9, 10), leaf_size=0.05, feature_size=2)


def _allocate(tree: SparseOctree, points: np.ndarray) -> tuple[np.ndarray, list[int]]:
    first_new = [len(lv.features) for lv in tree.levels]
    vidx, _ = tree.allocate(points)
    return vidx, first_new


def test_one_point_starts_at_its_target_from_the_coarse_level():
    tree = SparseOctree(CFG, feature_size=2)
    p = np.array([[0.03, 0.07, 0.11]], np.float32)
    vidx, first_new = _allocate(tree, p)
    target = torch.tensor([[1.5, -2.0]])
    n_set = init_new_corners(tree, p, vidx, first_new, target)
    assert n_set == 24  # the 8 new corners of each level
    coarse, fine = tree.levels[tree.coarse], tree.levels[tree.fine]
    np.testing.assert_allclose(coarse.features.data.numpy(), np.tile([1.5, -2.0], (8, 1)))
    # the coarse level reaches the target alone: the finer levels have nothing left
    np.testing.assert_allclose(fine.features.data.numpy(), 0.0, atol=1e-6)
    np.testing.assert_allclose(tree.encode(p).numpy(), target.numpy(), atol=1e-6)


def test_two_targets_in_one_coarse_voxel_leave_the_difference_to_the_finer_levels():
    tree = SparseOctree(CFG, feature_size=1)
    # both points in the coarse voxel [0, 0.2)^3 and in its middle-level voxel [0, 0.1)^3,
    # in two fine voxels; each point sits at the low corner of its fine voxel
    p = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]], np.float32)
    vidx, first_new = _allocate(tree, p)
    init_new_corners(tree, p, vidx, first_new, torch.tensor([[1.0], [3.0]]))
    coarse = tree.levels[tree.coarse].features.data[:, 0].numpy()
    # coarse corner (0,0,0): weight 1 from p0 and 0.75 from p1 -> (1 + 0.75*3) / 1.75;
    # corner (1,0,0): weight 0.25 from p1 only -> 3
    rows = tree.levels[tree.coarse].voxel_corners.data[0]
    assert coarse[rows[0]] == pytest.approx((1.0 + 0.75 * 3.0) / 1.75, rel=1e-6)
    assert coarse[rows[4]] == pytest.approx(3.0, rel=1e-6)
    enc = tree.encode(p).numpy()[:, 0]
    # the middle and fine levels take up what the coarse level leaves: both end near target
    np.testing.assert_allclose(enc, [1.0, 3.0], atol=1e-5)


def test_old_corners_keep_their_values_and_count_in_the_residual():
    tree = SparseOctree(CFG, feature_size=1)
    p0 = np.array([[0.01, 0.01, 0.01]], np.float32)
    vidx, first_new = _allocate(tree, p0)
    init_new_corners(tree, p0, vidx, first_new, torch.tensor([[2.0]]))
    before = [lv.features.data.clone() for lv in tree.levels]
    # a second point in the same coarse voxel, in a new middle and fine voxel
    p1 = np.array([[0.15, 0.15, 0.15]], np.float32)
    vidx1, first_new1 = _allocate(tree, p1)
    assert first_new1[tree.coarse] == len(tree.levels[tree.coarse].features)  # no new coarse
    init_new_corners(tree, p1, vidx1, first_new1, torch.tensor([[5.0]]))
    for lv, old in zip(tree.levels, before, strict=True):
        torch.testing.assert_close(lv.features.data[: len(old)], old)
    np.testing.assert_allclose(tree.encode(p1).numpy(), [[5.0]], atol=1e-5)
    np.testing.assert_allclose(tree.encode(p0).numpy(), [[2.0]], atol=1e-5)


def test_targets_are_the_replay_encodings_of_the_nearest_known_features():
    feats = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    mem = AdaptiveMemory(feats, torch.tensor([[10.0], [20.0], [30.0]]), torch.zeros((1, 4)),
                         torch.zeros(3, dtype=torch.int64))
    palette = np.array([[0.1, 0.9, 0.0], [5.0, 1.0, 0.0], [0.0, 0.2, -1.0]], np.float32)
    np.testing.assert_array_equal(nearest_known(mem, palette), [1, 0, 1])
    t = point_targets(mem, palette, np.array([2, 0, 1, 0]))
    np.testing.assert_array_equal(t.numpy()[:, 0], [20.0, 20.0, 10.0, 20.0])


def test_touches_new_finds_every_point_whose_voxel_got_a_new_corner():
    """Only voxels allocated for the frame can have new corners (a voxel's corners come with
    it): the fast test over those voxels equals looking at every point's 8 corners, for a
    frame that sees old surface, new surface, and new voxels whose corners all existed."""
    from lilmaps_cli.mapping.warmstart import touches_new

    rng = np.random.default_rng(3)
    tree = SparseOctree(CFG, feature_size=2)
    tree.allocate(rng.random((4000, 3)).astype(np.float32) * 2.0)  # earlier frames
    first_new = [len(lv.features) for lv in tree.levels]
    first_voxel = tree.voxels_per_level()
    pts = (rng.random((3000, 3)) * 3.0).astype(np.float32)  # overlaps and extends the map
    vidx, _ = tree.allocate(pts)
    brute = np.zeros(len(pts), bool)
    for li, lv in enumerate(tree.levels):
        brute |= (lv.voxel_corners.data[vidx[:, li]] >= first_new[li]).any(axis=1)
    got = touches_new(tree, vidx, first_new, first_voxel)
    np.testing.assert_array_equal(got, brute)
    assert 0 < got.sum() < len(pts)
