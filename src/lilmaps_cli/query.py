"""3D language-based detection (the paper's Fig. 6): query a map with text.

The map is decoded on its occupied region (:meth:`SemanticMap.occupied_points`) and every
point is scored by the cosine similarity of its feature with the text's embedding:

- text equal to one of the map's label names (exactly, else ignoring case and surrounding
  spaces) uses that label's stored embedding, so a map of a dataset prepared with a
  ``table:`` encoder can be queried for its own labels without the table at hand;
- other text goes through the map's text encoder (``header.text_encoder`` with the map's
  prompt, or ``text_encoder_override``); a :class:`DependencyError` says so when that
  encoder cannot be made here. (A label name always uses the stored embedding: it is the
  one the map was built and evaluated against.)

Ranking is by that cosine (the paper's "highest correspondences"). Because raw CLIP
cosines are all alike (0.2-0.3), each point also gets a *relevancy* relative to the label
set: ``cos(f, query) - max cos(f, l)`` over the labels ``l`` other than the query's own
label, which is the label nearest to the query embedding (the label itself for a
label-name query; e.g. "sofa" for "a couch"). Relevancy > 0 means the point resembles the
query more than any other label: against the label set it would be classified as the
query. It is reported per point (PLY property) and per cluster.

The top points are the ``top_k`` best (default: the top 2 %) plus any tying with the k-th
score. Outputs: a PLY coloured by score on one fixed cosine scale
(:data:`.colors.COSINE_RANGE`, as LERF's viewer: a map with nothing like the query stays
cold), grey below the scored region's threshold, with ``score``, ``relevancy`` and ``top``
properties; optionally a top-down PNG in the same colours with the best cluster outlined;
and the clusters of the *scored region* with size, centroid and extent. The scored region is the top points plus every point scoring at least halfway from
the median point's score to the best (:data:`REGION_FRACTION`): an object the query names
scores high over its whole surface, so the region covers it whole, whatever ``top_k``.
Clusters are its connected components at the voxel scale (neighbours within 1.8 x the
map's point spacing: 26-connected on a voxel grid). A cluster is *the query*
(:attr:`Cluster.is_query`) when most of its points are classified, against the map's
labels, as the query's own label (the label itself, or the label nearest to free text:
"bed" for "a place to sleep"); the others merely score high (a ceiling above the sofa
resembles "sofa" more than most points do, but "ceiling" more). Those that are the query
rank first, then by mass, the summed score above the median point's (an object's cluster
outranks a few stray points of similar score); ties: larger first. So a map that holds one
sofa answers "sofa" with one cluster that is the query, whatever else scores high.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DependencyError, InputFormatError, LilmapsError
from .fileio import atomic_path, check_outputs
from .mapheader import MapHeader
from .maps import SemanticMap, load_map
from .plyio import write_points
from .validate.options import integer, number
from .vectors import normalize_rows

DEFAULT_TOP_FRACTION = 0.02  # top 2 % of the occupied points when top_k is not given
TIE_TOLERANCE = 1e-6  # scores this close to the k-th best are top points too
#: the scored region: score >= median + REGION_FRACTION * (best - median)
REGION_FRACTION = 0.5
#: a cluster is the query when more than this share of its points is classified as the
#: query's own label (:attr:`Cluster.is_query`)
QUERY_MAJORITY = 0.5
#: a cluster that is the query with under this share of the largest one's points is a
#: fragment of an object (:func:`query_fragments`)
FRAGMENT_SHARE = 0.05
INVALID_COLOR = np.array([128, 128, 128], dtype=np.uint8)


@dataclass
class Cluster:
    rank: int
    size: int  # top points in the cluster
    centroid: np.ndarray  # (3,) metres
    bbox_min: np.ndarray  # (3,)
    bbox_max: np.ndarray  # (3,)
    mean_score: float
    max_score: float
    mean_relevancy: float
    mass: float = 0.0  # summed score above the median point's score (the ranking key)
    query_share: float = 0.0  # of its points, those classified as the query's own label

    @property
    def extent(self) -> np.ndarray:
        return self.bbox_max - self.bbox_min

    @property
    def is_query(self) -> bool:
        """The label set would call the cluster what the query names: most of its points
        are classified as the query's own label."""
        return self.query_share > QUERY_MAJORITY

    def to_dict(self) -> dict[str, Any]:
        return {"rank": self.rank, "size": self.size,
                "centroid": [float(v) for v in self.centroid],
                "extent": [float(v) for v in self.extent],
                "bbox_min": [float(v) for v in self.bbox_min],
                "bbox_max": [float(v) for v in self.bbox_max],
                "mean_score": self.mean_score, "max_score": self.max_score,
                "mean_relevancy": self.mean_relevancy, "query_share": self.query_share,
                "is_query": self.is_query, "mass": self.mass}


