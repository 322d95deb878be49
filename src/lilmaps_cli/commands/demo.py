"""``lilmaps demo``: the whole story on a built-in apartment, in minutes.

Prepares the synthetic apartment (fewer, smaller frames than the paper's) and keeps the GT
points its frames observe (:mod:`lilmaps_cli.datasets.observed`: a synthetic mesh has
surfaces no camera sees, a scanned dataset like the paper's Matterport3D has not), runs a
reduced ablation (every row of the paper's tables, the tau sweep and the cost table, with fewer
frames and iterations), prints the tables, checks the expected results, writes the plots
and a query example, and says where everything is. ``--full`` runs the paper's settings
(300 frames of 640x480, 100 mapping and decoder iterations per frame). Every cell runs once
per seed (``--seeds``; three by default), so each number carries its spread and each claim
is judged against its noise (:mod:`lilmaps_cli.evaluation.claims`); ``--scenes N`` adds the
procedural layouts ``random-1`` .. ``random-(N-1)`` beside the apartment. Rerunning the same
command reuses what is already done (the scenes and every finished cell).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import typer
from rich.markup import escape

from ..errors import LilmapsError
from ..fileio import check_outputs
from ..validate.options import integer
from .common import console, guarded, locked_output, out


@dataclass(frozen=True)
class DemoSize:
    """How big the demo is: the scene and the ablation's iteration counts."""

    name: str
    frames: int | None  # None: the source's own count (300)
    width: int
    height: int
    density: float  # GT points per m^2
    map_iters: int | None  # None: the paper's defaults (MappingConfig)
    decoder_iters: int | None
    pixel_stride: int | None  # None: MappingConfig's default (2)
    # from 0.01: below the simulated encoder's own cell-to-cell distance nearly every cell
    # is a new feature, and that count alone outlasts the run (eval --ablation --taus runs it)
    taus: tuple[float, ...] = (0.01, 0.02, 0.05, 0.1)
    other_vocabularies: tuple[str, ...] = ("scannet20", "nuscenes16")
    sweep_counts_only: bool = True
    # the measurement updates mapped: the paper's Table 1 rows (none: LiLMaps*, ema:
    # LiLMaps); the running mean of eq. (2) (LiLMaps^mean) only at the paper's settings
    updates: tuple[str, ...] = ("none", "ema")
    seeds: tuple[int, ...] = (0, 1, 2)  # the runs' seeds (the scenes are fixed)


#: the default demo (sized to run in minutes on two CPU cores; docs/results.md)
REDUCED = DemoSize(name="reduced", frames=20, width=160, height=120, density=400.0,
                   map_iters=14, decoder_iters=40, pixel_stride=1)
#: a smoke run (the end-to-end test)
QUICK = DemoSize(name="quick", frames=12, width=160, height=120, density=300.0,
                 map_iters=16, decoder_iters=40, pixel_stride=1, taus=(0.01, 0.02, 0.05),
                 other_vocabularies=("nuscenes16",), seeds=(0, 1))
#: the paper's settings (300 frames of 640x480, 100 iterations): about an hour on a 2-core
#: CPU. The tau sweep's off-default cells only count features, which gives exactly the
#: counts of full iterations (see GridOptions.sweep_counts_only)
FULL = DemoSize(name="full", frames=None, width=640, height=480, density=2500.0,
                map_iters=None, decoder_iters=None, pixel_stride=None,
                updates=("none", "ema", "mean"), seeds=(0,))

QUERY_TEXT = "a sofa"


def demo_grid_options(size: DemoSize, *, device: str = "auto",
                      seeds: tuple[int, ...] | None = None) -> Any:
    from ..config import InputConfig, MappingConfig
    from ..evaluation.grid import GridOptions

    base = MappingConfig()
    if size.pixel_stride is not None:
        base.inputs = InputConfig(pixel_stride=size.pixel_stride)
    return GridOptions(taus=size.taus, map_iters=size.map_iters,
                       decoder_iters=size.decoder_iters, device=device,
                       seeds=tuple(seeds if seeds is not None else size.seeds),
                       sweep_counts_only=size.sweep_counts_only,
                       other_vocabularies=size.other_vocabularies, updates=size.updates,
                       base=base)


