"""Benchmark: a full-size ENC cell from cached encoder features against a GT cell, same run.

The built-in apartment at the paper's settings (640x480 frames, pixel stride 2, tau 0.02,
N_opt 100 and 100 mapping iterations per frame, batch 384, the default decoder): the scene's
simulated encoder features are computed once (``lilmaps encode``, float32, as the ablation
caches them), then an ENC cell maps them (``--encoder features:PATH``) and a GT cell maps
the GT input, frame by frame with the library's own ``map_frame``.

Per frame it records where the time goes: the input (ENC: reading the cached features and
the pixel -> cell lookup; GT: the nearest GT point of every pixel), Algorithm 1's Unique +
Unknown, Algorithm 1's replay (N_opt iterations over every known feature), the eq. (1)
iterations and the rest of the frame (allocation, frame tables, measurement update); and the
encoder's own time per frame from the encoding step (what the cache saves each ENC cell).

Whole 300-frame cells take an hour here, so by default the timed frames are windows spread
over the sequence: between windows the cell runs on with no decoder or mapping iterations
(``decoder_iters = map_iters = 0``). That fills the memory of known features exactly as the
full run would (Unique and Unknown compare input features with the stored ones, never with
decoder outputs, and the random draws that pick candidates and samples do not depend on the
iteration counts; see ``GridOptions.sweep_counts_only``) and grows the octree alike, so each
timed frame costs what it costs at that point of a full run. The mean time of the timed
frames, ENC over GT, estimates the whole cells' ratio. ``--every 1`` times every frame.

Target (2-core reference CPU, the same settings for both cells): ENC / GT <= 1.5.

Usage: ``python benchmarks/bench_encoder.py [--frames 300] [--every 30] [--window 2]
[--threads 1] [--precision fp32|bf16]``. Writes ``benchmarks/out/encoder.{json,md}``; the
prepared apartment and its features are cached in ``benchmarks/out/cache/``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine_speed, peak_rss_mb, prepared_apartment, write_results  # noqa: E402

os.environ.setdefault("HF_HUB_OFFLINE", "1")
STAGES = ("input_s", "unique_unknown_s", "replay_s", "eq1_s", "other_s")


def cached_features(scene: Path, spec: str, seed: int) -> tuple[Path, float]:
    """The scene's encoder features (float32) and the encoder's seconds per frame."""
    import json

    from lilmaps_cli.encoders.encode import encode_dataset

    path = scene.with_name(f"{scene.stem}_{spec.replace(':', '_')}_s{seed}_features.h5")
    meta = path.with_suffix(".json")
    if not (path.exists() and meta.exists()):
        s = encode_dataset(scene, spec, path, seed=seed, dtype="float32")
        meta.write_text(json.dumps({"seconds": s.seconds, "frames": s.frames}))
    m = json.loads(meta.read_text())
    return path, m["seconds"] / max(m["frames"], 1)


class StageClock:
    """Seconds spent in Algorithm 1's Unique + Unknown (``adaptive.new_features``), read
    around each frame (the rest of Algorithm 1's time is its replay)."""

    def __init__(self) -> None:
        from lilmaps_cli.mapping import adaptive

        self.seconds = 0.0
        inner = adaptive.new_features

        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t

        adaptive.new_features = timed


def run_cells(scene: Path, cfgs: dict, timed: set[int], n_frames: int, clock: StageClock
              ) -> dict[str, list[dict[str, float]]]:
    """Map frames 0..n_frames-1 of ``scene`` once per config of ``cfgs``, the cells in
    lockstep (frame i of every cell, then frame i + 1; who goes first alternates), so that
    a busy neighbour slows them alike; full iterations on the ``timed`` frames, none on the
    others. Returns one record per timed frame and cell."""
    import copy

    import torch

    from lilmaps_cli.datasets.store import Dataset
    from lilmaps_cli.encoders.input_variants import make_input_source
    from lilmaps_cli.mapping.frame import map_frame
    from lilmaps_cli.mapping.mapfile import MapState

    records: dict[str, list[dict[str, float]]] = {name: [] for name in cfgs}
    with Dataset(scene) as ds:
        cells = {}
        for name, cfg in cfgs.items():
            fast = copy.deepcopy(cfg)
            fast.decoder_iters = fast.map_iters = 0
            cells[name] = (cfg, fast, MapState.new(cfg, ds.embedding_dim, torch.device("cpu")),
                           make_input_source(ds, cfg.inputs, seed=cfg.seed))
        names = list(cfgs)
        for i in range(n_frames):
            frame = ds.frame(i)
            for name in (names if i % 2 == 0 else names[::-1]):
                cfg, fast, state, source = cells[name]
                state.cfg = cfg if i in timed else fast
                t0 = time.perf_counter()
                lpc = source(frame)
                t_in = time.perf_counter() - t0
                clock.seconds = 0.0
                st = map_frame(state, lpc)
                total = time.perf_counter() - t0
                if i in timed:
                    records[name].append({
                        "frame": i, "frame_s": total, "input_s": t_in,
                        "unique_unknown_s": clock.seconds,
                        "replay_s": st.decoder_seconds - clock.seconds,
                        "eq1_s": st.opt_seconds,
                        "other_s": total - t_in - st.decoder_seconds - st.opt_seconds,
                        "known_features": len(state.memory),
                        "new_features": st.new_features, "points": st.points})
    return records


def summarise(records: list[dict[str, float]]) -> dict[str, float]:
    out = {k: float(np.mean([r[k] for r in records])) for k in ("frame_s", *STAGES)}
    out["known_features_mean"] = float(np.mean([r["known_features"] for r in records]))
    out["decoder_steps"] = int(sum(r["new_features"] > 0 for r in records))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames of the apartment tour")
    ap.add_argument("--every", type=int, default=30, help="a timed window every N frames")
    ap.add_argument("--window", type=int, default=2, help="timed frames per window")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--precision", default=None, choices=("fp32", "bf16", "auto"),
                    help="the decoder's arithmetic (default: MappingConfig's)")
    ap.add_argument("--encoder", default="simulated")
    ap.add_argument("--name", default="encoder")
    args = ap.parse_args()
    speed_before = machine_speed()

    import torch

    from lilmaps_cli.config import MappingConfig

    torch.set_num_threads(args.threads)
    t = time.perf_counter()
    scene = prepared_apartment(args.frames)
    feats, encoder_s = cached_features(scene, args.encoder, seed=0)
    prep_s = time.perf_counter() - t
    timed = {s + k for s in range(0, args.frames, args.every) for k in range(args.window)
             if s + k < args.frames}
    clock = StageClock()
    cfgs = {}
    for variant in ("encoder", "gt"):
        cfg = MappingConfig(device="cpu", threads=args.threads)
        if args.precision:
            cfg.precision = args.precision
        cfg.inputs.variant = variant  # type: ignore[assignment]
        cfg.inputs.encoder = f"features:{feats}"
        cfgs[variant] = cfg
    t = time.perf_counter()
    records = run_cells(scene, cfgs, timed, args.frames, clock)
    wall = time.perf_counter() - t
    cells = {k: {"records": r, "summary": summarise(r)} for k, r in records.items()}
    enc, gt = cells["encoder"]["summary"], cells["gt"]["summary"]
    ratio = enc["frame_s"] / gt["frame_s"]
    cfg = MappingConfig()
    results = {
        "frames": args.frames, "timed_frames": sorted(timed), "width": 640, "height": 480,
        "pixel_stride": cfg.inputs.pixel_stride, "tau": cfg.tau,
        "decoder_iters": cfg.decoder_iters, "map_iters": cfg.map_iters,
        "batch_size": cfg.batch_size, "precision": cfgs["gt"].precision, "wall_s": wall,
        "encoder": args.encoder, "encoder_s_per_frame": encoder_s,
        "enc": enc, "gt": gt, "enc_over_gt": ratio,
        "enc_extra_s_per_frame": enc["frame_s"] - gt["frame_s"],
        "per_frame": {k: v["records"] for k, v in cells.items()},
        "threads": args.threads, "load_average_1min": os.getloadavg()[0],
        "prepare_or_cache_s": prep_s, "peak_rss_mb": peak_rss_mb(),
    }

    def parts(s: dict[str, float]) -> str:
        return ", ".join(f"{k[:-2]} {s[k]:.2f}" for k in STAGES)

    targets = [
        ("ENC cell (cached features) / GT cell, mean s per frame, same run <= 1.5",
         f"{ratio:.2f} ({enc['frame_s']:.2f} / {gt['frame_s']:.2f} s)", ratio <= 1.5),
        ("ENC per-frame breakdown (s), reported",
         f"{parts(enc)}; {enc['known_features_mean']:.0f} known features on average", True),
        ("GT per-frame breakdown (s), reported",
         f"{parts(gt)}; {gt['known_features_mean']:.0f} known features on average", True),
        ("the encoder itself, s per frame (computed once per scene), reported",
         f"{encoder_s:.2f} s ({args.encoder})", True),
    ]
    md = write_results(args.name, results, targets, speed_before=speed_before)
    print(md.read_text())


if __name__ == "__main__":
    main()
