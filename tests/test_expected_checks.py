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
        == "A 96.0 vs 90.0 (+6.0)"
    assert checks[FULL_VS_SIMPLE].detail == "A 96.00 vs 95.50, mIoU 85.00 vs 85.00"
    # the scene's own labels are not "another vocabulary": only scannet20 is compared
    assert checks["adaptive decoder >= decoders pretrained on other vocabularies"].detail \
        == "Adaptive A 95.5 mIoU 85.0; Pretrained[scannet20] A 80.0 mIoU 50.0"
    assert checks["tau sweep: features fall as tau grows, GT stores its classes"].detail \
        == "tau 0.01 / 0.05: ENC 900 / 40 (GT classes 30)"
    # on the common support (97 vs 99: comparable), 12x fewer bytes
    assert checks["LiLMaps_GT map >= 10x smaller than Fusion3D_GT at comparable accuracy"
                  ].detail == "12.0x smaller; A (common support) 97.0 vs 99.0"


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
            "9.2x smaller; A (common support) 97.0 vs 99.0"}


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
