"""What both explicit baselines share: exact sparse cells, running-mean accumulation, the
frame loop and the map object behind the :class:`~lilmaps_cli.maps.SemanticMap` interface.

A baseline map is a set of cells (3D voxels for ``fusion3d``, 2D ground-plane cells for
``vlmaps2d``) of edge ``cell_size``. A cell exists only where an input point fell; it
stores the SUM of the features of every point that fell into it over all frames and their
COUNT, so its feature is the running mean ``sum / count`` (eq. (2) of the paper, the
"mean" of VLMaps and of OpenScene's / ConceptFusion's multi-view fusion). Decoding returns
that mean renormalised to unit length (cosine is scale-free; zero rows = not mapped).

Cells are addressed by exact int64 keys packed from their integer coordinates
(:func:`pack_keys`), kept sorted and looked up with ``searchsorted``: no hashing, no
collisions. Per frame the points are grouped by key with ``np.unique`` and their features
summed with one sparse (cells x palette) count matrix times the palette, so a frame costs
O(points + cells * D) and no dense (points, D) array is ever formed.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse

from ..config import BaselineConfig
from ..datasets.schedule import frame_schedule
from ..datasets.store import Dataset, Frame
from ..encoders.pointcloud import LanguagePointCloud
from ..errors import InputFormatError, LilmapsError
from ..fileio import H5Output, atomic_path, create_array, open_h5
from ..keys import pack_keys, unpack_keys
from ..mapheader import MapHeader, read_map_header, write_map_header
from ..progress import ProgressCallback, report
from ..validate.core import read_array
from ..vectors import normalize_rows


# -- keys ------------------------------------------------------------------------------
def cell_coords(points: np.ndarray, cell_size: float, ndim: int) -> np.ndarray:
    """Integer cell coordinates (N, ndim) int64 of world points: ``floor(p / cell_size)``
    over the first ``ndim`` axes (x, y for the 2D grid, x, y, z for voxels)."""
    p = np.asarray(points, dtype=np.float64)[:, :ndim]
    return np.floor(p / float(cell_size)).astype(np.int64)


def point_keys(points: np.ndarray, cell_size: float, ndim: int) -> np.ndarray:
    return pack_keys(cell_coords(points, cell_size, ndim))


# -- accumulation -----------------------------------------------------------------------
class SparseMeanAccumulator:
    """Per-cell sums and counts of features, grown frame by frame.

    Storage is append-only (slots in insertion order, capacity doubling) with a sorted
    key index beside it, so adding a frame never moves the (cells, D) feature sums. A
    per-cell maximum of one scalar (the highest point's z, for the 2D grid's height map)
    is kept when ``track_max`` is set.
    """

    def __init__(self, dim: int, *, track_max: bool = False, capacity: int = 4096) -> None:
        self.dim = int(dim)
        self.track_max = track_max
        self._n = 0
        self._keys = np.empty(capacity, dtype=np.int64)
        self._sums = np.zeros((capacity, self.dim), dtype=np.float32)
        self._counts = np.zeros(capacity, dtype=np.int64)
        self._max = np.full(capacity, -np.inf, dtype=np.float32) if track_max else None
        self._sorted_keys = np.empty(0, dtype=np.int64)
        self._sorted_slots = np.empty(0, dtype=np.int64)

    def __len__(self) -> int:
        return self._n

    def _reserve(self, n: int) -> None:
        cap = self._keys.shape[0]
        if n <= cap:
            return
        new_cap = max(n, 2 * cap)
        self._keys = np.resize(self._keys, new_cap)
        sums = np.zeros((new_cap, self.dim), dtype=np.float32)
        sums[: self._n] = self._sums[: self._n]
        self._sums = sums
        counts = np.zeros(new_cap, dtype=np.int64)
        counts[: self._n] = self._counts[: self._n]
        self._counts = counts
        if self._max is not None:
            mx = np.full(new_cap, -np.inf, dtype=np.float32)
            mx[: self._n] = self._max[: self._n]
            self._max = mx

    def add(self, keys: np.ndarray, index: np.ndarray, palette: np.ndarray,
            values: np.ndarray | None = None) -> None:
        """Add points with cell ``keys`` (N,) carrying features ``palette[index]``; ``values``
        (N,) feeds the per-cell maximum when ``track_max`` is set."""
        keys = np.asarray(keys, dtype=np.int64)
        n = keys.shape[0]
        if n == 0:
            return
        palette = np.asarray(palette, dtype=np.float32)
        if palette.shape[1] != self.dim:
            raise LilmapsError(f"feature dimension {palette.shape[1]} differs from the "
                               f"map's {self.dim}")
        uniq, inv = np.unique(keys, return_inverse=True)
        inv = inv.ravel()
        u = uniq.shape[0]
        # (cells x palette) multiplicities: duplicates are summed by the CSR conversion
        mult = scipy.sparse.csr_matrix(
            (np.ones(n, dtype=np.float32), (inv, np.asarray(index, dtype=np.int64))),
            shape=(u, palette.shape[0]))
        frame_sums = np.asarray(mult @ palette, dtype=np.float32)
        frame_counts = np.bincount(inv, minlength=u).astype(np.int64)
        frame_max = None
        if self._max is not None:
            if values is None:
                raise ValueError("values are required when track_max is set")
            frame_max = np.full(u, -np.inf, dtype=np.float32)
            np.maximum.at(frame_max, inv, np.asarray(values, dtype=np.float32))

        pos = np.searchsorted(self._sorted_keys, uniq)
        found = pos < self._sorted_keys.shape[0]
        found[found] = self._sorted_keys[pos[found]] == uniq[found]
        slots = self._sorted_slots[pos[found]]
        self._sums[slots] += frame_sums[found]
        self._counts[slots] += frame_counts[found]
        if self._max is not None and frame_max is not None:
            self._max[slots] = np.maximum(self._max[slots], frame_max[found])

        new = ~found
        k = int(new.sum())
        if k:
            start = self._n
            self._reserve(start + k)
            new_slots = np.arange(start, start + k, dtype=np.int64)
            self._keys[start:start + k] = uniq[new]
            self._sums[start:start + k] = frame_sums[new]
            self._counts[start:start + k] = frame_counts[new]
            if self._max is not None and frame_max is not None:
                self._max[start:start + k] = frame_max[new]
            self._n = start + k
            # uniq is sorted, so inserting before pos keeps the index sorted
            self._sorted_keys = np.insert(self._sorted_keys, pos[new], uniq[new])
            self._sorted_slots = np.insert(self._sorted_slots, pos[new], new_slots)

    def finalize(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """``(keys sorted (M,), counts (M,), mean features (M, D) float32, max (M,) | None)``."""
        order = self._sorted_slots
        counts = self._counts[order]
        means = self._sums[order]
        means /= np.maximum(counts, 1).astype(np.float32)[:, None]
        mx = self._max[order] if self._max is not None else None
        return self._sorted_keys.copy(), counts, means, mx


# -- the map ----------------------------------------------------------------------------
@dataclass
class SparseGridMap:
    """A baseline map: mean features on sparse cells (a :class:`SemanticMap`).

    ``ndim`` 3: voxels, a point is decoded through the voxel containing it. ``ndim`` 2:
    ground-plane cells, a point is decoded through the cell under it (its z is ignored);
    ``heights`` holds each cell's highest observed z (the top-down height map).
    """

    header: MapHeader
    cell_size: float
    ndim: int
    keys: np.ndarray  # (M,) int64, sorted
    counts: np.ndarray  # (M,) int64 points fused into the cell
    features: np.ndarray  # (M, D) mean features (not renormalised), float32 or float16
    heights: np.ndarray | None = None  # (M,) float32 for ndim 2

    @property
    def embedding_dim(self) -> int:
        return int(self.features.shape[1])

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def lookup(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(row (N,) int64, found (N,) bool)``: the cell row of each point, if observed."""
        keys = point_keys(points, self.cell_size, self.ndim)
        pos = np.searchsorted(self.keys, keys)
        found = pos < self.keys.shape[0]
        found[found] = self.keys[pos[found]] == keys[found]
        return np.where(found, pos, 0), found

    def decode(self, points: np.ndarray, batch_size: int = 65536) -> np.ndarray:
        points = np.asarray(points, dtype=np.float32)
        out = np.zeros((points.shape[0], self.embedding_dim), dtype=np.float32)
        for s in range(0, points.shape[0], max(1, int(batch_size))):
            row, found = self.lookup(points[s:s + batch_size])
            out[s:s + batch_size][found] = normalize_rows(self.features[row[found]])
        return out

    def inside(self, points: np.ndarray) -> np.ndarray:
        return self.lookup(np.asarray(points, dtype=np.float32))[1]

    def occupied_points(self) -> np.ndarray:
        """Cell centres; for the 2D grid at each cell's highest observed z."""
        coords = unpack_keys(self.keys, self.ndim).astype(np.float64)
        centres = (coords + 0.5) * self.cell_size
        if self.ndim == 3:
            return centres.astype(np.float32)
        z = self.heights if self.heights is not None else np.zeros(len(self), np.float32)
        return np.column_stack([centres, z]).astype(np.float32)

    def nbytes(self) -> int:
        n = self.keys.nbytes + self.counts.nbytes + self.features.nbytes
        return int(n + (self.heights.nbytes if self.heights is not None else 0))

    # -- file ---------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write the map file atomically (header + ``grid/{keys,counts,features,heights}``)."""
        with atomic_path(path) as tmp, H5Output(tmp, path) as f:
            write_map_header(f, self.header)
            g = f.create_group("grid")
            g.attrs["cell_size"] = float(self.cell_size)
            g.attrs["ndim"] = int(self.ndim)
            create_array(g, "keys", data=self.keys)
            create_array(g, "counts", data=self.counts)
            # mean features hardly compress: stored raw (gzip would only cost time)
            create_array(g, "features", data=self.features)
            if self.heights is not None:
                create_array(g, "heights", data=self.heights)


