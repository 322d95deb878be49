"""Map quality against ground truth: A, mR, mP, mIoU (the paper's Table 1) and per-class F1.

The map is decoded at every labelled GT point and each point is classified by cosine
argmax over the dataset's label embeddings (or a subset of its labels). Definitions, on
the confusion matrix ``cm`` (K GT classes x K predicted classes + 1 "unmapped" column):

- A GT point outside the mapped region (``map.inside`` False), or where the map decodes
  an all-zero feature, is predicted as "unmapped" (-1): it counts as wrong, in the
  accuracy and in its class's recall, but as a prediction of no class (it adds to no
  class's false positives). ``coverage`` = fraction of labelled GT points inside the
  mapped region.
- ``region``: which points count as inside. ``support`` (default): each map's own
  ``inside`` (LiLMaps: its coarse 0.2 m voxels, where the implicit map decodes; the
  baselines: their observed 0.05 m cells or columns). ``fine``: LiLMaps counts a point as
  inside only where its finest voxel was observed (the baselines' region is unchanged), so
  both kinds of map answer only at the resolution they observed.
- ``common`` (``common_with=`` other maps): the same metrics on the GT points inside this
  map AND every other one ("common support"): coverage no longer counts, only what each
  map says where all of them answer. ``common_coverage`` = fraction of the GT points there.
- Unlabelled GT points (label -1), and with ``labels=`` GT points whose label is not in
  the chosen subset, are ignored entirely.
- ``accuracy`` = correct points / all (considered) labelled GT points.
- Per class c: ``support`` = GT points of c (row sum, unmapped included), ``predicted`` =
  points predicted as c (column sum), ``tp`` = cm[c, c];
  recall = tp / support, precision = tp / predicted, IoU = tp / (support + predicted - tp),
  F1 = 2 tp / (support + predicted). A ratio with a zero denominator is defined as 0
  (e.g. the precision of a class that is never predicted); its class is then either
  excluded from a mean or counts as 0 there, as follows.
- ``mean_recall``, ``mean_precision``, ``miou`` (and ``mean_f1``): means over the classes
  PRESENT IN THE GT (support > 0). A present class that is never predicted contributes
  precision 0. ``fmiou`` (frequency-weighted IoU) = sum over the same classes of
  ``support_c / total * IoU_c``, ``total`` their summed support.
- ``excluded`` classes (``--exclude``) are left out of every class mean (and of ``fmiou``'s
  weights); their GT points still count in ``accuracy`` and ``coverage``, and they stay
  possible predictions. The ``ignore_label``'s GT points are dropped entirely (like
  unlabelled points); the label stays a possible prediction (a point predicted as it is
  wrong) and is out of every mean.
- ``*_all`` (the variant averaging over the whole label set, as OpenScene reports):
  means over every class of the label set except those absent from the GT AND never
  predicted (their IoU is 0/0, undefined, so they are excluded); a class absent from the
  GT but predicted contributes 0 to all three means (IoU and precision are 0, and its
  recall is taken as 0: predicting a class the scene does not have is penalised).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..datasets.store import Dataset
from ..errors import InputFormatError, LilmapsError
from ..maps import SemanticMap, load_map
from ..validate.dataset import voxel_face_caution
from ..vectors import normalize_rows

UNMAPPED = -1

#: the paper's Table 2 F1 ranges, top first (lower edge inclusive, upper exclusive; 1.0 in the top bin)
TABLE2_BINS: tuple[tuple[float, float], ...] = (
    (0.9, 1.0), (0.8, 0.9), (0.7, 0.8), (0.5, 0.7), (0.0, 0.5))


# -- pure confusion-matrix functions -----------------------------------------------------
def confusion_matrix(gt: np.ndarray, pred: np.ndarray, n_classes: int) -> np.ndarray:
    """(K, K + 1) int64 counts: rows GT class, columns predicted class, the last column
    "unmapped" (``pred == -1``). ``gt`` must be in [0, K), ``pred`` in [-1, K)."""
    gt = np.asarray(gt, dtype=np.int64)
    pred = np.asarray(pred, dtype=np.int64)
    k = int(n_classes)
    if gt.shape != pred.shape:
        raise ValueError("gt and pred differ in shape")
    if gt.size and (gt.min() < 0 or gt.max() >= k):
        raise ValueError("gt labels must be in [0, n_classes)")
    if pred.size and (pred.min() < -1 or pred.max() >= k):
        raise ValueError("predictions must be in [-1, n_classes)")
    col = np.where(pred < 0, k, pred)
    return np.bincount(gt * (k + 1) + col, minlength=k * (k + 1)).reshape(k, k + 1)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    num = np.asarray(num, dtype=np.float64)
    den = np.asarray(den, dtype=np.float64)
    return np.divide(num, den, out=np.zeros_like(num), where=den > 0)


@dataclass
class ClassMetrics:
    """Per-class arrays (K,) derived from a confusion matrix."""

    tp: np.ndarray
    support: np.ndarray
    predicted: np.ndarray
    recall: np.ndarray
    precision: np.ndarray
    iou: np.ndarray
    f1: np.ndarray


def class_metrics(cm: np.ndarray) -> ClassMetrics:
    """Recall, precision, IoU, F1 per class from a (K, K + 1) confusion matrix (0/0 -> 0)."""
    cm = np.asarray(cm, dtype=np.int64)
    k = cm.shape[0]
    tp = np.diagonal(cm[:, :k]).copy()
    support = cm.sum(axis=1)
    predicted = cm[:, :k].sum(axis=0)
    return ClassMetrics(
        tp=tp, support=support, predicted=predicted,
        recall=_ratio(tp, support), precision=_ratio(tp, predicted),
        iou=_ratio(tp, support + predicted - tp), f1=_ratio(2 * tp, support + predicted))


def summary_metrics(cm: np.ndarray, excluded: np.ndarray | None = None) -> dict[str, float]:
    """Accuracy and the class means (module docstring) of a confusion matrix; ``excluded``
    (K,) bool: classes left out of every mean (not of the accuracy)."""
    cm = np.asarray(cm, dtype=np.int64)
    c = class_metrics(cm)
    total = int(cm.sum())
    kept = np.ones(cm.shape[0], bool) if excluded is None else ~np.asarray(excluded, bool)
    present = (c.support > 0) & kept
    in_all = (present | (c.predicted > 0)) & kept
    weight = np.where(present, c.support, 0) / max(int(c.support[present].sum()), 1)

    def mean(x: np.ndarray, sel: np.ndarray) -> float:
        return float(x[sel].mean()) if sel.any() else 0.0

    return {
        "accuracy": float(c.tp.sum() / total) if total else 0.0,
        "mean_recall": mean(c.recall, present),
        "mean_precision": mean(c.precision, present),
        "miou": mean(c.iou, present),
        "mean_f1": mean(c.f1, present),
        "fmiou": float((weight * c.iou).sum()),
        # recall of an absent class is 0/0 -> 0 by _ratio, which is the rule for *_all
        "mean_recall_all": mean(c.recall, in_all),
        "mean_precision_all": mean(c.precision, in_all),
        "miou_all": mean(c.iou, in_all),
        "n_classes_present": int(present.sum()),
        "n_classes_all": int(in_all.sum()),
    }


def f1_histogram(per_class: Mapping[str, Mapping[str, float]],
                 bins: Sequence[tuple[float, float]] = TABLE2_BINS) -> list[dict[str, Any]]:
    """Count the classes whose F1 falls in each ``(low, high)`` range (paper Table 2).

    A class goes to the FIRST bin (in the order given) with ``low <= f1 < high``; an upper
    edge of 1.0 or more is inclusive (F1 = 1.0 is in the top bin). So F1 exactly 0.9 is in
    (0.9, 1.0), 0.8 in (0.8, 0.9), 0.0 in (0.0, 0.5). Only classes present in the GT
    (``support`` > 0, when given) are counted. Comparisons allow 1e-9 of float rounding.
    Returns ``[{"low", "high", "count", "classes": [names sorted by F1 descending]}]``.
    """
    eps = 1e-9
    out = [{"low": float(lo), "high": float(hi), "count": 0, "classes": []}
           for lo, hi in bins]
    ranked = sorted(per_class.items(), key=lambda kv: (-float(kv[1]["f1"]), kv[0]))
    for name, m in ranked:
        if "support" in m and int(m["support"]) <= 0:
            continue
        f = float(m["f1"])
        for b in out:
            top = b["high"] >= 1.0 - eps
            if f >= b["low"] - eps and (f < b["high"] - eps or (top and f <= b["high"] + eps)):
                b["count"] += 1
                b["classes"].append(name)
                break
    return out


# -- evaluating a map -----------------------------------------------------------------
def classify(features: np.ndarray, label_embeddings: np.ndarray) -> np.ndarray:
    """Cosine argmax (N,) int64 of features over label embeddings; -1 for all-zero rows."""
    feats = np.asarray(features, dtype=np.float32)
    sims = feats @ normalize_rows(label_embeddings).T
    pred = np.argmax(sims, axis=1).astype(np.int64)
    pred[~np.any(feats != 0, axis=1)] = UNMAPPED
    return pred


REGIONS = ("support", "fine")


def map_region(m: SemanticMap, points: np.ndarray, region: str = "support") -> np.ndarray:
    """(N,) bool: the points a map answers for under ``region`` (module docstring)."""
    if region not in REGIONS:
        raise LilmapsError(f"region must be one of {', '.join(REGIONS)}, got {region!r}")
    observed = getattr(m, "observed", None)
    if region == "fine" and observed is not None:
        return np.asarray(observed(points), dtype=bool)
    return np.asarray(m.inside(points), dtype=bool)


def subset_summary(gt: np.ndarray, pred: np.ndarray, n_classes: int, mask: np.ndarray,
                   excluded: np.ndarray | None = None) -> dict[str, float]:
    """Accuracy, mR, mP, mIoU of the points in ``mask`` (classes present there, less the
    ``excluded``), and the fraction of the points ``mask`` holds (``common_coverage``)."""
    cm = confusion_matrix(gt[mask], pred[mask], n_classes)
    s = summary_metrics(cm, excluded)
    out = {k: s[k] for k in ("accuracy", "mean_recall", "mean_precision", "miou")}
    out["common_coverage"] = float(mask.mean()) if len(mask) else 0.0
    out["n_points"] = int(mask.sum())
    return out


@dataclass
class PointResults:
    """Per evaluated GT point: its class, the map's prediction (-1 where the map is not
    inside its support), and whether the point is in the map's support and its observed
    (finest-level) region. Kept to compute common-support metrics across maps."""

    gt: np.ndarray  # (N,) int16
    pred: np.ndarray  # (N,) int16
    inside: np.ndarray  # (N,) bool, region "support"
    observed: np.ndarray  # (N,) bool, region "fine"

    def region(self, region: str) -> np.ndarray:
        if region not in REGIONS:
            raise LilmapsError(f"region must be one of {', '.join(REGIONS)}, got {region!r}")
        return self.inside if region == "support" else self.observed


@dataclass
class EvalResult:
    """Metrics of one map on one dataset (fractions in [0, 1])."""

    label_names: list[str]
    confusion: np.ndarray  # (K, K + 1), last column "unmapped"
    coverage: float
    n_points: int
    map_kind: str = ""
    map_config: dict[str, Any] = field(default_factory=dict)
    map_stats: dict[str, Any] = field(default_factory=dict)
    dataset_source: str = ""
    map_bytes: int = 0
    region: str = "support"
    common: dict[str, float] | None = None  # metrics on the common support (common_with)
    points: PointResults | None = None  # per-point results (keep_points=True)
    # what the metrics may not mean elsewhere (validate.dataset.voxel_face_caution)
    cautions: list[str] = field(default_factory=list)
    excluded: list[str] = field(default_factory=list)  # out of the class means
    protocol: dict[str, Any] | None = None  # Protocol.to_dict()

    def excluded_mask(self) -> np.ndarray:
        return np.isin(np.asarray(self.label_names, dtype=object), list(self.excluded))

    def summary(self) -> dict[str, float]:
        return summary_metrics(self.confusion, self.excluded_mask())

    @property
    def accuracy(self) -> float:
        return self.summary()["accuracy"]

    @property
    def miou(self) -> float:
        return self.summary()["miou"]

    def per_class(self) -> dict[str, dict[str, float]]:
        c = class_metrics(self.confusion)
        return {name: {"recall": float(c.recall[i]), "precision": float(c.precision[i]),
                       "iou": float(c.iou[i]), "f1": float(c.f1[i]),
                       "support": int(c.support[i]), "predicted": int(c.predicted[i])}
                for i, name in enumerate(self.label_names)}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: accuracy, mean_recall, mean_precision, miou, mean_f1, fmiou,
        coverage, the *_all means, per_class, n_points, n_unmapped, labels, map_kind,
        map_config, map_stats, map_bytes, dataset_source, region, excluded; common,
        cautions and protocol when there are."""
        d: dict[str, Any] = dict(self.summary())
        d["coverage"] = float(self.coverage)
        d["per_class"] = self.per_class()
        d["n_points"] = int(self.n_points)
        d["n_unmapped"] = int(self.confusion[:, -1].sum())
        d["labels"] = list(self.label_names)
        d["map_kind"] = self.map_kind
        d["map_config"] = self.map_config
        d["map_stats"] = self.map_stats
        d["map_bytes"] = int(self.map_bytes)
        d["dataset_source"] = self.dataset_source
        d["region"] = self.region
        if self.common is not None:
            d["common"] = dict(self.common)
        if self.cautions:
            d["cautions"] = list(self.cautions)
        d["excluded"] = list(self.excluded)
        if self.protocol is not None:
            d["protocol"] = dict(self.protocol)
        return d


