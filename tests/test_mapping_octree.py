"""The sparse octree: exact keys and lookups, shared corners, trilinear interpolation,
incremental growth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lilmaps_cli.config import OctreeConfig
from lilmaps_cli.errors import LilmapsError
from lilmaps_cli.keys import key_offset, pack_keys, unpack_keys
from lilmaps_cli.mapping.octree import KeyIndex, SparseOctree

KEY_OFFSET = key_offset(3)


def test_keys_round_trip_and_range():
    coords = np.array([[0, 0, 0], [-1, 2, -3], [KEY_OFFSET - 1, -KEY_OFFSET, 7],
                       [123456, -654321, 999999]], np.int64)
    keys = pack_keys(coords)
    assert keys.dtype == np.int64
    assert len(np.unique(keys)) == len(keys)
    np.testing.assert_array_equal(unpack_keys(keys), coords)
    with pytest.raises(LilmapsError):
        pack_keys(np.array([[KEY_OFFSET, 0, 0]]))
    # +-52 km at the 5 cm leaf, as the range promises
    assert KEY_OFFSET * 0.05 > 50_000


def test_key_index_add_and_lookup():
    idx = KeyIndex()
    ids, new = idx.add(np.array([50, 10, 50, 30]))
    np.testing.assert_array_equal(new, [0, 1, 2])  # 10, 30, 50 in ascending order
    np.testing.assert_array_equal(ids, [2, 0, 2, 1])
    ids2, new2 = idx.add(np.array([30, 20, 60]))
    np.testing.assert_array_equal(new2, [3, 4])
    np.testing.assert_array_equal(ids2, [1, 3, 4])
    np.testing.assert_array_equal(idx.lookup(np.array([10, 20, 30, 40, 50, 60, 70])),
                                  [0, 3, 1, -1, 2, 4, -1])
    again = KeyIndex.from_keys(idx.keys)
    np.testing.assert_array_equal(again.lookup(np.array([60, 10, 40])), [4, 0, -1])


def test_lookups_exact_against_brute_force():
    rng = np.random.default_rng(0)
    cfg = OctreeConfig(levels=(3, 4, 5), leaf_size=0.25)  # 0.25 m: exact binary boundaries
    tree = SparseOctree(cfg, feature_size=4)
    mapped = rng.uniform(-3, 3, (400, 3)).astype(np.float32)
    # points exactly on voxel boundaries belong to the voxel above them (floor)
    mapped[:20] = rng.integers(-8, 8, (20, 3)) * 0.25
    tree.allocate(mapped)
    query = np.concatenate([mapped, rng.uniform(-4, 4, (600, 3)).astype(np.float32)])
    got = tree.lookup(query)
    for li, size in enumerate(cfg.voxel_sizes()):
        vox = {tuple(v) for v in np.floor(mapped.astype(np.float64) / size).astype(int)}
        keys = unpack_keys(tree.levels[li].voxels.keys)
        assert {tuple(k) for k in keys} == vox  # exactly the voxels where points fell
        for q, g in zip(query, got[:, li], strict=True):
            c = tuple(np.floor(float(x) / size).astype(int) for x in q)
            if c in vox:
                assert g >= 0 and tuple(keys[g]) == c
            else:
                assert g == -1
    # a point exactly on a boundary lies in the voxel above it on the finest level
    fine = tree.levels[tree.fine]
    np.testing.assert_array_equal(fine.voxel_coords(np.array([[0.25, 0.5, -0.25]])),
                                  [[1, 2, -1]])
    assert (tree.inside(query) == (got[:, tree.fine] >= 0)).all()


def test_corners_are_shared_between_neighbours():
    tree = SparseOctree(OctreeConfig(levels=(1,), leaf_size=1.0), feature_size=2)
    tree.allocate(np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]], np.float32))
    lv = tree.levels[0]
    assert len(lv.voxels) == 2 and len(lv.corners) == 12  # 16 corners, 4 shared
    a, b = lv.voxel_corners.data[lv.lookup(np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]]))]
    # corners with dx = 1 of voxel a are those with dx = 0 of voxel b (c = 4 dx + 2 dy + dz)
    np.testing.assert_array_equal(a[4:], b[:4])
    assert len(set(a) | set(b)) == 12


def test_trilinear_interpolation_reproduces_a_linear_field():
    rng = np.random.default_rng(1)
    cfg = OctreeConfig(levels=(4, 5), leaf_size=0.1)
    tree = SparseOctree(cfg, feature_size=3)
    pts = rng.uniform(-1, 1, (500, 3)).astype(np.float32)
    tree.allocate(pts)
    mats = [rng.normal(size=(3, 3)) for _ in cfg.levels]
    offs = [rng.normal(size=3) for _ in cfg.levels]
    for lv, a, b in zip(tree.levels, mats, offs, strict=True):
        pos = unpack_keys(lv.corners.keys) * lv.voxel_size  # corner positions
        lv.features.data[:] = torch.from_numpy((pos @ a.T + b).astype(np.float32))
    enc = tree.encode(pts).numpy()
    expect = sum(pts.astype(np.float64) @ a.T + b for a, b in zip(mats, offs, strict=True))
    np.testing.assert_allclose(enc, expect, atol=1e-4)
    _, w = tree.interpolation(pts)
    np.testing.assert_allclose(w.sum(axis=2), 1.0, atol=1e-6)


def test_a_level_without_a_voxel_contributes_zero():
    tree = SparseOctree(OctreeConfig(levels=(1, 2), leaf_size=0.5), feature_size=2)
    coarse = tree.levels[tree.coarse]
    coarse.add_voxel_coords(np.array([[0, 0, 0]]))  # only the coarse voxel exists
    coarse.features.data[:] = 1.0
    p = np.array([[0.3, 0.2, 0.9], [5.0, 5.0, 5.0]], np.float32)
    rows, w = tree.interpolation(p)
    assert (rows[0, tree.fine] == -1).all() and (w[0, tree.fine] == 0).all()
    np.testing.assert_allclose(tree.encode(p).numpy(), [[1.0, 1.0], [0.0, 0.0]], atol=1e-6)
    assert not tree.inside(p).any()


def test_incremental_insertion_keeps_old_features_and_indices():
    rng = np.random.default_rng(2)
    tree = SparseOctree(OctreeConfig(), feature_size=16, f_size=8)
    first = rng.uniform(0, 1, (300, 3)).astype(np.float32)
    tree.allocate(first, torch.zeros(8))
    for lv in tree.levels:
        lv.features.data[:] = torch.randn(len(lv.features), 16)
    tree.fvectors.data[:] = torch.randn(len(tree.fvectors), 8)
    before = [(lv.voxels.keys.copy(), lv.corners.keys.copy(), lv.features.data.clone(),
               lv.voxel_corners.data.copy()) for lv in tree.levels]
    f_before = tree.fvectors.data.clone()
    idx_before = tree.lookup(first)
    enc_before = tree.encode(first)
    second = np.concatenate([first[:100], rng.uniform(0.5, 3, (3000, 3)).astype(np.float32)])
    idx_second, new = tree.allocate(second, torch.full((8,), 7.0))
    np.testing.assert_array_equal(idx_second, tree.lookup(second))
    for lv, (vk, ck, feats, vc), nv in zip(tree.levels, before, new, strict=True):
        assert len(nv) > 0 and nv.min() == len(vk)  # appended after the old voxels
        np.testing.assert_array_equal(lv.voxels.keys[: len(vk)], vk)
        np.testing.assert_array_equal(lv.corners.keys[: len(ck)], ck)
        np.testing.assert_array_equal(lv.voxel_corners.data[: len(vc)], vc)
        assert torch.equal(lv.features.data[: len(feats)], feats)
        assert (lv.features.data[len(feats):] == 0).all()  # new corners start at zero
    assert torch.equal(tree.fvectors.data[: len(f_before)], f_before)
    assert (tree.fvectors.data[len(f_before):] == 7.0).all()
    np.testing.assert_array_equal(tree.lookup(first), idx_before)
    assert torch.allclose(tree.encode(first), enc_before, atol=1e-6)
    assert len(tree.fvectors) == len(tree.levels[tree.coarse].voxels)


def test_voxel_sizes_follow_levels():
    tree = SparseOctree(OctreeConfig(levels=(8, 9, 10), leaf_size=0.05), feature_size=16)
    assert [lv.voxel_size for lv in tree.levels] == pytest.approx([0.2, 0.1, 0.05])
    assert tree.coarse == 0 and tree.fine == 2
    with pytest.raises(LilmapsError):
        SparseOctree(OctreeConfig(levels=(8, 8)), feature_size=16)
