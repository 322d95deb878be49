"""Spread of an ablation number over seeds and scenes, and its 95 % confidence interval.

The statistic is the mean over scenes of each scene's mean over its seeds (every scene
weighs the same, however many seeds it has). Its interval is a percentile interval of a
stratified bootstrap, as rliable computes it: each resample draws, within every scene, as
many seeds as that scene has, with replacement, and never mixes scenes. The resample count
and the RNG seed are fixed, so the same values always give the same interval.

- ``std``: the seed-to-seed standard deviation (ddof = 1), pooled over the scenes
  (``sqrt(sum((n_s - 1) var_s) / sum(n_s - 1))``); 0 where no scene has two values.
- ``n``: the number of values (scenes x seeds).
- One value per scene: std 0 and the interval is the statistic itself (every resample is
  the same), so a table shows the value alone and a claim is judged on the point.

:func:`paired_difference` gives the same on the differences of matched (scene, seed)
pairs: the noise the two compared runs share cancels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

RESAMPLES = 2000
CONFIDENCE = 0.95
BOOTSTRAP_SEED = 0


@dataclass(frozen=True)
class Spread:
    """A statistic over seeds (and scenes): its value, std, count and interval."""

    mean: float
    std: float
    n: int
    ci_low: float
    ci_high: float
    scenes: int = 1


def _clean(values_by_scene: Mapping[str, Sequence[float]]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for scene, values in values_by_scene.items():
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if not np.isfinite(v).all():
            raise ValueError(f"scene {scene!r}: a value is NaN or infinite")
        if v.size:
            out[str(scene)] = v
    if not out:
        raise ValueError("no values to summarise")
    return out


def bootstrap_statistics(values_by_scene: Mapping[str, Sequence[float]], *,
                         resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """The statistic (mean over scenes of the per-scene mean) of ``resamples`` stratified
    resamples: seeds drawn with replacement within each scene, in the mapping's order."""
    scenes = _clean(values_by_scene)
    rng = np.random.default_rng(seed)
    total = np.zeros(int(resamples))
    for v in scenes.values():
        idx = rng.integers(0, v.size, size=(int(resamples), v.size))
        total += v[idx].mean(axis=1)
    return total / len(scenes)


def spread(values_by_scene: Mapping[str, Sequence[float]], *, resamples: int = RESAMPLES,
           confidence: float = CONFIDENCE, seed: int = BOOTSTRAP_SEED) -> Spread:
    """Mean over scenes of the per-scene mean over seeds, the pooled seed-to-seed std,
    the count and the stratified-bootstrap percentile interval. Raises ``ValueError`` on
    no values or a non-finite one (callers drop missing cells first)."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    scenes = _clean(values_by_scene)
    mean = float(np.mean([v.mean() for v in scenes.values()]))
    dof = sum(v.size - 1 for v in scenes.values())
    pooled = sum(float(((v - v.mean()) ** 2).sum()) for v in scenes.values())
    std = float(np.sqrt(pooled / dof)) if dof > 0 else 0.0
    n = sum(v.size for v in scenes.values())
    if all(v.size == 1 or np.all(v == v[0]) for v in scenes.values()):
        low = high = mean  # every resample is the statistic itself
    else:
        stats = bootstrap_statistics(scenes, resamples=resamples, seed=seed)
        tail = 100 * (1 - confidence) / 2
        low, high = (float(x) for x in np.percentile(stats, [tail, 100 - tail]))
    return Spread(mean=mean, std=std, n=n, ci_low=low, ci_high=high, scenes=len(scenes))


def paired_differences(a_by_scene: Mapping[str, Mapping[int, float]],
                       b_by_scene: Mapping[str, Mapping[int, float]]
                       ) -> dict[str, list[float]]:
    """``a - b`` per scene on the seeds both have (in seed order); scenes without a
    matched pair are left out."""
    out: dict[str, list[float]] = {}
    for scene, a in a_by_scene.items():
        b = b_by_scene.get(scene, {})
        seeds = sorted(set(a) & set(b))
        if seeds:
            out[scene] = [float(a[s]) - float(b[s]) for s in seeds]
    return out


def paired_difference(a_by_scene: Mapping[str, Mapping[int, float]],
                      b_by_scene: Mapping[str, Mapping[int, float]], **kw: float) -> Spread:
    """:func:`spread` of ``a - b`` over the matched (scene, seed) pairs (``scene -> seed
    -> value`` on both sides). Raises ``ValueError`` when no pair matches."""
    diffs = paired_differences(a_by_scene, b_by_scene)
    if not diffs:
        raise ValueError("no (scene, seed) pair is in both")
    return spread(diffs, **kw)  # type: ignore[arg-type]


def judge(diff: Spread, threshold: float = 0.0, *, strict: bool = False) -> str:
    """The verdict on the claim ``statistic > threshold`` (``strict``) or ``>=``: ``pass``
    where the whole interval lies on the claimed side, ``miss`` where it lies wholly on
    the other, else ``unresolved (n = N)``."""
    if (diff.ci_low > threshold) if strict else (diff.ci_low >= threshold):
        return "pass"
    if (diff.ci_high <= threshold) if strict else (diff.ci_high < threshold):
        return "miss"
    return f"unresolved (n = {diff.n})"