def _stored_float(a: np.ndarray) -> np.ndarray:
    """Features as stored when float16 or float32 (``--storage``), else float32."""
    return a if a.dtype in (np.float16, np.float32) else a.astype(np.float32)


def load_grid_map(path: str | Path, kind: str) -> SparseGridMap:
    """Read a baseline map file of ``kind`` (``fusion3d`` / ``vlmaps2d``)."""
    p = Path(path)
    with open_h5(p, "map") as f:
        header = read_map_header(f, p)
        if header.kind != kind:
            raise InputFormatError(f"map kind is {header.kind!r}, expected {kind!r}",
                                   path=p, field="kind")
        for name in ("grid/keys", "grid/counts", "grid/features"):
            if name not in f:
                raise InputFormatError("missing dataset", path=p, field=name)
        g = f["grid"]
        ndim = int(g.attrs.get("ndim", 3))
        heights = read_array(g["heights"], p).astype(np.float32) if "heights" in g else None
        return SparseGridMap(header=header, cell_size=float(g.attrs["cell_size"]), ndim=ndim,
                             keys=read_array(g["keys"], p).astype(np.int64),
                             counts=read_array(g["counts"], p).astype(np.int64),
                             features=_stored_float(read_array(g["features"], p)), heights=heights)


# -- the frame loop ---------------------------------------------------------------------
PointFilter = Callable[[LanguagePointCloud, Frame], LanguagePointCloud]


