"""The ablation over several seeds and scenes: cell ids per seed, tables of mean ± std (n)
with intervals, the mean over scenes, results.csv and load_results with a seed column, and
a tiny two-seed ablation end to end (stand-in cells, as in tests/test_ablation.py)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest

from lilmaps_cli.evaluation import runs
from lilmaps_cli.evaluation.grid import GridOptions, RowRef, build_grid
from lilmaps_cli.evaluation.results import results_csv
from lilmaps_cli.evaluation.runs import CellResult, CellSpec, cell_id
from lilmaps_cli.evaluation.tables import (
    cost_table,
    decoders_table,
    quality_table,
    tau_table,
    to_csv,
    to_latex,
    to_markdown,
)
from test_ablation import fake_result, tiny_scene


def _res(cid: str, acc: float, *, known: int | None = None, map_bytes: int = 1000,
         seconds: float = 10.0, f1: float = 0.9) -> CellResult:
    metrics = {"accuracy": acc, "mean_recall": acc, "mean_precision": acc, "miou": acc,
               "coverage": 1.0, "per_class": {"wall": {"f1": f1, "support": 5}}}
    return CellResult(cell_id=cid, spec={}, map_file="", metrics=metrics, summary={},
                      seconds=seconds, eval_seconds=1.0, frames=20, fps=20 / seconds,
                      peak_rss_mb=100.0, rss_method="vmhwm-reset", map_bytes=map_bytes,
                      file_bytes=map_bytes, known_features=known)


def seeded_cells() -> tuple[list[RowRef], dict[str, CellResult]]:
    """LiLMaps_GT over seeds 0, 1, 2 on two scenes; Fusion3D_GT once per scene (it does
    not depend on the seed) filling every seed's row."""
    rows, results = [], {}
    acc = {"apt": (0.90, 0.92, 0.94), "house": (0.80, 0.80, 0.86)}
    for scene in ("apt", "house"):
        for seed in (0, 1, 2):
            cid = f"l-{scene}-{seed}"
            rows.append(RowRef("quality", scene, "LiLMaps_GT", "L", cid, "LiLMaps", "GT",
                               update="ema", tau=0.02, seed=seed))
            rows.append(RowRef("quality", scene, "Fusion3D_GT", "F", f"f-{scene}",
                               "Fusion3D", "GT", seed=seed))
            rows.append(RowRef("tau", scene, "tau=0.02_GT", "", cid, "LiLMaps", "GT",
                               update="ema", tau=0.02, seed=seed))
            rows.append(RowRef("decoders", scene, "LiLMaps^simple_Adaptive", "S",
                               f"s-{scene}-{seed}", "LiLMaps", "GT", seed=seed))
            results[cid] = _res(cid, acc[scene][seed], known=10 + seed, seconds=10 + seed)
            # F1 0.85 / 0.95 / 0.92: mean 0.907, in the 100-90 range (seed 0 alone: 90-80)
            results[f"s-{scene}-{seed}"] = _res(f"s-{scene}-{seed}", 0.9,
                                                f1=(0.85, 0.95, 0.92)[seed])
        results[f"f-{scene}"] = _res(f"f-{scene}", 0.95, map_bytes=20000, seconds=4.0)
    return rows, results


