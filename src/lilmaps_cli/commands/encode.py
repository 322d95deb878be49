"""``lilmaps encode DATASET.h5 --encoder SPEC -o FEATURES.h5``: per-pixel features, once."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import guarded, locked_output, out, progress_task


@guarded
def encode_command(
    dataset: Path = typer.Argument(..., help="Prepared dataset (.h5) from `lilmaps prepare`."),
    output: Path = typer.Option(..., "-o", "--out", help="Features file (.h5) to write."),
    encoder: str = typer.Option("simulated", "--encoder",
                                help="simulated[:key=value,...] | maskclip:ARCH:WEIGHTS"
                                "[,short_side=N]."),
    device: str = typer.Option("auto", "--device",
                               help="auto | cpu | cuda: where maskclip runs (the simulated "
                               "encoder always runs on the CPU)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulated encoder."),
    dtype: str = typer.Option("float16", "--dtype", help="float16 | float32 storage."),
    batch_size: int = typer.Option(1, "--batch-size",
                                   help="Frames per forward pass (maskclip; larger is faster "
                                   "on a GPU)."),
) -> None:
    """Run a per-pixel encoder over a dataset once and store its features (resumable: a
    rerun continues from FEATURES.h5.partial). Map them with
    `lilmaps map --input encoder --encoder features:FEATURES.h5`."""
    from rich.markup import escape
    from rich.table import Table

    from ..encoders.encode import encode_dataset
    from ..fileio import check_outputs
    from ..validate.options import integer
    from ..validate.options import seed as check_seed

    integer("--batch-size", batch_size, low=1)
    check_seed("--seed", seed)
    check_outputs({"-o": output}, {"the dataset": dataset})
    with locked_output(output), progress_task("encoding", unit="frames") as on_progress:
        s = encode_dataset(dataset, encoder, output, seed=seed, device=device, dtype=dtype,
                           batch_size=batch_size, on_progress=on_progress)
    t = Table(title="lilmaps encode", show_header=False, title_justify="left")
    t.add_column("what", style="bold")
    t.add_column("value")
    t.add_row("encoder", escape(s.encoder))
    resumed = f" ({s.resumed} from an interrupted run)" if s.resumed else ""
    t.add_row("frames", f"{s.frames}{resumed}")
    t.add_row("features", f"{s.grid[0]} x {s.grid[1]} x {s.dim} {s.dtype}")
    t.add_row("wall time", f"{s.seconds:.1f} s")
    t.add_row("file", escape(f"{s.path} ({s.file_bytes / 1e6:.1f} MB)"))
    out.print(t)
