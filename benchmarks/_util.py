"""Shared helpers of the benchmark scripts: peak memory, machine facts, JSON + markdown out.

Benchmarks measure ratios within one run where they compare speeds (the machines are shared
and noisy); each script writes ``benchmarks/out/<name>.json`` and ``<name>.md``.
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

OUT_DIR = Path(__file__).resolve().parent / "out"


def prepared_apartment(frames: int, seed: int = 0) -> Path:
    """The built-in apartment at 640x480 (no RGB), prepared once into ``out/cache/``."""
    from lilmaps_cli.config import PrepareOptions
    from lilmaps_cli.datasets.prepare import prepare_dataset

    path = OUT_DIR / "cache" / f"apartment_{frames}f_640x480_s{seed}.h5"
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

    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "numpy": numpy.__version__,
        "cuda": torch.cuda.is_available(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def write_results(name: str, results: dict[str, Any], targets: Iterable[tuple[str, str, bool]],
                  out_dir: Path = OUT_DIR) -> Path:
    """Write ``<name>.json`` (results + machine + targets) and ``<name>.md`` (a table).

    ``targets`` are ``(description, measured, passed)`` rows.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    targets = list(targets)
    payload = {"benchmark": name, "machine": machine(), "results": results,
               "targets": [{"target": t, "measured": m, "passed": bool(p)} for t, m, p in targets]}
    (out_dir / f"{name}.json").write_text(json.dumps(payload, indent=2, default=float))
    lines = [f"# Benchmark: {name}", "", f"Machine: {payload['machine']['processor']}, "
             f"{payload['machine']['cpus']} CPUs, torch {payload['machine']['torch']}, "
             f"{payload['machine']['date']}", "", "| target | measured | passed |",
             "|---|---|---|"]
    lines += [f"| {t} | {m} | {'yes' if p else 'NO'} |" for t, m, p in targets]
    lines += ["", "## All results", "", "```json", json.dumps(results, indent=2, default=float),
              "```", ""]
    md = out_dir / f"{name}.md"
    md.write_text("\n".join(lines))
    return md
