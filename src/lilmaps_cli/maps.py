"""One interface for every kind of language map (LiLMaps and the explicit baselines).

``eval`` and ``query`` use only this interface, so they work on LiLMaps maps and on the
baselines' maps alike. The file header is :mod:`lilmaps_cli.mapheader`; :func:`load_map`
opens a file by its ``kind``: ``lilmaps`` or any registered baseline.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from .baselines import BASELINES
from .errors import InputFormatError
from .mapheader import LILMAPS_KIND, MapHeader, map_kind
from .registry import load_ref


@runtime_checkable
class SemanticMap(Protocol):
    header: MapHeader

    @property
    def embedding_dim(self) -> int: ...

    def decode(self, points: np.ndarray, batch_size: int = 65536) -> np.ndarray:
        """Language features (N, D) float32 at world points (N, 3); rows are zero where the
        map has nothing (outside the mapped region). Memory is bounded by ``batch_size``."""
        ...

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: which points lie in the mapped region (an observed cell/fine voxel)."""
        ...

    def occupied_points(self) -> np.ndarray:
        """(M, 3) float32 centres of the observed cells / fine voxels (for query)."""
        ...

    def nbytes(self) -> int:
        """Bytes of the map's stored representation (parameters or cells)."""
        ...


def load_map(path: str | Path, device: str = "cpu") -> SemanticMap:
    """Open any map file (LiLMaps or a registered baseline) behind the
    :class:`SemanticMap` interface."""
    kind = map_kind(path)
    if kind == LILMAPS_KIND:
        from .mapping.mapfile import load_lilmaps_map

        return load_lilmaps_map(path, device=device)
    if kind in BASELINES:
        return load_ref(BASELINES.get(kind).load)(path, kind)
    raise InputFormatError(f"unknown map kind {kind!r} ({', '.join(map_kinds())})", path=path,
                           field="kind")


def map_kinds() -> tuple[str, ...]:
    """Every kind :func:`load_map` opens: ``lilmaps`` and the registered baselines."""
    return (LILMAPS_KIND, *BASELINES.names())