@dataclass
class FusionRun:
    accumulator: SparseMeanAccumulator
    frames: int
    seconds: float


def fuse_frames(dataset: Dataset, cfg: BaselineConfig, *, ndim: int, seed: int = 0,
                point_filter: PointFilter | None = None,
                on_progress: ProgressCallback | None = None) -> FusionRun:
    """Run the input variant of ``cfg.inputs`` on the chosen frames and fuse every point's
    feature into its cell (the shared loop of both baselines)."""
    from ..encoders.input_variants import make_input_source

    source = make_input_source(dataset, cfg.inputs, seed)
    acc = SparseMeanAccumulator(dataset.embedding_dim, track_max=(ndim == 2))
    indices = frame_schedule(dataset.n_frames, cfg.frame_step, cfg.max_frames)
    t0 = time.perf_counter()
    for done, i in enumerate(indices, start=1):
        frame = dataset.frame(i)
        lpc = source(frame)
        if point_filter is not None:
            lpc = point_filter(lpc, frame)
        if lpc.palette.shape[1] != acc.dim:
            raise InputFormatError(
                f"input features have dimension {lpc.palette.shape[1]}, the dataset's label "
                f"embeddings {acc.dim}", path=dataset.path, frame=i)
        keys = point_keys(lpc.points, cfg.cell_size, ndim)
        acc.add(keys, lpc.index, lpc.palette, values=lpc.points[:, 2] if ndim == 2 else None)
        report(on_progress, done, len(indices), points=len(lpc), cells=len(acc))
    return FusionRun(acc, len(indices), time.perf_counter() - t0)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def baseline_header(kind: str, dataset: Dataset, cfg_dict: dict, stats: dict) -> MapHeader:
    """The map header of a baseline: labels and text encoder copied from the dataset."""
    return MapHeader(kind=kind, dataset_source=dataset.source,
                     dataset_path=str(Path(dataset.path).resolve()),
                     text_encoder=dataset.text_encoder, prompt=dataset.prompt,
                     label_names=list(dataset.label_names),
                     label_embeddings=dataset.label_embeddings, config=cfg_dict, stats=stats)