@dataclass
class QueryResult:
    text: str
    embedding_source: str  # "label:NAME" or "encoder:SPEC"
    map_kind: str
    n_points: int  # occupied points scored
    n_top: int
    threshold: float  # lowest score among the top points
    clusters: list[Cluster]  # of the scored region, best first (at most max_clusters)
    ply_path: Path
    png_path: Path | None = None
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32), repr=False)
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32), repr=False)
    relevancy: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32), repr=False)
    own: np.ndarray = field(default_factory=lambda: np.zeros(0, bool), repr=False)
    top: np.ndarray = field(default_factory=lambda: np.zeros(0, bool), repr=False)
    region: np.ndarray = field(default_factory=lambda: np.zeros(0, bool), repr=False)
    region_threshold: float = float("nan")  # lowest score of the scored region (not top)
    n_clusters: int = 0  # clusters of the scored region, listed or not
    n_query_clusters: int = 0  # of them, those that are the query (Cluster.is_query)
    n_query_fragments: int = 0  # of those, fragments (query_fragments)
    own_label: str = ""  # the query's own label (own_label)

    def to_dict(self) -> dict[str, Any]:
        return {"text": self.text, "embedding_source": self.embedding_source,
                "map_kind": self.map_kind, "n_points": self.n_points, "n_top": self.n_top,
                "threshold": self.threshold, "region_threshold": self.region_threshold,
                "n_region": int(self.region.sum()), "n_clusters": self.n_clusters,
                "n_query_clusters": self.n_query_clusters,
                "n_query_fragments": self.n_query_fragments, "own_label": self.own_label,
                "ply": str(self.ply_path),
                "png": str(self.png_path) if self.png_path else None,
                "clusters": [c.to_dict() for c in self.clusters]}


# -- the query's embedding ----------------------------------------------------------------
def find_label(names: list[str], text: str) -> int | None:
    """Index of the label named ``text`` (exact, else case- and space-insensitive)."""
    if text in names:
        return names.index(text)
    folded = [n.strip().casefold() for n in names]
    key = text.strip().casefold()
    return folded.index(key) if key in folded else None


def query_embedding(header: MapHeader, text: str, text_encoder_override: str | None = None
                    ) -> tuple[np.ndarray, str, int | None]:
    """``(embedding (D,), source, label index or None)`` of the query text."""
    i = find_label(header.label_names, text)
    if i is not None:
        emb = normalize_rows(header.label_embeddings[i:i + 1])[0]
        return emb, f"label:{header.label_names[i]}", i
    spec = text_encoder_override or header.text_encoder
    if not spec:
        raise DependencyError(f"{text!r} is not one of the map's labels and the map names no "
                              "text encoder; pass --text-encoder")
    try:
        from .encoders.text import make_text_encoder

        encoder = make_text_encoder(spec, header.prompt)
        emb = np.asarray(encoder.encode([text]), dtype=np.float32)[0]
    except (ImportError, OSError, ValueError, RuntimeError, KeyError, LilmapsError) as e:
        reason = str(e) or type(e).__name__
        # a missing or bad table file is exit 3, as in every command; a missing model 4
        cls = InputFormatError if isinstance(e, InputFormatError) else DependencyError
        raise cls(
            f"{text!r} is not one of the map's labels, and the text encoder {spec!r} is not "
            f"available here to embed it ({reason}); query one of the "
            f"{len(header.label_names)} labels (lilmaps info MAP lists them) or pass "
            "--text-encoder") from e
    d = int(header.label_embeddings.shape[1])
    if emb.shape[0] != d:
        raise LilmapsError(f"text encoder {spec!r} gives {emb.shape[0]}-dimensional "
                           f"embeddings, the map holds {d}-dimensional features")
    return normalize_rows(emb[None])[0], f"encoder:{spec}", i