def _select_labels(names: list[str], labels: Sequence[str] | None, path: Path) -> np.ndarray:
    """Indices into ``names`` of the evaluated label set."""
    if labels is None:
        return np.arange(len(names), dtype=np.int64)
    index = {n: i for i, n in enumerate(names)}
    unknown = [n for n in labels if n not in index]
    if unknown:
        raise LilmapsError(f"labels not in the dataset: {', '.join(map(repr, unknown))}",
                           path=path, field="labels/names")
    if len(set(labels)) != len(labels) or not labels:
        raise LilmapsError("--labels must name distinct labels, at least one", path=path)
    return np.array([index[n] for n in labels], dtype=np.int64)


def check_same_dataset(header: Any, ds: Dataset) -> None:
    """The map was built from ``ds``: same source and label names, else a
    :class:`LilmapsError` that says how they differ."""
    names = list(ds.label_names)
    hint = "; pass --allow-other-dataset to evaluate it anyway"
    if header.dataset_source and header.dataset_source != ds.source:
        raise LilmapsError(f"the map was built from {header.dataset_source!r}, this dataset "
                           f"is {ds.source!r}{hint}", path=ds.path, field="attrs[source]")
    if header.label_names != names:
        if len(header.label_names) != len(names):
            how = f"the map has {len(header.label_names)} labels, the dataset {len(names)}"
        else:
            i = next(j for j, (a, b) in enumerate(zip(header.label_names, names, strict=True))
                     if a != b)
            how = f"label {i} is {header.label_names[i]!r} in the map, {names[i]!r} here"
        raise LilmapsError(f"the map's label names differ from the dataset's ({how}){hint}",
                           path=ds.path, field="labels/names")


