"""End to end: ``lilmaps demo --quick`` (prepare the apartment, the reduced ablation, the
report, the query example) and the expected results at that size.

The expected results (the paper's claims) on the built-in apartment:
LiLMaps_GT accuracy >= 95 %; the measurement update gives LiLMaps_SEM >= +4 A over
LiLMaps*_SEM and a better mIoU; LiLMaps beats VLMaps2D on every metric for every input; the
LiLMaps map needs at least 10x fewer bytes than Fusion3D at comparable accuracy; the full
decoder at least as good as the simple one at the same settings. Each is
its own test so that a miss names itself with its numbers.

At the ``--quick`` size some of the paper's claims are not reached (docs/results.md:
the numbers are reported there, not tuned away). Those claims stay here as strict xfails,
so the day they hold the test says so; next to each, a plain test pins what this
implementation does reach, so a regression fails.
"""

from __future__ import annotations

import csv
import json
from typing import Any

import pytest

pytestmark = pytest.mark.slow

METRICS = ("accuracy", "mean_recall", "mean_precision", "miou")


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from typer.testing import CliRunner

    from lilmaps_cli.cli import app

    out = tmp_path_factory.mktemp("demo")
    res = CliRunner().invoke(app, ["demo", "--quick", "-o", str(out), "--jobs", "2"])
    assert res.exit_code == 0, res.output
    ablation = out / "ablation_quick_s0"
    rows = list(csv.DictReader((ablation / "results.csv").open()))
    # the quick demo runs seeds 0 and 1; the per-claim tests below read seed 0's runs (a
    # run that does not depend on the seed is seed 0's too)
    by_label = {r["label"]: r for r in rows if r["seed"] == "0"}
    assert {r["seed"] for r in rows} == {"0", "1"}
    return {"out": out, "ablation": ablation, "output": res.output, "rows": by_label}


def metric(row: dict[str, str], key: str) -> float:
    return float(row[key])


def test_demo_writes_everything(demo: dict[str, Any]) -> None:
    out, ablation = demo["out"], demo["ablation"]
    for name in ("report.md", "results.csv", "map_quality.csv", "decoders.csv",
                 "tau_sweep.csv", "cost.csv", "tables.tex", "manifest.json"):
        assert (ablation / name).is_file(), name
    for name in ("tau_sweep.png", "f1_per_class.png", "fig3_update.png", "fig4_methods.png"):
        assert (ablation / "figures" / name).read_bytes()[:4] == b"\x89PNG", name
    assert (out / "query_sofa.ply").read_bytes().startswith(b"ply")
    assert (out / "query_sofa.png").read_bytes()[:4] == b"\x89PNG"
    # the quick tour's 12 frames never see the sofa (no sofa GT point is observed): the
    # query example must not call anything a sofa, and says what it outlines
    flat = " ".join(demo["output"].split())
    assert "0 cluster(s) are 'a sofa' against the map's labels" in flat
    assert "the best-scoring, not the query by the labels, (outlined in the PNG)" in flat
    for title in ("Map quality", "Decoders", "Stored features", "Cost per variant",
                  "Expected results", "demo finished in"):
        assert title in demo["output"]
    rows = demo["rows"]
    for label in ("LiLMaps*_GT", "LiLMaps_GT", "LiLMaps*_SEM", "LiLMaps_SEM",
                  "LiLMaps*_ENC", "LiLMaps_ENC", "Fusion3D_GT", "Fusion3D_SEM", "Fusion3D_ENC",
                  "VLMaps2D_GT", "VLMaps2D_SEM", "VLMaps2D_ENC", "LiLMaps^simple_Adaptive",
                  "LiLMaps^simple_Pretrained", "LiLMaps^simple_Pretrained[nuscenes16]"):
        assert label in rows, label
    assert not [r for r in rows if "^mean" in r]  # eq. (2)'s rows only with --full
    tau = list(csv.DictReader((ablation / "tau_sweep.csv").open()))
    assert [float(r["tau"]) for r in tau] == [0.01, 0.02, 0.05]
    gt_counts = [float(r["GT features"]) for r in tau]  # means over the seeds
    assert gt_counts == sorted(gt_counts, reverse=True)  # a larger tau merges more
    n_classes = int(tau[0]["GT classes"])
    assert 0 < gt_counts[-1] <= n_classes + 2
    manifest = json.loads((ablation / "manifest.json").read_text())
    assert manifest["seeds"] == [0, 1] and manifest["failed"] == {}
    # every number over the two seeds carries its spread; every claim a verdict with n
    report = (ablation / "report.md").read_text()
    assert "LiLMaps\\_GT | " in report and " ± " in report and "(2) [" in report
    assert "seeds: 0,1 (n = 2)" in report
    quality = list(csv.DictReader((ablation / "map_quality.csv").open()))
    lil = next(r for r in quality if r["Method"] == "LiLMaps_GT")
    assert float(lil["apartment A_ci_low"]) <= float(lil["apartment A"]) \
        <= float(lil["apartment A_ci_high"])
    verdicts = [line for line in report.splitlines() if line.startswith("- ")
                and "n = 2)" in line]
    assert len(verdicts) >= 10, report
    assert all(v[2:].lstrip("*").startswith(("pass", "miss", "unresolved (n = 2)"))
               for v in verdicts)
    # a rerun computes nothing and reproduces the tables
    from typer.testing import CliRunner

    from lilmaps_cli.cli import app

    before = (ablation / "map_quality.csv").read_text()
    res = CliRunner().invoke(app, ["demo", "--quick", "-o", str(out), "--jobs", "2"])
    assert res.exit_code == 0, res.output
    n = len(manifest["cells"])
    assert f"ablation: {n} cells ({n} already done)" in " ".join(res.output.split())
    assert (ablation / "map_quality.csv").read_text() == before


