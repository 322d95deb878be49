"""The demo's expected results (`evaluation/report.expected_checks`) on hand-made cells: each
claim passes and fails where the numbers say, prints its numbers, and a metric that is
missing (NaN) fails the claim instead of passing it."""

from __future__ import annotations

import pytest

from lilmaps_cli.evaluation.grid import Grid, RowRef
from lilmaps_cli.evaluation.report import Check, expected_checks
from lilmaps_cli.evaluation.runs import CellResult

SCENE = "apt"


def _cell(cid: str, a: float, mr: float, mp: float, miou: float, *, map_bytes: int = 1000,
          known: int | None = None, common: float | None = None) -> CellResult:
    metrics = {"accuracy": a, "mean_recall": mr, "mean_precision": mp, "miou": miou}
    if common is not None:
        metrics["accuracy_common"] = common
    return CellResult(cell_id=cid, spec={}, map_file="", metrics=metrics, summary={},
                      seconds=1.0, eval_seconds=0.1, frames=10, fps=10.0, peak_rss_mb=1.0,
                      rss_method="vmhwm-reset", map_bytes=map_bytes, file_bytes=map_bytes,
                      known_features=known)


def _row(table: str, label: str, method: str, inp: str, **kw: object) -> RowRef:
    return RowRef(table, SCENE, label, label, label, method, inp, **kw)  # type: ignore[arg-type]


def _grid() -> Grid:
    rows = []
    for inp in ("GT", "SEM", "ENC"):
        rows += [_row("quality", f"LiLMaps*_{inp}", "LiLMaps", inp, update="none", tau=0.02,
                      decoder="full"),
                 _row("quality", f"LiLMaps_{inp}", "LiLMaps", inp, update="ema", tau=0.02,
                      decoder="full"),
                 _row("quality", f"Fusion3D_{inp}", "Fusion3D", inp),
                 _row("quality", f"VLMaps2D_{inp}", "VLMaps2D", inp)]
    rows += [_row("decoders", "LiLMaps^simple_Adaptive", "LiLMaps", "GT", decoder="simple",
                  decoder_init="adaptive"),
             _row("decoders", "LiLMaps^simple_Pretrained", "LiLMaps", "GT", decoder="simple",
                  decoder_init="pretrained"),
             _row("decoders", "LiLMaps^simple_Pretrained[scannet20]", "LiLMaps", "GT",
                  decoder="simple", decoder_init="scannet20")]
    rows += [_row("tau", f"tau={t}_ENC", "LiLMaps", "ENC", update="ema", tau=t)
             for t in (0.01, 0.05)]
    return Grid(scenes={SCENE: "/nowhere.h5"}, cells={}, rows=rows, n_classes={SCENE: 30})


def _passing() -> dict[str, CellResult]:
    cells = {}
    for inp in ("GT", "SEM", "ENC"):
        cells[f"LiLMaps*_{inp}"] = _cell(f"LiLMaps*_{inp}", 0.90, 0.8, 0.8, 0.70)
        cells[f"LiLMaps_{inp}"] = _cell(f"LiLMaps_{inp}", 0.96, 0.9, 0.9, 0.85,
                                        common=0.97)
        cells[f"Fusion3D_{inp}"] = _cell(f"Fusion3D_{inp}", 0.93, 0.9, 0.9, 0.8,
                                         map_bytes=12000, common=0.99)
        cells[f"VLMaps2D_{inp}"] = _cell(f"VLMaps2D_{inp}", 0.7, 0.7, 0.7, 0.6)
    cells["LiLMaps^simple_Adaptive"] = _cell("LiLMaps^simple_Adaptive", 0.955, 0.9, 0.9, 0.85)
    cells["LiLMaps^simple_Pretrained"] = _cell("LiLMaps^simple_Pretrained", 0.99, 1, 1, 0.99)
    cells["LiLMaps^simple_Pretrained[scannet20]"] = _cell(
        "LiLMaps^simple_Pretrained[scannet20]", 0.8, 0.7, 0.7, 0.5)
    cells["tau=0.01_ENC"] = _cell("tau=0.01_ENC", 0.9, 0.9, 0.9, 0.9, known=900)
    cells["tau=0.05_ENC"] = _cell("tau=0.05_ENC", 0.9, 0.9, 0.9, 0.9, known=40)
    return cells


