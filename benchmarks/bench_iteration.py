"""Benchmark: one eq. (1) iteration of a 640x480 frame, stage by stage.

Where a mapping iteration's time goes, measured on the library's own functions with the
table sizes of a frame of ``bench_mapping``'s tour at the paper's settings (batch 384, the
frame's 38400 sampled points touching 24951 / 2152 / 1792 corner rows of 16 floats on the
three levels and 760 F vectors of 512, D = 512, the full decoder frozen in the mapper's
precision): the decoder's inputs (trilinear interpolation and the F rows' gather), the
decoder's written-out forward and backward (``frozen_cosine_grads``), the scatter of the
gradients back to the frame's tables, and Adam's step over them. Beside it, the decoder's
matrix products alone (the same shapes, nothing else): the floor of the arithmetic.

The stages run in turn, iteration after iteration, as in ``map_frame``'s loop, so each
sees the caches the others leave (Adam's pass over the whole tables evicts the rest); the
medians of ``--repeats`` rounds are reported. Ratios within the run are what compare.

Usage: ``python benchmarks/bench_iteration.py [--threads 2] [--precision auto|fp32|bf16]
[--iters 200] [--repeats 5]``. Writes ``benchmarks/out/iteration.{json,md}``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine_speed, write_results  # noqa: E402

CORNER_ROWS = (24951, 2152, 1792)  # per level, measured on a frame of the benchmark's tour
F_ROWS = 760
POINTS = 38400  # the frame's sample: 100 iterations x 384
BATCH = 384
DIM = 512
STAGES = ("inputs", "decoder", "scatter", "adam")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--iters", type=int, default=200, help="iterations per round")
    ap.add_argument("--repeats", type=int, default=5, help="rounds (the median is reported)")
    ap.add_argument("--name", default="iteration")
    args = ap.parse_args()
    speed_before = machine_speed()

    import torch

    from lilmaps_cli.config import DecoderConfig
    from lilmaps_cli.device import resolve_precision
    from lilmaps_cli.mapping.adam import make_adam
    from lilmaps_cli.mapping.decoders.common import make_decoder
    from lilmaps_cli.mapping.frame import (
        FrameTables,
        bf16_copy,
        sample_inputs,
        scatter_sample_grads,
    )

    torch.set_num_threads(args.threads)
    precision = resolve_precision(args.precision, torch.device("cpu"))
    gen = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    decoder = make_decoder(DecoderConfig(), 16, DIM, gen)
    decoder = bf16_copy(decoder) if precision == "bf16" else decoder
    for p in decoder.parameters():
        p.requires_grad_(False)

    offsets = np.cumsum((0, *CORNER_ROWS))
    local = np.concatenate([rng.integers(0, r, (POINTS, 8)) + offsets[i]
                            for i, r in enumerate(CORNER_ROWS)], axis=1)
    weights = rng.random((POINTS, len(CORNER_ROWS), 8)).astype(np.float32)
    weights = (weights / weights.sum(axis=2, keepdims=True)).reshape(POINTS, -1)  # sum to 1
    tables = FrameTables(torch.randn(int(offsets[-1]), 16, generator=gen) * 0.3, [],
                         torch.from_numpy(local), torch.from_numpy(weights),
                         torch.randn(F_ROWS, 512, generator=gen), np.zeros(0, np.int64),
                         torch.from_numpy(rng.integers(0, F_ROWS, POINTS)))
    unit = torch.nn.functional.normalize(torch.randn(POINTS, DIM, generator=gen), dim=1)
    corners = tables.corners.requires_grad_(True)
    fv = tables.fvectors.requires_grad_(True)
    corners.grad, fv.grad = torch.zeros_like(corners), torch.zeros_like(fv)
    opt = make_adam([{"params": [corners]}, {"params": [fv]}], 3e-2)
    scale = -(torch.ones(()) / BATCH)

    def one_round(n: int) -> dict[str, float]:
        spent = dict.fromkeys(STAGES, 0.0)
        for it in range(n):
            start = (it * BATCH) % POINTS
            sl = slice(start, start + BATCH)
            with torch.no_grad():
                t0 = time.perf_counter()
                e, f_b = sample_inputs(tables, corners, fv, sl)
                t1 = time.perf_counter()
                _, ge, gf = decoder.frozen_cosine_grads(e, f_b, unit[sl])
                t2 = time.perf_counter()
                scatter_sample_grads(tables, sl, ge.mul_(scale), gf.mul_(scale), corners.grad,
                                     fv.grad)
                t3 = time.perf_counter()
            opt.step()
            t4 = time.perf_counter()
            for k, a, b in zip(STAGES, (t0, t1, t2, t3), (t1, t2, t3, t4), strict=True):
                spent[k] += b - a
        return {k: 1e3 * v / n for k, v in spent.items()}

    # the decoder's products alone, the same shapes (forward 3, backward to the inputs 3)
    dt = next(decoder.parameters()).dtype
    w1, w2, w3 = (layer.weight.detach() for layer in (decoder.fc1, decoder.fc2, decoder.fc3))
    b1, b2, b3 = (layer.bias.detach() for layer in (decoder.fc1, decoder.fc2, decoder.fc3))
    x16 = torch.randn(BATCH, 16, generator=gen).to(dt)
    h = torch.randn(BATCH, w1.shape[0], generator=gen).to(dt)
    z = torch.randn(BATCH, w2.shape[0], generator=gen).to(dt)
    gp = torch.randn(BATCH, DIM, generator=gen).to(dt)

    def products_round(n: int) -> float:
        t = time.perf_counter()
        for _ in range(n):
            torch.addmm(b1, x16, w1.t())
            torch.addmm(b2, h, w2.t())
            torch.addmm(b3, z, w3.t())
            gzs = gp @ w3
            gh = gzs @ w2
            gh @ w1
        return 1e3 * (time.perf_counter() - t) / n

    one_round(20)  # warm-up
    products_round(20)
    rounds, products = [], []
    for _ in range(args.repeats):
        rounds.append(one_round(args.iters))
        products.append(products_round(args.iters))
    stage_ms = {k: float(np.median([r[k] for r in rounds])) for k in STAGES}
    total = float(np.median([sum(r.values()) for r in rounds]))
    products_ms = float(np.median(products))
    adam_params = corners.numel() + fv.numel()
    results = {
        "precision": args.precision, "precision_resolved": precision, "threads": args.threads,
        "batch": BATCH, "corner_rows": list(CORNER_ROWS), "f_rows": F_ROWS, "dim": DIM,
        "adam_parameters": int(adam_params),
        "ms_per_iteration": total, "stage_ms": stage_ms,
        "decoder_products_alone_ms": products_ms,
        "products_share_of_iteration": products_ms / total,
        "adam_gb_per_s": 28 * adam_params / (stage_ms["adam"] * 1e-3) / 1e9,  # 7 float passes
        "rounds": rounds, "products_rounds_ms": products,
    }
    targets = [
        ("ms per eq. (1) iteration, reported",
         f"{total:.2f} ms ({', '.join(f'{k} {v:.2f}' for k, v in stage_ms.items())})", True),
        ("the decoder's products alone, reported",
         f"{products_ms:.2f} ms ({100 * products_ms / total:.0f} % of the iteration)", True),
        ("Adam's memory traffic, reported",
         f"{results['adam_gb_per_s']:.1f} GB/s over {adam_params / 1e6:.2f} M parameters",
         True),
    ]
    md = write_results(args.name, results, targets, speed_before=speed_before)
    print(md.read_text())


if __name__ == "__main__":
    main()