def demo_scene_names(n: int) -> list[str]:
    """The demo's built-in scenes: the apartment, then the random layouts 1 .. n-1."""
    return ["apartment", *(f"random-{k}" for k in range(1, n))]


def prepare_demo_scene(outdir: Path, size: DemoSize, *, name: str = "apartment",
                       seed: int = 0) -> Path:
    """A built-in scene (``synthetic:NAME``) under ``outdir`` with its GT restricted to what
    the frames observe (``--gt-region observed``; named by its size; reused when it is
    there)."""
    from ..config import PrepareOptions
    from ..datasets.prepare import prepare_dataset
    from .common import progress_task

    path = outdir / f"scene_{size.name}_s{seed}" / f"{name}.h5"
    opts = PrepareOptions(seed=seed, frames=size.frames, width=size.width, height=size.height,
                          density=size.density, gt_region="observed")
    if path.exists():
        if _current_scene(path, opts.gt_tol):
            console.print(escape(f"scene: reusing {path}"), highlight=False)
            return path
        console.print(escape(f"scene: {path} was prepared by an earlier version (its GT "
                             "visibility test or its place on the voxel grid); preparing it "
                             "again"), highlight=False)
    with progress_task(f"preparing {name}", unit="frames") as on_progress:
        summary = prepare_dataset(f"synthetic:{name}", path, opts, on_progress=on_progress)
    console.print(f"scene {name}: {summary.frames} frames {summary.width}x{summary.height}, "
                  f"{summary.n_gt_points} GT points observed by the frames, "
                  f"{len(summary.labels)} labels, {summary.seconds:.1f} s -> {path}",
                  highlight=False)
    return path


def _current_scene(path: Path, tol: float) -> bool:
    """The prepared scene at ``path`` is today's: its GT restricted by today's visibility
    rule at ``tol`` (its ``extra["gt_observed"]``) and its world frame off the voxel grid
    (:func:`..datasets.synthetic.in_current_world_frame`)."""
    from ..datasets.observed import OBSERVED_TEST
    from ..datasets.store import Dataset
    from ..datasets.synthetic import in_current_world_frame

    with Dataset(path) as ds:
        rec = ds.extra.get("gt_observed") or {}
        current_frame = in_current_world_frame(ds.extra)
    return rec.get("test") == OBSERVED_TEST and rec.get("tol") == tol and current_frame


def _query_map(grid: Any, results: dict[str, Any]) -> tuple[str, Path] | None:
    """The map the query example runs on: LiLMaps_SEM (realistic input), else LiLMaps_GT."""
    for label in ("LiLMaps_SEM", "LiLMaps_GT", "LiLMaps_ENC"):
        for r in grid.rows_of("quality"):
            if r.label == label and r.cell_id in results:
                return label, Path(results[r.cell_id].map_file)
    return None


