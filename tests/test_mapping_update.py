"""Measurement update rules (Section 3.3) against hand-computed values."""

from __future__ import annotations

import pytest
import torch

from lilmaps_cli.mapping.update import ema_alpha, ema_printed_alpha, update_targets


def t(*rows):
    return torch.tensor(rows, dtype=torch.float64)


MEAS = t([1.0, 0.0], [1.0, 0.0], [1.0, 0.0])
# predictions at cos 0.6, 0 and -1 to the measurement; the first is not unit length
PRED = t([3.0, 4.0], [0.0, 1.0], [-1.0, 0.0])
SEEN = torch.tensor([2, 2, 2])  # observed before: n counts this observation


def test_ema_alpha_is_high_when_measurement_disagrees():
    # d = 1 - cos = 0.4, 1, 2 -> alpha = d / (0.5 + d)
    torch.testing.assert_close(ema_alpha(MEAS, PRED), t(4 / 9, 2 / 3, 0.8).reshape(-1))


def test_ema_targets():
    got = update_targets("ema", MEAS, PRED, SEEN)
    expect = t([4 / 9 * 0.6 + 5 / 9, 4 / 9 * 0.8],  # 0.82222, 0.35556
               [1 / 3, 2 / 3],
               [-0.8 + 0.2, 0.0])
    torch.testing.assert_close(got, expect)


def test_ema_printed_targets_and_negative_cosine():
    # c = 0.6 -> alpha = 0.6 / 1.1 = 6/11; c = 0 -> 0; c = -1 is clamped to 0 -> alpha 0
    torch.testing.assert_close(ema_printed_alpha(MEAS, PRED), t(6 / 11, 0.0, 0.0).reshape(-1))
    got = update_targets("ema-printed", MEAS, PRED, SEEN)
    expect = t([6 / 11 * 0.6 + 5 / 11, 6 / 11 * 0.8], [1.0, 0.0], [1.0, 0.0])
    torch.testing.assert_close(got, expect)


def test_mean_targets_follow_eq_2():
    n = torch.tensor([2, 3, 4])
    got = update_targets("mean", MEAS, PRED, n)
    expect = t([0.5 * 0.6 + 0.5, 0.5 * 0.8], [1 / 3, 2 / 3 * 1.0], [-3 / 4 + 1 / 4, 0.0])
    torch.testing.assert_close(got, expect)


@pytest.mark.parametrize("rule", ["ema", "ema-printed", "mean", "none"])
def test_first_observation_takes_the_measurement(rule):
    first = torch.tensor([1, 1, 1])
    torch.testing.assert_close(update_targets(rule, MEAS, PRED, first), MEAS)
    torch.testing.assert_close(update_targets(rule, MEAS, None, first), MEAS)


def test_none_is_the_measurement_and_mixed_rows():
    torch.testing.assert_close(update_targets("none", MEAS, PRED, SEEN), MEAS)
    mixed = update_targets("ema", MEAS, PRED, torch.tensor([1, 2, 1]))
    torch.testing.assert_close(mixed, t([1.0, 0.0], [1 / 3, 2 / 3], [1.0, 0.0]))
    with pytest.raises(ValueError):
        update_targets("median", MEAS, PRED, SEEN)


@pytest.mark.parametrize("rule", ["ema", "ema-printed", "mean", "none"])
def test_unit_targets_are_the_normalised_update(rule):
    """eq. (1)'s unit targets from the row sums (:func:`unit_update_targets`) equal the
    update's targets normalised, for first and later observations, a prediction opposite to
    the measurement and measurements that are not unit length."""
    from lilmaps_cli.mapping.update import unit_update_targets

    g = torch.Generator().manual_seed(0)
    meas = torch.randn(40, 7, generator=g, dtype=torch.float64) * 3.0
    pred = torch.randn(40, 7, generator=g, dtype=torch.float64)
    pred[5] = -meas[5]  # cos -1
    n_obs = torch.randint(1, 4, (40,), generator=g)
    meas_sq = (meas * meas).sum(dim=1)
    want = torch.nn.functional.normalize(update_targets(rule, meas, pred, n_obs), dim=1)
    torch.testing.assert_close(unit_update_targets(rule, meas, pred, n_obs, meas_sq), want)
    first = torch.ones(40, dtype=torch.int64)
    torch.testing.assert_close(unit_update_targets(rule, meas, pred, first, meas_sq),
                               torch.nn.functional.normalize(meas, dim=1))
    torch.testing.assert_close(unit_update_targets(rule, meas, None, n_obs, meas_sq),
                               torch.nn.functional.normalize(meas, dim=1))


@pytest.mark.parametrize("rule", ["ema", "mean", "none"])
def test_frame_targets_blockwise_equal_the_whole_update(rule):
    """eq. (1)'s targets as the mapper forms them (the prediction asked block by block for
    the rows observed before, into a reused array) equal the update of the whole sample,
    normalised: rows never observed take their measurement, the others mix it with the
    prediction; blocks and the split into seen and unseen rows change nothing."""
    from lilmaps_cli.mapping import frame

    g = torch.Generator().manual_seed(1)
    rows, dim = 2 * frame._TARGET_CHUNK + 123, 6
    palette = torch.randn(9, dim, generator=g) * 2.0
    pal_idx = torch.randint(0, 9, (rows,), generator=g)
    n_obs = torch.randint(1, 4, (rows,), generator=g)
    pred = torch.randn(rows, dim, generator=g)
    asked: list[int] = []

    def predict(r: torch.Tensor) -> torch.Tensor:
        assert bool((n_obs[r] > 1).all()), "asked for a row never observed"
        asked.append(len(r))
        return pred[r]

    out = torch.full((rows, dim), float("nan"))
    got = frame.unit_targets(rule, palette, pal_idx, n_obs, predict, out)
    meas = palette[pal_idx]
    want = torch.nn.functional.normalize(
        update_targets(rule, meas, pred * (n_obs > 1)[:, None], n_obs), dim=1)
    torch.testing.assert_close(got, want)
    assert got.data_ptr() == out.data_ptr()
    assert sum(asked) == int((n_obs > 1).sum())
    assert max(asked) == frame._TARGET_CHUNK  # one product shape for every full block
    none = frame.unit_targets(rule, palette, pal_idx, n_obs, None, torch.empty(rows, dim))
    torch.testing.assert_close(none, torch.nn.functional.normalize(meas, dim=1))
