"""A simulated LSeg-like per-pixel encoder (``--encoder simulated[:key=value,...]``).

Where no real vision-language model can run (an offline CPU machine), this stands in for
LSeg with the failure modes the paper reports for it (Sec. 1 and 4.1): "a painting can be
recognized as a wall from a greater distance; a bed ... misclassified as a sofa at
different angles of view; objects on image borders ... not visible enough; inaccurate
detection on the object edge can spoil features of the objects behind them", and LSeg
"frequently misses objects". It is a model of those errors, not of LSeg itself: it reads
the scene's ground truth and corrupts it. Nothing here learns from images.

Per frame (deterministic for a seed and frame index):

1. **Truth** per pixel, on a grid of every 2nd pixel: the label of the nearest GT point of
   the back-projected pixel (k-d tree, none beyond ``cutoff`` m), else the frame's
   semantic image where it has one (semantic images carry errors of their own, Habitat's
   or the synthetic SEM input's, which a real encoder would not share). Pixels without
   valid depth carry nothing.
2. **Segments**: connected regions of one true label. An LSeg misreading labels a whole
   object region, so every decision below is made once per segment.
   For each segment: its mean range (m), its mean viewing angle (between the viewing ray
   and the surface normal, normals from the depth image by finite differences), whether
   it touches the image border, its area.
3. **Readings** of each segment (``u`` a uniform draw per segment, see 5):

   - built-in pairs, when both names are in the label set: *picture -> wall* with
     probability ``min(1, 2.5 * confusion * ramp(range, 1 m, far))`` and *bed -> sofa*
     with ``min(1, 2.5 * confusion * ramp(angle, 45 deg, 85 deg))`` (``ramp`` rises
     linearly from 0 to 1 between its two ends);
   - otherwise a generic confusion with ``confusion * risk``, where
     ``risk = clip(0.45 * min(range / far, 1) + 0.45 * angle / 90deg + 0.1 * border, 0, 1)``
     ``* (1 - 0.8 * min(area_fraction / 0.25, 1))`` (large, near, frontal regions are read
     reliably). The wrong label is one of the ``neighbours`` labels whose embeddings are
     most similar (cosine above the label set's mean off-diagonal cosine), picked with
     weights ``exp((cos - cos_max) / 0.03)``: confusable labels come from the embedding
     space itself, whatever text encoder made it;
   - small objects are missed: a segment of ``a`` pixels is missed with probability
     ``miss * max(0, 1 - a / (small * downscale^2))`` (``small`` in output cells) and then
     reads as the segment it shares the longest border with (its background).
4. **Features** at ``1/downscale`` of the image size (by default ``downscale`` follows the
   image width so that a frame has :data:`CELLS_ACROSS` = 80 cells across whatever its
   resolution, see below): per output cell the histogram of read
   labels, blurred over neighbouring cells (a Gaussian of ``blur`` cells, normalised
   convolution), mixed as the weighted sum of the label embeddings (so cells on object
   edges mix the object with what is behind it), plus an isotropic Gaussian vector of RMS
   norm ``noise``, L2-normalised. Cells without any valid truth pixel are all zero.
   The label embeddings themselves *drift* with the view, as a real encoder's features of
   one class change from image to image: each label's embedding gets a random vector of
   RMS norm ``drift`` that changes smoothly with the frame index (fresh every
   ``drift_frames`` frames, interpolated in between).
   Scale of the defaults in cosine distance (1 - cos): two cells of one object in one
   frame differ by about ``noise^2`` = 0.01, under the paper's tau = 0.02, so Algorithm 1
   stores an object once per view; the same label ``drift_frames`` frames apart differs by
   about ``drift^2`` = 0.04, so it stores a few new features per label every few frames,
   while a drifted embedding stays ``drift^2 / 2`` = 0.02 from its label, well inside the
   label's own region of the embedding space. Most stored features are edge mixtures, so
   the count depends on how far apart the label embeddings are: CLIP's sit close together,
   ``minilm``'s much farther apart, so its mixtures count as more features (the numbers:
   docs/results.md, "Stored encoder features").
5. **Coherence**: an object misread in one frame tends to be misread in the next ones, as
   with a real network. Each draw is ``u = Phi(sqrt(c) z_obj + sqrt(1 - c) z_frame)``
   (``c = coherence``): ``z_obj`` is hashed from the seed, the true label and the segment's
   world centroid on a 1 m grid, ``z_frame`` from the seed and frame index; ``u`` stays
   uniform, so the probabilities above are exact, and ``coherence=0`` makes frames
   independent.

Defaults: ``downscale=0``, i.e. the image width / 80 rounded (8 for 640x480: 80x60 cells;
2 for 160x120, 4 for 320x240), ``noise=0.1``, ``confusion=0.3``, ``miss=0.9``, ``small=16``
(cells, i.e. 1024 pixels at downscale 8, 0.33 % of the image at any resolution),
``blur=0.7`` (cells), ``coherence=0.7``, ``far=5`` (m), ``cutoff=0.1`` (m),
``neighbours=2``, ``drift=0.2``, ``drift_frames=30``.

**Resolution.** The encoder is the same network whatever size the frames are rendered at:
its cells span the same angle of the view, so the same objects are small (``small``),
blurred (``blur``) and mixed on edges. A fixed pixel ``downscale`` would instead make a
lower resolution a coarser encoder: with 8-pixel cells a 160x120 frame (the reduced demo)
had 20x15 cells, every segment under 1024 pixels (5 % of that image) was missed with
probability up to 0.9, and most of the apartment's small classes were lost before
mapping began (the demo's ENC rows then scored about 32 mR for every method, against
65-80 at 640x480). An explicit ``downscale=N`` keeps N pixels per cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.special import ndtr, ndtri

from ..datasets.store import Dataset, Frame
from ..errors import InputFormatError, LilmapsError
from ..options import options_to_config, parse_options
from ..segments import dominant_neighbour, label_segments, touches_border
from ..vectors import normalize_rows
from .text import normalize_label

PAIR_GAIN = 2.5
PICTURE_NEAR_M = 1.0
BED_ANGLE_DEG = (45.0, 85.0)
W_DIST, W_ANGLE, W_BORDER = 0.45, 0.45, 0.1
LARGE_FRACTION, LARGE_DAMPING = 0.25, 0.8
CHOICE_TEMPERATURE = 0.03
OBJECT_GRID_M = 1.0
DEPTH_JUMP = 0.15  # relative depth change between neighbours that breaks a surface
WORK_STRIDE = 2
CELLS_ACROSS = 80  # feature cells across the image width with the default downscale

# (names that are misread, names they are read as, what drives the error)
BUILTIN_PAIRS: tuple[tuple[tuple[str, ...], tuple[str, ...], str], ...] = (
    (("picture", "painting", "poster"), ("wall",), "distance"),
    (("bed",), ("sofa", "couch"), "angle"),
)
_DRIVERS = {"distance": 1, "angle": 2}


@dataclass
class SimulatedConfig:
    """Keys of ``simulated:key=value,...`` (see the module doc)."""

    downscale: int = 0  # pixels per cell; 0: the image width / CELLS_ACROSS (8 at 640)
    noise: float = 0.1
    confusion: float = 0.3
    miss: float = 0.9
    small: float = 16.0
    blur: float = 0.7
    coherence: float = 0.7
    far: float = 5.0
    cutoff: float = 0.1
    neighbours: int = 2
    drift: float = 0.2
    drift_frames: int = 30

    def __post_init__(self) -> None:
        checks = [("downscale", self.downscale >= 0), ("noise", self.noise >= 0),
                  ("confusion", self.confusion >= 0), ("miss", 0 <= self.miss <= 1),
                  ("small", self.small >= 0), ("blur", self.blur >= 0),
                  ("coherence", 0 <= self.coherence <= 1), ("far", self.far > 0),
                  ("cutoff", self.cutoff > 0), ("neighbours", self.neighbours >= 0),
                  ("drift", self.drift >= 0), ("drift_frames", self.drift_frames >= 1)]
        bad = [name for name, ok in checks if not ok]
        if bad:
            raise LilmapsError(f"simulated encoder: invalid value for {', '.join(bad)} "
                               f"({', '.join(f'{b}={getattr(self, b)}' for b in bad)})")


@dataclass
class Reading:
    """What the simulated encoder made of one frame, on the working pixel grid."""

    rows: np.ndarray  # (h,) full-resolution row of each working row
    cols: np.ndarray  # (w,) full-resolution column of each working column
    truth: np.ndarray  # (h, w) int64 true label, -1 = none
    read: np.ndarray  # (h, w) int64 label the encoder reads, -1 = none
    segment: np.ndarray  # (h, w) int64 segment id, -1 = none
    seg_label: np.ndarray  # (S,) true label of each segment
    seg_read: np.ndarray  # (S,) label each segment is read as
    seg_range: np.ndarray  # (S,) mean range, m
    seg_angle: np.ndarray  # (S,) mean viewing angle, degrees (0 = frontal)
    seg_area: np.ndarray  # (S,) area in full-resolution pixels
    seg_border: np.ndarray  # (S,) touches the image border
    p_pair: np.ndarray  # (S,) probability of the built-in pair confusion
    p_generic: np.ndarray  # (S,) probability of a generic confusion
    p_miss: np.ndarray  # (S,) probability of being missed
    missed: np.ndarray  # (S,) bool


def _ramp(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.clip((x - lo) / max(hi - lo, 1e-9), 0.0, 1.0)


def _splitmix(x: np.ndarray) -> np.ndarray:
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def hashed_uniform(*keys: np.ndarray | int) -> np.ndarray:
    """Uniform (0, 1) numbers, a deterministic hash of integer keys (broadcast)."""
    arrays = np.broadcast_arrays(*[np.asarray(k, dtype=np.int64) for k in keys])
    h = np.zeros(arrays[0].shape, dtype=np.uint64)
    with np.errstate(over="ignore"):
        for a in arrays:
            h = _splitmix(h ^ a.astype(np.uint64))
    return ((h >> np.uint64(11)).astype(np.float64) + 0.5) / float(2**53)


def confusable_labels(embeddings: np.ndarray, neighbours: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """For each label, up to ``neighbours`` labels it may be confused with and the
    cumulative probabilities of picking each: ``(cand (K, n) int64 -1 = none, cum (K, n))``.

    Candidates are the most similar other labels with cosine above the mean off-diagonal
    cosine of the label set; weights ``exp((cos - cos_best) / 0.03)``.
    """
    k = embeddings.shape[0]
    n = max(0, min(neighbours, k - 1))
    cand = np.full((k, n), -1, dtype=np.int64)
    cum = np.ones((k, n), dtype=np.float64)
    if n == 0:
        return cand, cum
    sim = embeddings @ embeddings.T
    off = sim[~np.eye(k, dtype=bool)]
    np.fill_diagonal(sim, -np.inf)
    order = np.argsort(-sim, axis=1, kind="stable")[:, :n]
    best = np.take_along_axis(sim, order, axis=1)
    ok = best > off.mean()
    w = np.where(ok, np.exp((best - best[:, :1]) / CHOICE_TEMPERATURE), 0.0)
    total = w.sum(axis=1, keepdims=True)
    cum = np.where(total > 0, np.cumsum(w, axis=1) / np.maximum(total, 1e-300), 1.0)
    cand = np.where(ok, order, -1)
    return cand, cum


def builtin_pairs(label_names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """``(target (K,) int64 -1 = none, driver (K,) 0 none / 1 distance / 2 angle)``."""
    key = [normalize_label(n) for n in label_names]
    target = np.full(len(key), -1, dtype=np.int64)
    driver = np.zeros(len(key), dtype=np.int64)
    for sources, targets, drive in BUILTIN_PAIRS:
        dst = next((key.index(t) for t in targets if t in key), -1)
        if dst < 0:
            continue
        for i, name in enumerate(key):
            if name in sources and i != dst:
                target[i], driver[i] = dst, _DRIVERS[drive]
    return target, driver


def viewing_angle(cam: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Angle (degrees) between the viewing ray and the surface normal per pixel of a grid
    of camera-frame points (finite differences); NaN where undefined."""
    z = cam[..., 2]
    pad = np.pad(cam, ((1, 1), (1, 1), (0, 0)), mode="edge")
    vpad = np.pad(valid, 1, mode="constant", constant_values=False)
    du = pad[1:-1, 2:] - pad[1:-1, :-2]
    dv = pad[2:, 1:-1] - pad[:-2, 1:-1]
    ok = valid & vpad[1:-1, 2:] & vpad[1:-1, :-2] & vpad[2:, 1:-1] & vpad[:-2, 1:-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        for nbz in (pad[1:-1, 2:, 2], pad[1:-1, :-2, 2], pad[2:, 1:-1, 2], pad[:-2, 1:-1, 2]):
            ok &= np.abs(nbz - z) <= DEPTH_JUMP * z
        normal = np.cross(du, dv)
        nn = np.linalg.norm(normal, axis=-1)
        rn = np.linalg.norm(cam, axis=-1)
        cos = np.abs(np.einsum("ijk,ijk->ij", normal, cam)) / (nn * rn)
    ok &= nn > 0
    return np.where(ok, np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))), np.nan)