# -- scoring, selection, clusters ---------------------------------------------------------
def own_label(label_embeddings: np.ndarray, query: np.ndarray, query_label: int | None
              ) -> int | None:
    """The query's own label: ``query_label`` (a label-name query), else the label nearest
    to the query's embedding; None for a map without labels."""
    if query_label is not None:
        return int(query_label)
    if not len(label_embeddings):
        return None
    return int(np.argmax(normalize_rows(label_embeddings) @ query))


def score_points(m: SemanticMap, points: np.ndarray, query: np.ndarray,
                 label_embeddings: np.ndarray, own: int | None,
                 batch_size: int = 65536
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(score (M,), relevancy (M,), valid (M,), own (M,))``: cosine to the query, its
    margin over the best label other than the query's own (``own``, :func:`own_label`),
    which points decode to a non-zero feature, and which of those are classified as the
    query's own label (their nearest label)."""
    labels = normalize_rows(label_embeddings)
    other = np.ones(labels.shape[0], dtype=bool)
    if own is not None:
        other[own] = False
    n = points.shape[0]
    score = np.full(n, -1.0, dtype=np.float32)
    rel = np.full(n, -2.0, dtype=np.float32)
    valid = np.zeros(n, dtype=bool)
    own_pts = np.zeros(n, dtype=bool)
    step = max(1, int(batch_size))
    for s in range(0, n, step):
        f = np.asarray(m.decode(points[s:s + step], batch_size=step), dtype=np.float32)
        ok = np.any(f != 0, axis=1)
        f = normalize_rows(f[ok])
        sc = f @ query
        sims = f @ labels.T  # (k, K) cosines to every label
        best_other = sims[:, other].max(axis=1) if other.any() else np.full_like(sc, -1)
        idx = np.arange(s, s + ok.shape[0])[ok]
        score[idx], rel[idx], valid[idx] = sc, sc - best_other, True
        if own is not None:
            own_pts[idx] = sims.argmax(axis=1) == own
    return score, rel, valid, own_pts


def select_top(score: np.ndarray, valid: np.ndarray, top_k: int | None) -> np.ndarray:
    """(M,) bool: the ``top_k`` valid points of highest score (default: the top 2 %), and
    every other point that ties with the k-th score (within 1e-6): maps built from label
    embeddings give whole objects exactly the same score, and cutting a tie would pick
    an arbitrary part of them."""
    n_valid = int(valid.sum())
    if top_k is None:
        top_k = max(1, math.ceil(DEFAULT_TOP_FRACTION * n_valid))
    k = min(int(top_k), n_valid)
    if k <= 0:
        return np.zeros(score.shape[0], dtype=bool)
    cand = score[valid]
    kth = float(np.partition(cand, cand.shape[0] - k)[cand.shape[0] - k])
    return valid & (score >= kth - TIE_TOLERANCE)


def scored_region(score: np.ndarray, valid: np.ndarray, top: np.ndarray,
                  fraction: float = REGION_FRACTION) -> tuple[np.ndarray, float, float]:
    """``(region (M,) bool, threshold, median)``: the top points and every valid point
    scoring at least ``median + fraction * (best - median)`` over the valid points."""
    if not valid.any():
        return np.zeros_like(valid), float("nan"), float("nan")
    med = float(np.median(score[valid]))
    t = med + fraction * (float(score[valid].max()) - med)
    return top | (valid & (score >= t)), t, med


def point_spacing(points: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Median nearest-neighbour distance of (a sample of) the points."""
    from scipy.spatial import cKDTree

    if points.shape[0] < 2:
        return 0.05
    rng = np.random.default_rng(seed)
    pts = points if points.shape[0] <= sample else points[
        rng.choice(points.shape[0], sample, replace=False)]
    d, _ = cKDTree(points).query(pts, k=2)
    med = float(np.median(d[:, 1]))
    return med if med > 0 else 0.05


def cluster_top_points(points: np.ndarray, top: np.ndarray, score: np.ndarray,
                       relevancy: np.ndarray, own: np.ndarray, radius: float, *,
                       min_size: int = 3, base: float | None = None) -> list[Cluster]:
    """Connected components of the selected points ``top`` (neighbours within
    ``radius``): those that are the query first (most points ``own``: classified as the
    query's label), then by mass (summed ``score - base``; ``base`` default: the lowest
    selected score), ties larger first. Clusters under ``min_size`` points are dropped
    unless no cluster reaches it."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(top)
    if idx.size == 0:
        return []
    p = points[idx].astype(np.float64)
    pairs = cKDTree(p).query_pairs(float(radius), output_type="ndarray")
    graph = coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])),
                       shape=(idx.size, idx.size))
    n_comp, comp = connected_components(graph, directed=False)
    size = np.bincount(comp, minlength=n_comp)
    sc = score[idx].astype(np.float64)
    mean_score = np.bincount(comp, weights=sc, minlength=n_comp) / size
    mean_rel = np.bincount(comp, weights=relevancy[idx].astype(np.float64),
                           minlength=n_comp) / size
    share = np.bincount(comp, weights=own[idx].astype(np.float64), minlength=n_comp) / size
    centroid = np.stack([np.bincount(comp, weights=p[:, a], minlength=n_comp) / size
                         for a in range(3)], axis=1)
    order = np.argsort(comp, kind="stable")
    starts = np.r_[0, np.cumsum(size)[:-1]]
    ps = p[order]
    bmin = np.minimum.reduceat(ps, starts, axis=0)
    bmax = np.maximum.reduceat(ps, starts, axis=0)
    smax = np.maximum.reduceat(sc[order], starts)
    b = float(sc.min()) if base is None else float(base)
    mass = np.bincount(comp, weights=sc - b, minlength=n_comp)
    keep = np.flatnonzero(size >= min_size)
    if keep.size == 0:
        keep = np.arange(n_comp)
    # the query first; then mass to 4 decimals (float noise must not outrank size); size
    keep = keep[np.lexsort((-size[keep], -np.round(mass[keep], 4),
                            share[keep] <= QUERY_MAJORITY))]
    return [Cluster(rank=r + 1, size=int(size[c]), centroid=centroid[c],
                    bbox_min=bmin[c], bbox_max=bmax[c], mean_score=float(mean_score[c]),
                    max_score=float(smax[c]), mean_relevancy=float(mean_rel[c]),
                    mass=float(mass[c]), query_share=float(share[c]))
            for r, c in enumerate(keep)]


