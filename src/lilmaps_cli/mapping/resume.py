"""Resuming a LiLMaps run: where it resumes from (:func:`resume_point`), which settings a
resumed run may change (:data:`RUN_FIELDS`) and the checks that every other (algorithm)
setting, and the dataset, equal the map's (:func:`check_resume_agrees`).

The dataset is the same when its source and its content digest
(:meth:`~lilmaps_cli.datasets.store.Dataset.content_digest`: labels, camera, poses, GT)
equal what the map stored; a map written before maps stored the digest is compared by its
source and the dataset's path instead.

A run writes its checkpoints to ``MAP.h5.partial`` (:func:`partial_path`), never to
``MAP.h5``: an existing map there is replaced only by the complete result, whose rename
also removes the side file. ``--resume`` continues from ``MAP.h5.partial`` when there is
one (an interrupted run), else from ``MAP.h5`` itself (a run stopped by ``--max-frames``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..config import MappingConfig, differing_settings, from_dict, to_dict
from ..errors import InputFormatError, LilmapsError
from ..fileio import open_h5

if TYPE_CHECKING:
    from ..datasets.store import Dataset

# The MappingConfig fields that may differ between a run and the run it resumes: how far
# it goes (resuming to more frames is the point), how often it checkpoints, and where and
# on how many threads it computes. Every other field changes the map and must agree.
RUN_FIELDS = ("max_frames", "checkpoint_every", "device", "threads")


def _algorithm_fields(cfg: MappingConfig) -> dict:
    d = to_dict(cfg)
    for k in RUN_FIELDS:
        d.pop(k, None)
    return d


def partial_path(out_path: str | Path) -> Path:
    """The side file a run checkpoints into: ``MAP.h5`` -> ``MAP.h5.partial``."""
    out = Path(out_path)
    return out.with_name(out.name + ".partial")


@dataclass
class ResumePoint:
    path: Path  # the file a resumed run starts from (MAP.h5.partial or MAP.h5)
    config: MappingConfig  # the settings stored in it
    frames_done: int  # position in the frame schedule
    next_frame: int  # dataset index of the next frame
    dataset_source: str = ""  # as the map stored them
    dataset_path: str = ""
    dataset_digest: str = ""  # "": a map written before maps stored it


def resume_point(out_path: str | Path) -> ResumePoint:
    """Where ``--resume`` for the map ``out_path`` starts: its checkpoint side file, else
    the map itself. Neither existing, or either not a LiLMaps map, is an
    :class:`InputFormatError`."""
    from ..validate import validate_map

    out = Path(out_path)
    part = partial_path(out)
    src = part if part.exists() else out if out.exists() else None
    if src is None:
        raise InputFormatError(f"nothing to resume: neither the map nor its checkpoint "
                               f"{part.name} exists", path=out)
    with open_h5(src, "map") as f:
        chk = validate_map(f, src, values=False, kind="lilmaps")
        return ResumePoint(path=src, config=from_dict(MappingConfig, chk.value("config")),
                           frames_done=int(chk.value("frames_done", on="lilmaps")),
                           next_frame=int(chk.value("next_frame", on="lilmaps")),
                           dataset_source=chk.value("dataset_source", default=""),
                           dataset_path=chk.value("dataset_path", default=""),
                           dataset_digest=chk.value("dataset_digest", default=""))


def check_resume(path: str | Path, cfg: MappingConfig) -> ResumePoint:
    """The :func:`resume_point` of the map at ``path``, after checking that ``cfg`` may
    resume it (a :class:`LilmapsError` for different algorithm settings)."""
    point = resume_point(path)
    check_resumable(point.config, cfg, point.path)
    return point


def setting_conflicts(stored: MappingConfig, cfg: MappingConfig) -> list[str]:
    """Every algorithm setting of ``cfg`` that differs from the stored one, as
    ``"tau (0.02 in the map, 0.05 now)"`` (dotted MappingConfig keys, sorted)."""
    return [f"{k} ({a} in the map, {b} now)"
            for k, a, b in differing_settings(_algorithm_fields(stored), _algorithm_fields(cfg))]


def dataset_conflicts(point: ResumePoint, dataset: Dataset) -> list[str]:
    """How ``dataset`` differs from the one the map was built from (empty: the same)."""
    found = []
    if point.dataset_source and point.dataset_source != dataset.source:
        found.append(f"dataset source ({point.dataset_source!r} in the map, "
                     f"{dataset.source!r} now)")
    if point.dataset_digest:
        digest = dataset.content_digest()
        if digest != point.dataset_digest:
            found.append(f"dataset content (digest {point.dataset_digest} in the map, "
                         f"{digest} now)")
    elif point.dataset_path:  # no digest stored: the file it was made from
        now = str(Path(dataset.path).resolve())
        if now != point.dataset_path:
            found.append(f"dataset file ({point.dataset_path} in the map, {now} now)")
    return found


def check_resume_agrees(point: ResumePoint, cfg: MappingConfig,
                        dataset: Dataset | None = None) -> None:
    """A :class:`LilmapsError` (exit 2) naming every setting, and the dataset, in which this
    run differs from the map it would resume (at most three, then how many more)."""
    found = setting_conflicts(point.config, cfg)
    if dataset is not None:
        found = dataset_conflicts(point, dataset) + found
    if found:
        more = f" and {len(found) - 3} more" if len(found) > 3 else ""
        raise LilmapsError(f"cannot resume with different settings: "
                           f"{'; '.join(found[:3])}{more}", path=point.path)


def check_resumable(stored: MappingConfig, cfg: MappingConfig, path: Path) -> None:
    """The settings part of :func:`check_resume_agrees`, for a config read from ``path``."""
    check_resume_agrees(ResumePoint(path=path, config=stored, frames_done=0, next_frame=0),
                        cfg)