def _by_name(checks: list[Check]) -> dict[str, Check]:
    return {c.name: c for c in checks}


FULL_VS_SIMPLE = "full decoder >= simple decoder at the same settings (GT)"


def test_every_claim_passes_on_numbers_that_meet_it() -> None:
    checks = _by_name(expected_checks(_grid(), _passing()))
    assert list(checks) == [
        "LiLMaps_GT accuracy >= 95 %",
        "measurement update >= +4 A on SEM (LiLMaps_SEM vs LiLMaps*_SEM)",
        "LiLMaps_SEM beats LiLMaps*_SEM in mIoU",
        "LiLMaps_GT beats VLMaps2D_GT on every metric",
        "LiLMaps_SEM beats VLMaps2D_SEM on every metric",
        "LiLMaps_ENC beats VLMaps2D_ENC on every metric",
        "adaptive decoder >= decoders pretrained on other vocabularies",
        FULL_VS_SIMPLE,
        "tau sweep: features fall as tau grows, GT stores its classes",
        "LiLMaps_GT map >= 10x smaller than Fusion3D_GT at comparable accuracy",
        "LiLMaps_SEM map >= 10x smaller than Fusion3D_SEM at comparable accuracy",
        "LiLMaps_ENC map >= 10x smaller than Fusion3D_ENC at comparable accuracy"]
    assert [n for n, c in checks.items() if not c.passed] == []
    assert checks["measurement update >= +4 A on SEM (LiLMaps_SEM vs LiLMaps*_SEM)"].detail \
        == "A 96.0 vs 90.0: +6.0"
    assert checks[FULL_VS_SIMPLE].detail == "A 96.00 vs 95.50: +0.50, mIoU 85.00 vs 85.00: +0.00"
    # the scene's own labels are not "another vocabulary": only scannet20 is compared
    assert checks["adaptive decoder >= decoders pretrained on other vocabularies"].detail \
        == ("Pretrained[scannet20] A 95.5 vs 80.0: +15.5; "
            "Pretrained[scannet20] mIoU 85.0 vs 50.0: +35.0")
    assert checks["tau sweep: features fall as tau grows, GT stores its classes"].detail \
        == "tau 0.01 / 0.05: ENC 900 / 40 (GT classes 30)"
    # on the common support (97 vs 99: comparable), 12x fewer bytes
    assert checks["LiLMaps_GT map >= 10x smaller than Fusion3D_GT at comparable accuracy"
                  ].detail == "12.0x smaller; A (common support) 97.0 vs 99.0: -2.0"


@pytest.mark.parametrize(("label", "key", "value", "failing"), [
    ("LiLMaps_GT", "accuracy", 0.949, ["LiLMaps_GT accuracy >= 95 %", FULL_VS_SIMPLE]),
    ("LiLMaps*_SEM", "accuracy", 0.921,
     ["measurement update >= +4 A on SEM (LiLMaps_SEM vs LiLMaps*_SEM)"]),
    ("LiLMaps*_SEM", "miou", 0.85, ["LiLMaps_SEM beats LiLMaps*_SEM in mIoU"]),
    ("VLMaps2D_ENC", "mean_recall", 0.9, ["LiLMaps_ENC beats VLMaps2D_ENC on every metric"]),
    ("LiLMaps^simple_Pretrained[scannet20]", "miou", 0.851,
     ["adaptive decoder >= decoders pretrained on other vocabularies"]),
    ("LiLMaps^simple_Adaptive", "miou", 0.8501,
     [FULL_VS_SIMPLE]),
    ("Fusion3D_SEM", "accuracy_common", 1.021,
     ["LiLMaps_SEM map >= 10x smaller than Fusion3D_SEM at comparable accuracy"]),
])
def test_each_claim_fails_where_its_numbers_miss(label: str, key: str, value: float,
                                                 failing: list[str]) -> None:
    cells = _passing()
    cells[label].metrics[key] = value  # type: ignore[index]
    checks = expected_checks(_grid(), cells)
    assert [c.name for c in checks if not c.passed] == failing


