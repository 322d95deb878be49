"""``lilmaps prepare SOURCE -o scene.h5``: a scene -> the prepared dataset (GT + frames)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import typer

from ..datasets.sources import source_usages
from ..encoders.text import BUILTIN_TABLES
from ..errors import LilmapsError
from .common import console, guarded, locked_output, out, progress_task

BUILTIN_CLIP_HELP = ", ".join(f"clip:{n}" for n in BUILTIN_TABLES)


def parse_resolution(text: str) -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``."""
    parts = text.lower().replace(" ", "").split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise LilmapsError(f"--resolution must be WIDTHxHEIGHT like 640x480, got {text!r}",
                           field="resolution") from None
    if w <= 0 or h <= 0 or w > 8192 or h > 8192:
        raise LilmapsError(f"--resolution must be within 1x1..8192x8192, got {text!r}",
                           field="resolution")
    return w, h


def _numbers(text: str, n: int) -> tuple[float, ...] | None:
    """``"1, 2,3"`` -> ``(1.0, 2.0, 3.0)`` when it is ``n`` finite numbers; else None."""
    try:
        vals = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        return None
    return vals if len(vals) == n and all(math.isfinite(v) for v in vals) else None


def parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    """``"540,540,540,360"`` -> ``(fx, fy, cx, cy)``; ``"fr1"`` -> TUM's fr1 camera."""
    from ..datasets.source_options import TUM_INTRINSICS

    if text.strip().lower() in TUM_INTRINSICS:
        return TUM_INTRINSICS[text.strip().lower()]
    vals = _numbers(text, 4)
    if vals is None or vals[0] <= 0 or vals[1] <= 0:
        raise LilmapsError(f"--intrinsics must be fx,fy,cx,cy with fx, fy > 0 (or "
                           f"{'|'.join(TUM_INTRINSICS)}), got {text!r}", field="intrinsics")
    return vals  # type: ignore[return-value]


def parse_world_offset(text: str) -> tuple[float, float, float]:
    """``"0.0123,0.0123,0.0123"`` -> ``(x, y, z)`` metres."""
    vals = _numbers(text, 3)
    if vals is None:
        raise LilmapsError(f"--world-offset must be X,Y,Z in metres, got {text!r}",
                           field="world_offset")
    return vals  # type: ignore[return-value]


def _summary_table(summary: Any) -> Any:
    from rich.markup import escape
    from rich.table import Table

    t = Table(title="Prepared dataset", show_header=False, title_justify="left")
    t.add_column("what", style="bold")
    t.add_column("value")
    t.add_row("source", escape(summary.source))
    t.add_row("frames", f"{summary.frames} at {summary.width}x{summary.height}")
    t.add_row("frames/s", f"{summary.fps:.2f}")
    t.add_row("GT points", f"{summary.n_gt_points:,}" if summary.has_gt
              else "none (an unlabelled recording)")
    t.add_row("labels" if summary.has_gt else "vocabulary",
              escape(f"{len(summary.labels)}: {', '.join(summary.labels)}"))
    for what, text in summary.notes.items():
        t.add_row(escape(what), escape(text))
    if summary.label_set:
        t.add_row("label set", escape(summary.label_set))
    t.add_row("text encoder", escape(f"{summary.text_encoder} ({summary.embedding_dim}-D)"))
    t.add_row("wall time", f"{summary.seconds:.1f} s")
    t.add_row("file", escape(str(summary.path)))
    return t


