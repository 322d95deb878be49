"""The ablation grid (rows, cells, ids), its resumable store, the tables and the plots.

The jobs here are stand-ins (a monkeypatched ``run_cell``); the real cells run in
tests/test_executors_ray.py and tests/test_demo_e2e.py.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from lilmaps_cli.datasets.store import Dataset, DatasetHeader, Frame, write_dataset
from lilmaps_cli.errors import LilmapsError
from lilmaps_cli.evaluation import runs
from lilmaps_cli.evaluation.ablation import run_grid
from lilmaps_cli.evaluation.executors import SequentialExecutor
from lilmaps_cli.evaluation.grid import GridOptions, RowRef, build_grid, run_rank
from lilmaps_cli.evaluation.plots import f1_per_class_plot, tau_sweep_plot
from lilmaps_cli.evaluation.results import results_csv
from lilmaps_cli.evaluation.runs import CellResult, CellSpec, cell_id
from lilmaps_cli.evaluation.tables import (
    cost_table,
    decoders_table,
    f1_ranges,
    human_bytes,
    quality_table,
    tau_table,
    to_csv,
    to_latex,
    to_markdown,
)


def tiny_scene(path: Path, *, semantic: bool = True, text_encoder: str = "minilm",
               floor_at_zero: bool = False) -> Path:
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(3, 8)).astype(np.float32)
    gt = rng.uniform(0, 1, (30, 3)).astype(np.float32)
    if floor_at_zero:
        gt[:10, 2] = 0.0  # a third of the GT on the z = 0 plane, a voxel face
    header = DatasetHeader(
        source="test:tiny", label_names=["wall", "floor", "sofa"], label_embeddings=emb,
        gt_points=gt,
        gt_labels=np.array([0, 1, 2, -1, 1] * 6, np.int32),
        intrinsics=np.array([[4.0, 0, 4], [0, 4, 3], [0, 0, 1]]), width=8, height=6,
        text_encoder=text_encoder)
    frames = [Frame(index=i, pose=np.eye(4), depth=np.ones((6, 8), np.float32),
                    semantic=np.zeros((6, 8), np.int32) if semantic else None)
              for i in range(2)]
    write_dataset(path, header, frames)
    return path


@pytest.fixture()
def scene(tmp_path: Path) -> Path:
    return tiny_scene(tmp_path / "tiny.h5")


# -- grid ---------------------------------------------------------------------------------

def test_grid_rows_and_cells(scene: Path) -> None:
    grid = build_grid([scene], GridOptions())
    quality = [r.label for r in grid.rows_of("quality")]
    assert quality == [
        "LiLMaps*_GT", "LiLMaps_GT", "LiLMaps^mean_GT", "Fusion3D_GT", "VLMaps2D_GT",
        "LiLMaps*_SEM", "LiLMaps_SEM", "LiLMaps^mean_SEM", "Fusion3D_SEM", "VLMaps2D_SEM",
        "LiLMaps*_ENC", "LiLMaps_ENC", "LiLMaps^mean_ENC", "Fusion3D_ENC", "VLMaps2D_ENC"]
    assert [r.label for r in grid.rows_of("decoders")] == [
        "LiLMaps^simple_Adaptive", "LiLMaps^simple_Pretrained",
        "LiLMaps^simple_Pretrained[scannet20]", "LiLMaps^simple_Pretrained[nuscenes16]"]
    tau = grid.rows_of("tau")
    assert [(r.input, r.tau) for r in tau] == [
        (i, t) for i in ("GT", "ENC") for t in (0.005, 0.01, 0.02, 0.05, 0.1)]
    # LiLMaps_GT and the GT sweep cell at the default tau are one cell
    by_label = {r.label: r.cell_id for r in grid.rows}
    assert by_label["LiLMaps_GT"] == by_label["tau=0.02_GT"]
    assert by_label["LiLMaps_ENC"] == by_label["tau=0.02_ENC"]
    # 15 quality + 4 decoders + 2 vocabulary decoders + 10 sweep - 2 shared + 1 encoder
    assert len(grid.cells) == 30
    methods = [c.method for c in grid.cells.values()]
    assert methods[:3] == ["encode", "vocab-decoder", "vocab-decoder"]  # prerequisites first
    assert methods.count("fusion3d") == 3 and methods.count("vlmaps2d") == 3
    # the dependent cells require their vocabulary decoders
    vocab_ids = [cid for cid, c in grid.cells.items() if c.method == "vocab-decoder"]
    deps = [c.requires["decoder_init"] for c in grid.cells.values()
            if "decoder_init" in c.requires]
    assert deps == vocab_ids
    # every ENC cell (LiLMaps, baselines, sweep) reads the scene's encoder features, computed
    # once by the encode cell
    (enc_row,) = grid.rows_of("encoder")
    assert enc_row.label == "encoder features [simulated]"
    encode = grid.cells[enc_row.cell_id]
    # encoder_revision: the simulated encoder's cells follow the image size since revision
    # 2, so an encode cell of an earlier folder (and the ENC cells on it) is not reused
    assert encode.method == "encode" and encode.config == {
        "encoder": "simulated", "frame_step": 1, "max_frames": None, "dtype": "float32",
        "device": "auto", "encoder_revision": 2}
    enc_cells = {r.cell_id for r in grid.rows if r.input == "ENC"}
    assert len(enc_cells) == 5 + 5 - 1
    assert {cid for cid, c in grid.cells.items() if "features" in c.requires} == enc_cells
    assert {c.requires["features"] for cid, c in grid.cells.items() if cid in enc_cells} == {
        enc_row.cell_id}
    # the three updates of one input share one Algorithm 1: LiLMaps* records its decoder
    # track, LiLMaps and LiLMaps^mean replay it
    for inp in ("GT", "SEM", "ENC"):
        leader = grid.cells[by_label[f"LiLMaps*_{inp}"]]
        assert leader.record_track and "decoder_track" not in leader.requires
        for label in (f"LiLMaps_{inp}", f"LiLMaps^mean_{inp}"):
            follower = grid.cells[by_label[label]]
            assert follower.requires["decoder_track"] == by_label[f"LiLMaps*_{inp}"]
            assert not follower.record_track
    assert sum(c.record_track for c in grid.cells.values()) == 3  # nothing else records
    followers = {by_label[f"{u}_{i}"] for u in ("LiLMaps", "LiLMaps^mean")
                 for i in ("GT", "SEM", "ENC")}
    assert {cid for cid, c in grid.cells.items() if c.requires} == {by_label[
        "LiLMaps^simple_Pretrained[scannet20]"], by_label["LiLMaps^simple_Pretrained[nuscenes16]"],
        *enc_cells, *followers}
    # hand-out order: prerequisites, the ENC cell that runs Algorithm 1 for its input's
    # updates (the sweep's ENC cells off the default tau run their own), the other cells
    # that optimise a map, then the baselines (and the tau sweep's counting cells)
    order = grid.schedule()
    assert sorted(order) == sorted(grid.cells)
    ranks = [run_rank(grid.cells[cid]) for cid in order]
    assert ranks == sorted(ranks) and ranks.count(0) == 3
    lil_enc = {cid for cid in enc_cells if grid.cells[cid].method == "lilmaps"
               and "decoder_track" not in grid.cells[cid].requires}
    assert len(lil_enc) == 1 + 4 and by_label["LiLMaps*_ENC"] in lil_enc
    assert set(order[3:3 + len(lil_enc)]) == lil_enc and ranks.count(1) == len(lil_enc)
    assert run_rank(grid.cells[by_label["LiLMaps_ENC"]]) == 2
    assert run_rank(grid.cells[by_label["LiLMaps^simple_Adaptive"]]) == 2
    assert run_rank(grid.cells[by_label["Fusion3D_ENC"]]) == 3
    counting = build_grid([scene], GridOptions(sweep_counts_only=True))
    swept = {r.cell_id for r in counting.rows if r.table == "tau" and r.tau != 0.02}
    assert len(swept) == 8 and {run_rank(counting.cells[c]) for c in swept} == {3}
    assert set(counting.schedule()[-len(swept):]) <= {
        cid for cid, c in counting.cells.items() if run_rank(c) == 3}
    # configs carry the row's settings
    spec = grid.cells[by_label["LiLMaps*_SEM"]]
    assert spec.config["update"] == "none" and spec.config["inputs"]["variant"] == "sem"
    simple = grid.cells[by_label["LiLMaps^simple_Pretrained"]]
    assert simple.config["decoder"]["kind"] == "simple"
    assert simple.config["decoder_init"] == "pretrained"
    assert grid.cells[by_label["tau=0.1_ENC"]].config["tau"] == 0.1
    assert grid.n_classes == {"tiny": 3}
    assert grid.notes == []


def test_cell_ids_are_stable_and_follow_the_spec(scene: Path) -> None:
    a = build_grid([scene], GridOptions())
    b = build_grid([scene], GridOptions())
    assert list(a.cells) == list(b.cells)
    assert all(cid.startswith(("lilmaps-", "fusion3d-", "vlmaps2d-", "vocab-", "encode-"))
               for cid in a.cells)
    assert "lilmaps-sem-none-full-adaptive-tau0.02-" in " ".join(a.cells)
    # another seed or another dataset state gives other ids
    c = build_grid([scene], GridOptions(seeds=(1,)))
    assert not set(a.cells) & set(c.cells)
    st = scene.stat()
    os.utime(scene, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    d = build_grid([scene], GridOptions())
    assert not set(a.cells) & set(d.cells)
    # the hash covers the spec exactly
    spec = next(iter(a.cells.values()))
    assert cell_id(CellSpec.from_dict(spec.to_dict())) == cell_id(spec)


def test_encoder_features_given_as_a_file_are_not_encoded_again(scene: Path) -> None:
    grid = build_grid([scene], GridOptions(encoder="features:/data/lseg.h5", max_frames=7))
    assert grid.rows_of("encoder") == []
    assert not any(c.method == "encode" or c.requires.get("features")
                   for c in grid.cells.values())
    enc = grid.cells[next(r.cell_id for r in grid.rows if r.label == "LiLMaps_ENC")]
    assert enc.config["inputs"]["encoder"] == "features:/data/lseg.h5"
    # another spec: its encode cell covers the frames the ENC cells map
    grid = build_grid([scene], GridOptions(encoder="simulated:noise=0", max_frames=7))
    (row,) = grid.rows_of("encoder")
    assert grid.cells[row.cell_id].config["encoder"] == "simulated:noise=0"
    assert grid.cells[row.cell_id].config["max_frames"] == 7


def test_enc_cells_from_the_encode_cell_give_the_same_results(tmp_path: Path) -> None:
    """Real cells: each ENC cell reads the scene's features computed once, and its metrics,
    map and feature count equal those of the same cell running the encoder itself."""
    scene = tiny_scene(tmp_path / "tiny.h5")
    opts = GridOptions(inputs=("encoder",), updates=("ema",), baselines=("fusion3d",),
                       sweep_inputs=(), decoders=False, map_iters=3, decoder_iters=3)
    grid = build_grid([scene], opts)
    assert [c.method for c in grid.cells.values()] == ["encode", "lilmaps", "fusion3d"]
    out = run_grid(grid, tmp_path / "out", SequentialExecutor(), threads=1)
    assert out.failed == {}
    (enc_row,) = grid.rows_of("encoder")
    assert out.results[enc_row.cell_id].frames == 2
    for cid, cell in grid.cells.items():
        if cell.method == "encode":
            continue
        cached = out.results[cid]
        alone = runs.run_cell(CellSpec.from_dict({**cell.to_dict(), "requires": {}}),
                              tmp_path / "alone", threads=1)
        a, b = dict(cached.metrics), dict(alone.metrics)
        # what may differ: the encoder spec in the map's config, the wall time
        assert a.pop("map_config")["inputs"]["encoder"].startswith("features:")
        assert b.pop("map_config")["inputs"]["encoder"] == "simulated"
        sa, sb = a.pop("map_stats", {}), b.pop("map_stats", {})
        for timing in ("seconds", "fps"):
            sa.pop(timing, None), sb.pop(timing, None)
        assert a == b and sa == sb and set(a) >= {"accuracy", "miou", "per_class"}
        assert cached.map_bytes == alone.map_bytes
        assert cached.known_features == alone.known_features


def test_quick_options_shrink_the_run(scene: Path) -> None:
    grid = build_grid([scene], GridOptions.quick())
    cfg = next(c.config for c in grid.cells.values() if c.method == "lilmaps")
    assert (cfg["max_frames"], cfg["map_iters"], cfg["decoder_iters"]) == (20, 20, 30)
    assert sorted({r.tau for r in grid.rows_of("tau")}) == [0.01, 0.02, 0.05]
    base = next(c.config for c in grid.cells.values() if c.method == "fusion3d")
    assert base["max_frames"] == 20
    # off the default tau the sweep only counts features: no iterations, no evaluation
    tau_cells = {r.tau: grid.cells[r.cell_id] for r in grid.rows_of("tau") if r.input == "GT"}
    assert [(c.config["map_iters"], c.config["decoder_iters"], c.evaluate)
            for _, c in sorted(tau_cells.items())] == [(0, 0, False), (20, 30, True),
                                                        (0, 0, False)]
    by_label = {r.label: r.cell_id for r in grid.rows}
    assert by_label["tau=0.02_GT"] == by_label["LiLMaps_GT"]


def test_grid_notes_a_scene_whose_gt_lies_on_voxel_faces(tmp_path: Path) -> None:
    on_grid = tiny_scene(tmp_path / "cad.h5", floor_at_zero=True)
    grid = build_grid([on_grid], GridOptions())
    assert len(grid.notes) == 1
    assert grid.notes[0].startswith(f"{on_grid}: z 33.3 % of the GT points lie on 5 cm voxel")
    assert "--world-offset" in grid.notes[0]


def test_grid_notes_for_missing_inputs(tmp_path: Path, clip_dir: Path) -> None:
    no_sem = tiny_scene(tmp_path / "nosem.h5", semantic=False)
    grid = build_grid([no_sem], GridOptions())
    assert not [r for r in grid.rows if r.input == "SEM"]
    assert grid.notes == ["nosem: SEM rows skipped: the dataset has no semantic images"]
    table = tiny_scene(tmp_path / "table.h5", text_encoder="table:/x/matterport21.npz")
    grid = build_grid([table], GridOptions(other_vocabularies=("scannet20",)))
    assert [r.label for r in grid.rows_of("decoders")] == [
        "LiLMaps^simple_Adaptive", "LiLMaps^simple_Pretrained"]
    assert "give the other vocabulary's table with --other-labels" in grid.notes[0]
    other = clip_dir / "scannet20_vitb32.npz"
    grid = build_grid([table], GridOptions(other_vocabularies=(str(other),)))
    vocab = next(c.vocab for c in grid.cells.values() if c.method == "vocab-decoder")
    assert vocab is not None and vocab["name"] == "scannet20_vitb32"
    assert vocab["path"] == str(other.resolve()) and len(vocab["sha256"]) == 64
    with pytest.raises(LilmapsError, match="neither a built-in vocabulary"):
        build_grid([table], GridOptions(other_vocabularies=("nope",)))
    # two scenes with the same stem get distinct names
    (tmp_path / "b").mkdir()
    twin = tiny_scene(tmp_path / "b" / "nosem.h5", semantic=False)
    grid = build_grid([no_sem, twin], GridOptions(decoders=False, taus=(0.02,)))
    assert list(grid.scenes) == ["nosem", "nosem_2"]


# -- running and resuming -----------------------------------------------------------------

def fake_result(cell: CellSpec, workdir: str | Path) -> CellResult:
    """A deterministic stand-in for a real cell (no mapping)."""
    cid = cell_id(cell)
    path = runs.map_path(workdir, cid)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"map")
    tau = float(cell.config.get("tau", 0.02))
    metrics = {"accuracy": 0.9, "mean_recall": 0.8, "mean_precision": 0.7, "miou": 0.6,
               "coverage": 1.0, "per_class": {"wall": {"f1": 0.95, "support": 5}}}
    return CellResult(cell_id=cid, spec=cell.to_dict(), map_file=f"cells/{cid}.h5",
                      metrics=None if cell.method == "vocab-decoder" else metrics,
                      summary={}, seconds=1.0, eval_seconds=0.1, frames=2, fps=2.0,
                      peak_rss_mb=100.0, rss_method="vmhwm-reset", map_bytes=1000,
                      file_bytes=3, known_features=int(round(0.1 / tau)))


def test_run_grid_resumes_without_recomputing(scene: Path, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[str] = []

    def counting(cell: CellSpec, workdir: str | Path, **kw: object) -> CellResult:
        calls.append(cell_id(cell))
        for required in cell.requires.values():  # prerequisites' files exist by then
            assert runs.map_path(workdir, required).exists()
        return fake_result(cell, workdir)

    monkeypatch.setattr(runs, "run_cell", counting)
    grid = build_grid([scene], GridOptions())
    out = tmp_path / "out"
    first = run_grid(grid, out, SequentialExecutor())
    assert sorted(calls) == sorted(grid.cells) and len(calls) == 30
    assert first.failed == {} and first.skipped == [] and len(first.results) == 30
    stored = json.loads((out / "cells" / f"{calls[0]}.json").read_text())
    assert stored["cell_id"] == calls[0] and stored["spec"] == grid.cells[calls[0]].to_dict()
    calls.clear()
    second = run_grid(build_grid([scene], GridOptions()), out, SequentialExecutor())
    assert calls == [] and second.computed == [] and len(second.skipped) == 30
    assert {k: v.to_dict() for k, v in second.results.items()} == {
        k: v.to_dict() for k, v in first.results.items()}


def test_failed_cells_are_reported_and_retried(scene: Path, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    grid = build_grid([scene], GridOptions(taus=(0.02,), other_vocabularies=("scannet20",)))
    vocab_id = next(c for c, s in grid.cells.items() if s.method == "vocab-decoder")
    dependant = next(c for c, s in grid.cells.items() if "decoder_init" in s.requires)
    calls: list[str] = []

    def flaky(cell: CellSpec, workdir: str | Path, **kw: object) -> CellResult:
        calls.append(cell_id(cell))
        if cell.method == "vocab-decoder":
            raise LilmapsError("no decoder today", path="x.h5")
        return fake_result(cell, workdir)

    monkeypatch.setattr(runs, "run_cell", flaky)
    out = tmp_path / "out"
    res = run_grid(grid, out, SequentialExecutor())
    assert res.failed == {vocab_id: "x.h5: no decoder today",
                          dependant: f"required job {vocab_id} did not finish"}
    assert dependant not in calls and not (out / "cells" / f"{vocab_id}.json").exists()
    monkeypatch.setattr(runs, "run_cell", lambda cell, workdir, **kw: (
        calls.append(cell_id(cell)), fake_result(cell, workdir))[1])
    calls.clear()
    again = run_grid(grid, out, SequentialExecutor())
    assert calls == [vocab_id, dependant] and again.failed == {}


# -- tables -------------------------------------------------------------------------------

def _res(cid: str, acc: float, miou: float, *, seconds: float = 10.0, frames: int = 20,
         map_bytes: int = 1000, known: int | None = None,
         per_class: dict | None = None) -> CellResult:
    metrics = {"accuracy": acc, "mean_recall": acc - 0.05, "mean_precision": acc - 0.1,
               "miou": miou, "coverage": 0.99, "per_class": per_class or {},
               "n_points": 1000, "n_unmapped": 10}
    return CellResult(cell_id=cid, spec={}, map_file="", metrics=metrics, summary={},
                      seconds=seconds, eval_seconds=1.0, frames=frames, fps=frames / seconds,
                      peak_rss_mb=512.4, rss_method="vmhwm-reset", map_bytes=map_bytes,
                      file_bytes=map_bytes, known_features=known)


def hand_made() -> tuple[list[RowRef], dict[str, CellResult]]:
    rows = [
        RowRef("quality", "apt", "LiLMaps*_GT", "LiLMaps*$_\\textrm{GT}$", "a", "LiLMaps", "GT",
               update="none", tau=0.02),
        RowRef("quality", "apt", "LiLMaps_GT", "LiLMaps$_\\textrm{GT}$", "b", "LiLMaps", "GT",
               update="ema", tau=0.02),
        RowRef("quality", "apt", "Fusion3D_GT", "Fusion3D$_\\textrm{GT}$", "c", "Fusion3D",
               "GT"),
        RowRef("quality", "apt", "LiLMaps_SEM", "LiLMaps$_\\textrm{SEM}$", "d", "LiLMaps",
               "SEM", update="ema", tau=0.02),
        RowRef("tau", "apt", "tau=0.02_GT", "", "b", "LiLMaps", "GT", update="ema", tau=0.02),
        RowRef("tau", "apt", "tau=0.05_GT", "", "e", "LiLMaps", "GT", update="ema", tau=0.05),
    ]
    results = {
        "a": _res("a", 0.97, 0.93, known=12),
        "b": _res("b", 0.955, 0.9012, known=12, map_bytes=2048),
        "c": _res("c", 0.96, 0.91, seconds=4.0, map_bytes=3 * 2**20),
        # "d" failed: shows as missing
        "e": _res("e", 0.5, 0.4, known=7),
    }
    return rows, results


def test_quality_table_renderings_exact() -> None:
    rows, results = hand_made()
    t = quality_table(rows, results)
    assert to_markdown(t) == (
        "### Map quality (A / mR / mP / mIoU / coverage in %)\n\n"
        "| Method | apt A | apt mR | apt mP | apt mIoU | apt Cov |\n"
        "|---|---:|---:|---:|---:|---:|\n"
        "| LiLMaps\\*\\_GT | 97.0 | 92.0 | 87.0 | 93.0 | 99.0 |\n"
        "| LiLMaps\\_GT | 95.5 | 90.5 | 85.5 | 90.1 | 99.0 |\n"
        "| Fusion3D\\_GT | 96.0 | 91.0 | 86.0 | 91.0 | 99.0 |\n"
        "| LiLMaps\\_SEM | - | - | - | - | - |\n\n"
        "region: support · seeds: 0 (n = 1) · 95 % CI: stratified bootstrap over seeds "
        "within scenes, 2000 resamples\n")
    # one seed: std 0 and the interval is the value itself
    spread_cols = lambda m: f"apt {m},apt {m}_std,apt {m}_ci_low,apt {m}_ci_high"  # noqa: E731
    assert to_csv(t) == (
        ",".join(["Method", *(spread_cols(m) for m in ("A", "mR", "mP", "mIoU", "Cov"))])
        + "\n"
        "LiLMaps*_GT,97.00,0.00,97.00,97.00,92.00,0.00,92.00,92.00,87.00,0.00,87.00,87.00,"
        "93.00,0.00,93.00,93.00,99.00,0.00,99.00,99.00\n"
        "LiLMaps_GT,95.50,0.00,95.50,95.50,90.50,0.00,90.50,90.50,85.50,0.00,85.50,85.50,"
        "90.12,0.00,90.12,90.12,99.00,0.00,99.00,99.00\n"
        "Fusion3D_GT,96.00,0.00,96.00,96.00,91.00,0.00,91.00,91.00,86.00,0.00,86.00,86.00,"
        "91.00,0.00,91.00,91.00,99.00,0.00,99.00,99.00\n"
        "LiLMaps_SEM" + "," * 20 + "\n")
    assert to_latex(t) == (
        "% Map quality (A / mR / mP / mIoU / coverage in %)\n"
        "\\begin{table}[t]\n\\centering\n"
        "\\caption{Map quality (A / mR / mP / mIoU / coverage in \\%)}\n"
        "\\label{tab:map_quality}\n"
        "\\begin{tabular}{lrrrrr}\n\\toprule\n"
        " & \\multicolumn{5}{c}{apt} \\\\\n"
        "\\cmidrule(lr){2-6}\n"
        "Method & A & mR & mP & mIoU & Cov \\\\\n\\midrule\n"
        "LiLMaps*$_\\textrm{GT}$ & 97.0 & 92.0 & 87.0 & 93.0 & 99.0 \\\\\n"
        "LiLMaps$_\\textrm{GT}$ & 95.5 & 90.5 & 85.5 & 90.1 & 99.0 \\\\\n"
        "Fusion3D$_\\textrm{GT}$ & 96.0 & 91.0 & 86.0 & 91.0 & 99.0 \\\\\n"
        "\\midrule\n"
        "LiLMaps$_\\textrm{SEM}$ & -- & -- & -- & -- & -- \\\\\n"
        "\\bottomrule\n\\end{tabular}\n\\end{table}\n")


def test_tau_and_cost_tables_and_results_csv() -> None:
    rows, results = hand_made()
    tau = tau_table(rows, results, {"apt": 9})
    assert to_csv(tau) == ("Scene,tau,GT features,GT features_std,GT features_ci_low,"
                           "GT features_ci_high,GT classes\n"
                           "apt,0.020,12,0.000,12.000,12.000,9\n"
                           "apt,0.050,7,0.000,7.000,7.000,9\n")
    cost = cost_table(rows, results)
    assert to_markdown(cost).splitlines()[2:8] == [
        "| Scene | Variant | Frames | Seconds | Frames/s | Peak RSS (MB) | Map bytes "
        "| Fusion3D / map |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
        "| apt | LiLMaps\\*\\_GT | 20 | 10.0 | 2.00 | 512 | 1000 B | 3145.7x |",
        "| apt | LiLMaps\\_GT | 20 | 10.0 | 2.00 | 512 | 2.0 KiB | 1536.0x |",
        "| apt | Fusion3D\\_GT | 20 | 4.0 | 5.00 | 512 | 3.0 MiB | 1.0x |",
        "| apt | LiLMaps\\_SEM | - | - | - | - | - | - |"]
    assert "LiLMaps_GT (tau=0.05) | 20 | 10.0" in to_markdown(cost).replace("\\", "")
    assert "3145.7$\\times$" in to_latex(cost)
    lines = results_csv(rows, results).splitlines()
    assert lines[0] == ("scene,seed,method,input,update,accuracy,mean_recall,mean_precision,miou,"
                        "coverage,seconds,map_bytes,label,accuracy_mapped,tables,decoder,"
                        "decoder_init,tau,known_features,frames,fps,peak_rss_mb,eval_seconds,"
                        "cell_id,accuracy_common,miou_common,common_coverage,mean_f1,fmiou")
    assert lines[2] == ("apt,0,LiLMaps,GT,ema,0.955000,0.905000,0.855000,0.901200,0.990000,"
                        "10.000,2048,LiLMaps_GT,0.964646,quality;tau,,,0.02,12,20,2.000,512.4,"
                        "1.000,b,,,,,")  # no common support, no mF1/fmIoU in the stand-in
    assert len(lines) == 1 + 4  # a, b, c, e: one line per finished cell
    assert human_bytes(1023) == "1023 B" and human_bytes(1536) == "1.5 KiB"


def test_decoders_table_names_low_f1_classes() -> None:
    per = {"wall": {"f1": 0.99, "support": 10}, "floor": {"f1": 0.9, "support": 10},
           "sofa": {"f1": 0.85, "support": 10}, "picture": {"f1": 0.75, "support": 10},
           "towel": {"f1": 0.6, "support": 3}, "shelf": {"f1": 0.1, "support": 2},
           "lamp": {"f1": 0.3, "support": 2}, "bus": {"f1": 0.0, "support": 0}}
    assert f1_ranges(per) == ["2", "1", "1 (picture)", "1 (towel)", "2 (lamp, shelf)"]
    rows = [RowRef("decoders", "apt", "LiLMaps^simple_Adaptive",
                   "LiLMaps$^\\textrm{simple}_\\textrm{Adaptive}$", "x", "LiLMaps", "GT"),
            RowRef("decoders", "apt", "LiLMaps^simple_Pretrained[nuscenes16]",
                   "LiLMaps$^\\textrm{simple}_\\textrm{Pretrained[nuscenes16]}$", "y",
                   "LiLMaps", "GT")]
    t = decoders_table(rows, {"x": _res("x", 0.9, 0.8, per_class=per)})
    assert to_csv(t) == ("Scene,Decoder,100-90,90-80,80-70,70-50,50-0\n"
                         "apt,LiLMaps^simple_Adaptive,2,1,1 (picture),1 (towel),"
                         "\"2 (lamp, shelf)\"\n"
                         "apt,LiLMaps^simple_Pretrained[nuscenes16],,,,,\n")
    latex = to_latex(t)
    assert "Scene & Decoder & 100--90 & 90--80 & 80--70 & 70--50 & 50--0 \\\\" in latex
    assert ("apt & LiLMaps$^\\textrm{simple}_\\textrm{Adaptive}$ & 2 & 1 & 1 (picture) & "
            "1 (towel) & 2 (lamp, shelf) \\\\") in latex


# -- plots --------------------------------------------------------------------------------

def test_tau_sweep_plot_writes_png(tmp_path: Path) -> None:
    counts = {"apt": {"GT": {0.005: 30, 0.02: 12, 0.1: 8}, "ENC": {0.005: 900, 0.02: None,
                                                                  0.1: 40}}}
    out = tau_sweep_plot(counts, {"apt": 9}, tmp_path / "tau.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert [p.name for p in tmp_path.iterdir()] == ["tau.png"]  # no temp files left
    f1 = f1_per_class_plot({"a": {"wall": {"f1": 0.9, "support": 3},
                                  "bus": {"f1": 0.0, "support": 0}},
                            "b": {"wall": {"f1": 0.5, "support": 3}}}, tmp_path / "f1.png")
    assert f1.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_files(scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from lilmaps_cli.evaluation.report import make_manifest, write_report

    monkeypatch.setattr(runs, "run_cell", lambda cell, workdir, **kw: fake_result(cell, workdir))
    opts = GridOptions(taus=(0.01, 0.02), other_vocabularies=("scannet20",))
    grid = build_grid([scene], opts)
    out = tmp_path / "out"
    res = run_grid(grid, out, SequentialExecutor())
    manifest = make_manifest(grid, opts, executor="local", argv=["lilmaps", "eval"])
    report = write_report(out, grid, res.results, manifest=manifest)
    names = sorted(p.name for p in report.files.values())
    assert names == ["cost.csv", "decoders.csv", "f1_per_class.png", "manifest.json",
                     "map_quality.csv", "report.md", "results.csv", "tables.tex",
                     "tau_sweep.csv", "tau_sweep.png", "views.json"]
    md = (out / "report.md").read_text()
    # the tiny scene's two frames see a plane its GT points (a cube's volume) rarely touch
    assert "## SEM input: views per voxel" in md and "median 2 (mean 2.0, 2 frames)" in md
    assert "SEM views per" in md  # in the update's expected-result line too
    assert set(report.views) == {"tiny"} and "nan" not in md
    for title in ("### Map quality", "### Decoders", "### Stored features", "### Cost"):
        assert title in md
    m = json.loads((out / "manifest.json").read_text())
    assert set(m["versions"]) >= {"python", "torch", "numpy", "lilmaps-cli", "embreex"}
    assert m["host"]["cpu"]["precision_auto"] in ("bf16", "fp32")
    with Dataset(scene) as ds:
        contents = {"frames": ds.n_frames, "width": ds.width, "height": ds.height,
                    "gt_points": len(ds.gt_labels), "digest": ds.content_digest()}
    assert m["scene_contents"] == {"tiny": contents}
    assert m["seeds"] == [0] and m["command"] == ["lilmaps", "eval"]
    assert set(m["cells"]) == set(grid.cells)
    assert len((out / "results.csv").read_text().splitlines()) == 1 + len(grid.cells)
    assert not list(out.glob(".*.tmp"))


def test_a_scene_digest_names_its_contents_not_its_file(tmp_path: Path) -> None:
    """The same scene written twice (another path, another time) has one digest; a GT
    point moved by one float32 step, a pose or a label name changed, gives another."""
    from dataclasses import replace

    a, b = tiny_scene(tmp_path / "a.h5"), tiny_scene(tmp_path / "b.h5")
    with Dataset(a) as da, Dataset(b) as db:
        assert da.content_digest() == db.content_digest()
        header = da.header()
        frames = list(da.frames())
    digests = set()
    for change in ("gt", "pose", "name"):
        h = replace(header)
        fr = list(frames)
        if change == "gt":
            h.gt_points = header.gt_points.copy()
            h.gt_points[7, 1] = np.nextafter(h.gt_points[7, 1], np.float32(2))
        elif change == "pose":
            pose = frames[1].pose.copy()
            pose[0, 3] += 1e-3
            fr[1] = Frame(index=1, pose=pose, depth=frames[1].depth,
                          semantic=frames[1].semantic)
        else:
            h.label_names = ["wall", "floor", "couch"]
        path = tmp_path / f"{change}.h5"
        write_dataset(path, h, fr)
        with Dataset(path) as dc:
            digests.add(dc.content_digest())
    with Dataset(a) as da:
        assert len(digests) == 3 and da.content_digest() not in digests


def test_load_results_from_csv_and_from_cells(scene: Path, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    from lilmaps_cli.evaluation import load_results
    from lilmaps_cli.evaluation.report import make_manifest, write_report
    from lilmaps_cli.evaluation.results import RESULT_COLUMNS

    monkeypatch.setattr(runs, "run_cell", lambda cell, workdir, **kw: fake_result(cell, workdir))
    opts = GridOptions(taus=(0.01, 0.02), other_vocabularies=("scannet20",))
    grid = build_grid([scene], opts)
    out = tmp_path / "out"
    with pytest.raises(LilmapsError, match="neither results.csv nor cells"):
        load_results(out)
    res = run_grid(grid, out, SequentialExecutor())
    # before the report: from cells/*.json, labels and inputs from the cell specs
    cells = load_results(out)
    assert list(cells.columns) == list(RESULT_COLUMNS) and len(cells) == len(grid.cells)
    assert (cells["tables"] == "").all()
    write_report(out, grid, res.results, manifest=make_manifest(grid, opts, executor="local",
                                                                argv=["lilmaps"]))
    df = load_results(out)
    assert list(df.columns) == list(RESULT_COLUMNS) and len(df) == len(grid.cells)
    assert str(df["miou"].dtype) == "float64" and str(df["known_features"].dtype) == "Int64"
    # no update rule: 2 baselines x 3 inputs, the vocabulary decoder, the encoder features
    assert df["update"].tolist().count("") == 8
    assert df[df["method"] == "encoder"]["label"].tolist() == ["encoder features [simulated]"]
    quality = df[df["tables"].str.contains("quality")]
    wide = quality.pivot_table(index=["method", "update"], columns="input", values="miou")
    assert wide.shape == (5, 3) and (wide == 0.6).all().all()  # fake_result's mIoU
    assert list(wide.columns) == ["ENC", "GT", "SEM"]
    # the vocabulary decoder: no metrics; the tau=0.01 cells: 0.1 / 0.01 known features
    vocab = df[(df["method"] == "LiLMaps") & (df["decoder_init"] == "scannet20")]
    assert vocab["accuracy"].isna().tolist() == [True, False]
    assert df.loc[df["tau"] == 0.01, "known_features"].tolist() == [10, 10]
    # the same cells and numbers either way; the cells' labels for the quality rows agree
    a, b = df.set_index("cell_id"), cells.set_index("cell_id").loc[df["cell_id"]]
    for col in ("scene", "method", "input", "update", "decoder", "decoder_init", "tau",
                "accuracy", "miou", "map_bytes", "known_features", "frames"):
        pd_equal = (a[col] == b[col]) | (a[col].isna() & b[col].isna())
        assert pd_equal.all(), col
    q = a["tables"].str.startswith("quality")
    assert (a.loc[q, "label"] == b.loc[q, "label"]).all()


# -- the eval command -----------------------------------------------------------------------

@pytest.fixture()
def eval_app():
    import typer

    from lilmaps_cli.commands.evaluate import eval_command

    app = typer.Typer()
    app.command()(eval_command)
    return app


@pytest.mark.parametrize(("args", "message"), [
    (["m.h5"], "--dataset SCENE.h5 is required"),
    ([], "missing MAP.h5"),
    (["a.h5", "b.h5", "--dataset", "s.h5"], "exactly one MAP.h5"),
    (["m.h5", "--dataset", "s.h5", "--jobs", "2", "--quick"], "--quick, --jobs only apply"),
    (["--ablation", "s.h5"], "needs an output directory"),
    (["--ablation", "-o", "out"], "at least one prepared scene"),
    (["--ablation", "s.h5", "-o", "out", "--json", "x.json"], "--json does not apply"),
    (["--ablation", "s.h5", "-o", "out", "--executor", "slurm"], "unknown --executor"),
    (["--ablation", "s.h5", "-o", "out", "--ray-address", "auto"], "need --executor ray"),
    (["--ablation", "s.h5", "-o", "out", "--executor", "ray", "--jobs", "2"],
     "--jobs is for the local executor"),
    (["--ablation", "s.h5", "-o", "out", "--taus", "0.1,x"], "comma-separated numbers"),
])
def test_eval_rejects_wrong_combinations(eval_app, args: list[str], message: str) -> None:
    from typer.testing import CliRunner

    res = CliRunner().invoke(eval_app, args)
    assert res.exit_code == 2, res.output
    assert message in " ".join(res.output.split())


def test_eval_one_map_prints_and_writes_json(eval_app, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from lilmaps_cli.baselines.build import build_baseline
    from lilmaps_cli.config import BaselineConfig, InputConfig

    scene = tiny_scene(tmp_path / "tiny.h5")
    m = tmp_path / "fusion.h5"
    build_baseline("fusion3d", scene, m, BaselineConfig(inputs=InputConfig(
        variant="sem", pixel_stride=1)))
    out = tmp_path / "metrics.json"
    res = CliRunner().invoke(eval_app, [str(m), "--dataset", str(scene), "--json", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    for key in ("accuracy", "mean_recall", "mean_precision", "miou", "coverage", "per_class",
                "map_config", "dataset_source"):
        assert key in data
    assert data["dataset_source"] == "test:tiny"
    assert "per class" in res.output and "mIoU" in res.output
    res = CliRunner().invoke(eval_app, [str(m), "--dataset", str(scene), "--labels",
                                        "wall,floor"])
    assert res.exit_code == 0 and "sofa" not in res.output.split("per class")[1]


# -- GT restricted to what the frames observe ---------------------------------------------

def test_observed_mask_and_restricted_copy(tmp_path: Path) -> None:
    from lilmaps_cli.datasets.observed import OBSERVED_TEST, observed_mask, restrict_gt_to_observed
    from lilmaps_cli.datasets.store import open_dataset

    # camera at the origin looking along +z at a wall 1 m away (8x6 px, fx = 4)
    pts = np.array([[0.0, 0.0, 1.0],     # on the wall, in view: seen
                    [0.1, 0.1, 1.005],   # 5 mm off the wall surface: within tol, seen
                    [0.1, 0.1, 1.02],    # 2 cm behind it (a wall behind a picture): hidden
                    [0.0, 0.0, 2.0],     # behind the wall: hidden
                    [5.0, 0.0, 1.0],     # outside the image: unseen
                    [0.0, 0.0, -1.0]],   # behind the camera: unseen
                   np.float32)
    header = DatasetHeader(source="test:wall", label_names=["wall", "sofa"],
                           label_embeddings=np.eye(2, 4, dtype=np.float32), gt_points=pts,
                           gt_labels=np.array([0, 0, 0, 1, 1, 0], np.int32),
                           intrinsics=np.array([[4.0, 0, 4], [0, 4, 3], [0, 0, 1]]), width=8,
                           height=6, extra={"k": 1})
    frames = [Frame(index=0, pose=np.eye(4), depth=np.ones((6, 8), np.float32),
                    semantic=np.zeros((6, 8), np.int32))]
    src, dst = tmp_path / "wall.h5", tmp_path / "wall_obs.h5"
    write_dataset(src, header, frames)
    with open_dataset(src) as ds:
        assert observed_mask(ds).tolist() == [True, True, False, False, False, False]
        assert observed_mask(ds, tol=0.05).tolist() == [True, True, True, False, False, False]
        assert observed_mask(ds, tol=0.002).tolist() == [True, False, False, False, False,
                                                         False]
        assert observed_mask(ds, max_depth=0.5).tolist() == [False] * 6
    assert restrict_gt_to_observed(src, dst) == (2, 6)
    with open_dataset(dst) as ds:
        np.testing.assert_array_equal(ds.gt_points, pts[:2])
        assert ds.gt_labels.tolist() == [0, 0] and ds.n_frames == 1 and ds.has_semantic
        assert ds.extra["k"] == 1
        assert {k: ds.extra["gt_observed"][k] for k in ("kept", "total", "tol", "test")} == \
            {"kept": 2, "total": 6, "tol": 0.01, "test": OBSERVED_TEST}
        np.testing.assert_array_equal(ds.frame(0).depth, frames[0].depth)


def test_observed_mask_follows_an_oblique_surface_and_not_a_depth_edge() -> None:
    from lilmaps_cli.datasets.observed import frame_observes

    k = np.array([[4.0, 0, 4], [0, 4, 3], [0, 0, 1]])
    rng = np.random.default_rng(0)
    # a wall tilted about the camera's y axis: Z = 1 + 0.3 X. Its depth changes by about
    # 7 cm a pixel, so a point half a pixel off the pixel's centre differs from the pixel's
    # depth by about 4 cm: only the surface's slope explains it
    cols = np.arange(8) + 0.5
    depth = np.tile((1.0 / (1.0 - 0.3 * (cols - 4) / 4)).astype(np.float32), (6, 1))
    frame = Frame(index=0, pose=np.eye(4), depth=depth, semantic=np.zeros((6, 8), np.int32))
    u, v = rng.uniform(1, 7, 200), rng.uniform(1, 5, 200)  # sub-pixel positions
    xn, yn = (u - 4) / 4, (v - 3) / 4
    z = 1.0 / (1.0 - 0.3 * xn)
    on_wall = np.stack([xn * z, yn * z, z], axis=1)
    behind = on_wall * ((z + 0.02) / z)[:, None]  # 2 cm deeper along the same rays
    assert frame_observes(on_wall, frame, k, 8, 6).all()
    assert not frame_observes(behind, frame, k, 8, 6).any()
    off_centre = np.abs(u - (np.floor(u) + 0.5)) > 0.25  # the pixel's own depth disagrees
    assert (np.abs(depth[0, np.floor(u).astype(int)] - z)[off_centre] > 0.01).all()

    # a depth edge: columns 0-3 show an occluder at 1 m, columns 4-7 a wall at 2 m. A wall
    # point in column 4 takes the flat slope of the wall's side, not the edge's
    edge = np.where(np.arange(8) < 4, 1.0, 2.0).astype(np.float32)
    frame = Frame(index=0, pose=np.eye(4), depth=np.tile(edge, (6, 1)),
                  semantic=np.zeros((6, 8), np.int32))
    pts = np.array([[(4.1 - 4) / 4 * 2.0, 0.0, 2.0],    # on the wall, left part of column 4
                    [(3.9 - 4) / 4 * 1.0, 0.0, 1.0],    # on the occluder, column 3
                    [(3.9 - 4) / 4 * 2.0, 0.0, 2.0]])   # wall behind the occluder: hidden
    assert frame_observes(pts, frame, k, 8, 6).tolist() == [True, True, False]


def test_eval_ablation_cli_runs_grid_and_resumes(eval_app, scene: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    calls: list[str] = []

    def fake(cell: CellSpec, workdir: str | Path, *, on_progress=None, **kw: object
             ) -> CellResult:
        calls.append(cell_id(cell))
        if on_progress is not None:
            on_progress(1, 2, {"loss": -0.5})
            on_progress(2, 2, {"loss": -0.9})
        return fake_result(cell, workdir)

    monkeypatch.setattr(runs, "run_cell", fake)
    out = tmp_path / "abl"
    args = ["--ablation", str(scene), "-o", str(out), "--quick", "--taus", "0.02,0.1",
            "--other-labels", "scannet20", "--seeds", "3"]
    res = CliRunner().invoke(eval_app, args)
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "ablation: 22 cells (0 already done)" in text
    assert "Map quality" in text and "Cost per variant" in text
    assert len(calls) == 22
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["options"]["seeds"] == [3] and manifest["options"]["taus"] == [0.02, 0.1]
    assert manifest["options"]["sweep_counts_only"] is True
    calls.clear()
    res = CliRunner().invoke(eval_app, args)
    assert res.exit_code == 0 and calls == []
    assert "ablation: 22 cells (22 already done)" in " ".join(res.output.split())