def query_fragments(clusters: list[Cluster], share: float = FRAGMENT_SHARE) -> list[Cluster]:
    """The clusters that are the query but hold under ``share`` of the points of the
    largest such cluster: bits the scored region cut off an object's edge (a few points
    beside a sofa of a thousand), not objects of their own."""
    sizes = [c.size for c in clusters if c.is_query]
    if not sizes:
        return []
    return [c for c in clusters if c.is_query and c.size < share * max(sizes)]


def score_colors(score: np.ndarray, valid: np.ndarray, threshold: float | None
                 ) -> np.ndarray:
    """(M, 3) uint8: the cosine on the fixed scale of every picture
    (:func:`..colors.cosine_colors`: never stretched to this map's range, so a map with
    nothing like the query stays cold), grey below ``threshold`` and without a feature."""
    from .colors import cosine_colors

    colors = cosine_colors(score, None if threshold is None or not np.isfinite(threshold)
                           else threshold)
    colors[~valid] = INVALID_COLOR
    return colors


def cluster_members(points: np.ndarray, region: np.ndarray, cluster: Cluster,
                    pad: float = 1e-6) -> np.ndarray:
    """(M,) bool: the scored region's points inside the cluster's bounding box."""
    inside = np.all((points >= cluster.bbox_min - pad) & (points <= cluster.bbox_max + pad),
                    axis=1)
    return region & inside


