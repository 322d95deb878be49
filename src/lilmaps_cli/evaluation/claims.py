"""The paper's claims on an ablation's results, each judged against its noise.

A claim compares two rows of the tables (or one row with a level). It is judged on the
paired differences of the two rows' runs on the same scene and seed (the noise the two
runs share cancels), over every scene that has both rows: the statistic is the mean over
scenes of the per-scene mean difference, with its stratified-bootstrap 95 % interval
(:mod:`.stats`). The verdict is ``pass`` where the whole interval lies on the claimed side
of the threshold, ``miss`` where it lies wholly on the other, ``unresolved (n = N)`` where
it straddles it (N matched runs). With one run the interval is the value itself.

A claim on several metrics (or several rows) passes where every part passes and misses
where one part misses. The count-like claims (the tau sweep's shape, the map size ratio)
are exact on every run: they pass only where every (scene, seed) run passes. A metric a
run lacks (NaN) misses its claim.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from .grid import Grid
from .runs import CellResult
from .stats import judge, paired_differences, spread
from .views import ViewStats, describe

COMPARABLE_ACCURACY = 0.05  # "comparable accuracy": within 5 points of Fusion3D's
GT_ACCURACY = 0.95  # LiLMaps_GT's accuracy (the paper: 95-98)
UPDATE_GAIN = 0.04  # the measurement update's gain in A on SEM (the paper: +4 to +7)
SIZE_RATIO = 10.0  # the LiLMaps map is at least this many times smaller than Fusion3D's
_KEYS = (("accuracy", "A"), ("mean_recall", "mR"), ("mean_precision", "mP"), ("miou", "mIoU"))
_A_MIOU = (_KEYS[0], _KEYS[3])  # the decoder claims' two metrics

#: scene -> seed -> value
BySeed = dict[str, dict[int, float]]


@dataclass
class Check:
    """One claim: its verdict, the numbers it was judged on, and the matched runs."""

    name: str
    verdict: str  # "pass" | "miss" | "unresolved (n = N)"
    detail: str  # per part: the compared means, their mean difference and its interval
    n: int = 1  # matched (scene, seed) runs

    @property
    def passed(self) -> bool:
        return self.verdict == "pass"


@dataclass
class _Part:
    text: str
    verdict: str
    n: int


def _combine(parts: list[_Part]) -> tuple[str, int]:
    n = max(p.n for p in parts)
    if all(p.verdict == "pass" for p in parts):
        return "pass", n
    if any(p.verdict == "miss" for p in parts):
        return "miss", n
    return f"unresolved (n = {n})", n


def _check(name: str, parts: list[_Part], sep: str = ", ", tail: str = "") -> Check:
    verdict, n = _combine(parts)
    return Check(name, verdict, sep.join(p.text for p in parts) + tail, n)


def _num(x: float, decimals: int, sign: bool = False) -> str:
    return f"{100 * x:{'+' if sign else ''}.{decimals}f}"


def _mean_text(values: BySeed, decimals: int) -> str:
    flat = [v for per in values.values() for v in per.values()]
    if not flat or not np.isfinite(flat).all():
        return "nan"
    return _num(spread({s: list(per.values()) for s, per in values.items()}).mean, decimals)


def _matched(a: BySeed, b: BySeed) -> tuple[BySeed, BySeed]:
    """Both sides restricted to the (scene, seed) runs they share."""
    keep = {s: sorted(set(a[s]) & set(b.get(s, {}))) for s in a}
    return ({s: {k: a[s][k] for k in ks} for s, ks in keep.items() if ks},
            {s: {k: b[s][k] for k in ks} for s, ks in keep.items() if ks})


def compare(name: str, a: BySeed, b: BySeed | None, threshold: float = 0.0, *,
            strict: bool = False, decimals: int = 1) -> _Part:
    """One part of a claim: ``a - b > threshold`` (``strict``) or ``>=`` on the paired
    differences; ``b`` None: ``a >= threshold`` itself."""
    if b is not None:
        a, b = _matched(a, b)
        diffs = paired_differences(a, b)
        head = f"{name} {_mean_text(a, decimals)} vs {_mean_text(b, decimals)}: "
    else:
        diffs = {s: [per[k] for k in sorted(per)] for s, per in a.items() if per}
        head = f"{name} "
    n = sum(len(v) for v in diffs.values())
    flat = [v for vs in diffs.values() for v in vs]
    if not flat or not np.isfinite(flat).all():
        return _Part(head + "nan", "miss", n)
    d = spread(diffs)
    signed = b is not None
    text = head + _num(d.mean, decimals, signed)
    if d.n > 1:
        text += (f" [{_num(d.ci_low, decimals, signed)}, "
                 f"{_num(d.ci_high, decimals, signed)}]")
    return _Part(text, judge(d, threshold, strict=strict), n)


def _runs_by_label(grid: Grid, results: Mapping[str, CellResult]
                   ) -> dict[str, dict[str, dict[int, CellResult]]]:
    """label -> scene -> seed -> the evaluated run of that quality/decoders row."""
    out: dict[str, dict[str, dict[int, CellResult]]] = {}
    for r in grid.rows:
        if r.table in ("quality", "decoders") and r.cell_id in results \
                and results[r.cell_id].metrics:
            out.setdefault(r.label, {}).setdefault(r.scene, {}).setdefault(
                r.seed, results[r.cell_id])
    return out


def expected_checks(grid: Grid, results: Mapping[str, CellResult],
                    views: Mapping[str, ViewStats] | None = None) -> list[Check]:
    """The paper's claims, over every scene and seed of the grid:

    - LiLMaps_GT accuracy >= 95 %;
    - the measurement update: LiLMaps_SEM >= LiLMaps*_SEM + 4 A, and better in mIoU;
    - LiLMaps beats VLMaps2D on A, mR, mP and mIoU, for every input;
    - the adaptive decoder >= every decoder pretrained on another vocabulary (A and mIoU);
    - the full decoder >= the simple one at the same settings (LiLMaps_GT against
      LiLMaps^simple_Adaptive, both GT input and the ema update: A and mIoU);
    - the tau sweep's shape: stored features never grow with tau, and GT input stores at
      most its classes (on every run);
    - the LiLMaps map needs >= 10x fewer bytes than Fusion3D's (on every run) at comparable
      accuracy (at most 5 points lower; on the common support where it was computed, else
      plain A).

    Claims whose rows have no finished run are left out. With ``views`` (per scene,
    :mod:`.views`) the update's claim also says how many views a voxel has."""
    runs = _runs_by_label(grid, results)

    def m(label: str, key: str) -> BySeed:
        return {sc: {seed: float((res.metrics or {}).get(key, float("nan")))
                     for seed, res in per.items()} for sc, per in runs.get(label, {}).items()}

    checks: list[Check] = []
    if "LiLMaps_GT" in runs:
        checks.append(_check(f"LiLMaps_GT accuracy >= {100 * GT_ACCURACY:.0f} %",
                             [compare("A", m("LiLMaps_GT", "accuracy"), None, GT_ACCURACY)]))
    if "LiLMaps_SEM" in runs and "LiLMaps*_SEM" in runs:
        seen = [s for s in runs["LiLMaps_SEM"] if views and s in views]
        tail = ""
        if views and seen:
            tail = "; SEM " + ("; ".join(f"{s}: {describe(views[s])}" for s in seen)
                               if len(grid.scenes) > 1 else describe(views[seen[0]]))
        checks.append(_check(
            f"measurement update >= +{100 * UPDATE_GAIN:.0f} A on SEM "
            "(LiLMaps_SEM vs LiLMaps*_SEM)",
            [compare("A", m("LiLMaps_SEM", "accuracy"), m("LiLMaps*_SEM", "accuracy"),
                     UPDATE_GAIN)], tail=tail))
        checks.append(_check("LiLMaps_SEM beats LiLMaps*_SEM in mIoU", [compare(
            "mIoU", m("LiLMaps_SEM", "miou"), m("LiLMaps*_SEM", "miou"), strict=True)]))
    for inp in ("GT", "SEM", "ENC"):
        ours, vl = f"LiLMaps_{inp}", f"VLMaps2D_{inp}"
        if ours in runs and vl in runs:
            checks.append(_check(f"{ours} beats {vl} on every metric", [
                compare(n, m(ours, k), m(vl, k), strict=True) for k, n in _KEYS]))
    adaptive = "LiLMaps^simple_Adaptive"
    others = list(dict.fromkeys(
        r.label for r in grid.rows_of("decoders")
        if r.decoder_init not in ("adaptive", "pretrained") and r.label in runs))
    if adaptive in runs and others:
        checks.append(_check(
            "adaptive decoder >= decoders pretrained on other vocabularies",
            [compare(f"{o.split('_', 1)[1]} {n}", m(adaptive, k), m(o, k))
             for o in others for k, n in _A_MIOU], sep="; "))
    if "LiLMaps_GT" in runs and adaptive in runs:  # two decimals: they lie close
        checks.append(_check(
            "full decoder >= simple decoder at the same settings (GT)",
            [compare(n, m("LiLMaps_GT", k), m(adaptive, k), decimals=2) for k, n in _A_MIOU]))
    tau = _tau_check(grid, results)
    if tau is not None:
        checks.append(tau)
    for inp in ("GT", "SEM", "ENC"):
        ours, fu = f"LiLMaps_{inp}", f"Fusion3D_{inp}"
        if ours in runs and fu in runs:
            checks.append(_size_check(runs, ours, fu, m))
    return checks


