"""Benchmark: what the fletcher32 checksums on every array cost (file size, write, read).

A dataset of the built-in studio (320x240, depth + semantic + RGB) and a LiLMaps map made
from its first frames are written by the project's own writers twice each, with the
checksums (as shipped) and without them (the writers' checksum switch turned off, as files
were written before), then read back the way ``map`` / ``eval`` read them (every frame of
the dataset; the whole map, validated). Times are medians of ``--repeats`` in one run, so
the ratios compare like with like on a shared machine.

Targets: the checksums add <= 1 % to either file's size, and <= 25 % to its write and read
time (fletcher32 is one pass over each chunk; the gzip the dataset's frames already carry
costs far more).

Usage: ``python benchmarks/bench_integrity.py [--frames 12] [--map-frames 3]
[--repeats 3]``. Writes ``benchmarks/out/integrity.{json,md}``.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine_speed, median_seconds, peak_rss_mb, write_results  # noqa: E402


@contextlib.contextmanager
def checksums(on: bool) -> Iterator[None]:
    """The writers with (``on``) or without the fletcher32 filter."""
    from lilmaps_cli import fileio

    real = fileio.checksummable
    if not on:
        fileio.checksummable = lambda shape, dtype: False  # type: ignore[assignment]
    try:
        yield
    finally:
        fileio.checksummable = real


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--map-frames", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    speed_before = machine_speed()

    import torch

    from lilmaps_cli.config import InputConfig, MappingConfig, OctreeConfig, PrepareOptions
    from lilmaps_cli.datasets.prepare import prepare_dataset
    from lilmaps_cli.datasets.store import Dataset, write_dataset
    from lilmaps_cli.mapping.mapfile import MapState
    from lilmaps_cli.mapping.mapper import run_mapping

    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="bench-integrity-"))
    src = work / "studio.h5"
    prepare_dataset("synthetic:studio", src, PrepareOptions(
        frames=args.frames, width=320, height=240, text_encoder="clip:matterport21-vitb32",
        label_set="matterport21"))
    with Dataset(src) as ds:
        header, frames = ds.header(), list(ds.frames())
    cfg = MappingConfig(octree=OctreeConfig(), inputs=InputConfig(variant="sem"),
                        max_frames=args.map_frames, map_iters=3, decoder_iters=3)
    run_mapping(src, work / "map.h5", cfg)
    state, map_header = MapState.load(work / "map.h5")

    def read_dataset(path: Path) -> None:
        with Dataset(path) as ds:
            _ = ds.gt_points, ds.gt_labels
            for _fr in ds.frames():
                pass

    def measure(on: bool) -> dict[str, float]:
        key = "fletcher32" if on else "none"
        ds_path, map_path = work / f"ds_{key}.h5", work / f"map_{key}.h5"
        with checksums(on):
            w_ds = median_seconds(lambda: write_dataset(ds_path, header, frames), args.repeats)
            w_map = median_seconds(lambda: state.save(map_path, map_header), args.repeats)
        r_ds = median_seconds(lambda: read_dataset(ds_path), args.repeats)
        r_map = median_seconds(lambda: MapState.load(map_path), args.repeats)
        return {"dataset_bytes": ds_path.stat().st_size, "dataset_write_s": w_ds,
                "dataset_read_s": r_ds, "map_bytes": map_path.stat().st_size,
                "map_write_s": w_map, "map_read_s": r_map}

    try:
        results = {"fletcher32": measure(True), "none": measure(False)}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    on, off = results["fletcher32"], results["none"]
    ratio = {k: on[k] / off[k] for k in on}
    summary = {"frames": args.frames, "resolution": "320x240", "map_frames": args.map_frames,
               "repeats": args.repeats, "with": on, "without": off, "ratio": ratio,
               "peak_rss_mb": peak_rss_mb()}
    targets = []
    for what in ("dataset", "map"):
        size = ratio[f"{what}_bytes"]
        targets.append((f"{what} file size with checksums <= 1.01x",
                        f"{size:.4f}x ({on[f'{what}_bytes'] / 1e6:.2f} MB vs "
                        f"{off[f'{what}_bytes'] / 1e6:.2f} MB)", size <= 1.01))
        for op in ("write", "read"):
            r = ratio[f"{what}_{op}_s"]
            targets.append((f"{what} {op} time with checksums <= 1.25x",
                            f"{r:.2f}x ({on[f'{what}_{op}_s']:.3f} s vs "
                            f"{off[f'{what}_{op}_s']:.3f} s)", r <= 1.25))
    md = write_results("integrity", summary, targets, speed_before=speed_before)
    print(md.read_text())


if __name__ == "__main__":
    main()
