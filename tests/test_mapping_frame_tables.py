"""A frame's tables (:func:`.mapping.frame.frame_tables`): the map rows its sample touches,
numbered in the order the sample first touches them, so that the rows eq. (1)'s batches
have touched so far are a prefix of each table (:func:`.mapping.frame.touched_rows`), the
rows Adam steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lilmaps_cli.config import MappingConfig
from lilmaps_cli.mapping import frame
from lilmaps_cli.mapping.mapfile import MapState


@pytest.fixture(scope="module")
def sample():
    """A map holding two clouds of points, and a frame's sample of 700 of them."""
    state = MapState.new(MappingConfig(device="cpu"), 24, "cpu")
    rng = np.random.default_rng(0)
    tree = state.octree
    g = torch.Generator().manual_seed(0)
    clouds = [rng.uniform((0, 0, 0), (2.0, 1.5, 1.0), (2000, 3)),
              rng.uniform((1.0, 1.0, 0.5), (1.6, 1.4, 0.9), (500, 3))]
    for pts in clouds:
        tree.allocate(pts.astype(np.float32), frame.initial_f(state))
    for lv in tree.levels:  # distinct features, so a wrong row shows
        lv.features.data.copy_(torch.randn(lv.features.data.shape, generator=g))
    tree.fvectors.data.copy_(torch.randn(tree.fvectors.data.shape, generator=g))
    points = np.concatenate(clouds).astype(np.float32)[rng.permutation(2500)[:700]]
    vidx, _ = tree.allocate(points, frame.initial_f(state))  # nothing new: the indices
    return state, points, vidx


def _first_touch(index: np.ndarray, n_rows: int) -> np.ndarray:
    """The first sample row whose entries (S, k) hold each row, by brute force."""
    first = np.full(n_rows, len(index), np.int64)
    for s, row in enumerate(index):
        for j in row:
            first[j] = min(first[j], s)
    return first


def test_tables_hold_the_touched_map_rows_numbered_by_first_touch(sample):
    state, points, vidx = sample
    tree = state.octree
    t = frame.frame_tables(state, points, vidx)
    local = t.local.numpy()
    ok = np.repeat(vidx >= 0, 8, axis=1)  # the entries of levels with a voxel
    first = _first_touch(np.where(ok, local, 0), len(t.corners))
    assert np.array_equal(t.corner_first, first)
    assert np.all(np.diff(t.corner_first) >= 0) and t.corner_first[-1] < len(points)
    f_first = _first_touch(t.f_local.numpy()[:, None], len(t.fvectors))
    assert np.array_equal(t.f_first, f_first) and np.all(np.diff(t.f_first) >= 0)
    # each table row is the map row it names, and the entries point at the right corners
    for lv, rows, here in zip(tree.levels, t.corner_rows, t.corner_local, strict=True):
        assert torch.equal(t.corners[torch.from_numpy(here)],
                           lv.features.data[torch.from_numpy(rows)])
    assert sorted(np.concatenate(t.corner_local).tolist()) == list(range(len(t.corners)))
    assert torch.equal(t.fvectors, tree.fvectors.data[torch.from_numpy(t.f_rows)])
    for li, lv in enumerate(tree.levels):
        want = lv.voxel_corners.data[vidx[:, li]]  # (S, 8) map rows of each point's corners
        here = local[:, li * 8:(li + 1) * 8]
        inverse = np.empty(len(t.corners), np.int64)
        inverse[np.concatenate(t.corner_local)] = np.concatenate(
            [np.full(len(u), k) for k, u in enumerate(t.corner_rows)])
        assert np.all(inverse[here] == li)
        map_row = np.empty(len(t.corners), np.int64)
        map_row[t.corner_local[li]] = t.corner_rows[li]
        assert np.array_equal(map_row[here], want)
    assert np.array_equal(t.f_rows[t.f_local.numpy()], vidx[:, tree.coarse])


@pytest.mark.parametrize(("batch", "iters"), [(100, 7), (96, 12), (700, 3)])
def test_touched_rows_cover_every_batch_so_far(sample, batch, iters):
    """Every row an iteration's batch touches lies in its prefix (also when the batches
    wrap around the sample), and the prefix is no longer than the rows touched so far."""
    state, points, vidx = sample
    t = frame.frame_tables(state, points, vidx)
    n = len(points)
    rows = frame.touched_rows(t.corner_first, len(t.corners), batch, n, iters)
    f_rows = frame.touched_rows(t.f_first, len(t.fvectors), batch, n, iters)
    seen_c, seen_f = set(), set()
    for it in range(iters):
        batch_rows = np.arange(it * batch, it * batch + batch) % n
        touched = t.local.numpy()[batch_rows][np.repeat(vidx[batch_rows] >= 0, 8, axis=1)]
        seen_c |= set(touched.tolist())
        seen_f |= set(t.f_local.numpy()[batch_rows].tolist())
        assert max(seen_c) < rows[it] and rows[it] == len(seen_c) == max(seen_c) + 1
        assert max(seen_f) < f_rows[it] and f_rows[it] == len(seen_f)
    assert frame.touched_rows(None, 9, batch, n, 2) == [9, 9]
