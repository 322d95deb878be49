"""Evaluation against ground truth (:mod:`.metrics`) and the paper's ablation grid."""

from __future__ import annotations

from .metrics import EvalResult, evaluate_map, f1_histogram

__all__ = ["EvalResult", "evaluate_map", "f1_histogram"]