def _size_check(runs: Mapping[str, Mapping[str, Mapping[int, CellResult]]], ours: str,
                fu: str, m: Callable[[str, str], BySeed]) -> Check:
    """Map bytes on every run (exact), accuracy on the paired differences."""
    ratios = [runs[fu][sc][seed].map_bytes / max(1, res.map_bytes)
              for sc, per in runs[ours].items() for seed, res in per.items()
              if seed in runs[fu].get(sc, {})]
    flat = [v for side in _matched(m(ours, "accuracy_common"), m(fu, "accuracy_common"))
            for per in side.values() for v in per.values()]
    common = bool(flat) and bool(np.isfinite(flat).all())
    key = "accuracy_common" if common else "accuracy"
    low, high = (f"{min(ratios):.1f}", f"{max(ratios):.1f}") if ratios else ("-", "-")
    size = f"{low}x smaller" if low == high else f"{low}x to {high}x smaller"
    size_part = _Part(size, "pass" if ratios and min(ratios) >= SIZE_RATIO else "miss",
                      len(ratios))
    acc = compare(f"A{' (common support)' if common else ''}", m(ours, key), m(fu, key),
                  -COMPARABLE_ACCURACY)
    return _check(f"{ours} map >= {SIZE_RATIO:.0f}x smaller than {fu} at comparable accuracy",
                  [size_part, acc], sep="; ")