@guarded
def demo_command(
    outdir: Path = typer.Option(Path("lilmaps-demo"), "-o", "--out",
                                help="Where the scene, maps, tables and plots go."),
    full: bool = typer.Option(False, "--full",
                              help="The paper's settings (300 frames 640x480, 100 iterations)"
                              ": under an hour on 2 CPU cores."),
    quick: bool = typer.Option(False, "--quick",
                               help="A smaller smoke run (12 frames 160x120, 16 iterations)."),
    jobs: int = typer.Option(2, "--jobs", "-j",
                             help="Local worker processes (each with cores/jobs threads)."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda[:N]."),
    seeds: str | None = typer.Option(
        None, "--seeds", help="Seeds of the runs, comma-separated: every cell runs once per "
        "seed (default 0,1,2; --quick 0,1; --full 0)."),
    scenes: int = typer.Option(
        1, "--scenes", help="Scenes: the apartment and the random layouts random-1 .. "
        "random-(N-1); the quality table gets one column group per scene and their mean."),
) -> None:
    """Prepare a built-in apartment, run a reduced ablation (every row of the paper's
    tables), print the tables, write the plots and a query example."""
    import time

    from .evaluate import parse_seeds

    t0 = time.perf_counter()
    if full and quick:
        raise LilmapsError("--full and --quick exclude each other")
    integer("--jobs", jobs, low=1)
    integer("--scenes", scenes, low=1, high=50)
    run_seeds = parse_seeds(seeds) if seeds is not None else None
    check_outputs({"-o": outdir}, folders=["-o"])
    size = FULL if full else QUICK if quick else REDUCED
    outdir.mkdir(parents=True, exist_ok=True)
    with locked_output(outdir):  # one demo per folder
        _run_demo(outdir, size, seeds=run_seeds, scenes=scenes, device=device, jobs=jobs,
                  t0=t0)


def _run_demo(outdir: Path, size: DemoSize, *, seeds: tuple[int, ...] | None, scenes: int,
              device: str, jobs: int, t0: float) -> None:
    import time

    from ..evaluation.report import expected_checks
    from ..query import query_summary, run_query
    from .evaluate import run_ablation_cli

    scene_files = [prepare_demo_scene(outdir, size, name=n) for n in demo_scene_names(scenes)]
    # "_s0": the scenes' seed, so a folder of an earlier one-seed demo resumes
    results_dir = outdir / f"ablation_{size.name}_s0"
    grid, outcome, report = run_ablation_cli(
        scene_files, results_dir, demo_grid_options(size, device=device, seeds=seeds),
        jobs=jobs)
    checks = expected_checks(grid, report.results, report.views)
    from ..evaluation.tables import checks_table, to_rich

    out.print(to_rich(checks_table(checks)))

    query_files: list[Path] = []
    picked = _query_map(grid, outcome.results)
    if picked is not None:
        label, rel = picked
        stem = "query_" + QUERY_TEXT.split()[-1]
        ply, png = outdir / f"{stem}.ply", outdir / f"{stem}.png"
        try:
            with console.status(f"querying the {label} map for {QUERY_TEXT!r}"):
                res = run_query(results_dir / rel, QUERY_TEXT, ply, png=png)
        except LilmapsError as e:
            console.print(f"[yellow]query example skipped:[/] {escape(str(e))}", highlight=False)
        else:
            query_files = [ply, png]
            best = res.clusters[0] if res.clusters else None
            where = ("" if best is None else
                     f" {query_summary(res)}; the best"
                     + ("" if best.is_query else "-scoring, not the query by the labels,")
                     + " (outlined in the PNG): "
                     f"{best.size} points at "
                     + ", ".join(f"{v:.2f}" for v in best.centroid) + " m, extent "
                     + " x ".join(f"{v:.2f}" for v in best.extent) + " m")
            console.print(f"query {QUERY_TEXT!r} on {label}: the top {res.n_top} of "
                          f"{res.n_points} points;{where}", highlight=False)
    minutes = (time.perf_counter() - t0) / 60
    console.print(f"\n[bold]demo finished in {minutes:.1f} min.[/] Everything is under "
                  f"{outdir}/:", highlight=False)
    lines = [("scene", f) for f in scene_files]
    lines += [("report (all tables)", report.files.get("report.md")),
             ("results (long CSV)", report.files.get("results.csv")),
             ("LaTeX tables", report.files.get("tables.tex")),
             ("figures (Fig. 3, Fig. 4)", results_dir / "figures"),
             ("tau-sweep plot", report.files.get("tau_sweep.png")),
             ("F1 per class", report.files.get("f1_per_class.png")),
             ("maps and per-cell results", results_dir / "cells")]
    lines += [("query example", p) for p in query_files]
    for what, path in lines:
        if path is not None:
            console.print(escape(f"  {what:<26} {path}"), highlight=False)
    console.print(f"  try: lilmaps query {results_dir / rel if picked else 'MAP.h5'} "
                  f"\"a place to sleep\" -o bed.ply --png bed.png", highlight=False)
    missed = [c for c in checks if c.verdict == "miss"]
    unresolved = [c for c in checks if not c.passed and c.verdict != "miss"]
    if missed:
        console.print(f"[yellow]{len(missed)} expected result(s) missed at this size: see "
                      "the table above (reported, not tuned away).[/]", highlight=False)
    if unresolved:
        console.print(f"[yellow]{len(unresolved)} expected result(s) unresolved: their 95 % "
                      "interval straddles the threshold; more seeds (--seeds) narrow it.[/]",
                      highlight=False)
