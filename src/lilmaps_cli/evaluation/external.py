"""Another method's predictions scored on a dataset's GT exactly as a map is.

:func:`evaluate_external` reads a prediction (PLY, NPZ or OpenScene's ``.pt`` + ``.pth``,
checked by :mod:`lilmaps_cli.validate.external`), turns it into one class per predicted
point and associates it with the GT, then scores it through
:func:`.metrics.evaluate_predictions`, the same code that scores a map:

- **classes**: label ids index the dataset's labels (or, with ``label_names``, the
  prediction's own names, matched to the dataset's by name; an id whose name the dataset
  lacks predicts no evaluated class and counts as wrong, a caution names it); features
  are classified by cosine argmax over the dataset's label embeddings
  (:func:`.metrics.classify`), as a map's decoded features are. A predicted point with
  label -1 or an all-zero feature makes no prediction and is dropped before association.
- **association**: each GT point takes the class of its nearest predicted point if that
  lies within ``max_distance`` (inclusive; default the 5 cm GT cutoff); a GT point with
  none is uncovered and counts as a map's unmapped points do (wrong in A and in its
  class's recall, no class's false positive; not in the coverage).
- **frame**: ``source`` (default): the prediction is in the frame of the source the dataset
  was prepared from, and the dataset's recorded world offset (``extra["world_offset"]``:
  ``prepare --world-offset`` plus any offset the reader applied, e.g. the synthetic
  scenes' off-grid shift) is added to its points; ``dataset``: already in the dataset's
  frame (e.g. points taken from the dataset's own ``gt/points``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import InputFormatError, LilmapsError
from ..validate.external import PredictionArrays, read_label_names, read_prediction
from .metrics import (
    UNMAPPED,
    EvalResult,
    GroundTruth,
    check_excluded,
    classify,
    evaluate_predictions,
    load_ground_truth,
)
from .protocol import DEFAULT_MAX_DISTANCE, NEAREST, Protocol

FRAMES = ("source", "dataset")
#: a predicted point whose class the evaluated label set lacks: answers, and is wrong
NO_CLASS = -2


def world_offset(extra: dict) -> np.ndarray:
    """(3,) metres the dataset's world frame lies off its source's (0 if none recorded)."""
    value = extra.get("world_offset", (0.0, 0.0, 0.0))
    off = np.asarray(value, np.float64).reshape(-1)
    return off if off.shape == (3,) and np.isfinite(off).all() else np.zeros(3)


def associate(gt_points: np.ndarray, pred_points: np.ndarray, max_distance: float,
              batch_size: int = 1 << 18) -> tuple[np.ndarray, np.ndarray]:
    """For each GT point the index of its nearest predicted point and whether that lies
    within ``max_distance`` (inclusive): ``(index (N,) int64, covered (N,) bool)``."""
    from scipy.spatial import cKDTree

    n = len(gt_points)
    index = np.zeros(n, np.int64)
    covered = np.zeros(n, bool)
    if len(pred_points) == 0 or n == 0:
        return index, covered
    # sliding-midpoint splits build faster; 1-NN lookups gain nothing from median splits
    tree = cKDTree(np.asarray(pred_points, np.float64), balanced_tree=False,
                   compact_nodes=False)
    bound = float(np.nextafter(max_distance, np.inf))
    for s in range(0, n, batch_size):
        dist, idx = tree.query(np.asarray(gt_points[s:s + batch_size], np.float64), k=1,
                               distance_upper_bound=bound, workers=-1)
        ok = np.isfinite(dist)
        covered[s:s + batch_size] = ok
        index[s:s + batch_size] = np.where(ok, idx, 0)
    return index, covered


def _point_classes(pred: PredictionArrays, gt: GroundTruth, names: list[str] | None,
                   cautions: list[str]) -> np.ndarray:
    """One class per predicted point: an evaluated class index, :data:`NO_CLASS`, or
    :data:`UNMAPPED` (no prediction: dropped before association)."""
    if pred.features is not None:
        return classify(pred.features, gt.embeddings)
    assert pred.labels is not None
    # dataset label id -> evaluated class (NO_CLASS: outside the evaluated labels)
    to_class = np.full(len(gt.dataset_labels), NO_CLASS, np.int64)
    to_class[gt.selected] = np.arange(len(gt.selected))
    if names is not None:
        index = {n: i for i, n in enumerate(gt.dataset_labels)}
        unknown = [n for n in names if n not in index]
        if unknown:
            cautions.append(f"{pred.path}: label names not in the dataset, predicted as no "
                            f"class (wrong): {', '.join(unknown[:10])}"
                            + (" ..." if len(unknown) > 10 else ""))
        own = np.array([to_class[index[n]] if n in index else NO_CLASS for n in names],
                       np.int64)
    else:
        own = to_class
    labels = pred.labels
    return np.where(labels < 0, UNMAPPED, own[np.maximum(labels, 0)])


def evaluate_external(prediction: str | Path, dataset_path: str | Path, *,
                      points: str | Path | None = None, label_names: str | Path | None = None,
                      max_distance: float = DEFAULT_MAX_DISTANCE, frame: str = "source",
                      labels: Sequence[str] | None = None, excluded: Sequence[str] = (),
                      ignore_label: str | None = None, keep_points: bool = False
                      ) -> EvalResult:
    """Score an external prediction on a prepared dataset (module docstring); ``points``:
    OpenScene's ``SCENE.pth`` for a ``SCENE.pt``; ``label_names``: the prediction's own
    names file; the rest as :func:`.metrics.evaluate_map`."""
    if frame not in FRAMES:
        raise LilmapsError(f"--frame must be one of {', '.join(FRAMES)}, got {frame!r}")
    if not (np.isfinite(max_distance) and max_distance > 0):
        raise LilmapsError(f"--max-distance must be a positive distance in metres, got "
                           f"{max_distance!r}")
    dpath = Path(dataset_path)
    gt = load_ground_truth(dpath, labels=labels, ignore_label=ignore_label)
    excluded = check_excluded(gt.label_names, excluded, dpath)
    names = read_label_names(label_names) if label_names is not None else None
    n_labels = len(names) if names is not None else len(gt.dataset_labels)
    pred = read_prediction(prediction, points=points, n_labels=n_labels,
                           dim=int(gt.embeddings.shape[1]))
    cautions: list[str] = []
    classes = _point_classes(pred, gt, names, cautions)
    pts = pred.points + (world_offset(gt.extra) if frame == "source" else 0.0)
    answers = classes != UNMAPPED
    if not answers.any():
        raise InputFormatError("the prediction predicts nothing (every label -1 or every "
                               "feature zero)", path=pred.path,
                               field="labels" if pred.labels is not None else "features")
    index, covered = associate(gt.points, pts[answers], max_distance)
    per_gt = np.where(covered, classes[answers][index], UNMAPPED)
    per_gt = np.where(per_gt == NO_CLASS, UNMAPPED, per_gt)  # answers, but no class: wrong
    protocol = Protocol(classes=tuple(gt.label_names), excluded=tuple(excluded),
                        ignore_label=ignore_label, region="support", association=NEAREST,
                        max_distance=float(max_distance))
    result = evaluate_predictions(
        gt, per_gt, covered, excluded=excluded, ignore_label=ignore_label,
        keep_points=keep_points, protocol=protocol.to_dict(), map_kind=f"external:{pred.kind}",
        map_config={"prediction": str(pred.path), "points": None if points is None
                    else str(points), "label_names": None if label_names is None
                    else str(label_names), "frame": frame, "max_distance": float(max_distance)},
        map_stats={"predicted_points": int(len(pred.points)),
                   "answering_points": int(answers.sum())},
        map_bytes=int(Path(prediction).stat().st_size))
    result.cautions.extend(cautions)
    return result
