"""Resuming a LiLMaps run: which settings a resumed run may change (:data:`RUN_FIELDS`)
and the check that every other (algorithm) setting equals the map's."""

from __future__ import annotations

from pathlib import Path

import h5py

from ..config import MappingConfig, from_dict, to_dict
from ..errors import LilmapsError
from ..mapheader import read_map_header

# MappingConfig fields that may differ between a run and the run it resumes
RUN_FIELDS = ("max_frames", "checkpoint_every", "device", "threads")


def _algorithm_fields(cfg: MappingConfig) -> dict:
    d = to_dict(cfg)
    for k in RUN_FIELDS:
        d.pop(k, None)
    return d


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_resume(path: str | Path, cfg: MappingConfig) -> None:
    """Raise :class:`LilmapsError` now if ``run_mapping(..., resume=True)`` would refuse
    ``cfg`` for the map at ``path`` (different algorithm settings); no-op without a file."""
    path = Path(path)
    if not path.exists():
        return
    with h5py.File(path, "r") as f:
        stored = from_dict(MappingConfig, read_map_header(f, path).config)
    check_resumable(stored, cfg, path)


def check_resumable(stored: MappingConfig, cfg: MappingConfig, path: Path) -> None:
    a, b = _flatten(_algorithm_fields(stored)), _flatten(_algorithm_fields(cfg))
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if diff:
        shown = ", ".join(f"{k} ({a.get(k)} in the map, {b.get(k)} now)" for k in diff[:3])
        raise LilmapsError(f"cannot resume with different settings: {shown}", path=path)