def _outline(ax: Any, xy: np.ndarray, cell: float) -> None:
    """A thick white-and-black outline around the footprint of ``xy`` (one cell wider)."""
    from scipy.ndimage import binary_dilation

    lo = xy.min(axis=0) - 3 * cell
    idx = np.floor((xy - lo) / cell).astype(np.int64)
    shape = idx.max(axis=0) + 4
    mask = np.zeros((shape[1], shape[0]), dtype=bool)
    mask[idx[:, 1], idx[:, 0]] = True
    mask = binary_dilation(mask, iterations=1)
    xs = lo[0] + (np.arange(shape[0]) + 0.5) * cell
    ys = lo[1] + (np.arange(shape[1]) + 0.5) * cell
    for color, width in (("white", 5.0), ("black", 2.2)):
        ax.contour(xs, ys, mask.astype(float), levels=[0.5], colors=color, linewidths=width)


def write_topdown_png(path: str | Path, points: np.ndarray, score: np.ndarray,
                      top: np.ndarray, valid: np.ndarray, clusters: list[Cluster],
                      title: str, spacing: float | None = None, *,
                      threshold: float | None = None, region: np.ndarray | None = None
                      ) -> None:
    """Top-down scatter of the occupied points coloured by their cosine to the query on
    the fixed scale (:data:`..colors.COSINE_RANGE`), grey below ``threshold``; higher
    scores drawn over lower ones and the top points last, so what resembles the query
    shows under a ceiling. The best cluster gets a thick outline around its points'
    footprint and a star, the others their rank at the centroid; axes in metres; square
    markers about one cell wide (the points' ``spacing``). Written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    from .colors import COSINE_CMAP, COSINE_RANGE

    fig = Figure(figsize=(8, 7), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    colors = score_colors(score, valid, threshold) / 255.0
    order = np.flatnonzero(valid)
    order = order[np.lexsort((score[order], top[order]))]  # non-top first, by score
    spacing = spacing if spacing is not None else point_spacing(points)
    span = float(np.ptp(points[:, :2], axis=0).max()) + spacing if points.size else 1.0
    side_pt = spacing / span * 420.0  # the axes are about 420 pt wide
    size = float(np.clip(side_pt, 0.7, 15.0)) ** 2
    ax.scatter(points[order, 0], points[order, 1], c=colors[order], s=size, marker="s",
               linewidths=0)
    if clusters:
        best = clusters[0]
        members = cluster_members(points, region if region is not None else top, best)
        if members.any():
            _outline(ax, points[members, :2], spacing)
        what = ("best cluster" if best.is_query
                else "best-scoring cluster, not the query by the labels")
        ax.scatter([float(best.centroid[0])], [float(best.centroid[1])], marker="*", s=260,
                   c="white", edgecolors="black", linewidths=1.5, zorder=5,
                   label=f"{what} ({best.size} points, outlined)")
    for c in clusters[1:]:
        ax.annotate(str(c.rank), (float(c.centroid[0]), float(c.centroid[1])),
                    color="black", fontsize=9, fontweight="bold", ha="center", va="center",
                    bbox={"boxstyle": "circle,pad=0.2", "fc": "white", "alpha": 0.8})
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    if clusters:
        ax.legend(loc="upper right", fontsize=8)
    below = "" if threshold is None else f"; grey: below {threshold:.2f}"
    fig.colorbar(ScalarMappable(norm=Normalize(*COSINE_RANGE), cmap=COSINE_CMAP), ax=ax,
                 label=f"cosine similarity to the query (fixed scale{below})", shrink=0.8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")


def run_query(map_path: str | Path | SemanticMap, text: str, out_ply: str | Path, *,
              top_k: int | None = None, png: str | Path | None = None,
              text_encoder_override: str | None = None, cluster_radius: float | None = None,
              min_cluster_size: int = 3, max_clusters: int = 10, device: str = "cpu",
              batch_size: int = 65536) -> QueryResult:
    """Score the map's occupied points against ``text``, write the coloured PLY (and the
    PNG) and return the clusters of the ``top_k`` best points (default: the top 2 %)."""
    if not text.strip():
        raise LilmapsError("the query text is empty")
    integer("--top", top_k, low=1)
    integer("--clusters", max_clusters, low=1)
    integer("min_cluster_size", min_cluster_size, low=1)
    number("cluster radius", cluster_radius, low=0, low_open=True)
    if isinstance(map_path, str | Path):
        check_outputs({"-o": out_ply, "--png": png}, {"the map": map_path})
    m = (load_map(map_path, device=device) if isinstance(map_path, str | Path)
         else map_path)
    header = m.header
    q, source, qlabel = query_embedding(header, text, text_encoder_override)
    if q.shape[0] != m.embedding_dim:
        raise LilmapsError(f"the query embedding has dimension {q.shape[0]}, the map's "
                           f"features {m.embedding_dim}")
    points = np.asarray(m.occupied_points(), dtype=np.float32)
    if points.shape[0] == 0:
        raise LilmapsError("the map is empty (no occupied points)")
    own_i = own_label(header.label_embeddings, q, qlabel)
    score, rel, valid, own = score_points(m, points, q, header.label_embeddings, own_i,
                                          batch_size=batch_size)
    if not valid.any():
        raise LilmapsError("the map decodes no feature at any of its occupied points")
    top = select_top(score, valid, top_k)
    region, region_t, median = scored_region(score, valid, top)
    spacing = point_spacing(points)
    radius = cluster_radius if cluster_radius is not None else 1.8 * spacing
    every = cluster_top_points(points, region, score, rel, own, radius,
                               min_size=min_cluster_size, base=median)
    clusters = every[:max_clusters]
    write_points(out_ply, points, score_colors(score, valid, region_t),
                 {"score": score, "relevancy": rel, "top": top.astype(np.float32)})
    png_path = None
    if png is not None:
        png_path = Path(png)
        write_topdown_png(png_path, points, score, top, valid, clusters,
                          f'"{text}": top {int(top.sum())} of {points.shape[0]} points',
                          spacing=spacing, threshold=region_t, region=region)
    return QueryResult(
        text=text, embedding_source=source, map_kind=header.kind,
        n_points=int(points.shape[0]), n_top=int(top.sum()),
        threshold=float(score[top].min()) if top.any() else float("nan"),
        clusters=clusters, ply_path=Path(out_ply), png_path=png_path, points=points,
        scores=score, relevancy=rel, own=own, top=top, region=region, region_threshold=region_t,
        n_clusters=len(every), n_query_clusters=sum(c.is_query for c in every),
        n_query_fragments=len(query_fragments(every)),
        own_label=header.label_names[own_i] if own_i is not None else "")


def query_summary(res: QueryResult) -> str:
    """One line: how many clusters are the query (objects and fragments), how many only
    score high."""
    objects = res.n_query_clusters - res.n_query_fragments
    frag = (f" and {res.n_query_fragments} fragment(s) under "
            f"{100 * FRAGMENT_SHARE:.0f} % of the largest one's points"
            if res.n_query_fragments else "")
    return (f"{objects} cluster(s){frag} are {res.text!r} against the map's labels (most of "
            f"their points classified as {res.own_label!r}); "
            f"{res.n_clusters - res.n_query_clusters} more only score high")
