"""Simulated semantic errors: edge errors (only boundary pixels, the right fraction,
background labels) and whole-segment confusions (whole segments, surrounding labels, more
often far away)."""

from __future__ import annotations

import numpy as np
import pytest

from lilmaps_cli.scenes.semnoise import (
    SegmentConfusion,
    add_semantic_noise,
    boundary_mask,
    confuse_segments,
    segment_probabilities,
    simulate_semantic_errors,
)
from lilmaps_cli.segments import label_segments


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


# -- whole-segment confusions ---------------------------------------------------------------

ALWAYS = SegmentConfusion(rate=1.0, max_probability=1.0, large_factor=1.0, border_factor=1.0,
                          small_factor=1.0, min_distance_factor=1.0, max_distance_factor=1.0)


def test_segments_split_one_label_into_connected_parts():
    sem = np.zeros((6, 8), np.int32)
    sem[1:3, 1:3] = 1
    sem[4:6, 5:8] = 1  # a second, separate region of label 1
    sem[0, 7] = -1
    seg, labels = label_segments(sem, connectivity=8)
    assert sorted(labels.tolist()) == [0, 1, 1]
    assert seg[0, 7] == -1
    assert seg[1, 1] != seg[4, 5] and labels[seg[1, 1]] == labels[seg[4, 5]] == 1
    assert len(np.unique(seg[sem == 0])) == 1
    diagonal = np.array([[1, 0], [0, 1]], np.int32)  # two pixels touching at a corner
    assert len(label_segments(diagonal, connectivity=8)[1]) == 2  # label 0 and label 1
    assert len(label_segments(diagonal, connectivity=4)[1]) == 4


def test_segment_probabilities_by_hand():
    m = SegmentConfusion(rate=0.2, reference_depth=2.0, border_factor=1.5, small_fraction=0.01,
                         small_factor=2.0, large_fraction=0.5, large_factor=0.25,
                         max_probability=0.9)
    p = segment_probabilities(area=np.array([500, 500, 5, 800, 500]),
                              depth=np.array([2.0, 8.0, 2.0, 2.0, 2.0]),
                              on_border=np.array([False, False, False, False, True]),
                              image_pixels=1000, model=m)
    # x1; distance factor capped at 2; small x2; large x0.25; border x1.5
    np.testing.assert_allclose(p, [0.2, 0.4, 0.4, 0.05, 0.3])
    assert segment_probabilities(np.array([5]), np.array([100.0]), np.array([True]), 1000,
                                 SegmentConfusion(rate=1.0)).item() == 0.8  # the cap


def test_zero_rate_is_identity_and_rates_are_checked():
    sem, depth = square_scene()
    out = confuse_segments(sem, depth, 0, 0, SegmentConfusion(rate=0.0))
    np.testing.assert_array_equal(out, sem)
    with pytest.raises(ValueError):
        confuse_segments(sem, depth, 0, 0, SegmentConfusion(rate=-1.0))


def test_a_confused_segment_changes_whole_and_takes_its_surrounding_label():
    sem, depth = square_scene()
    sem[60:70, 10:20] = 3  # a "picture" on the background wall, not touching anything else
    model = SegmentConfusion(**{**ALWAYS.__dict__, "surround_probability": 1.0})
    out = confuse_segments(sem, depth, seed=0, frame=0, model=model)
    assert (out[60:70, 10:20] == 0).all()  # the picture reads as the wall around it
    assert (out[40:80, 50:90] == 0).all()  # so does the square
    seg, _ = label_segments(sem, connectivity=8)
    for s in np.unique(seg[seg >= 0]):
        assert len(np.unique(out[seg == s])) == 1  # segments change whole, never in part
    assert (out[0:5, 0:5] == -1).all() and (out >= 0).sum() == (sem >= 0).sum()


def test_other_labels_of_the_view_when_not_the_surrounding_one():
    sem, depth = square_scene()
    model = SegmentConfusion(**{**ALWAYS.__dict__, "surround_probability": 0.0})
    outs = [confuse_segments(sem, depth, seed=0, frame=k, model=model) for k in range(20)]
    square = np.array([o[60, 70] for o in outs])
    assert set(square.tolist()) == {0, 2}  # any other label in view, never its own
    assert all(set(np.unique(o).tolist()) <= {-1, 0, 1, 2} for o in outs)


def test_far_segments_are_confused_more_often_and_views_disagree():
    sem = np.zeros((60, 80), np.int32)
    depth = np.full((60, 80), 4.0, np.float32)
    sem[10:20, 10:20], depth[10:20, 10:20] = 1, 0.75  # near: distance factor 0.25
    sem[30:40, 50:60], depth[30:40, 50:60] = 2, 6.0  # far: distance factor 2
    model = SegmentConfusion(rate=0.2, max_probability=1.0)
    outs = [confuse_segments(sem, depth, seed=5, frame=k, model=model) for k in range(400)]
    near = np.mean([o[15, 15] != 1 for o in outs])
    far = np.mean([o[35, 55] != 2 for o in outs])
    assert near == pytest.approx(0.2 * 0.25, abs=0.03)
    assert far == pytest.approx(0.2 * 2.0, abs=0.07)
    a, b = confuse_segments(sem, depth, 1, 2, model), confuse_segments(sem, depth, 1, 2, model)
    np.testing.assert_array_equal(a, b)  # deterministic per (seed, frame)


def test_simulated_errors_combine_segments_and_edges():
    sem, depth = square_scene()
    edges = simulate_semantic_errors(sem, depth, edge_fraction=0.5, segment_rate=0.0,
                                     seed=0, frame=0)
    np.testing.assert_array_equal(edges, add_semantic_noise(sem, depth, 0.5, 0, 0))
    none = simulate_semantic_errors(sem, depth, edge_fraction=0.0, segment_rate=0.0,
                                    seed=0, frame=0)
    np.testing.assert_array_equal(none, sem)


def test_default_model_on_the_apartment_views():
    """The default model's error level on real rendered views (docs/commands.md reports it): a few
    percent of the labelled pixels, some views untouched, no view mostly wrong on average."""
    from lilmaps_cli.config import PrepareOptions
    from lilmaps_cli.datasets.synthetic import load_synthetic_source

    src = load_synthetic_source("apartment", PrepareOptions(frames=12, width=160, height=120,
                                                            sem_noise=0.0,
                                                            sem_segment_noise=0.0))
    errors = []
    for k, fr in enumerate(src.frames()):
        noisy = simulate_semantic_errors(fr.semantic, fr.depth, edge_fraction=0.1,
                                         segment_rate=SegmentConfusion().rate, seed=0, frame=k)
        errors.append((noisy != fr.semantic)[fr.semantic >= 0].mean())
    assert 0.02 < np.mean(errors) < 0.15
    assert min(errors) < 0.01 < max(errors)
