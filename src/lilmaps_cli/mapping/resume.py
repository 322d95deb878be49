"""Resuming a LiLMaps run: where it resumes from (:func:`resume_point`), which settings a
resumed run may change (:data:`RUN_FIELDS`) and the check that every other (algorithm)
setting equals the map's.

A run writes its checkpoints to ``MAP.h5.partial`` (:func:`partial_path`), never to
``MAP.h5``: an existing map there is replaced only by the complete result, whose rename
also removes the side file. ``--resume`` continues from ``MAP.h5.partial`` when there is
one (an interrupted run), else from ``MAP.h5`` itself (a run stopped by ``--max-frames``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..config import MappingConfig, differing_settings, from_dict, to_dict
from ..errors import InputFormatError, LilmapsError
from ..fileio import open_h5

# MappingConfig fields that may differ between a run and the run it resumes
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
                           next_frame=int(chk.value("next_frame", on="lilmaps")))


def check_resume(path: str | Path, cfg: MappingConfig) -> ResumePoint:
    """The :func:`resume_point` of the map at ``path``, after checking that ``cfg`` may
    resume it (a :class:`LilmapsError` for different algorithm settings)."""
    point = resume_point(path)
    check_resumable(point.config, cfg, point.path)
    return point


def check_resumable(stored: MappingConfig, cfg: MappingConfig, path: Path) -> None:
    diff = differing_settings(_algorithm_fields(stored), _algorithm_fields(cfg))
    if diff:
        shown = ", ".join(f"{k} ({a} in the map, {b} now)" for k, a, b in diff[:3])
        raise LilmapsError(f"cannot resume with different settings: {shown}", path=path)
