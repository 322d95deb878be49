"""Benchmark: ``lilmaps prepare synthetic`` (the default apartment, 300 frames at 640x480).

Target (issue 3): preparing the default apartment with 300 frames at 640x480 takes under
2 minutes on the 2-core reference machine. Also reported: frames/s of rendering alone
(ray casting + shading), of the semantic-noise pass, the cost of each preparation stage,
the file size and the peak memory.

Usage: ``python benchmarks/bench_prepare.py [--frames 300] [--resolution 640x480]
[--text-encoder minilm]``. Writes ``benchmarks/out/bench_prepare.{json,md}``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine_speed, peak_rss_mb, write_results  # noqa: E402

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def stage_timings(width: int, height: int, n_render: int) -> dict[str, float]:
    """Each stage of a synthetic prepare on its own (seconds, frames/s)."""
    from lilmaps_cli.geometry import intrinsics_from_hfov
    from lilmaps_cli.scenes.apartment import build_apartment
    from lilmaps_cli.scenes.render import MeshRenderer
    from lilmaps_cli.scenes.sampling import sample_surface_points
    from lilmaps_cli.scenes.semnoise import add_semantic_noise
    from lilmaps_cli.scenes.trajectory import generate_trajectory

    out: dict[str, float] = {}
    t = time.perf_counter()
    scene = build_apartment("apartment")
    out["build_scene_s"] = time.perf_counter() - t
    out["mesh_faces"] = scene.mesh.n_faces
    t = time.perf_counter()
    poses = generate_trajectory(scene.mesh, 300, 0,
                                waypoints=np.array([r.viewpoint for r in scene.rooms]),
                                start=scene.start)
    out["trajectory_s"] = time.perf_counter() - t
    t = time.perf_counter()
    pts, _ = sample_surface_points(scene.mesh, 2500.0, 0)
    out["gt_sampling_s"] = time.perf_counter() - t
    out["gt_points"] = len(pts)
    renderer = MeshRenderer(scene.mesh)
    k = intrinsics_from_hfov(width, height, 90.0)
    sel = poses[np.linspace(0, len(poses) - 1, n_render).astype(int)]
    renderer.render(sel[0], k, width, height)  # warm-up (thread pool, ray cache)
    t = time.perf_counter()
    views = [renderer.render(p, k, width, height) for p in sel]
    dt = time.perf_counter() - t
    out["render_fps"] = n_render / dt
    out["render_mrays_per_s"] = n_render * width * height / dt / 1e6
    t = time.perf_counter()
    for pose in sel:
        renderer.cast(pose, k, width, height)
    out["raycast_only_fps"] = n_render / (time.perf_counter() - t)
    t = time.perf_counter()
    for i, v in enumerate(views):
        add_semantic_noise(v.semantic, v.depth, 0.1, 0, i)
    out["semnoise_fps"] = n_render / (time.perf_counter() - t)
    out["renderer_backend"] = renderer.backend
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--resolution", default="640x480")
    ap.add_argument("--text-encoder", default="minilm")
    ap.add_argument("--render-frames", type=int, default=40)
    args = ap.parse_args()
    speed_before = machine_speed()
    width, height = (int(v) for v in args.resolution.split("x"))

    from lilmaps_cli.config import PrepareOptions
    from lilmaps_cli.datasets import prepare as prep

    results: dict = {"frames": args.frames, "width": width, "height": height,
                     "text_encoder": args.text_encoder, "cpus": os.cpu_count()}
    results.update(stage_timings(width, height, args.render_frames))

    t = time.perf_counter()
    encoder = prep.make_encoder(args.text_encoder, "{}")
    results["text_encoder_load_s"] = time.perf_counter() - t
    real_make = prep.make_encoder
    prep.make_encoder = lambda spec, prompt: encoder  # timed above; the run reuses it
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "apartment.h5"
            opts = PrepareOptions(frames=args.frames, width=width, height=height,
                                  text_encoder=args.text_encoder)
            t = time.perf_counter()
            summary = prep.prepare_dataset("synthetic:apartment", out, opts)
            total = time.perf_counter() - t
            results["file_mb"] = out.stat().st_size / 2**20
    finally:
        prep.make_encoder = real_make
    results["prepare_s"] = total
    results["prepare_with_encoder_load_s"] = total + results["text_encoder_load_s"]
    results["frame_loop_fps"] = summary.fps
    results["gt_points_stored"] = summary.n_gt_points
    results["labels"] = len(summary.labels)
    results["peak_rss_mb"] = peak_rss_mb()

    full = args.frames == 300 and (width, height) == (640, 480)
    targets = [
        ("prepare apartment, 300 frames 640x480 < 120 s (incl. text encoder load)"
         if full else f"prepare {args.frames} frames {width}x{height} < 120 s",
         f"{results['prepare_with_encoder_load_s']:.1f} s",
         results["prepare_with_encoder_load_s"] < 120.0),
        ("rendering frames/s (depth + semantic + RGB), reported",
         f"{results['render_fps']:.1f} frames/s ({results['render_mrays_per_s']:.1f} Mrays/s)",
         True),
    ]
    md = write_results("bench_prepare", results, targets, speed_before=speed_before)
    print(md.read_text())


if __name__ == "__main__":
    main()
