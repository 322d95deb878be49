"""Evaluation against ground truth (:mod:`.metrics`) and the paper's ablation grid.

``load_results(OUTDIR)`` (:mod:`.results`) reads an ablation's results as a pandas
DataFrame, ``evaluate_external(PRED, DATASET)`` (:mod:`.external`) scores another method's
prediction file; both are imported on first use, so ``import lilmaps_cli.evaluation``
stays light.
"""

from __future__ import annotations

from typing import Any

from .metrics import EvalResult, evaluate_map, f1_histogram

__all__ = ["EvalResult", "evaluate_external", "evaluate_map", "f1_histogram", "load_results"]


def __getattr__(name: str) -> Any:
    if name == "load_results":
        from .results import load_results

        return load_results
    if name == "evaluate_external":
        from .external import evaluate_external

        return evaluate_external
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
