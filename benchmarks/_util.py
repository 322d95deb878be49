"""Shared helpers of the benchmark scripts: peak memory, machine facts, JSON + markdown out.

Benchmarks measure ratios within one run where they compare speeds (the machines are shared
and noisy); each script writes ``<name>.json`` and ``<name>.md`` into ``benchmarks/out/``, or
into the folder ``LILMAPS_BENCH_OUT`` names (``docs/results/benchmarks`` for the published ones).
"""

from __future__ import annotations

import json
import os
import platform
import resource
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

OUT_DIR = Path(__file__).resolve().parent / "out"  # the prepared scenes' cache stays here


def results_dir() -> Path:
    """Where results go: ``LILMAPS_BENCH_OUT`` if set, else ``benchmarks/out/``."""
    return Path(os.environ.get("LILMAPS_BENCH_OUT") or OUT_DIR)


def prepared_apartment(frames: int, seed: int = 0) -> Path:
    """The built-in apartment at 640x480 (no RGB), prepared once into ``out/cache/`` (again
    when the cached file is of an earlier scene: its world frame not today's)."""
    from lilmaps_cli.config import PrepareOptions
    from lilmaps_cli.datasets.prepare import prepare_dataset
    from lilmaps_cli.datasets.store import Dataset
    from lilmaps_cli.datasets.synthetic import in_current_world_frame

    path = OUT_DIR / "cache" / f"apartment_{frames}f_640x480_s{seed}.h5"
    if path.exists():
        with Dataset(path) as ds:
            current = in_current_world_frame(ds.extra)
        if not current:
            path.unlink()
    if not path.exists():
        opts = PrepareOptions(frames=frames, width=640, height=480, seed=seed, with_rgb=False)
        prepare_dataset("synthetic:apartment", path, opts)
    return path


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine() -> dict[str, Any]:
    import numpy
    import torch

    from lilmaps_cli.device import cpu_description

    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu": cpu_description(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "numpy": numpy.__version__,
        "cuda": torch.cuda.is_available(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def median_seconds(fn: Any, repeats: int, warmup: int = 0) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def machine_speed(repeats: int = 15) -> dict[str, float]:
    """How fast this (shared, noisy) machine is right now, on one thread: the median time of
    a 512 x 512 x 512 matrix product in float32 and in bfloat16, and the bandwidth of a
    64 MiB copy. Taken before and after a benchmark's run (:func:`write_results`), so
    that a run is read against the state of the machine it ran on. Where that state moves
    within minutes (measured on one of the project's machines: the float32 product 3.6 to
    10.6 ms in runs minutes apart) the figures mark a noisy run; they do not correct it."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(0)
        out: dict[str, float] = {}
        for dt, key in ((torch.float32, "matmul_512_fp32_ms"),
                        (torch.bfloat16, "matmul_512_bf16_ms")):
            out[key] = _product_ms(dt, repeats, 2, gen)
        src = torch.ones(16 * 1024 * 1024)  # 64 MiB of float32
        dst = torch.empty_like(src)
        copy_s = median_seconds(lambda: dst.copy_(src), 5, warmup=1)
        out["copy_64mib_gb_per_s"] = 2 * src.numel() * 4 / copy_s / 1e9  # read + write
        return out
    finally:
        torch.set_num_threads(threads)


def speed_probe(precision: str = "bf16", repeats: int = 5) -> float:
    """ms of a 512 x 512 x 512 product on the threads torch has now (median of ``repeats``),
    in ``precision`` (``bf16`` or ``fp32``: the mapper's resolved one, so that the probe
    runs the arithmetic the frames run; a CPU without bf16 instructions emulates bf16 at
    about 200 ms a product): a probe of the machine's speed short enough (1-3 ms) to take
    after every frame of a run, so that per-frame times can be read against the machine's
    state at that moment (:mod:`bench_mapping`'s late / early ratio)."""
    import torch

    dtype = {"bf16": torch.bfloat16, "fp32": torch.float32}[precision]
    return _product_ms(dtype, repeats, 1, torch.Generator().manual_seed(0))


def _product_ms(dtype: Any, repeats: int, warmup: int, gen: Any) -> float:
    """Median ms of a 512 x 512 x 512 product in ``dtype`` on the threads torch has now, of
    matrices drawn from ``gen``."""
    import torch

    a = torch.randn(512, 512, generator=gen).to(dtype)
    b = torch.randn(512, 512, generator=gen).to(dtype)
    return 1e3 * median_seconds(lambda: a @ b, repeats, warmup)


def _speed_line(before: dict[str, float] | None, after: dict[str, float]) -> str:
    def fmt(d: dict[str, float]) -> str:
        return (f"512^3 product {d['matmul_512_fp32_ms']:.2f} ms fp32, "
                f"{d['matmul_512_bf16_ms']:.2f} ms bf16; copy "
                f"{d['copy_64mib_gb_per_s']:.1f} GB/s")
    return ("Machine speed (one thread): "
            + (f"before the run {fmt(before)}; after it " if before else "after the run ")
            + fmt(after))


def write_results(name: str, results: dict[str, Any], targets: Iterable[tuple[str, str, bool]],
                  out_dir: Path | None = None, speed_before: dict[str, float] | None = None
                  ) -> Path:
    """Write ``<name>.json`` (results + machine + its speed + targets) and ``<name>.md``.

    ``targets`` are ``(description, measured, passed)`` rows; ``speed_before`` is
    :func:`machine_speed` taken when the run began (it is taken again now).
    """
    out_dir = results_dir() if out_dir is None else out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    targets = list(targets)
    speed_after = machine_speed()
    payload = {"benchmark": name, "machine": machine(),
               "machine_speed": {"before": speed_before, "after": speed_after},
               "results": results,
               "targets": [{"target": t, "measured": m, "passed": bool(p)} for t, m, p in targets]}
    (out_dir / f"{name}.json").write_text(json.dumps(payload, indent=2, default=float))
    lines = [f"# Benchmark: {name}", "", f"Machine: {payload['machine']['processor']}, "
             f"{payload['machine']['cpus']} CPUs, torch {payload['machine']['torch']}, "
             f"{payload['machine']['date']}", "", _speed_line(speed_before, speed_after), "",
             "| target | measured | passed |",
             "|---|---|---|"]
    lines += [f"| {t} | {m} | {'yes' if p else 'NO'} |" for t, m, p in targets]
    lines += ["", "## All results", "", "```json", json.dumps(results, indent=2, default=float),
              "```", ""]
    md = out_dir / f"{name}.md"
    md.write_text("\n".join(lines))
    return md
