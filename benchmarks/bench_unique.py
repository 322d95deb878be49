"""Benchmark: Algorithm 1's Unique and Unknown on encoder-like features.

A frame of the simulated encoder brings up to ``unique_samples`` = 4096 candidate features
(512-D, clustered around the labels of the view, with edge mixtures and drift); at small
tau most of them are kept, and the memory of known features grows to tens of thousands.
Measures, in one run, the library's blockwise float32 Unique + Unknown against the
straightforward scan (float64, one pass over the remaining candidates per kept feature,
one cosine matrix against all known features), checks that both keep the same features,
and reports the speed-up.

Targets on the 2-core reference CPU: blockwise Unique + Unknown of one frame <= 2 s at
tau = 0.005 against 20000 known features, and >= 5x faster than the straightforward scan.

Usage: ``python benchmarks/bench_unique.py [--known 20000] [--candidates 4096]
[--threads 1]``. Writes ``benchmarks/out/unique.{json,md}``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine_speed, peak_rss_mb, write_results  # noqa: E402


def straightforward_unique(features: np.ndarray, tau: float) -> np.ndarray:
    """The greedy scan as first written: float64, the remaining candidates gathered and
    compared once per kept feature."""
    x = features / np.maximum(np.linalg.norm(features, axis=1, keepdims=True), 1e-12)
    x = x.astype(np.float64)
    _, first = np.unique(x, axis=0, return_index=True)
    cand = np.sort(first)
    kept: list[int] = []
    while len(cand):
        i = int(cand[0])
        kept.append(i)
        rest = cand[1:]
        cand = rest[np.maximum(1.0 - x[rest] @ x[i], 0.0) >= tau]
    return np.asarray(kept, np.int64)


def straightforward_unknown(features: np.ndarray, known: np.ndarray, tau: float) -> np.ndarray:
    x = features / np.linalg.norm(features, axis=1, keepdims=True)
    k = known / np.linalg.norm(known, axis=1, keepdims=True)
    return np.maximum(1.0 - x.astype(np.float64) @ k.astype(np.float64).T, 0).min(1) >= tau


def encoder_like(n: int, dim: int, labels: int, rng: np.random.Generator) -> np.ndarray:
    """Label directions, pairwise edge mixtures and per-feature noise (RMS 0.1)."""
    base = rng.normal(size=(labels, dim))
    base /= np.linalg.norm(base, axis=1, keepdims=True)
    a, b = rng.integers(0, labels, n), rng.integers(0, labels, n)
    w = np.where(rng.random(n) < 0.5, 1.0, rng.random(n))[:, None]
    x = w * base[a] + (1 - w) * base[b] + rng.normal(scale=0.1 / np.sqrt(dim), size=(n, dim))
    return x.astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--known", type=int, default=20000)
    ap.add_argument("--candidates", type=int, default=4096)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--tau", type=float, default=0.005)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    speed_before = machine_speed()

    import torch

    from lilmaps_cli.mapping.adaptive import unique_features, unknown_mask

    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    feats = encoder_like(args.candidates, args.dim, 30, rng)
    known = encoder_like(args.known, args.dim, 30, rng)

    def timed(fn):
        t = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - t

    kept, t_unique = timed(lambda: unique_features(feats, args.tau))
    mask, t_unknown = timed(lambda: unknown_mask(feats[kept], known, args.tau))
    ref_kept, t_ref_unique = timed(lambda: straightforward_unique(feats, args.tau))
    ref_mask, t_ref_unknown = timed(lambda: straightforward_unknown(feats[ref_kept], known,
                                                                    args.tau))
    same = bool(np.array_equal(kept, ref_kept) and np.array_equal(mask, ref_mask))
    ours, ref = t_unique + t_unknown, t_ref_unique + t_ref_unknown
    results = {
        "candidates": args.candidates, "known": args.known, "dim": args.dim, "tau": args.tau,
        "threads": args.threads, "kept": int(len(kept)), "unknown": int(mask.sum()),
        "unique_s": t_unique, "unknown_s": t_unknown,
        "straightforward_unique_s": t_ref_unique, "straightforward_unknown_s": t_ref_unknown,
        "speedup": ref / ours, "same_result": same, "peak_rss_mb": peak_rss_mb(),
    }
    targets = [
        (f"Unique + Unknown of {args.candidates} features vs {args.known} known <= 2 s",
         f"{ours:.2f} s (Unique {t_unique:.2f}, Unknown {t_unknown:.2f})", ours <= 2.0),
        ("blockwise >= 5x faster than the straightforward scan (same run)",
         f"{ref / ours:.1f}x ({ref:.2f} s)", ref / ours >= 5.0),
        ("same features kept as the straightforward scan", f"{same} ({len(kept)} kept)", same),
    ]
    md = write_results("unique", results, targets, speed_before=speed_before)
    print(md.read_text())


if __name__ == "__main__":
    main()