def test_map_size_and_tau_sweep_fail_on_their_own_numbers() -> None:
    cells = _passing()
    cells["LiLMaps_ENC"].map_bytes = 1300  # 12000 / 1300: 9.2x
    cells["tau=0.05_ENC"].known_features = 901  # more features at a larger tau
    failed = {c.name: c.detail for c in expected_checks(_grid(), cells) if not c.passed}
    assert failed == {
        "tau sweep: features fall as tau grows, GT stores its classes":
            "tau 0.01 / 0.05: ENC 900 / 901 (GT classes 30)",
        "LiLMaps_ENC map >= 10x smaller than Fusion3D_ENC at comparable accuracy":
            "9.2x smaller; A (common support) 97.0 vs 99.0: -2.0"}


@pytest.mark.parametrize(("label", "key", "failing"), [
    ("LiLMaps_SEM", "mean_precision", "LiLMaps_SEM beats VLMaps2D_SEM on every metric"),
    ("VLMaps2D_GT", "miou", "LiLMaps_GT beats VLMaps2D_GT on every metric"),
    ("LiLMaps^simple_Adaptive", "accuracy",
     "adaptive decoder >= decoders pretrained on other vocabularies"),
    ("LiLMaps^simple_Pretrained[scannet20]", "miou",
     "adaptive decoder >= decoders pretrained on other vocabularies"),
    ("LiLMaps_GT", "miou", FULL_VS_SIMPLE),
    ("LiLMaps^simple_Adaptive", "miou", FULL_VS_SIMPLE),
])
def test_a_missing_metric_fails_its_claim(label: str, key: str, failing: str) -> None:
    cells = _passing()
    del cells[label].metrics[key]  # type: ignore[union-attr]
    checks = _by_name(expected_checks(_grid(), cells))
    assert not checks[failing].passed
    assert "nan" in checks[failing].detail


def test_claims_whose_cells_are_missing_are_left_out() -> None:
    cells = _passing()
    del cells["LiLMaps^simple_Adaptive"], cells["VLMaps2D_SEM"]
    names = [c.name for c in expected_checks(_grid(), cells)]
    assert FULL_VS_SIMPLE not in names
    assert "adaptive decoder >= decoders pretrained on other vocabularies" not in names
    assert "LiLMaps_SEM beats VLMaps2D_SEM on every metric" not in names
    assert "LiLMaps_GT beats VLMaps2D_GT on every metric" in names


# -- several seeds and scenes: judged on paired differences and their 95 % interval --------

SHARED = ("Fusion3D_GT", "Fusion3D_SEM", "VLMaps2D_GT", "VLMaps2D_SEM")  # one run, every seed


def _seeded(scenes: tuple[str, ...] = (SCENE,), seeds: tuple[int, ...] = (0, 1, 2)
            ) -> tuple[Grid, dict[str, CellResult]]:
    """The passing cells once per (scene, seed), ids ``label@scene@seed``; the baselines on
    GT and SEM input once per scene, filling every seed's row (as build_grid does)."""
    base = _grid()
    rows, cells = [], {}
    for scene in scenes:
        for seed in seeds:
            for r in base.rows:
                cid = f"{r.label}@{scene}@{0 if r.label in SHARED else seed}"
                rows.append(RowRef(r.table, scene, r.label, r.latex, cid, r.method, r.input,
                                   update=r.update, tau=r.tau, decoder=r.decoder,
                                   decoder_init=r.decoder_init, seed=seed))
                cells.setdefault(cid, _passing()[r.label])
    grid = Grid(scenes={s: f"/{s}.h5" for s in scenes}, cells={}, rows=rows,
                n_classes={s: 30 for s in scenes}, seeds=seeds)
    return grid, {cid: CellResult.from_dict({**c.to_dict(), "cell_id": cid})
                  for cid, c in cells.items()}


def _set(cells: dict[str, CellResult], label: str, key: str, by_seed: dict[int, float],
         scene: str = SCENE) -> None:
    for seed, value in by_seed.items():
        cells[f"{label}@{scene}@{seed}"].metrics[key] = value  # type: ignore[index]


UPDATE = "measurement update >= +4 A on SEM (LiLMaps_SEM vs LiLMaps*_SEM)"
MIOU = "LiLMaps_SEM beats LiLMaps*_SEM in mIoU"