@dataclass
class GroundTruth:
    """The evaluated GT of a dataset: labelled points (less the ignored label's) and their
    class index into ``label_names`` (the evaluated label set, ``embeddings`` its rows)."""

    points: np.ndarray  # (N, 3) float32, the dataset's world frame
    labels: np.ndarray  # (N,) int64 in [0, K)
    label_names: list[str]
    embeddings: np.ndarray  # (K, D) float32
    dataset_labels: list[str]  # every label of the dataset, in its order
    selected: np.ndarray  # (K,) index of each evaluated class among dataset_labels
    source: str
    extra: dict[str, Any]
    cautions: list[str]


def load_ground_truth(dataset_path: str | Path, *, labels: Sequence[str] | None = None,
                      ignore_label: str | None = None,
                      header: Any = None) -> GroundTruth:
    """The labelled GT points of a dataset in the chosen ``labels`` (None: all), without
    those of ``ignore_label``; ``header``: a map header checked against the dataset
    (:func:`check_same_dataset`) before anything else is read."""
    dpath = Path(dataset_path)
    with Dataset(dpath) as ds:
        ds.require_gt("eval")
        if header is not None:
            check_same_dataset(header, ds)
        names = list(ds.label_names)
        sel = _select_labels(names, labels, dpath)
        emb = ds.label_embeddings[sel]
        # dataset label index -> evaluated class index (-1: ignored)
        remap = np.full(len(names), -1, dtype=np.int64)
        remap[sel] = np.arange(sel.shape[0])
        keep_remap = remap.copy()
        if ignore_label is not None:
            if ignore_label not in names:
                raise LilmapsError(f"--ignore-label {ignore_label!r} is not a label of the "
                                   "dataset", path=dpath, field="labels/names")
            keep_remap[names.index(ignore_label)] = -1
        gt_all = ds.gt_labels.astype(np.int64)
        keep = gt_all >= 0
        keep[keep] = keep_remap[gt_all[keep]] >= 0
        if not keep.any():
            if (labels is not None or ignore_label is not None) and (gt_all >= 0).any():
                raise LilmapsError("no GT point has one of the chosen --labels (less "
                                   "--ignore-label): nothing to evaluate", path=dpath,
                                   field="gt/labels")
            raise InputFormatError("the dataset has no labelled GT point (every gt/labels "
                                   "entry is -1): nothing to evaluate", path=dpath,
                                   field="gt/labels")
        points = ds.gt_points[keep]
        gt = remap[gt_all[keep]]
        source, extra = ds.source, dict(ds.extra)
    cautions = [c for c in (voxel_face_caution(points, dpath),) if c]
    return GroundTruth(points=points, labels=gt, label_names=[names[i] for i in sel],
                       embeddings=emb, dataset_labels=names, selected=sel, source=source,
                       extra=extra, cautions=cautions)