def _tau_check(grid: Grid, results: Mapping[str, CellResult]) -> Check | None:
    """The tau sweep's shape on every (scene, seed) run: counts never grow with tau; GT
    stores at most its classes."""
    per_run: dict[tuple[str, int], dict[str, list[tuple[float, int]]]] = {}
    for r in grid.rows_of("tau"):
        res = results.get(r.cell_id)
        if res is not None and res.known_features is not None and r.tau is not None:
            per_run.setdefault((r.scene, r.seed), {}).setdefault(r.input, []).append(
                (float(r.tau), int(res.known_features)))
    per_run = {k: v for k, v in per_run.items() if any(len(p) >= 2 for p in v.values())}
    if not per_run:
        return None
    by_text: dict[str, list[tuple[str, int]]] = {}  # identical runs told once
    bad_runs = 0
    for (scene, seed), per_input in per_run.items():
        bad, parts = [], []
        n_classes = grid.n_classes.get(scene)
        for inp, pairs in per_input.items():
            counts = [c for _, c in sorted(pairs)]
            parts.append(f"{inp} {' / '.join(str(c) for c in counts)}")
            if any(b > a for a, b in zip(counts, counts[1:], strict=False)):
                bad.append(inp)
            if inp == "GT" and n_classes is not None and max(counts) > n_classes:
                bad.append("GT > classes")
        bad_runs += bool(bad)
        taus = sorted({t for pairs in per_input.values() for t, _ in pairs})
        text = (f"tau {' / '.join(f'{t:g}' for t in taus)}: " + "; ".join(parts)
                + (f" (GT classes {n_classes})" if n_classes is not None else ""))
        by_text.setdefault(text, []).append((scene, seed))
    n = len(per_run)
    if n == 1:
        detail = next(iter(by_text))
    else:
        multi = len(grid.scenes) > 1
        detail = f"{n - bad_runs} of {n} runs hold it: " + " | ".join(
            "; ".join(f"{scene + ' ' if multi else ''}seed"
                      f"{'s' if len(seeds) > 1 else ''} {','.join(str(s) for s in seeds)}"
                      for scene, seeds in _by_scene(where).items()) + f": {text}"
            for text, where in by_text.items())
    return Check("tau sweep: features fall as tau grows, GT stores its classes",
                 "pass" if not bad_runs else "miss", detail, n)


def _by_scene(runs: list[tuple[str, int]]) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for scene, seed in runs:
        out.setdefault(scene, []).append(seed)
    return out