def test_three_seeds_clear_pass_clear_miss_and_straddle() -> None:
    grid, cells = _seeded()
    # A: +5.5 / +6.0 / +6.5 over LiLMaps*: the whole interval above +4
    _set(cells, "LiLMaps_SEM", "accuracy", {0: 0.955, 1: 0.96, 2: 0.965})
    # mIoU: 2 to 4 points below LiLMaps* on every seed: wholly on the wrong side
    _set(cells, "LiLMaps_SEM", "miou", {0: 0.67, 1: 0.68, 2: 0.66})
    # the full decoder against the simple one: +0.3 / -0.2 / +0.1 A, straddling zero
    _set(cells, "LiLMaps_GT", "accuracy", {0: 0.958, 1: 0.953, 2: 0.956})
    checks = _by_name(expected_checks(grid, cells))
    assert checks[UPDATE].verdict == "pass" and checks[UPDATE].n == 3
    assert checks[UPDATE].detail == "A 96.0 vs 90.0: +6.0 [+5.5, +6.5]"
    assert checks[MIOU].verdict == "miss" and not checks[MIOU].passed
    assert checks[MIOU].detail == "mIoU 67.0 vs 70.0: -3.0 [-4.0, -2.0]"
    assert checks[FULL_VS_SIMPLE].verdict == "unresolved (n = 3)"
    assert not checks[FULL_VS_SIMPLE].passed
    assert checks[FULL_VS_SIMPLE].detail.startswith("A 95.57 vs 95.50: +0.07 [-0.20, +0.30]")
    # a baseline that ran once pairs with every seed of LiLMaps
    assert checks["LiLMaps_GT beats VLMaps2D_GT on every metric"].n == 3
    assert checks["LiLMaps_GT beats VLMaps2D_GT on every metric"].passed


def test_a_gap_that_one_seed_shows_is_unresolved_with_three() -> None:
    # the single-seed judgement passes on seed 0 alone; the other two seeds disagree
    one, cells1 = _seeded(seeds=(0,))
    _set(cells1, "LiLMaps_SEM", "miou", {0: 0.71})
    assert _by_name(expected_checks(one, cells1))[MIOU].verdict == "pass"
    grid, cells = _seeded()
    _set(cells, "LiLMaps_SEM", "miou", {0: 0.71, 1: 0.69, 2: 0.705})
    assert _by_name(expected_checks(grid, cells))[MIOU].verdict == "unresolved (n = 3)"


def test_count_claims_pass_only_where_every_seed_passes() -> None:
    grid, cells = _seeded()
    cells[f"tau=0.05_ENC@{SCENE}@2"].known_features = 901
    cells[f"LiLMaps_ENC@{SCENE}@1"].map_bytes = 1300  # 9.2x on one seed
    checks = _by_name(expected_checks(grid, cells))
    tau = checks["tau sweep: features fall as tau grows, GT stores its classes"]
    assert tau.verdict == "miss" and tau.n == 3
    assert tau.detail == ("2 of 3 runs hold it: seeds 0,1: tau 0.01 / 0.05: ENC 900 / 40 "
                          "(GT classes 30) | seed 2: tau 0.01 / 0.05: ENC 900 / 901 "
                          "(GT classes 30)")
    size = checks["LiLMaps_ENC map >= 10x smaller than Fusion3D_ENC at comparable accuracy"]
    assert size.verdict == "miss"
    assert size.detail == ("9.2x to 12.0x smaller; A (common support) 97.0 vs 99.0: -2.0 "
                           "[-2.0, -2.0]")
    assert checks["LiLMaps_GT map >= 10x smaller than Fusion3D_GT at comparable accuracy"
                  ].passed


def test_several_scenes_pool_into_one_claim_per_scene_and_seed_pair() -> None:
    grid, cells = _seeded(scenes=("apt", "house"), seeds=(0, 1))
    _set(cells, "LiLMaps_SEM", "accuracy", {0: 0.96, 1: 0.98}, scene="apt")
    _set(cells, "LiLMaps_SEM", "accuracy", {0: 0.93, 1: 0.93}, scene="house")
    checks = _by_name(expected_checks(grid, cells))
    assert UPDATE in checks and not any(n.startswith(("apt:", "house:")) for n in checks)
    # per-scene means +7 and +3, their mean +5; resampled: apt in {6, 7, 8}, house 3
    assert checks[UPDATE].n == 4
    assert checks[UPDATE].detail == "A 95.0 vs 90.0: +5.0 [+4.5, +5.5]"
    assert checks[UPDATE].verdict == "pass"
