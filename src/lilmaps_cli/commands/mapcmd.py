"""``lilmaps map DATASET.h5 -o MAP.h5``: incremental LiLMaps mapping of a prepared dataset."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import typer

from ..config import config_help
from ..encoders.per_pixel import check_pixel_encoder, features_file, pixel_usages
from ..errors import InputFormatError, LilmapsError
from ..mapping.decoders import DECODERS
from .common import console, guarded, locked_output, out, progress_task

INPUTS = ("gt", "sem", "encoder")
UPDATES = ("ema", "ema-printed", "mean", "none")


def _choice(name: str, value: str | None, choices: tuple[str, ...]) -> None:
    if value is not None and value not in choices:
        raise LilmapsError(f"{name} must be one of {', '.join(choices)}, got {value!r}")


def _parse_levels(text: str) -> tuple[int, ...]:
    try:
        levels = tuple(int(v) for v in text.replace(" ", "").split(",") if v)
    except ValueError:
        raise LilmapsError(f"--levels must be comma-separated integers like 8,9,10, got {text!r}"
                           ) from None
    if not levels:
        raise LilmapsError("--levels needs at least one level")
    return levels


def _first_line(e: BaseException) -> str:
    from ..validate import shown

    lines = str(e).strip().splitlines()
    return shown(lines[0], 160)[1:-1] if lines else type(e).__name__


def build_config(options: dict[str, Any], *, config_path: Path | None = None,
                 base: Any = None) -> Any:
    """A MappingConfig from ``base`` (or the TOML file, or the defaults) with every option
    that was given (not None) applied on top."""
    from ..config import MappingConfig, load_toml

    if base is not None:
        cfg = base
    elif config_path is not None:
        if not config_path.is_file():
            raise InputFormatError("no such config file" if not config_path.exists()
                                   else "the config is not a file", path=config_path)
        try:
            cfg = load_toml(MappingConfig, config_path)
        except (ValueError, TypeError) as e:
            raise InputFormatError(f"bad mapping config ({_first_line(e)})",
                                   path=config_path) from e
        except OSError as e:
            raise InputFormatError(f"cannot read the config file ({e.strerror or e})",
                                   path=config_path) from e
    else:
        cfg = MappingConfig()
    o = {k: v for k, v in options.items() if v is not None}
    _choice("--input", o.get("input"), INPUTS)
    _choice("--update", o.get("update"), UPDATES)
    _choice("--decoder", o.get("decoder"), DECODERS.names())
    _choice("--precision", o.get("precision"), ("auto", "fp32", "bf16"))
    _choice("--corner-init", o.get("corner_init"), ("replay", "zero"))
    _choice("--storage", o.get("storage"), ("fp32", "fp16"))
    if "decoder" in o:
        cfg.decoder.kind = o["decoder"]
    simple_fields = {"tau": "tau", "decoder_iters": "decoder_iters", "map_iters": "map_iters",
                     "batch_size": "batch_size", "lr_features": "lr_features",
                     "lr_decoder": "lr_decoder", "update": "update",
                     "decoder_init": "decoder_init", "device": "device", "seed": "seed",
                     "max_frames": "max_frames", "frame_step": "frame_step",
                     "checkpoint_every": "checkpoint_every", "threads": "threads",
                     "precision": "precision", "corner_init": "corner_init",
                     "storage": "storage"}
    for opt, fld in simple_fields.items():
        if opt in o:
            setattr(cfg, fld, o[opt])
    if "levels" in o:
        cfg.octree.levels = _parse_levels(o["levels"])
    if "leaf_size" in o:
        cfg.octree.leaf_size = o["leaf_size"]
    if "feature_size" in o:  # m of whichever decoder is used
        if DECODERS.get(cfg.decoder.kind).own_encoding:
            cfg.decoder.simple_feature_size = o["feature_size"]
        else:
            cfg.octree.feature_size = o["feature_size"]
    if "f_size" in o:
        cfg.decoder.f_size = o["f_size"]
    if "input" in o:
        cfg.inputs.variant = o["input"]
    if "encoder" in o:
        cfg.inputs.encoder = o["encoder"]
    if "pixel_stride" in o:
        cfg.inputs.pixel_stride = o["pixel_stride"]
    return cfg


def _summary_table(summary: Any) -> Any:
    from rich.markup import escape
    from rich.table import Table

    t = Table(title="LiLMaps mapping", show_header=False, title_justify="left")
    t.add_column("what", style="bold")
    t.add_column("value")
    resumed = f" (resumed after {summary.resumed_from})" if summary.resumed_from else ""
    t.add_row("frames", f"{summary.frames}{resumed}")
    t.add_row("wall time", f"{summary.seconds:.1f} s")
    t.add_row("frames/s", f"{summary.fps:.2f}")
    track = {"recorded": ", decoder track recorded",
             "replayed": f", from the decoder track (recorded in "
                         f"{summary.track_decoder_seconds:.1f} s)"}.get(summary.decoder_track, "")
    t.add_row("decoder steps",
              f"{summary.decoder_steps} ({summary.decoder_seconds:.1f} s{track})")
    t.add_row("known features", str(summary.known_features))
    t.add_row("voxels per level", " / ".join(str(v) for v in summary.voxels_per_level))
    t.add_row("map size", f"{summary.map_bytes / 1e6:.2f} MB")
    t.add_row("final loss", f"{summary.final_loss:.4f}")
    t.add_row("peak memory", f"{summary.peak_rss_mb:.0f} MB")
    t.add_row("map file", escape(summary.path))
    return t


@guarded
def map_command(
    dataset: Path = typer.Argument(..., help="Prepared dataset (.h5) from `lilmaps prepare`."),
    output: Path = typer.Option(..., "-o", "--out", help="Map file (.h5) to write."),
    config: Path | None = typer.Option(None, "--config",
                                       help="TOML file of MappingConfig fields (options win)."),
    tau: float | None = typer.Option(None, help=config_help("tau")),
    levels: str | None = typer.Option(None, help=config_help("octree.levels")),
    leaf_size: float | None = typer.Option(None, help=config_help("octree.leaf_size")),
    feature_size: int | None = typer.Option(
        None, help=config_help("octree.feature_size", "decoder.simple_feature_size")),
    f_size: int | None = typer.Option(None, help=config_help("decoder.f_size")),
    decoder_iters: int | None = typer.Option(None, help=config_help("decoder_iters")),
    map_iters: int | None = typer.Option(None, help=config_help("map_iters")),
    batch_size: int | None = typer.Option(None, help=config_help("batch_size")),
    lr_features: float | None = typer.Option(None, help=config_help("lr_features")),
    lr_decoder: float | None = typer.Option(None, help=config_help("lr_decoder")),
    input: str | None = typer.Option(None, "--input", help=config_help("inputs.variant")),
    encoder: str | None = typer.Option(None, help=f"{pixel_usages()}. "
                                       + config_help("inputs.encoder")),
    pixel_stride: int | None = typer.Option(None, help=config_help("inputs.pixel_stride")),
    update: str | None = typer.Option(None, help=config_help("update")),
    decoder: str | None = typer.Option(None, help=f"{DECODERS.choices(' | ')}. "
                                       + config_help("decoder.kind")),
    decoder_init: str | None = typer.Option(None, help=config_help("decoder_init")),
    device: str | None = typer.Option(None, help=config_help("device")),
    seed: int | None = typer.Option(None, help=config_help("seed")),
    max_frames: int | None = typer.Option(None, help=config_help("max_frames")),
    frame_step: int | None = typer.Option(None, help=config_help("frame_step")),
    checkpoint_every: int | None = typer.Option(None, help=config_help("checkpoint_every")),
    threads: int | None = typer.Option(None, help=config_help("threads")),
    precision: str | None = typer.Option(None, help=config_help("precision")),
    corner_init: str | None = typer.Option(None, help=config_help("corner_init")),
    storage: str | None = typer.Option(None, help=config_help("storage")),
    resume: bool = typer.Option(False, "--resume", help="Continue from the last checkpoint "
                                "(MAP.h5.partial, else MAP.h5 itself) to the end or a new "
                                "--max-frames (settings kept; given options must agree)."),
    record_track: Path | None = typer.Option(
        None, "--record-track", help="Also write Algorithm 1's decoder track (.h5): runs "
        "with other --update and otherwise the same settings replay it with "
        "--decoder-track instead of computing Algorithm 1, and give the same maps."),
    decoder_track: Path | None = typer.Option(
        None, "--decoder-track", help="Take Algorithm 1 from a track of --record-track "
        "(recorded with the same settings but --update)."),
) -> None:
    """Build a LiLMaps map frame by frame (Algorithm 1 + octree optimisation)."""
    from rich.markup import escape

    from ..datasets.schedule import frame_schedule
    from ..datasets.store import open_dataset
    from ..fileio import check_outputs
    from ..mapping.mapper import run_mapping
    from ..mapping.resume import check_resume_agrees, partial_path, resume_point
    from ..mapping.track import check_track_options
    from ..mapping.validate import validate_config

    options = dict(tau=tau, levels=levels, leaf_size=leaf_size, feature_size=feature_size,
                   f_size=f_size, decoder_iters=decoder_iters, map_iters=map_iters,
                   batch_size=batch_size, lr_features=lr_features, lr_decoder=lr_decoder,
                   input=input, encoder=encoder, pixel_stride=pixel_stride, update=update,
                   decoder=decoder, decoder_init=decoder_init, device=device, seed=seed,
                   max_frames=max_frames, frame_step=frame_step,
                   checkpoint_every=checkpoint_every, threads=threads,
                   precision=precision, corner_init=corner_init, storage=storage)
    point = resume_point(output) if resume else None
    base = None
    if point is not None:  # the stored settings; the run goes on to the end (or --max-frames)
        base = copy.deepcopy(point.config)  # (the stored ones stay to compare with)
        base.max_frames = None
    cfg = build_config(options, config_path=config, base=base)
    validate_config(cfg)  # fail before the progress bar appears
    init = cfg.decoder_init if cfg.decoder_init not in ("adaptive", "pretrained") else None
    if init is not None and not Path(init).is_file():
        raise InputFormatError("--decoder-init is neither 'adaptive', 'pretrained' nor an "
                               "existing map file", path=init)
    check_track_options(cfg, record_track, decoder_track, resume)
    features = (features_file(cfg.inputs.encoder) or None) if cfg.inputs.variant == "encoder" \
        else None
    check_outputs({"-o": output, "-o's checkpoint": partial_path(output),
                   "--record-track": record_track},
                  {"the dataset": dataset, "--config": config, "--decoder-init": init,
                   "--encoder's features file": features, "--decoder-track": decoder_track})
    with locked_output(output):  # MAP.h5 and MAP.h5.partial: one run at a time
        with open_dataset(dataset) as ds:  # a missing or malformed dataset fails here, too
            n_frames = ds.n_frames
            if cfg.inputs.variant in ("gt", "sem"):
                ds.require_gt(f"--input {cfg.inputs.variant}")
            if cfg.inputs.variant == "encoder":  # and an encoder spec that cannot work on it
                check_pixel_encoder(cfg.inputs.encoder, ds)
            if point is not None:  # read again: the checkpoint is ours only now
                point = resume_point(output)
                check_resume_agrees(point, cfg, ds)
        if point is not None:
            total = len(frame_schedule(n_frames, cfg.frame_step, cfg.max_frames))
            if point.frames_done >= total:
                console.print(f"nothing to resume: {escape(str(point.path))} already holds "
                              f"{point.frames_done} of {total} frames", highlight=False)
                return
            console.print(f"resuming from {escape(str(point.path))}: {point.frames_done} of "
                          f"{total} frames done, continuing at frame {point.next_frame}",
                          highlight=False)
        with progress_task("mapping", unit="frames") as on_progress:
            summary = run_mapping(dataset, output, cfg, on_progress=on_progress,
                                  resume=resume, record_track=record_track,
                                  replay_track=decoder_track)
    out.print(_summary_table(summary))
    for caution in summary.cautions:
        console.print(f"[yellow]caution:[/] {escape(caution)}", highlight=False)
