"""Benchmark: LiLMaps mapping at the paper's settings on the built-in synthetic apartment.

Measures frames/s of ``run_mapping`` (Table 1 settings: tau 0.02, levels 8,9,10, 0.05 m
leaf, m 16, L 512, N_opt 100, 100 mapping iterations per frame; 640x480 frames, pixel
stride 2, ``gt`` input, ``ema`` update), ms per mapping iteration, Algorithm 1 decoder
optimisation steps/s in the precision the mapper resolved (and in fp32 beside it; the paper
reports 4 fps), the per-frame time at the start against the
per-frame time once the map has grown 10x (the cost must follow the frame, not the map),
peak RSS, map bytes per mapped m^2 and, as a sanity check, the point accuracy of the map.

Targets on the 2-core reference CPU (issue 11): decoder optimisation >= 10 steps/s; mapping
>= 2 frames/s; late/early per-frame time <= 1.3, each frame's time read in units of a
1-3 ms machine probe (a product in the mapper's precision) taken after it, since the
machine's speed drifts within a run (the raw ratio is reported beside it).

Label embeddings: ``--dim 512`` (default) replaces the prepared dataset's text embeddings by
CLIP ViT-B/32 ones (the built-in table ``clip:matterport21-vitb32`` where a label is in it, else a
random direction mixed into the table's mean so that labels stay about as close together as
CLIP's), because the decoder's last layer (512 x D) dominates the cost and the paper used
CLIP; ``--dim 0`` keeps the dataset's own (minilm, D = 384).

Usage: ``python benchmarks/bench_mapping.py [--frames 150] [--batch-size N] [--dim 512]
[--threads N] [--precision auto|fp32|bf16] [--device cpu|cuda|auto]``; on a GPU the
frames/s target is 30 (issue 11, one H100). The 2 vCPUs of the reference machine are shared
with other jobs at times: with 2 torch threads a busy neighbour slows the many small parallel
regions of the loop by 2-10x, so the JSON records the 1-minute load average of the run.
Writes ``benchmarks/out/mapping.{json,md}``; the prepared apartment is cached in
``benchmarks/out/cache/``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import (  # noqa: E402
    OUT_DIR,
    machine_speed,
    peak_rss_mb,
    prepared_apartment,
    speed_probe,
    write_results,
)

from lilmaps_cli.encoders.text import builtin_table_path  # noqa: E402

os.environ.setdefault("HF_HUB_OFFLINE", "1")
REPO = Path(__file__).resolve().parents[1]
CLIP_TABLE = builtin_table_path("matterport21-vitb32")


def with_clip_embeddings(src: Path, dst: Path, seed: int = 0) -> list[str]:
    """Copy ``src`` to ``dst`` with 512-d CLIP(-like) label embeddings; returns the labels
    that came from the real table."""
    import h5py

    shutil.copyfile(src, dst)
    with np.load(CLIP_TABLE, allow_pickle=False) as t:
        table = {str(k): v.astype(np.float64) for k, v in zip(t["labels"], t["embeddings"],
                                                              strict=True)}
    mean = np.mean(list(table.values()), axis=0)
    rng = np.random.default_rng(seed)
    with h5py.File(dst, "r+") as f:
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["labels/names"][()]]
        rows, real = [], []
        for name in names:
            if name in table:
                rows.append(table[name])
                real.append(name)
            else:
                r = rng.normal(size=mean.shape)
                rows.append(mean / np.linalg.norm(mean) + 0.55 * r / np.linalg.norm(r))
        emb = np.asarray(rows)
        emb /= np.linalg.norm(emb, axis=1, keepdims=True)
        del f["labels/embeddings"]
        f.create_dataset("labels/embeddings", data=emb.astype(np.float32))
        f.attrs["text_encoder"] = "table:bench-clip512"
    return real


def decoder_steps_per_s(dim_emb: np.ndarray, bf16: bool, repeats: int = 3,
                        device: str = "cpu") -> dict[str, float]:
    """Algorithm 1 alone: N_opt = 100 steps adding features to a memory of the scene's
    labels (the realistic size: every label known), in bfloat16 products with ``bf16``
    (what the mapper runs under its resolved ``--precision``), on ``device``."""
    import torch

    from lilmaps_cli.config import DecoderConfig
    from lilmaps_cli.mapping.adaptive import AdaptiveMemory, optimize
    from lilmaps_cli.mapping.decoders.common import make_decoder

    gen = torch.Generator().manual_seed(0)
    dec = make_decoder(DecoderConfig(), 16, dim_emb.shape[1], gen).to(device)
    mem = AdaptiveMemory.empty(dim_emb.shape[1], 16, 512, device=device)
    k = len(dim_emb)
    optimize(dec, mem, dim_emb[: k // 2], tau=0.02, iters=100, lr=1e-3, generator=gen,
             bf16=bf16)
    times = []
    rest = dim_emb[k // 2:]
    chunk = max(1, len(rest) // repeats)
    for i in range(repeats):
        feats = rest[i * chunk: (i + 1) * chunk] if i < repeats - 1 else rest[i * chunk:]
        t = time.perf_counter()
        optimize(dec, mem, feats, tau=0.02, iters=100, lr=1e-3, generator=gen, bf16=bf16)
        _synchronize(device)
        times.append(time.perf_counter() - t)
    return {"decoder_step_s": float(np.median(times)),
            "decoder_steps_per_s": float(1.0 / np.median(times)), "memory_features": len(mem)}


def _synchronize(device: str) -> None:
    """Wait for the device's queued work (a GPU's kernels run asynchronously)."""
    import torch

    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150, help="frames of the apartment tour")
    ap.add_argument("--batch-size", type=int, default=None, help="default: MappingConfig's")
    ap.add_argument("--map-iters", type=int, default=100)
    ap.add_argument("--dim", type=int, default=512, choices=(0, 512))
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    ap.add_argument("--device", default="cpu",
                    help="cpu, cuda or auto (the mapper's --device); the 2 frames/s and 10 "
                         "steps/s targets are the 2-core CPU's, 30 frames/s a GPU's")
    ap.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"),
                    help="auto: bf16 where the CPU has AMX/AVX512-BF16 (MappingConfig's default)")
    ap.add_argument("--name", default="mapping")
    args = ap.parse_args()
    speed_before = machine_speed()

    import torch

    from lilmaps_cli.config import MappingConfig
    from lilmaps_cli.datasets.store import Dataset
    from lilmaps_cli.device import resolve_device, resolve_precision
    from lilmaps_cli.mapping.mapfile import load_lilmaps_map
    from lilmaps_cli.mapping.mapper import run_mapping

    t = time.perf_counter()
    src = prepared_apartment(args.frames)
    prep_s = time.perf_counter() - t
    work = OUT_DIR / "cache" / "work"
    work.mkdir(parents=True, exist_ok=True)
    data = src
    real_clip: list[str] = []
    if args.dim == 512:
        data = work / "apartment_clip512.h5"
        real_clip = with_clip_embeddings(src, data)
    device = resolve_device(args.device)
    on_gpu = device.type == "cuda"
    cfg = MappingConfig(device=str(device), map_iters=args.map_iters, threads=args.threads,
                        precision=args.precision)
    if args.batch_size:
        cfg.batch_size = args.batch_size
    with Dataset(data) as ds:
        emb, gt_pts, gt_lab = ds.label_embeddings, ds.gt_points, ds.gt_labels
        density = float(ds.extra.get("density", 2500.0))
        n_labels = len(ds.label_names)

    progress: list[dict[str, float]] = []
    map_path = work / "map.h5"
    precision = resolve_precision(cfg.precision, device)
    # after every frame (outside its timed span) a short probe of the CPU's speed, a
    # product in the precision the frames run (fp32 beside a GPU)
    probe_precision = precision if device.type == "cpu" else "fp32"
    summary = run_mapping(data, map_path, cfg,
                          on_progress=lambda d, n, s: progress.append(
                              {**s, "probe_ms": speed_probe(probe_precision)}))
    fs = np.asarray(summary.frame_seconds)
    voxels = np.asarray([p["voxels"] for p in progress], float)
    points = np.asarray(summary.frame_points, float)
    probe = np.asarray([p["probe_ms"] for p in progress], float)

    # per-frame cost early vs. once the map is 10x bigger (frames 0-1 are warm-up); a tour
    # whose map stops short of 10x (just under it with the scene off the voxel grid, whose
    # floor is one layer of voxels) is read at its last five frames, the largest map it
    # reaches, and the growth is reported with the ratio
    early = slice(2, 7)
    early_vox = voxels[early.start: early.stop].mean()
    late_idx = np.flatnonzero(voxels >= 10 * early_vox)
    if len(late_idx) < 5 and len(voxels) >= early.stop + 5:
        late_idx = np.arange(len(voxels) - 5, len(voxels))
    growth = float(voxels[late_idx].mean() / early_vox) if len(late_idx) else float("nan")
    ratio = ratio_pp = ratio_machine = ratio_median = ratio_machine_median = float("nan")
    late_s = late_pp = float("nan")
    early_s = float(fs[early].mean())
    early_pp = float((fs[early] / points[early]).mean())
    if len(late_idx) >= 5:
        late_s = float(fs[late_idx].mean())
        late_pp = float((fs[late_idx] / points[late_idx]).mean())
        ratio, ratio_pp = late_s / early_s, late_pp / early_pp
        # the same ratio with each frame's time in units of the probe taken after it: the
        # shared machine's speed drifts by up to 1.7x within a run, which the raw ratio
        # reads as a cost of the map's size
        in_probes = fs / probe
        ratio_machine = float(in_probes[late_idx].mean() / in_probes[early].mean())
        # the same with medians, which one frame slowed by a neighbour's burst does not
        # move (reported beside the mean, which the target reads)
        ratio_median = float(np.median(fs[late_idx]) / np.median(fs[early]))
        ratio_machine_median = float(np.median(in_probes[late_idx])
                                     / np.median(in_probes[early]))

    # sanity: accuracy of the map on the ground truth it observed; bytes per mapped m^2
    m = load_lilmaps_map(map_path)
    inside = m.inside(gt_pts) & (gt_lab >= 0)
    idx = np.flatnonzero(inside)
    sel = idx[np.random.default_rng(0).permutation(len(idx))[:200_000]]
    pred = (m.decode(gt_pts[sel]) @ emb.T).argmax(axis=1)
    accuracy = float(np.mean(pred == gt_lab[sel]))
    mapped_m2 = float(inside.sum() / density)
    if args.threads:
        torch.set_num_threads(args.threads)
    dec = decoder_steps_per_s(emb, bf16=precision == "bf16",  # what the mapper ran
                              device=str(device))
    dec_fp32 = dec if precision == "fp32" else decoder_steps_per_s(emb, bf16=False,
                                                                   device=str(device))

    iters = max(summary.map_iterations, 1)
    results = {
        "frames": summary.frames, "width": 640, "height": 480,
        "pixel_stride": cfg.inputs.pixel_stride, "embedding_dim": int(emb.shape[1]),
        "labels": n_labels, "labels_with_real_clip": real_clip,
        "batch_size": cfg.batch_size, "map_iters": cfg.map_iters, "precision": cfg.precision,
        "precision_resolved": precision,
        "decoder_iters": cfg.decoder_iters, "hidden_size": cfg.decoder.hidden_size,
        "mean_points_per_frame": float(points.mean()),
        "seconds": summary.seconds, "frames_per_s": summary.fps,
        "ms_per_map_iteration": 1e3 * summary.opt_seconds / iters,
        "ms_per_frame_map_phase": 1e3 * summary.map_seconds / max(summary.frames, 1),
        "ms_per_frame_other": 1e3 * (summary.seconds - summary.map_seconds
                                     - summary.decoder_seconds) / max(summary.frames, 1),
        "decoder_steps_in_run": summary.decoder_steps,
        "decoder_s_per_step_in_run": summary.decoder_seconds / max(summary.decoder_steps, 1),
        **dec, "decoder_steps_per_s_fp32": dec_fp32["decoder_steps_per_s"],
        "known_features": summary.known_features,
        "voxels_per_level": summary.voxels_per_level,
        "early_frames": [early.start, early.stop - 1], "early_voxels": float(early_vox),
        "late_frames_n": int(len(late_idx)), "late_map_growth": growth,
        "late_first_frame": int(late_idx[0]) if len(late_idx) else None,
        "final_voxels": float(voxels[-1]),
        "early_frame_s": early_s, "late_frame_s": late_s, "late_over_early": ratio,
        "early_s_per_point": early_pp, "late_s_per_point": late_pp,
        "late_over_early_per_point": ratio_pp,
        "probe_ms_early": float(probe[early].mean()),
        "probe_ms_late": float(probe[late_idx].mean()) if len(late_idx) else None,
        "late_over_early_in_probe_units": ratio_machine,
        "late_over_early_median": ratio_median,
        "late_over_early_in_probe_units_median": ratio_machine_median,
        "map_bytes": summary.map_bytes, "mapped_m2": mapped_m2,
        "map_bytes_per_m2": summary.map_bytes / max(mapped_m2, 1e-9),
        "accuracy_on_observed_gt": accuracy, "coverage": float(inside.mean()),
        "peak_rss_mb_mapping": summary.peak_rss_mb,  # at the end of run_mapping
        "peak_rss_mb": max(summary.peak_rss_mb, peak_rss_mb()),  # incl. the evaluation
        "prepare_or_cache_s": prep_s, "torch_threads": torch.get_num_threads(),
        "threads_option": args.threads,
        "load_average_1min": os.getloadavg()[0],
        "device": str(device),
        "gpu": torch.cuda.get_device_name(device) if on_gpu else None,
        # every frame's numbers, so that a ratio can be read again from the run
        "per_frame": {"seconds": fs.tolist(), "points": points.tolist(),
                      "fine_voxels": voxels.tolist(), "probe_ms": probe.tolist()},
    }
    # the targets: the 2-core CPU's, and a GPU's frames/s (one H100)
    fps_target = 30.0 if on_gpu else 2.0
    # on a GPU the CPU probe says little of the frame's speed: the ratio in seconds
    if on_gpu:
        cost_ratio, cost_median, cost_unit = ratio, ratio_median, "in seconds"
    else:
        cost_ratio, cost_median = ratio_machine, ratio_machine_median
        cost_unit = "in units of the machine probe taken after each frame"
    targets = [
        ("decoder optimisation (Algorithm 1, N_opt 100) >= 10 steps/s",
         f"{dec['decoder_steps_per_s']:.1f} steps/s in {precision} "
         f"(fp32: {dec_fp32['decoder_steps_per_s']:.1f})", dec["decoder_steps_per_s"] >= 10.0),
        (f"mapping >= {fps_target:g} frames/s at paper settings (100 iterations/frame, "
         f"640x480, stride 2) on {results['device']}",
         f"{summary.fps:.2f} frames/s", summary.fps >= fps_target),
        (f"per-frame time late (map >= 10x) / early <= 1.3, {cost_unit}",
         (f"{cost_ratio:.2f} (median {cost_median:.2f}; in seconds {ratio:.2f}, "
          f"per point {ratio_pp:.2f}; probe "
          f"{results['probe_ms_early']:.2f} -> {results['probe_ms_late']:.2f} ms; the late "
          f"frames' map {growth:.2f}x the early one's {early_vox:.0f} fine voxels)")
         if len(late_idx) >= 5 else f"not measured: {len(voxels)} frames are too few",
         bool(cost_ratio <= 1.3)),
        ("ms per mapping iteration, reported",
         f"{results['ms_per_map_iteration']:.2f} ms (batch {cfg.batch_size})", True),
        ("map bytes per mapped m^2, reported", f"{results['map_bytes_per_m2'] / 1e3:.1f} kB/m^2",
         True),
        ("peak RSS, reported", f"{summary.peak_rss_mb:.0f} MiB while mapping "
         f"({results['peak_rss_mb']:.0f} MiB with the evaluation)", True),
        ("accuracy on observed GT points, reported", f"{accuracy:.3f}", True),
    ]
    md = write_results(args.name, results, targets, speed_before=speed_before)
    print(md.read_text())


if __name__ == "__main__":
    main()