def check_excluded(names: Sequence[str], excluded: Sequence[str], path: Path | None = None
                   ) -> list[str]:
    """``excluded`` as a list, each one a name of ``names`` (else a LilmapsError)."""
    unknown = [n for n in excluded if n not in names]
    if unknown:
        raise LilmapsError(f"--exclude: not among the evaluated labels: "
                           f"{', '.join(map(repr, unknown))}", path=path, field="labels/names")
    return list(dict.fromkeys(excluded))


def evaluate_predictions(gt: GroundTruth, pred: np.ndarray, inside: np.ndarray, *,
                         observed: np.ndarray | None = None, region: str = "support",
                         common_mask: np.ndarray | None = None,
                         excluded: Sequence[str] = (), ignore_label: str | None = None,
                         keep_points: bool = False, protocol: dict[str, Any] | None = None,
                         **fields: Any) -> EvalResult:
    """Score per-GT-point predictions the same way whatever made them (a map decoded at the
    GT points, an external prediction associated to them): ``pred`` (N,) class index or -1,
    ``inside`` / ``observed`` (N,) bool (the ``support`` and ``fine`` regions; a point
    outside the chosen one counts as unmapped); ``common_mask``: the other maps' region,
    for ``EvalResult.common``; ``fields``: the rest of :class:`EvalResult`."""
    if region not in REGIONS:
        raise LilmapsError(f"region must be one of {', '.join(REGIONS)}, got {region!r}")
    k = len(gt.label_names)
    n = int(gt.labels.shape[0])
    pred = np.asarray(pred, np.int64)
    inside = np.asarray(inside, bool)
    observed = inside if observed is None else np.asarray(observed, bool) & inside
    answered = inside if region == "support" else observed
    pred_region = np.where(answered, pred, UNMAPPED)
    cm = confusion_matrix(gt.labels, pred_region, k)
    out_of_means = list(excluded) + ([ignore_label] if ignore_label is not None
                                     and ignore_label in gt.label_names
                                     and ignore_label not in excluded else [])
    common = None
    if common_mask is not None:
        common = subset_summary(gt.labels, pred_region, k, answered & common_mask,
                                np.isin(np.asarray(gt.label_names, object), out_of_means))
    kept = None
    if keep_points:
        kept = PointResults(gt=gt.labels.astype(np.int16), pred=pred.astype(np.int16),
                            inside=inside, observed=observed)
    return EvalResult(label_names=list(gt.label_names), confusion=cm,
                      coverage=float(answered.mean()) if n else 0.0, n_points=n,
                      dataset_source=gt.source, region=region, common=common, points=kept,
                      cautions=list(gt.cautions), excluded=out_of_means, protocol=protocol,
                      **fields)