@guarded
def prepare_command(
    source: str = typer.Argument(..., help=f"{source_usages(' or ')}; synthetic NAME: "
                                 "apartment, studio, large-house, random, random-N."),
    output: Path = typer.Option(..., "-o", "--out", help="Dataset file (.h5) to write."),
    seed: int = typer.Option(0, help="Random seed (trajectory, GT sampling, semantic noise; "
                             "the layout of synthetic:random)."),
    frames: int | None = typer.Option(None, help="Number of frames (default 300 for synthetic, "
                                      "all for the other sources)."),
    resolution: str = typer.Option("640x480", help="Rendered image size WIDTHxHEIGHT."),
    hfov: float = typer.Option(90.0, help="Horizontal field of view of rendered frames (deg)."),
    text_encoder: str = typer.Option(
        "minilm", help="minilm | clip:NAME, a built-in CLIP table: " + BUILTIN_CLIP_HELP
        + " | table:PATH.npz | openclip:ARCH:WEIGHTS."),
    prompt: str = typer.Option("{}", help='Prompt template, e.g. "a {} in a scene".'),
    density: float = typer.Option(2500.0, help="Ground-truth points per m^2."),
    sem_noise: float = typer.Option(0.1, help="Synthetic: fraction of object-edge pixels "
                                    "with a wrong label (0 disables)."),
    sem_segment_noise: float = typer.Option(
        0.3, help="Synthetic: probability that a visible segment is mislabelled in a view "
                  "(x distance/3 m, more at the border and for small segments; 0 disables)."),
    render: bool = typer.Option(False, "--render", help="scannet without exported frames: "
                                "render a trajectory from the mesh."),
    no_rgb: bool = typer.Option(False, "--no-rgb", help="Do not store RGB images."),
    gt_region: str | None = typer.Option(
        None, "--gt-region", metavar="all|observed",
        help="GT from the whole mesh, or only the points some frame observes (on the "
             "surface its depth shows, within --gt-tol; crops a multi-floor house to the "
             "visited floor) [synthetic: observed, as a scan holds only what was seen; "
             "other sources: all].", show_default=False),
    gt_tol: float = typer.Option(
        0.01, "--gt-tol", metavar="METRES",
        help="--gt-region observed: how closely a point must lie on the surface a frame's "
             "depth shows (0.01 for rendered depth; 0.03-0.05 for sensor depth)."),
    mesh: Path | None = typer.Option(None, "--mesh", help="vlmaps: the Matterport3D "
                                     "house_segmentations/<scene>.ply."),
    category_mapping: Path | None = typer.Option(None, "--category-mapping",
                                                 help="vlmaps: Matterport3D "
                                                 "category_mapping.tsv."),
    intrinsics: str | None = typer.Option(None, "--intrinsics", help="fx,fy,cx,cy "
                                          "(overrides --hfov), or TUM's fr1|fr2|fr3."),
    depth_scale: float | None = typer.Option(None, "--depth-scale", help="tum, replica: "
                                             "depth PNG units per metre [5000, 6553.5]."),
    max_dt: float | None = typer.Option(None, "--max-dt", metavar="SECONDS",
                                        help="tum: colour/pose time match [0.02]."),
    labels: str | None = typer.Option(None, "--labels", metavar="A,B,C",
                                      help="Vocabulary of a recording without GT "
                                      "[--label-set's classes, or matterport21's]."),
    world_offset: str | None = typer.Option(
        None, "--world-offset", metavar="X,Y,Z",
        help="Metres added to every pose and GT point: moves a scene whose floor or walls "
             "lie on the 5 cm voxel faces (a CAD floor at z = 0; `lilmaps info` shows the "
             "share) off the grid, e.g. 0.0123,0.0123,0.0123."),
    label_names: Path | None = typer.Option(None, "--label-names", help="mesh: names file, "
                                            "one label name per line (line i = id i)."),
    label_set: str | None = typer.Option(
        None, "--label-set", metavar="NAME|FILE",
        help="Map the source's categories onto a label set before embedding them: "
             "matterport21 (OpenScene's 21 classes), scannet20, mpcat40, nyu40, or a TSV "
             "file of source_name<TAB>target_name lines (empty target = unlabelled)."),
    scannet20: bool = typer.Option(False, "--scannet20", help="Same as --label-set "
                                   "scannet20 (the ScanNet benchmark's 20 classes)."),
    source_option: list[str] | None = typer.Option(
        None, "--source-option", metavar="KEY=VALUE",
        help="An option of the source's reader (repeatable), e.g. y_up=true (mesh), "
             "semantic_ids=instance (vlmaps), render_semantic=false (scannet), "
             "camera_height=1.2."),
) -> None:
    """Prepare a scene or a recording: RGB-D(-S) frames, ground-truth points (none for
    tum: and replica: recordings) and label embeddings."""
    from ..config import PrepareOptions
    from ..datasets.prepare import prepare_dataset
    from ..datasets.sources import parse_source_spec, source_options
    from ..fileio import check_outputs
    from ..validate.options import check_prepare_options

    width, height = parse_resolution(resolution)
    entry, arg = parse_source_spec(source)  # a bad SOURCE fails before the progress bar appears
    flags: dict[str, Any] = {k: None if v is None else str(v) for k, v in (
        ("mesh", mesh), ("category_mapping", category_mapping), ("label_names", label_names))}
    src_opts = source_options(entry, {**flags, "depth_scale": depth_scale, "max_dt": max_dt},
                              source_option)
    if gt_region is None:  # a synthetic mesh has surfaces no camera sees; a scan has not
        gt_region = "observed" if entry.name == "synthetic" else "all"
    if scannet20:
        if label_set not in (None, "scannet20"):
            raise LilmapsError(f"--scannet20 is --label-set scannet20; it contradicts "
                               f"--label-set {label_set}", field="label_set")
        label_set = "scannet20"
    opts = PrepareOptions(seed=seed, frames=frames, width=width, height=height, hfov_deg=hfov,
                          text_encoder=text_encoder, prompt=prompt, density=density,
                          sem_noise=sem_noise, sem_segment_noise=sem_segment_noise,
                          render=render, with_rgb=not no_rgb, gt_region=gt_region, gt_tol=gt_tol,
                          label_set=label_set,
                          labels=None if labels is None else tuple(labels.split(",")),
                          intrinsics=None if intrinsics is None else parse_intrinsics(intrinsics),
                          world_offset=((0.0, 0.0, 0.0) if world_offset is None
                                        else parse_world_offset(world_offset)),
                          source=src_opts)
    check_prepare_options(opts)
    table = text_encoder.partition(":")[2] if text_encoder.startswith("table:") else None
    given = {f"--source-option {t}": t.partition("=")[2] for t in (source_option or [])}
    check_outputs({"-o": output}, {
        "SOURCE": arg, "--mesh": mesh, "--category-mapping": category_mapping,
        "--label-names": label_names,
        "--label-set": label_set if label_set and Path(label_set).exists() else None,
        "--text-encoder's table": table,
        **{k: v for k, v in given.items() if v and Path(v).exists()}})
    with locked_output(output), progress_task("preparing", unit="frames") as on_progress:
        summary = prepare_dataset(source, output, opts, on_progress=on_progress)
    out.print(_summary_table(summary))
    from rich.markup import escape

    for caution in summary.cautions:
        console.print(f"[yellow]caution:[/] {escape(caution)}", highlight=False)