def test_quality_table_mean_std_n_and_the_mean_over_scenes() -> None:
    rows, results = seeded_cells()
    t = quality_table(rows, results)
    assert t.header()[:6] == ["Method", "apt A", "apt mR", "apt mP", "apt mIoU", "apt Cov"]
    assert t.header()[11:13] == ["mean over scenes A", "mean over scenes mR"]
    md = to_markdown(t)
    # apt: 90 / 92 / 94 -> 92.0 ± 2.0 (3); house 80 / 80 / 86 -> 82.0 ± 3.5 (3); the mean
    # over scenes 87.0, pooled std sqrt((8 + 24) / 4) = 2.8, n = 6
    line = next(x for x in md.splitlines() if x.startswith("| LiLMaps\\_GT"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1].startswith("92.0 ± 2.0 (3) [90.0, 94.0]")
    assert cells[6].startswith("82.0 ± 3.5 (3) [80.0, 86.0]")
    assert cells[11].startswith("87.0 ± 2.8 (6) [")
    # Fusion3D ran once per scene: one value, no ± and no interval
    fusion = next(x for x in md.splitlines() if x.startswith("| Fusion3D\\_GT"))
    assert "| 95.0 | 95.0 |" in fusion and "±" not in fusion
    assert "region: support · seeds: 0,1,2 (n = 3) · 95 % CI: stratified bootstrap" in md
    assert "mean over scenes: the mean of the per-scene means" in md
    assert "Fusion3D\\_GT: nothing in them depends on the seed" in md
    # CSV: the mean, then its std and interval, in %
    table = list(csv.DictReader(io.StringIO(to_csv(t))))
    lil = next(r for r in table if r["Method"] == "LiLMaps_GT")
    assert (lil["apt A"], lil["apt A_std"], lil["apt A_ci_low"], lil["apt A_ci_high"]) == (
        "92.00", "2.00", "90.00", "94.00")
    assert lil["mean over scenes A"] == "87.00" and lil["mean over scenes A_std"] == "2.83"
    low, high = float(lil["mean over scenes A_ci_low"]), float(lil["mean over scenes A_ci_high"])
    assert 85.0 <= low < 87.0 < high <= 90.0  # resampled: (apt in [90, 94] + house [80, 86]) / 2
    fu = next(r for r in table if r["Method"] == "Fusion3D_GT")
    assert (fu["apt A"], fu["apt A_std"], fu["apt A_ci_low"]) == ("95.00", "0.00", "95.00")
    # the terminal's and LaTeX's cell: mean ± std (n), no interval
    assert "92.0 $\\pm$ 2.0 (3)" in to_latex(t) and "[" not in to_latex(t).split("toprule")[1]
    assert "nan" not in md.lower() and "nan" not in to_csv(t).lower()


def test_tau_decoders_and_cost_tables_over_seeds() -> None:
    rows, results = seeded_cells()
    tau = list(csv.DictReader(io.StringIO(to_csv(tau_table(rows, results, {"apt": 9})))))
    assert (tau[0]["GT features"], tau[0]["GT features_std"]) == ("11", "1.000")
    assert "11.0 ± 1.0 (3)" in to_markdown(tau_table(rows, results, {"apt": 9}))
    dec = decoders_table(rows, results)
    assert dec.frame.iloc[0].tolist() == ["apt", "LiLMaps^simple_Adaptive", "1", "0", "0",
                                          "0", "0"]  # the mean F1 0.907
    assert "mean F1 over the seeds" in " ".join(dec.notes)
    cost = cost_table(rows, results)
    assert cost.frame["Variant"].tolist() == ["LiLMaps_GT", "Fusion3D_GT",
                                              "LiLMaps^simple_Adaptive"] * 2
    assert cost.frame["Seconds"].tolist()[:2] == [11.0, 4.0]  # the mean over the seeds' runs
    assert cost.frame["Fusion3D / map"].tolist()[:2] == [20.0, 1.0]


def test_results_csv_keeps_one_line_per_seed() -> None:
    rows, results = seeded_cells()
    lines = list(csv.DictReader(io.StringIO(results_csv(rows, results))))
    lil = [(r["scene"], r["seed"], r["accuracy"]) for r in lines if r["label"] == "LiLMaps_GT"]
    assert lil == [("apt", "0", "0.900000"), ("apt", "1", "0.920000"),
                   ("apt", "2", "0.940000"), ("house", "0", "0.800000"),
                   ("house", "1", "0.800000"), ("house", "2", "0.860000")]
    # the run that serves every seed is one line, under the first seed
    assert [(r["scene"], r["seed"]) for r in lines if r["label"] == "Fusion3D_GT"] == [
        ("apt", "0"), ("house", "0")]


def test_seed_zero_keeps_its_ids_and_other_seeds_add_cells(tmp_path: Path) -> None:
    scene = tiny_scene(tmp_path / "tiny.h5")
    one = build_grid([scene], GridOptions())
    three = build_grid([scene], GridOptions(seeds=(0, 1, 2)))
    assert set(one.cells) < set(three.cells)  # a finished one-seed folder resumes
    by_method: dict[str, int] = {}
    for spec in three.cells.values():
        by_method[spec.method] = by_method.get(spec.method, 0) + 1
    # the baselines on GT and SEM run once; on ENC once per seed (the seeded features)
    assert by_method["fusion3d"] == 2 + 3 and by_method["vlmaps2d"] == 2 + 3
    assert by_method["encode"] == 3
    assert len(three.cells) == 3 * len(one.cells) - 2 * 4
    assert {r.seed for r in three.rows} == {0, 1, 2}
    assert all(three.cells[r.cell_id].seed == (0 if r.method in ("Fusion3D", "VLMaps2D")
                                               and r.input != "ENC" else r.seed)
               for r in three.rows)
    # an ENC cell reads the encode cell of its own seed
    for spec in three.cells.values():
        if "features" in spec.requires:
            assert three.cells[spec.requires["features"]].seed == spec.seed
    with pytest.raises(Exception, match="distinct"):
        build_grid([scene], GridOptions(seeds=(1, 1)))


@pytest.mark.slow
def test_two_seed_ablation_end_to_end(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                      ) -> None:
    from typer.testing import CliRunner

    from lilmaps_cli.commands.evaluate import eval_command
    from lilmaps_cli.evaluation import load_results

    def fake(cell: CellSpec, workdir: str | Path, **kw: object) -> CellResult:
        res = fake_result(cell, workdir)  # accuracy 0.9 on seed 0, 0.92 on seed 1
        res.metrics = res.metrics and {**res.metrics, "accuracy": 0.9 + 0.02 * cell.seed}
        return res

    import typer

    app = typer.Typer()
    app.command()(eval_command)
    monkeypatch.setattr(runs, "run_cell", fake)
    scene = tiny_scene(tmp_path / "tiny.h5")
    out = tmp_path / "abl"
    args = ["--ablation", str(scene), "-o", str(out), "--quick", "--taus", "0.02,0.1",
            "--other-labels", "scannet20", "--seeds", "0,1"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seeds"] == [0, 1] and manifest["options"]["seeds"] == [0, 1]
    df = load_results(out)
    assert sorted(set(df["seed"])) == [0, 1]
    lil = df[df["label"] == "LiLMaps_GT"].sort_values("seed")
    assert lil["accuracy"].tolist() == [0.9, 0.92]
    # without results.csv (a running ablation) the seeds come from the cells' specs
    csv_text = (out / "results.csv").read_text()
    (out / "results.csv").unlink()
    from_cells = load_results(out)
    assert sorted(zip(from_cells["cell_id"], from_cells["seed"], strict=True)) == sorted(
        zip(df["cell_id"], df["seed"], strict=True))
    (out / "results.csv").write_text(csv_text)
    quality = list(csv.DictReader((out / "map_quality.csv").open()))
    row = next(r for r in quality if r["Method"] == "LiLMaps_GT")
    assert (row["tiny A"], row["tiny A_std"], row["tiny A_ci_low"], row["tiny A_ci_high"]) \
        == ("91.00", "1.41", "90.00", "92.00")
    md = (out / "report.md").read_text()
    assert "91.0 ± 1.4 (2) [90.0, 92.0]" in md and "seeds: 0,1 (n = 2)" in md
    assert "## Expected results" in md and "n = 2)" in md
    # the same cells again: nothing runs, the same report
    calls: list[str] = []
    monkeypatch.setattr(runs, "run_cell", lambda cell, workdir, **kw: (
        calls.append(cell_id(cell)), fake(cell, workdir))[1])
    assert CliRunner().invoke(app, args).exit_code == 0 and calls == []
    assert (out / "report.md").read_text().split("Created")[0] == md.split("Created")[0]
    # --seed N is the one-seed form; both at once is refused
    res = CliRunner().invoke(app, [*args, "--seed", "3"])
    assert res.exit_code == 2 and "give the seeds once" in res.output
    res = CliRunner().invoke(app, [*args[:-1], "0,x"])
    assert res.exit_code == 2 and "comma-separated integers" in res.output


@pytest.mark.slow
def test_demo_scenes_and_seeds_with_stand_in_cells(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """``demo --scenes 2 --seeds 0,1``: the apartment and random-1 are prepared, every cell
    runs per seed, the quality table has a group per scene and their mean, the claims
    are judged over both scenes (stand-ins for the preparation and the cells)."""
    from typer.testing import CliRunner

    from lilmaps_cli.cli import app
    from lilmaps_cli.datasets import prepare

    sources: list[str] = []

    def fake_prepare(source: str, path: Path, opts: object, on_progress: object = None
                     ) -> prepare.PrepareSummary:
        sources.append(source)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        tiny_scene(Path(path))
        return prepare.PrepareSummary(path=Path(path), source=source, frames=2, width=8,
                                      height=6, n_gt_points=30, labels=["wall"], seconds=0.0)

    monkeypatch.setattr(prepare, "prepare_dataset", fake_prepare)
    monkeypatch.setattr(runs, "run_cell", lambda cell, workdir, **kw: fake_result(cell, workdir))
    out = tmp_path / "demo"
    res = CliRunner().invoke(app, ["demo", "--quick", "-o", str(out), "--jobs", "1",
                                   "--scenes", "2", "--seeds", "0,1"])
    assert res.exit_code == 0, res.output
    assert sources == ["synthetic:apartment", "synthetic:random-1"]
    ablation = out / "ablation_quick_s0"
    header = (ablation / "map_quality.csv").read_text().splitlines()[0].split(",")
    assert {"apartment A", "random-1 A", "mean over scenes A", "mean over scenes A_ci_low"
            } <= set(header)
    manifest = json.loads((ablation / "manifest.json").read_text())
    assert manifest["seeds"] == [0, 1] and set(manifest["scenes"]) == {"apartment", "random-1"}
    flat = " ".join(res.output.split())
    assert "Expected results" in flat and "Verdict" in flat
    # the stand-in cells give every row the same numbers: LiLMaps ties VLMaps2D, a miss
    # over 2 scenes x 2 seeds
    md = (ablation / "report.md").read_text()
    assert "- **miss**: LiLMaps_GT beats VLMaps2D_GT on every metric" in md
    assert "n = 4)" in md