def segment_geometry(segment: np.ndarray, n: int, cam: np.ndarray, valid: np.ndarray,
                     pose: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per segment: mean range (m), mean viewing angle (deg; segments without a defined
    normal get the frame's mean), pixel count, touches-the-border flag, world centroid."""
    flat = segment.ravel()
    inside = flat >= 0
    ids = flat[inside]
    pts = cam.reshape(-1, 3)[inside]
    count = np.bincount(ids, minlength=n).astype(np.float64)
    seg_range = np.bincount(ids, np.linalg.norm(pts, axis=1), minlength=n) / np.maximum(count, 1)
    angle = viewing_angle(cam, valid).ravel()[inside]
    finite = np.isfinite(angle)
    n_ang = np.bincount(ids[finite], minlength=n)
    sum_ang = np.bincount(ids[finite], angle[finite], minlength=n)
    fallback = float(angle[finite].mean()) if finite.any() else 0.0
    seg_angle = np.where(n_ang > 0, sum_ang / np.maximum(n_ang, 1), fallback)
    border = touches_border(segment, n)
    centroid = np.stack([np.bincount(ids, pts[:, i], minlength=n) for i in range(3)], 1)
    centroid = centroid.astype(np.float64) / np.maximum(count, 1)[:, None]
    return seg_range, seg_angle, count, border, centroid @ pose[:3, :3].T + pose[:3, 3]


def resolved_downscale(downscale: int, width: int) -> int:
    """Pixels per feature cell: ``downscale`` itself, or for 0 the image ``width`` /
    :data:`CELLS_ACROSS` rounded (at least 1), so a frame has 80 cells across at any
    resolution."""
    if downscale:
        return int(downscale)
    return max(1, int(round(width / CELLS_ACROSS)))


class SimulatedEncoder:
    """The simulated LSeg-like encoder of the module doc."""

    name = "simulated"

    def __init__(self, dataset: Dataset, cfg: SimulatedConfig | None = None, seed: int = 0):
        self.cfg = cfg or SimulatedConfig()
        self.seed = int(seed)
        self.dataset = dataset
        emb = np.asarray(dataset.label_embeddings, dtype=np.float32)
        self.embeddings = normalize_rows(emb)
        self.n_labels, self.dim = int(emb.shape[0]), int(emb.shape[1])
        self.intrinsics = np.asarray(dataset.intrinsics, dtype=np.float64)
        self.width, self.height = int(dataset.width), int(dataset.height)
        ds = self.downscale = resolved_downscale(self.cfg.downscale, self.width)
        self.grid = (max(1, round(self.height / ds)), max(1, round(self.width / ds)))
        self.stride = min(WORK_STRIDE, ds)
        self.cand, self.cum = confusable_labels(self.embeddings, self.cfg.neighbours)
        self.pair_target, self.pair_driver = builtin_pairs(list(dataset.label_names))
        self._tree = None
        self._tree_labels: np.ndarray | None = None

    # -- 1. truth -------------------------------------------------------------------------
    def _gt_labels(self, world: np.ndarray) -> np.ndarray:
        if self._tree is None:
            from scipy.spatial import cKDTree

            lab = np.asarray(self.dataset.gt_labels)
            keep = lab >= 0
            self._tree = cKDTree(np.asarray(self.dataset.gt_points)[keep])
            self._tree_labels = lab[keep].astype(np.int64)
        assert self._tree_labels is not None
        if not len(self._tree_labels):
            return np.full(len(world), -1, dtype=np.int64)
        dist, nn = self._tree.query(world, k=1, distance_upper_bound=self.cfg.cutoff)
        ok = np.isfinite(dist)
        out = np.full(len(world), -1, dtype=np.int64)
        out[ok] = self._tree_labels[nn[ok]]
        return out

    def _truth(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                            np.ndarray, np.ndarray]:
        if frame.depth.shape != (self.height, self.width):
            raise InputFormatError(f"depth is {frame.depth.shape}, the dataset's camera is "
                                   f"{self.height}x{self.width}", frame=frame.index,
                                   field="frames/depth")
        s = self.stride
        rows, cols = np.arange(0, self.height, s), np.arange(0, self.width, s)
        z = frame.depth[::s, ::s].astype(np.float64)
        valid = np.isfinite(z) & (z > 0)
        z = np.where(valid, z, 0.0)
        k = self.intrinsics
        x = (cols[None, :] + 0.5 - k[0, 2]) / k[0, 0] * z
        y = (rows[:, None] + 0.5 - k[1, 2]) / k[1, 1] * z
        cam = np.stack([x, y, z], axis=-1)
        # the GT point cloud first: a dataset's semantic images carry their own errors
        # (Habitat's, or the synthetic SEM input's), which an encoder does not share
        world = cam[valid] @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        truth = np.full(z.shape, -1, dtype=np.int64)
        truth[valid] = self._gt_labels(world)
        if frame.semantic is not None:
            top = int(frame.semantic.max()) if frame.semantic.size else -1
            if top >= self.n_labels:
                raise InputFormatError(f"semantic label {top} out of range "
                                       f"(dataset has {self.n_labels} labels)",
                                       frame=frame.index, field="frames/semantic")
            sem = frame.semantic[::s, ::s].astype(np.int64)
            truth = np.where(valid & (truth < 0) & (sem >= 0), sem, truth)
        return rows, cols, truth, cam, valid

    # -- 5. coherent draws ----------------------------------------------------------------
    def _uniforms(self, frame_index: int, stream: int, obj: np.ndarray) -> np.ndarray:
        """One uniform per segment; ``obj`` (S, 4) int keys (label, cell x, y, z)."""
        n = len(obj)
        rng = np.random.default_rng([self.seed, int(frame_index), stream])
        z_frame = rng.standard_normal(n)
        c = self.cfg.coherence
        if c <= 0 or n == 0:
            return ndtr(z_frame)
        u_obj = hashed_uniform(self.seed, stream, *[obj[:, i] for i in range(obj.shape[1])])
        return ndtr(np.sqrt(c) * ndtri(u_obj) + np.sqrt(1.0 - c) * z_frame)

    # -- 2. + 3. segments and readings ----------------------------------------------------
    def read(self, frame: Frame) -> Reading:
        """The labels the simulated encoder reads in ``frame`` (steps 1-3 and 5)."""
        cfg = self.cfg
        rows, cols, truth, cam, valid = self._truth(frame)
        segment, seg_label = label_segments(truth)
        n = len(seg_label)
        seg_range, seg_angle, count, seg_border, centroid = segment_geometry(
            segment, n, cam, valid, frame.pose)
        seg_area = count * self.stride**2
        area_frac = count / max(truth.size, 1)
        obj = np.concatenate([seg_label[:, None],
                              np.floor(centroid / OBJECT_GRID_M).astype(np.int64)], axis=1)

        # built-in pairs
        driver = self.pair_driver[seg_label] if n else np.zeros(0, np.int64)
        ramp = np.where(driver == 1, _ramp(seg_range, PICTURE_NEAR_M, cfg.far),
                        np.where(driver == 2, _ramp(seg_angle, *BED_ANGLE_DEG), 0.0))
        p_pair = np.clip(PAIR_GAIN * cfg.confusion * ramp, 0.0, 1.0)
        # generic confusions
        has_cand = (self.cand[seg_label, 0] >= 0) if self.cand.shape[1] else np.zeros(n, bool)
        risk = np.clip(W_DIST * np.minimum(seg_range / cfg.far, 1.0) + W_ANGLE * seg_angle / 90.0
                       + W_BORDER * seg_border, 0.0, 1.0)
        risk *= 1.0 - LARGE_DAMPING * np.minimum(area_frac / LARGE_FRACTION, 1.0)
        p_generic = np.where(has_cand, np.clip(cfg.confusion * risk, 0.0, 1.0), 0.0)

        u = self._uniforms(frame.index, 0, obj)
        seg_read = seg_label.copy()
        pair_hit = u < p_pair
        seg_read[pair_hit] = self.pair_target[seg_label[pair_hit]]
        gen_hit = ~pair_hit & (u < p_pair + (1.0 - p_pair) * p_generic)
        if gen_hit.any():
            v = self._uniforms(frame.index, 1, obj)[gen_hit]
            lab = seg_label[gen_hit]
            pick = np.minimum((v[:, None] > self.cum[lab]).sum(axis=1), self.cand.shape[1] - 1)
            seg_read[gen_hit] = self.cand[lab, pick]
        # small objects missed: read as the background they sit on
        small_px = cfg.small * self.downscale**2
        p_miss = cfg.miss * (np.clip(1.0 - seg_area / small_px, 0.0, 1.0) if small_px > 0
                             else np.zeros(n))
        missed = self._uniforms(frame.index, 2, obj) < p_miss
        nb = dominant_neighbour(segment, n)
        take = missed & (nb >= 0)
        seg_read[take] = seg_read[nb[take]]

        read = np.where(segment >= 0, seg_read[np.maximum(segment, 0)] if n else -1, -1)
        return Reading(rows, cols, truth, read, segment, seg_label, seg_read, seg_range,
                       seg_angle, seg_area, seg_border, p_pair, p_generic, p_miss, missed)

    # -- 4. features ----------------------------------------------------------------------
    def view_embeddings(self, frame_index: int) -> np.ndarray:
        """The label embeddings as the encoder renders them in this frame: each one moved
        by a random vector of RMS norm ``drift`` that changes smoothly with the frame index
        (independent knots every ``drift_frames`` frames, interpolated with constant
        variance), L2-normalised."""
        if self.cfg.drift <= 0:
            return self.embeddings
        knot, step = divmod(int(frame_index), self.cfg.drift_frames)
        a = step / self.cfg.drift_frames
        g0, g1 = (np.random.default_rng([self.seed, 11, knot + i])
                  .standard_normal(self.embeddings.shape, dtype=np.float32) for i in (0, 1))
        g = ((1 - a) * g0 + a * g1) / np.float32(np.hypot(1 - a, a))
        out = self.embeddings + g * np.float32(self.cfg.drift / np.sqrt(self.dim))
        return normalize_rows(out)

    def features(self, reading: Reading, frame_index: int) -> np.ndarray:
        """(gh, gw, D) float32 cell features from a reading (step 4)."""
        gh, gw = self.grid
        k, cfg = self.n_labels, self.cfg
        r_cell = (reading.rows * gh) // self.height  # same cell rule as EncoderInput
        c_cell = (reading.cols * gw) // self.width
        cell = (r_cell[:, None] * gw + c_cell[None, :]).ravel()
        lab = reading.read.ravel()
        ok = lab >= 0
        counts = np.bincount(cell[ok] * k + lab[ok], minlength=gh * gw * k)
        counts = counts.reshape(gh, gw, k).astype(np.float64)
        occupied = counts.sum(axis=-1) > 0
        if cfg.blur > 0:
            counts = ndimage.gaussian_filter(counts, sigma=(cfg.blur, cfg.blur, 0.0),
                                             mode="nearest", truncate=2.0)
        total = counts.sum(axis=-1, keepdims=True)
        weights = (counts / np.maximum(total, 1e-300))[occupied].astype(np.float32)
        feats = weights @ self.view_embeddings(frame_index)  # (cells with data, D)
        feats = normalize_rows(feats)
        if cfg.noise > 0:
            rng = np.random.default_rng([self.seed, int(frame_index), 7])
            noise = rng.standard_normal(feats.shape, dtype=np.float32)
            feats += noise * np.float32(cfg.noise / np.sqrt(self.dim))
            feats = normalize_rows(feats)
        out = np.zeros((gh, gw, self.dim), dtype=np.float32)
        out[occupied] = feats
        return out

    def encode(self, frame: Frame) -> np.ndarray:
        return self.features(self.read(frame), frame.index)


def check_spec(rest: str, spec: str, dataset: Dataset) -> None:
    """Before any work: the options parse and the dataset has the GT to simulate from."""
    dataset.require_gt(f"--encoder {spec}")
    options_to_config(SimulatedConfig, parse_options(rest, spec), spec)


def from_spec(rest: str, spec: str, dataset: Dataset | None, seed: int = 0
              ) -> SimulatedEncoder:
    """``simulated[:key=value,...]`` (the keys are :class:`SimulatedConfig`'s fields)."""
    if dataset is None:
        raise LilmapsError(f"encoder {spec!r} simulates from a dataset's ground truth")
    dataset.require_gt(f"--encoder {spec}")
    cfg = options_to_config(SimulatedConfig, parse_options(rest, spec), spec)
    return SimulatedEncoder(dataset, cfg, seed=seed)
