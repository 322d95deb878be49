"""How many views a map's input gives each voxel, and what fusing them can gain.

A measurement update (paper Sec. 3.3) can only correct a voxel's wrong observations with
right ones from other views, so what it may gain on an input is bounded by how often each
surface is seen. :func:`semantic_view_stats` measures that on a dataset's semantic images
(the SEM input), frames and pixels as a map reads them:

- each frame's SEM point cloud, as ``lilmaps map --input sem`` reads it (the same reader:
  ``pixel_stride``, depth within ``max_depth``, labelled pixels), is binned into voxels of
  ``voxel_size`` (the map's finest level, world-aligned); a
  voxel's *view* in a frame is the label most of that frame's pixels in it carry (ties to
  the smaller label id);
- per voxel, over the frames: the number of views; its *majority* label (the label most of
  its views give, a tie going to the one seen last), its *first* and its *last* view;
- per GT point, the voxel it lies in: ``majority`` / ``first`` / ``last`` are the accuracy of
  those labels on the GT points whose voxel has at least one view (``covered`` of them).

``last`` is what a map that keeps each voxel's latest measurement reads (a strong fit
without the update, LiLMaps*), ``majority`` what an equal vote of every view reads; their
difference is the headroom of fusing the views. With two views a voxel, a disagreement has
no majority, so the headroom is small whatever the update rule.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..progress import ProgressCallback, report


@dataclass(frozen=True)
class ViewStats:
    """Views per voxel of a dataset's semantic images and the accuracy of fusing them."""

    frames: int
    voxel_size: float
    voxels: int  # voxels with at least one view
    views_median: float
    views_mean: float
    covered: float  # fraction of the GT points whose voxel has a view
    # accuracy of the voxel's majority / first / last label on the covered GT points (None:
    # no GT point lies in a viewed voxel)
    majority: float | None
    first: float | None
    last: float | None

    @property
    def headroom(self) -> float | None:
        """What an equal vote of every view gains over keeping the last one."""
        if self.majority is None or self.last is None:
            return None
        return self.majority - self.last

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def frame_views(keys: np.ndarray, labels: np.ndarray, n_labels: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """A frame's view of each voxel it sees: ``(voxel keys (V,), label (V,))``, the label
    most of the voxel's pixels carry (ties to the smaller label id)."""
    uniq, inv = np.unique(keys, return_inverse=True)  # compact ids: no overflow below
    pair, count = np.unique(inv * np.int64(n_labels) + labels, return_counts=True)
    vox, lab = pair // n_labels, pair % n_labels
    pick = _per_voxel_pick(vox, -count, lab)  # the largest count, then the smallest label
    return uniq[vox[pick]], lab[pick]


#: frames whose views are gathered before they are reduced to per (voxel, label) tallies
_REDUCE_EVERY = 32


def _reduce(vox: np.ndarray, lab: np.ndarray, votes: np.ndarray, earliest: np.ndarray,
            latest: np.ndarray) -> tuple[np.ndarray, ...]:
    """Tallies with one row per (voxel, label): votes summed, earliest and latest frame."""
    order = np.lexsort((lab, vox))
    vox, lab = vox[order], lab[order]
    start = np.ones(len(order), bool)
    start[1:] = (vox[1:] != vox[:-1]) | (lab[1:] != lab[:-1])
    at = np.flatnonzero(start)
    return (vox[at], lab[at], np.add.reduceat(votes[order], at),
            np.minimum.reduceat(earliest[order], at), np.maximum.reduceat(latest[order], at))


def _per_voxel_pick(vox: np.ndarray, *keys: np.ndarray) -> np.ndarray:
    """Per voxel of ``vox`` (sorted), the row that sorts first by ``keys`` (most
    significant first, ascending)."""
    order = np.lexsort((*reversed(keys), vox))
    head = np.ones(len(order), bool)
    head[1:] = vox[order][1:] != vox[order][:-1]
    return order[head]


def fuse_views(views: Iterable[tuple[np.ndarray, np.ndarray]]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``views``: per frame (in order) the voxel keys and labels of :func:`frame_views`.
    Returns ``(voxel keys (V,) sorted, view counts, majority, first, last labels)``; the
    majority's tie goes to the label among the tied ones seen last. The views are reduced
    to per (voxel, label) tallies every few frames, so memory follows the map, not the
    number of frames."""
    tally: tuple[np.ndarray, ...] = tuple(np.zeros(0, np.int64) for _ in range(5))
    pending: list[tuple[np.ndarray, ...]] = []
    for t, (v, lab) in enumerate(views):
        when = np.full(len(v), t, np.int64)
        pending.append((np.asarray(v, np.int64), np.asarray(lab, np.int64),
                        np.ones(len(v), np.int64), when, when))
        if len(pending) >= _REDUCE_EVERY:
            tally = _reduce(*(np.concatenate(c) for c in zip(tally, *pending, strict=True)))
            pending = []
    if pending:
        tally = _reduce(*(np.concatenate(c) for c in zip(tally, *pending, strict=True)))
    vox, lab, votes, earliest, latest = tally
    keys, inv = np.unique(vox, return_inverse=True)
    counts = np.bincount(inv, weights=votes, minlength=len(keys)).astype(np.int64)
    majority = lab[_per_voxel_pick(vox, -votes, -latest)]
    first = lab[_per_voxel_pick(vox, earliest)]
    last = lab[_per_voxel_pick(vox, -latest)]
    return keys, counts, majority, first, last


def semantic_view_stats(dataset_path: str | Path, *, voxel_size: float = 0.05,
                        pixel_stride: int = 1, max_depth: float = 10.0,
                        max_frames: int | None = None, frame_step: int = 1,
                        on_progress: ProgressCallback | None = None) -> ViewStats:
    """:class:`ViewStats` of the dataset's semantic images (module doc); the frames are
    those a map with ``max_frames`` / ``frame_step`` reads (``on_progress`` after each)."""
    from ..baselines.common import point_keys
    from ..config import InputConfig
    from ..datasets.schedule import frame_schedule
    from ..datasets.store import open_dataset
    from ..encoders.input_variants import SemanticInput

    with open_dataset(dataset_path) as ds:
        if not ds.has_semantic:
            raise ValueError(f"{dataset_path}: the dataset has no semantic images")
        sem_input = SemanticInput(ds, InputConfig(variant="sem", pixel_stride=pixel_stride,
                                                  max_depth=max_depth))
        gt_labels = np.asarray(ds.gt_labels, np.int64)
        n_labels = max(len(ds.label_names), int(gt_labels.max(initial=-1)) + 1)
        indices = frame_schedule(ds.n_frames, frame_step=frame_step, max_frames=max_frames)

        def views() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            for n, i in enumerate(indices):
                if n:
                    report(on_progress, n, len(indices))
                cloud = sem_input(ds.frame(i))
                yield frame_views(point_keys(cloud.points, voxel_size, 3), cloud.index,
                                  n_labels)

        keys, counts, majority, first, last = fuse_views(views())
        report(on_progress, len(indices), len(indices))
        gt_keys = point_keys(np.asarray(ds.gt_points), voxel_size, 3)
    labelled = gt_labels >= 0
    covered = np.zeros(len(gt_labels), bool)
    pos = np.zeros(len(gt_labels), np.int64)
    if len(keys):
        pos = np.minimum(np.searchsorted(keys, gt_keys), len(keys) - 1)
        covered = labelled & (keys[pos] == gt_keys)
    truth, at = gt_labels[covered], pos[covered]

    def accuracy(labels: np.ndarray) -> float | None:
        return float(np.mean(labels[at] == truth)) if len(truth) else None

    return ViewStats(frames=len(indices), voxel_size=float(voxel_size), voxels=len(keys),
                     views_median=float(np.median(counts)) if len(keys) else 0.0,
                     views_mean=float(np.mean(counts)) if len(keys) else 0.0,
                     covered=float(np.mean(covered[labelled])) if labelled.any() else 0.0,
                     majority=accuracy(majority), first=accuracy(first), last=accuracy(last))


def sem_view_stats_of_grid(grid: Any, cache_path: Path | None = None,
                           on_progress: ProgressCallback | None = None
                           ) -> dict[str, ViewStats]:
    """:class:`ViewStats` of each scene of an ablation grid whose quality table has a
    LiLMaps SEM row, with that row's frames, pixel stride, depth limit and finest voxel
    (its cell's config). Kept in ``cache_path`` (JSON, keyed by the scene file's size and
    modification time and those settings), so a report made again does not read the
    frames again."""
    import json

    from ..config import MappingConfig, from_dict
    from ..fileio import write_text_atomic
    from .runs import scene_fingerprint

    cache: dict[str, Any] = {}
    if cache_path is not None and cache_path.exists():
        try:
            cache = json.loads(cache_path.read_text())
        except (OSError, ValueError):
            cache = {}
    out: dict[str, ViewStats] = {}
    for r in grid.rows:
        if r.table != "quality" or r.input != "SEM" or r.method != "LiLMaps" or r.scene in out:
            continue
        cfg = from_dict(MappingConfig, grid.cells[r.cell_id].config)
        settings = {"voxel_size": cfg.octree.leaf_size,
                    "pixel_stride": cfg.inputs.pixel_stride,
                    "max_depth": cfg.inputs.max_depth, "max_frames": cfg.max_frames,
                    "frame_step": cfg.frame_step}
        path = grid.scenes[r.scene]
        key = json.dumps({"scene": list(scene_fingerprint(path)), **settings}, sort_keys=True)
        if key in cache:
            out[r.scene] = ViewStats(**cache[key])
            continue
        stats = semantic_view_stats(path, **settings, on_progress=on_progress)
        out[r.scene] = stats
        cache[key] = stats.to_dict()
    if cache_path is not None and out:
        write_text_atomic(cache_path, json.dumps(cache, indent=1, sort_keys=True))
    return out


def describe(stats: ViewStats, *, coverage: bool = False) -> str:
    """One line for a report: the views and the headroom of fusing them (with
    ``coverage``, also the share of the GT points in viewed voxels)."""
    views = (f"views per {100 * stats.voxel_size:g} cm voxel: median {stats.views_median:g} "
             f"(mean {stats.views_mean:.1f}, {stats.frames} frame"
             f"{'' if stats.frames == 1 else 's'})")
    if stats.majority is None or stats.last is None:
        return f"{views}; no GT point lies in a viewed voxel"
    text = (f"{views}; on the GT points of viewed voxels the majority of a voxel's views is "
            f"right for {100 * stats.majority:.1f} %, its last view for "
            f"{100 * stats.last:.1f} % (a vote over the views gains "
            f"{100 * (stats.majority - stats.last):+.1f})")
    if coverage:
        text += f"; {100 * stats.covered:.1f} % of the GT points lie in a viewed voxel"
    return text
