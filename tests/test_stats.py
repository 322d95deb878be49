"""Spread over seeds and scenes (evaluation/stats.py): hand-computed bootstrap intervals,
stratification, determinism, one value, paired differences and verdicts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lilmaps_cli.evaluation.stats import (
    Spread,
    bootstrap_statistics,
    judge,
    paired_difference,
    spread,
)


def test_two_seeds_give_the_enumerable_interval() -> None:
    # resampled means of {a, b}: a, (a+b)/2, b with probabilities 1/4, 1/2, 1/4, so the
    # 2.5 % and 97.5 % percentiles are a and b
    s = spread({"apt": [0.2, 0.6]})
    assert (s.ci_low, s.ci_high) == (0.2, 0.6)
    assert s.mean == pytest.approx(0.4) and s.n == 2 and s.scenes == 1
    assert s.std == pytest.approx(math.sqrt(0.08))  # ddof = 1: (0.2^2 + 0.2^2) / 1
    stats = bootstrap_statistics({"apt": [0.2, 0.6]})
    assert set(np.round(stats, 12)) == {0.2, 0.4, 0.6}
    assert np.mean(np.isclose(stats, 0.4)) == pytest.approx(0.5, abs=0.04)


def test_three_seeds_percentiles_fall_where_the_binomial_puts_them() -> None:
    # {0, 0, 3}: the mean of three draws is k with k ~ Binomial(3, 1/3) threes:
    # P(k <= 2) = 26/27 = 0.963, so the 95th percentile is 2 and the 97.5th is 3
    assert (spread({"a": [0, 0, 3]}).ci_low, spread({"a": [0, 0, 3]}).ci_high) == (0.0, 3.0)
    s90 = spread({"a": [0, 0, 3]}, confidence=0.9)
    assert (s90.ci_low, s90.ci_high) == (0.0, 2.0)


def test_resampling_never_mixes_scenes() -> None:
    # constant within each scene: every stratified resample gives (0 + 1) / 2 exactly;
    # pooled resampling of the four values would not
    s = spread({"a": [0.0, 0.0], "b": [1.0, 1.0]})
    assert (s.mean, s.std, s.n, s.scenes, s.ci_low, s.ci_high) == (0.5, 0.0, 4, 2, 0.5, 0.5)
    # one varying scene: (mean_a + 10) / 2 with mean_a in {0, 0.5, 1}
    stats = bootstrap_statistics({"a": [0.0, 1.0], "b": [10.0, 10.0]})
    assert set(np.round(stats, 12)) == {5.0, 5.25, 5.5}
    t = spread({"a": [0.0, 1.0], "b": [10.0, 10.0]})
    assert (t.ci_low, t.ci_high) == (5.0, 5.5)
    # the statistic averages per-scene means: 3 seeds in a, 1 in b weigh the same
    u = spread({"a": [1.0, 2.0, 3.0], "b": [10.0]})
    assert u.mean == 6.0 and u.std == 1.0 and u.n == 4  # pooled: (1 + 0 + 1) / 2


def test_the_same_values_give_the_same_interval() -> None:
    values = {"a": [0.91, 0.95, 0.93, 0.97], "b": [0.88, 0.9, 0.86]}
    assert spread(values) == spread({k: list(v) for k, v in values.items()})
    assert spread(values) != spread(values, seed=1)  # the seed is what fixes it


def test_one_value_has_no_spread_and_no_nan() -> None:
    s = spread({"apt": [0.8]})
    assert s == Spread(mean=0.8, std=0.0, n=1, ci_low=0.8, ci_high=0.8, scenes=1)
    assert spread({"a": [0.8], "b": [0.6]}) == Spread(0.7, 0.0, 2, 0.7, 0.7, 2)
    with pytest.raises(ValueError, match="no values"):
        spread({"apt": []})
    with pytest.raises(ValueError, match="NaN"):
        spread({"apt": [0.5, float("nan")]})


def test_paired_difference_matches_scene_and_seed() -> None:
    a = {"x": {0: 0.90, 1: 0.80, 2: 0.70}, "y": {0: 0.5}}
    b = {"x": {0: 0.85, 1: 0.75, 2: 0.65, 3: 0.1}, "z": {0: 0.0}}
    d = paired_difference(a, b)
    # seed 3 and scenes y, z have no partner; the shared noise cancels: +0.05 every seed
    assert d.n == 3 and d.scenes == 1
    assert d.mean == pytest.approx(0.05) and d.std == pytest.approx(0.0, abs=1e-12)
    assert d.ci_low == pytest.approx(0.05) and d.ci_high == pytest.approx(0.05)
    with pytest.raises(ValueError, match="no \\(scene, seed\\) pair"):
        paired_difference({"x": {0: 1.0}}, {"x": {1: 1.0}})


def test_verdicts() -> None:
    clear = Spread(0.02, 0.01, 3, 0.01, 0.03)
    miss = Spread(-0.02, 0.01, 3, -0.03, -0.01)
    straddle = Spread(0.001, 0.01, 3, -0.01, 0.012)
    assert judge(clear) == "pass" and judge(miss) == "miss"
    assert judge(straddle) == "unresolved (n = 3)"
    tie = Spread(0.0, 0.0, 1, 0.0, 0.0)
    assert judge(tie) == "pass" and judge(tie, strict=True) == "miss"
    assert judge(clear, 0.04) == "miss" and judge(clear, 0.015) == "unresolved (n = 3)"
