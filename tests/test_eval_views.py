"""Views per voxel of the SEM input and the headroom of fusing them (evaluation/views.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lilmaps_cli.baselines.common import point_keys
from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.evaluation.views import (
    ViewStats,
    describe,
    frame_views,
    fuse_views,
    semantic_view_stats,
)


def test_frame_views_take_the_label_most_pixels_carry() -> None:
    keys = np.array([5, 5, 5, 9, 9, 7], np.int64)
    labels = np.array([2, 1, 2, 3, 0, 4], np.int64)  # voxel 9: a tie of 3 and 0
    vox, lab = frame_views(keys, labels, n_labels=5)
    assert dict(zip(vox.tolist(), lab.tolist(), strict=True)) == {5: 2, 7: 4, 9: 0}


def test_fuse_views_counts_majority_first_and_last() -> None:
    # voxel 1: views 1, 2, 1 -> majority 1; voxel 2: views 2, 1 -> a tie, the later (1)
    # wins; voxel 3: one view 0
    views = [(np.array([1, 2]), np.array([1, 2])), (np.array([1, 3]), np.array([2, 0])),
             (np.array([1, 2]), np.array([1, 1]))]
    keys, counts, majority, first, last = fuse_views(views)
    assert keys.tolist() == [1, 2, 3] and counts.tolist() == [3, 2, 1]
    assert majority.tolist() == [1, 1, 0]
    assert first.tolist() == [1, 2, 0] and last.tolist() == [1, 1, 0]
    assert all(len(a) == 0 for a in fuse_views([]))


def test_voxel_keys_are_world_aligned() -> None:
    """The views bin points with the baselines' exact cell keys (``point_keys``)."""
    pts = np.array([[0.01, 0.01, 0.01], [0.04, 0.02, 0.049], [0.06, 0.0, 0.0],
                    [-0.01, 0.0, 0.0]])
    k = point_keys(pts, 0.05, 3)
    assert k[0] == k[1] and len(set(k.tolist())) == 3
    assert point_keys(pts[2:], 0.05, 3).tolist() == k[2:].tolist()  # not relative to the set


def _wall_scene(path: Path, frame_labels: list[int]) -> Path:
    """A wall 2 m ahead, seen head-on by every frame from the same pose; frame i labels
    every pixel ``frame_labels[i]``; GT points on the wall, all 'wall' (label 0)."""
    w = h = 20
    k = np.array([[10.0, 0, 10.0], [0, 10.0, 10.0], [0, 0, 1]])
    xs, ys = np.meshgrid(np.arange(-1.9, 1.9, 0.1), np.arange(-1.9, 1.9, 0.1))
    pts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 2.0)], 1).astype(np.float32)
    header = DatasetHeader(source="test:wall", label_names=["wall", "door", "sofa"],
                           label_embeddings=np.eye(3, 4, dtype=np.float32), gt_points=pts,
                           gt_labels=np.zeros(len(pts), np.int32), intrinsics=k, width=w,
                           height=h)
    frames = [Frame(i, np.eye(4), np.full((h, w), 2.0, np.float32),
                    np.full((h, w), lab, np.int32)) for i, lab in enumerate(frame_labels)]
    write_dataset(path, header, frames)
    return path


def test_semantic_view_stats_on_a_wall_seen_three_times(tmp_path: Path) -> None:
    # right, right, wrong: the majority is right everywhere, the last view wrong
    stats = semantic_view_stats(_wall_scene(tmp_path / "w.h5", [0, 0, 1]), voxel_size=0.1)
    assert stats.frames == 3 and stats.views_median == 3 and stats.views_mean == 3
    assert stats.majority == 1.0 and stats.first == 1.0 and stats.last == 0.0
    assert stats.headroom == 1.0 and 0.5 < stats.covered <= 1.0
    # progress: one report per frame read, the last at the total
    seen: list[tuple[int, int]] = []
    semantic_view_stats(tmp_path / "w.h5", voxel_size=0.1,
                        on_progress=lambda done, total, stats: seen.append((done, total)))
    assert seen == [(1, 3), (2, 3), (3, 3)]
    # the frames a map reads: max_frames 2 leaves the wrong view out
    two = semantic_view_stats(tmp_path / "w.h5", voxel_size=0.1, max_frames=2)
    assert two.frames == 2 and two.last == 1.0 and two.headroom == 0.0
    # wrong, right: a tie goes to the later view, which is also the last: no headroom
    tie = semantic_view_stats(_wall_scene(tmp_path / "t.h5", [2, 0]), voxel_size=0.1)
    assert tie.majority == 1.0 and tie.last == 1.0 and tie.first == 0.0


def test_describe_names_the_views_and_the_headroom() -> None:
    s = ViewStats(frames=48, voxel_size=0.05, voxels=10, views_median=2.0, views_mean=2.04,
                  covered=0.84, majority=0.807, first=0.748, last=0.789)
    assert s.headroom == pytest.approx(0.018)
    text = describe(s)
    assert "5 cm voxel: median 2 (mean 2.0, 48 frames)" in text
    assert "80.7 %" in text and "78.9 %" in text and "+1.8" in text
    blind = ViewStats(frames=2, voxel_size=0.05, voxels=3, views_median=1.0, views_mean=1.0,
                      covered=0.0, majority=None, first=None, last=None)
    assert blind.headroom is None and describe(blind).endswith("no GT point lies in a viewed voxel")


def test_fusing_in_chunks_equals_fusing_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """The views are reduced to tallies every few frames: the same result as one pass."""
    import lilmaps_cli.evaluation.views as views_mod

    rng = np.random.default_rng(3)
    frames = []
    for _ in range(40):
        vox = np.unique(rng.integers(0, 50, 30))
        frames.append((vox, rng.integers(0, 4, len(vox))))
    at_once = fuse_views(frames)
    monkeypatch.setattr(views_mod, "_REDUCE_EVERY", 3)
    for a, b in zip(at_once, fuse_views(iter(frames)), strict=True):
        np.testing.assert_array_equal(a, b)
    # the majority by hand for one voxel: most votes, the tie to the later
    keys, _, majority, _, last = at_once
    k = int(keys[0])
    seen = [(t, int(lab[vox == k][0])) for t, (vox, lab) in enumerate(frames) if k in vox]
    tally = {lab: (sum(1 for _, x in seen if x == lab), max(t for t, x in seen if x == lab))
             for _, lab in seen}
    assert majority[0] == max(tally, key=lambda lab: tally[lab]) and last[0] == seen[-1][1]
