"""Benchmark: one eq. (1) iteration of a 640x480 frame, stage by stage.

Where a mapping iteration's time goes, measured on the library's own functions with the
table sizes of a frame of ``bench_mapping``'s tour at the paper's settings (batch 384, the
frame's 38400 sampled points touching 24951 / 2152 / 1792 corner rows of 16 floats on the
three levels and 760 F vectors of 512, D = 512, the full decoder frozen in the mapper's
precision): the decoder's inputs (trilinear interpolation and the F rows' gather), the
decoder's written-out forward and backward (its body and the Gram form of its last layer,
``mapping.gram.frozen_cosine_grads``), the scatter of the gradients back to the frame's
tables, and Adam's step over them. Beside it, the decoder's matrix products alone (the
same shapes, nothing else): the floor of the arithmetic; and the same forward and backward
with the last layer in D dimensions (``W z`` forward, ``d cos / dy`` times ``W`` backward:
the mapper before the Gram form), in the same rounds, so their ratio compares.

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
    from lilmaps_cli.mapping.decoders.common import cosines_and_grad, make_decoder
    from lilmaps_cli.mapping.frame import (
        FrameTables,
        bf16_copy,
        sample_inputs,
        scatter_sample_grads,
    )
    from lilmaps_cli.mapping.gram import FrozenHead, frozen_cosine_grads

    torch.set_num_threads(args.threads)
    precision = resolve_precision(args.precision, torch.device("cpu"))
    gen = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    decoder = make_decoder(DecoderConfig(), 16, DIM, gen)
    head = FrozenHead.of(decoder.head, torch.bfloat16 if precision == "bf16" else torch.float32)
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
    t_v, t_c = head.project(unit)  # the targets as the frozen last layer sees them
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
                _, ge, gf = frozen_cosine_grads(decoder, head, e, f_b, t_v[sl], t_c[sl],
                                                scale)
                t2 = time.perf_counter()
                scatter_sample_grads(tables, sl, ge, gf, corners.grad, fv.grad)
                t3 = time.perf_counter()
            opt.step()
            t4 = time.perf_counter()
            for k, a, b in zip(STAGES, (t0, t1, t2, t3), (t1, t2, t3, t4), strict=True):
                spent[k] += b - a
        return {k: 1e3 * v / n for k, v in spent.items()}

    # the decoder's products alone, the same shapes (forward: FC1, FC2, G z; backward to
    # the inputs: FC2, FC1)
    dt = next(decoder.parameters()).dtype
    w1, w2, w3 = (layer.weight.detach() for layer in (decoder.fc1, decoder.fc2, decoder.fc3))
    b1, b2, b3 = (layer.bias.detach() for layer in (decoder.fc1, decoder.fc2, decoder.fc3))
    x16 = torch.randn(BATCH, 16, generator=gen).to(dt)
    h = torch.randn(BATCH, w1.shape[0], generator=gen).to(dt)
    z = torch.randn(BATCH, w2.shape[0], generator=gen).to(dt)

    def products_round(n: int) -> float:
        t = time.perf_counter()
        for _ in range(n):
            torch.addmm(b1, x16, w1.t())
            torch.addmm(b2, h, w2.t())
            gzs = torch.addmm(head.wb, z, head.gram)
            gh = gzs @ w2
            gh @ w1
        return 1e3 * (time.perf_counter() - t) / n

    e0, f0 = sample_inputs(tables, corners.detach(), fv.detach(), slice(0, BATCH))

    def decoder_round(n: int, plain: bool) -> float:
        """The decoder's forward and backward alone on one batch, its last layer in the
        Gram form or (``plain``) in D dimensions."""
        t = time.perf_counter()
        for _ in range(n):
            if plain:
                zb, saved = decoder.frozen_body(e0, f0)
                _, gp = cosines_and_grad(torch.addmm(b3, zb, w3.t()), unit[:BATCH])
                decoder.frozen_body_grads(saved, (gp.to(dt) @ w3).mul_(scale))
            else:
                frozen_cosine_grads(decoder, head, e0, f0, t_v[:BATCH], t_c[:BATCH], scale)
        return 1e3 * (time.perf_counter() - t) / n

    one_round(20)  # warm-up
    products_round(20)
    decoder_round(20, True)
    rounds, products, gram_ms, plain_ms = [], [], [], []
    for _ in range(args.repeats):
        rounds.append(one_round(args.iters))
        products.append(products_round(args.iters))
        gram_ms.append(decoder_round(args.iters, False))
        plain_ms.append(decoder_round(args.iters, True))
    stage_ms = {k: float(np.median([r[k] for r in rounds])) for k in STAGES}
    total = float(np.median([sum(r.values()) for r in rounds]))
    products_ms = float(np.median(products))
    plain_over_gram = float(np.median([p / g for p, g in zip(plain_ms, gram_ms, strict=True)]))
    adam_params = corners.numel() + fv.numel()
    results = {
        "precision": args.precision, "precision_resolved": precision, "threads": args.threads,
        "batch": BATCH, "corner_rows": list(CORNER_ROWS), "f_rows": F_ROWS, "dim": DIM,
        "adam_parameters": int(adam_params),
        "ms_per_iteration": total, "stage_ms": stage_ms,
        "decoder_products_alone_ms": products_ms,
        "products_share_of_iteration": products_ms / total,
        "decoder_alone_gram_ms": float(np.median(gram_ms)),
        "decoder_alone_plain_ms": float(np.median(plain_ms)),
        "plain_over_gram": plain_over_gram,
        "adam_gb_per_s": 28 * adam_params / (stage_ms["adam"] * 1e-3) / 1e9,  # 7 float passes
        "rounds": rounds, "products_rounds_ms": products, "decoder_gram_rounds_ms": gram_ms,
        "decoder_plain_rounds_ms": plain_ms,
    }
    targets = [
        ("ms per eq. (1) iteration, reported",
         f"{total:.2f} ms ({', '.join(f'{k} {v:.2f}' for k, v in stage_ms.items())})", True),
        ("the decoder's products alone, reported",
         f"{products_ms:.2f} ms ({100 * products_ms / total:.0f} % of the iteration)", True),
        ("the decoder's forward and backward, Gram form against D dimensions, reported",
         f"{np.median(gram_ms):.2f} ms against {np.median(plain_ms):.2f} ms "
         f"({plain_over_gram:.2f}x, the median of the rounds' ratios)", True),
        ("Adam's memory traffic, reported",
         f"{results['adam_gb_per_s']:.1f} GB/s over {adam_params / 1e6:.2f} M parameters",
         True),
    ]
    md = write_results(args.name, results, targets, speed_before=speed_before)
    print(md.read_text())


if __name__ == "__main__":
    main()