QUICK_DISAGREES = ("disagrees with the paper at the --quick size; reported in "
                   "docs/results.md (not tuned away)")


def test_lilmaps_gt_accuracy_quality_threshold(demo: dict[str, Any]) -> None:
    # 97.7 at this size since the scene lies off the voxel grid (92.3 with its floor and
    # ceiling on voxel faces; 84 before eq. (1)'s warm start)
    row = demo["rows"]["LiLMaps_GT"]
    assert metric(row, "accuracy") >= 0.90, (
        f"LiLMaps_GT A {metric(row, 'accuracy'):.3f} (coverage {metric(row, 'coverage'):.3f}, "
        f"A on the mapped points {metric(row, 'accuracy_mapped'):.3f})")
    assert metric(row, "coverage") >= 0.9


def test_lilmaps_gt_accuracy_at_least_95(demo: dict[str, Any]) -> None:
    assert metric(demo["rows"]["LiLMaps_GT"], "accuracy") >= 0.95


def test_full_decoder_at_least_the_simple_decoder(demo: dict[str, Any]) -> None:
    # at the demo's iteration count, the full decoder (16-float corners and an
    # F vector per coarse voxel) >= the simple one (96-float corners), same input and
    # settings; the reduced demo's near tie is reported in its expected results
    # (docs/results.md)
    full, simple = demo["rows"]["LiLMaps_GT"], demo["rows"]["LiLMaps^simple_Adaptive"]
    for key in ("accuracy", "miou"):
        assert metric(full, key) >= metric(simple, key), (key, full[key], simple[key])


def test_measurement_update_close_to_none_on_sem(demo: dict[str, Any]) -> None:
    # At this size the update may cost SEM a little (docs/results.md): 12 views give it
    # few re-observations to average, and a misread first view resists the later right
    # ones; the reduced demo's longer tour gains from it.
    ema, none = demo["rows"]["LiLMaps_SEM"], demo["rows"]["LiLMaps*_SEM"]
    assert metric(ema, "miou") >= metric(none, "miou") - 0.03, (
        f"mIoU LiLMaps_SEM {metric(ema, 'miou'):.4f} vs LiLMaps*_SEM {metric(none, 'miou'):.4f}")
    assert metric(ema, "accuracy") >= metric(none, "accuracy") - 0.03


@pytest.mark.xfail(strict=True, reason=QUICK_DISAGREES)
def test_measurement_update_gains_4_points_on_sem(demo: dict[str, Any]) -> None:
    ema, none = demo["rows"]["LiLMaps_SEM"], demo["rows"]["LiLMaps*_SEM"]
    assert metric(ema, "accuracy") >= metric(none, "accuracy") + 0.04
    assert metric(ema, "miou") > metric(none, "miou")


@pytest.mark.parametrize("inp", ["GT", "SEM", pytest.param("ENC", marks=pytest.mark.xfail(
    strict=True, reason=QUICK_DISAGREES + ": at 12 views LiLMaps_ENC trails VLMaps2D_ENC in "
    "mR (57.6 vs 64.8) and mIoU (47.6 vs 52.9)"))])
def test_lilmaps_beats_vlmaps2d_on_every_metric(demo: dict[str, Any], inp: str) -> None:
    ours, vl = demo["rows"][f"LiLMaps_{inp}"], demo["rows"][f"VLMaps2D_{inp}"]
    worse = {k: (metric(ours, k), metric(vl, k)) for k in METRICS
             if metric(ours, k) <= metric(vl, k)}
    assert not worse, f"LiLMaps_{inp} not better than VLMaps2D_{inp} on {worse}"


def test_lilmaps_enc_beats_vlmaps2d_in_accuracy_and_precision(demo: dict[str, Any]) -> None:
    # what the quick size reaches on ENC: 78.7 A / 73.7 mP against VLMaps2D's 69.3 / 72.7
    ours, vl = demo["rows"]["LiLMaps_ENC"], demo["rows"]["VLMaps2D_ENC"]
    for k, margin in (("accuracy", 0.05), ("mean_precision", 0.0)):
        assert metric(ours, k) > metric(vl, k) + margin, (k, metric(ours, k), metric(vl, k))


def _size_ratio(demo: dict[str, Any], inp: str) -> float:
    ours, fu = demo["rows"][f"LiLMaps_{inp}"], demo["rows"][f"Fusion3D_{inp}"]
    return int(fu["map_bytes"]) / int(ours["map_bytes"])


@pytest.mark.parametrize("inp", ["GT", "SEM"])
def test_lilmaps_map_smaller_than_fusion3d_and_as_accurate(demo: dict[str, Any], inp: str
                                                           ) -> None:
    ours, fu = demo["rows"][f"LiLMaps_{inp}"], demo["rows"][f"Fusion3D_{inp}"]
    assert metric(ours, "accuracy") >= metric(fu, "accuracy") - 0.05
    assert _size_ratio(demo, inp) >= 3.0, f"{_size_ratio(demo, inp):.1f}x"


@pytest.mark.xfail(strict=True, reason=QUICK_DISAGREES + ": 16-float corners on three levels "
                   "plus a 512-float F per 0.2 m voxel come to about a third of Fusion3D's "
                   "384 floats per 0.05 m voxel")
@pytest.mark.parametrize("inp", ["GT", "SEM", "ENC"])
def test_lilmaps_map_10x_smaller_than_fusion3d(demo: dict[str, Any], inp: str) -> None:
    assert _size_ratio(demo, inp) >= 10