def evaluate_map(map_or_path: SemanticMap | str | Path, dataset_path: str | Path, *,
                 labels: Sequence[str] | None = None, batch_size: int = 65536,
                 allow_other_dataset: bool = False, region: str = "support",
                 common_with: Sequence[SemanticMap | str | Path] = (),
                 keep_points: bool = False, excluded: Sequence[str] = (),
                 ignore_label: str | None = None) -> EvalResult:
    """Evaluate a map (a file any kind, or a SemanticMap object) on a prepared dataset.

    ``labels``: evaluate on this subset of the dataset's label names only (classification
    is over the subset; GT points of other labels are ignored). See the module docstring
    for every definition. A map built from another dataset (its stored source or label
    names differ) is a :class:`LilmapsError` unless ``allow_other_dataset``; a dataset
    without a labelled GT point (in the chosen labels) is an error, not a 0.
    ``region``: ``support`` or ``fine`` (what counts as inside); ``common_with``: other
    maps whose region, with this map's, makes the common support of
    ``EvalResult.common``; ``keep_points``: keep the per-point results
    (``EvalResult.points``); ``excluded``: classes out of the means; ``ignore_label``: a
    label whose GT points are dropped (module docstring).
    """
    from .protocol import DECODED, Protocol

    if region not in REGIONS:
        raise LilmapsError(f"region must be one of {', '.join(REGIONS)}, got {region!r}")
    m = load_map(map_or_path) if isinstance(map_or_path, str | Path) else map_or_path
    dpath = Path(dataset_path)
    gt = load_ground_truth(dpath, labels=labels, ignore_label=ignore_label,
                           header=None if allow_other_dataset else m.header)
    excluded = check_excluded(gt.label_names, excluded, dpath)
    emb = gt.embeddings
    if emb.shape[1] != m.embedding_dim:
        raise InputFormatError(
            f"the map's features have dimension {m.embedding_dim}, the dataset's label "
            f"embeddings {emb.shape[1]} (was the map built from another dataset?)",
            path=dpath, field="labels/embeddings")
    points = gt.points
    n = int(points.shape[0])
    pred_all = np.full(n, UNMAPPED, np.int64)
    inside_all = np.zeros(n, bool)
    observed_all = np.zeros(n, bool)
    step = max(1, int(batch_size))
    for s in range(0, n, step):
        p = points[s:s + step]
        inside = np.asarray(m.inside(p), dtype=bool)
        pred = classify(m.decode(p, batch_size=step), emb)
        pred[~inside] = UNMAPPED
        pred_all[s:s + step] = pred
        inside_all[s:s + step] = inside
        observed_all[s:s + step] = map_region(m, p, "fine") & inside
    common_mask = None
    if common_with:
        common_mask = np.ones(n, bool)
        for other in common_with:
            om = load_map(other) if isinstance(other, str | Path) else other
            common_mask &= map_region(om, points, region)
    header = m.header
    protocol = Protocol(classes=tuple(gt.label_names), excluded=tuple(excluded),
                        ignore_label=ignore_label, region=region, association=DECODED)
    return evaluate_predictions(
        gt, pred_all, inside_all, observed=observed_all, region=region,
        common_mask=common_mask, excluded=excluded, ignore_label=ignore_label,
        keep_points=keep_points, protocol=protocol.to_dict(), map_kind=header.kind,
        map_config=dict(header.config), map_stats=dict(header.stats),
        map_bytes=int(m.nbytes()))
