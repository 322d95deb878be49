"""The map in a browser: what ``lilmaps view`` shows, computed as plain arrays, and a thin
class that pushes it into a viser server.

The points are the map's occupied points, or a dataset's labelled GT points (then the GT,
the prediction and its errors can be compared). Each point is coloured by its class (the
cosine argmax of its decoded feature over the label embeddings, the palette of
:mod:`lilmaps_cli.colors`); an open-vocabulary query recolours them by cosine on the fixed
scale, with the points outside the query's scored region grey, and boxes its clusters
(:mod:`lilmaps_cli.query`). At most ``max_points`` points are sent to the browser (a random
subsample with a fixed seed) so that a large map stays interactive.
"""

from __future__ import annotations

import html
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .colors import CORRECT, NO_PREDICTION, WRONG, class_palette, cosine_colors, label_colors
from .errors import DependencyError, InputFormatError, LilmapsError
from .evaluation.metrics import UNMAPPED, classify
from .mapheader import MapHeader
from .maps import SemanticMap
from .query import (
    cluster_top_points,
    own_label,
    point_spacing,
    query_embedding,
    score_points,
    scored_region,
    select_top,
)

MODES = ("prediction", "GT", "errors")  # the colourings a dataset with GT offers
QUERY_MODE = "query"
DEFAULT_MAX_POINTS = 300_000
DEFAULT_MAX_FRUSTUMS = 100
QUERY_BOX_COLOR = (220, 20, 60)  # a cluster that is the query
OTHER_BOX_COLOR = (60, 60, 60)  # a cluster that only scores high
FRUSTUM_COLOR = (40, 40, 40)
#: seconds of quiet in the query box before it runs: the browser sends the text as it is
#: typed, and Enter can arrive before the last keystrokes
QUERY_DELAY = 0.6


@dataclass
class ViewOptions:
    max_points: int = DEFAULT_MAX_POINTS
    max_frustums: int = DEFAULT_MAX_FRUSTUMS
    max_clusters: int = 10  # boxes drawn per query
    seed: int = 0  # of the point subsample
    batch_size: int = 65536
    text_encoder: str | None = None  # for free-text queries (default: the map's own)


@dataclass
class LegendEntry:
    index: int  # class index in the label set
    name: str
    color: tuple[int, int, int]
    count: int  # shown points of the class


@dataclass
class Frustum:
    wxyz: np.ndarray  # (4,) camera-to-world rotation as a quaternion, scalar first
    position: np.ndarray  # (3,)


@dataclass
class Box:
    center: np.ndarray  # (3,)
    dimensions: np.ndarray  # (3,)
    rank: int
    is_query: bool


@dataclass
class QueryView:
    """A query's colours for the shown points and its clusters' boxes."""

    text: str
    source: str  # "label:NAME" or "encoder:SPEC"
    own_label: str
    colors: np.ndarray  # (N, 3) uint8
    threshold: float  # lowest cosine of the scored region (coloured; the rest is grey)
    n_region: int
    boxes: list[Box] = field(default_factory=list)

    def summary(self) -> str:
        n_query = sum(b.is_query for b in self.boxes)
        return (f"{self.n_region} points with cos >= {self.threshold:.3f}; "
                f"{len(self.boxes)} cluster(s), {n_query} of them {self.own_label!r} "
                "against the labels")


@dataclass
class ViewScene:
    """Everything the browser shows, as arrays (no viser in here)."""

    points: np.ndarray  # (N, 3) float32 shown points
    n_total: int  # points before the subsample
    source: str  # "map" (its occupied points) or "gt" (the dataset's labelled GT points)
    label_names: list[str]
    label_embeddings: np.ndarray  # (K, D) the labels the points are classified against
    pred: np.ndarray  # (N,) int64 class index, -1 where the map has nothing
    gt: np.ndarray | None = None  # (N,) int64 GT class index (source "gt")
    frustums: list[Frustum] = field(default_factory=list)
    fov: float = 1.0  # vertical field of view (radians) of the frustums
    aspect: float = 4 / 3
    spacing: float = 0.05  # median nearest-neighbour distance of the shown points

    @property
    def modes(self) -> tuple[str, ...]:
        return MODES if self.gt is not None else MODES[:1]

    def colors(self, mode: str) -> np.ndarray:
        k = len(self.label_names)
        if mode == "prediction":
            return label_colors(self.pred, k)
        if mode == "GT" and self.gt is not None:
            return label_colors(self.gt, k)
        if mode == "errors" and self.gt is not None:
            return error_colors(self.gt, self.pred)
        raise LilmapsError(f"no view {mode!r} here (views: {', '.join(self.modes)})")

    def legend(self, mode: str) -> list[LegendEntry]:
        labels = self.gt if mode == "GT" and self.gt is not None else self.pred
        return legend_entries(labels, self.label_names)


# -- pure functions ----------------------------------------------------------------------
def subsample(n: int, max_points: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of at most ``max_points`` of ``n`` points (all of them if fewer), a
    uniform random choice with a fixed seed: the same map always shows the same points."""
    if max_points < 1:
        raise LilmapsError(f"--max-points must be >= 1, got {max_points}")
    if n <= max_points:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=max_points, replace=False)).astype(np.int64)


def predict_labels(m: SemanticMap, points: np.ndarray, label_embeddings: np.ndarray,
                   batch_size: int = 65536) -> np.ndarray:
    """(N,) int64: the class of each point (cosine argmax of its decoded feature, as
    ``eval`` classifies), -1 outside the map's region or where it decodes nothing."""
    n = points.shape[0]
    pred = np.full(n, UNMAPPED, dtype=np.int64)
    step = max(1, int(batch_size))
    for s in range(0, n, step):
        p = points[s:s + step]
        batch = classify(m.decode(p, batch_size=step), label_embeddings)
        batch[~np.asarray(m.inside(p), dtype=bool)] = UNMAPPED
        pred[s:s + step] = batch
    return pred


def error_colors(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: wrongly classified points red, right ones grey, points the map does not
    cover (or without a GT label) light grey."""
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    out = np.tile(NO_PREDICTION, (gt.shape[0], 1))
    judged = (pred >= 0) & (gt >= 0)
    out[judged & (pred == gt)] = CORRECT
    out[judged & (pred != gt)] = WRONG
    return out


def legend_entries(labels: np.ndarray, names: list[str]) -> list[LegendEntry]:
    """The classes present among ``labels`` (-1 ignored), most points first (ties: label
    order), each with its palette colour."""
    labels = np.asarray(labels, dtype=np.int64)
    counts = np.bincount(labels[labels >= 0], minlength=len(names))
    palette = class_palette(len(names))
    present = np.flatnonzero(counts)
    order = present[np.lexsort((present, -counts[present]))]
    return [LegendEntry(int(i), names[i], tuple(int(v) for v in palette[i]), int(counts[i]))
            for i in order]


def _swatch(color: tuple[int, int, int] | np.ndarray) -> str:
    r, g, b = (int(v) for v in color)
    return (f'<span style="display:inline-block;width:0.9em;height:0.9em;'
            f'background:#{r:02x}{g:02x}{b:02x};border:1px solid #888;'
            f'margin-right:0.4em;vertical-align:middle"></span>')


def legend_html(entries: list[LegendEntry], n_unmapped: int = 0, max_rows: int = 40) -> str:
    """A legend of colour swatches and class names (escaped) with their point counts; past
    ``max_rows`` classes the rest are summed in one line."""
    rows = [f"<div>{_swatch(e.color)}{html.escape(e.name)} "
            f'<span style="color:#888">{e.count}</span></div>' for e in entries[:max_rows]]
    if len(entries) > max_rows:
        rest = entries[max_rows:]
        rows.append(f'<div style="color:#888">{len(rest)} more classes, '
                    f"{sum(e.count for e in rest)} points</div>")
    if n_unmapped:
        rows.append(f"<div>{_swatch(NO_PREDICTION)}not in the map "
                    f'<span style="color:#888">{n_unmapped}</span></div>')
    return '<div style="font-size:0.85em;line-height:1.5">' + "".join(rows) + "</div>"


def errors_legend_html(gt: np.ndarray, pred: np.ndarray) -> str:
    """The errors view's legend: wrong, right, not covered, with counts."""
    judged = (pred >= 0) & (gt >= 0)
    rows = [(WRONG, "wrong class", int((judged & (pred != gt)).sum())),
            (CORRECT, "right class", int((judged & (pred == gt)).sum())),
            (NO_PREDICTION, "not covered by the map", int((~judged).sum()))]
    return ('<div style="font-size:0.85em;line-height:1.5">'
            + "".join(f"<div>{_swatch(c)}{t} <span style=\"color:#888\">{n}</span></div>"
                      for c, t, n in rows) + "</div>")


def cosine_legend_html(threshold: float, steps: int = 6) -> str:
    """The query view's legend: the fixed cosine scale, and grey below the threshold."""
    from .colors import COSINE_RANGE

    lo, hi = COSINE_RANGE
    values = np.linspace(lo, hi, steps)
    cells = "".join(f"<div>{_swatch(c)}{v:.1f}</div>"
                    for v, c in zip(values[::-1], cosine_colors(values[::-1]), strict=True))
    return ('<div style="font-size:0.85em;line-height:1.5">cosine to the query' + cells
            + f"<div>{_swatch(NO_PREDICTION)}below {threshold:.3f}</div></div>")


def rotation_to_wxyz(rotation: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) of (..., 3, 3) rotation matrices."""
    from scipy.spatial.transform import Rotation

    r = np.asarray(rotation, dtype=np.float64)
    xyzw = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_quat()
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1).reshape(*r.shape[:-2], 4)


def camera_frustums(poses: np.ndarray, max_frustums: int = DEFAULT_MAX_FRUSTUMS
                    ) -> list[Frustum]:
    """Frustums of at most ``max_frustums`` camera-to-world poses (T, 4, 4), evenly spaced
    over the sequence, first and last included."""
    poses = np.asarray(poses, dtype=np.float64)
    t = poses.shape[0]
    if t == 0 or max_frustums < 1:
        return []
    idx = np.unique(np.round(np.linspace(0, t - 1, min(t, max_frustums))).astype(np.int64))
    wxyz = rotation_to_wxyz(poses[idx, :3, :3])
    return [Frustum(wxyz[j], poses[i, :3, 3].copy()) for j, i in enumerate(idx)]


def camera_fov(intrinsics: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """``(vertical field of view in radians, aspect width / height)`` of a pinhole camera."""
    fy = float(np.asarray(intrinsics)[1, 1])
    return 2.0 * float(np.arctan(height / (2.0 * fy))), float(width) / float(height)


def cluster_boxes(clusters: list[Any], pad: float) -> list[Box]:
    """One box per cluster (:class:`lilmaps_cli.query.Cluster`), around its points' extent
    grown by ``pad`` on each side (points are cells of about that half-width)."""
    return [Box(center=(c.bbox_min + c.bbox_max) / 2.0,
                dimensions=np.asarray(c.extent, dtype=np.float64) + 2 * pad,
                rank=c.rank, is_query=c.is_query) for c in clusters]


def box_edges(boxes: list[Box]) -> tuple[np.ndarray, np.ndarray]:
    """``(segments (12 B, 2, 3) float32, colours (12 B, 2, 3) uint8)``: the twelve edges of
    each box, red for a cluster that is the query, dark grey for one that only scores high.
    (Lines, not viser's boxes: a box's lit material takes a software renderer many seconds
    to compile, the frustums' lines are compiled already.)"""
    corner = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    # corner pairs that differ in exactly one coordinate
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8)
             if np.count_nonzero(corner[a] != corner[b]) == 1]
    segs, cols = [], []
    for box in boxes:
        c = np.asarray(box.center) + corner * np.asarray(box.dimensions)
        segs += [(c[a], c[b]) for a, b in edges]
        cols += [(QUERY_BOX_COLOR if box.is_query else OTHER_BOX_COLOR,) * 2] * len(edges)
    return (np.asarray(segs, np.float32).reshape(-1, 2, 3),
            np.asarray(cols, np.uint8).reshape(-1, 2, 3))


def query_view(m: SemanticMap, header: MapHeader, points: np.ndarray, text: str, *,
               spacing: float | None = None, max_clusters: int = 10,
               text_encoder: str | None = None, batch_size: int = 65536) -> QueryView:
    """Score ``points`` against ``text`` as ``lilmaps query`` does (its embedding, cosine
    and scored region, :mod:`lilmaps_cli.query`): colours on the fixed cosine scale, grey
    below the scored region's threshold, and the region's clusters as boxes."""
    if not text.strip():
        raise LilmapsError("the query text is empty")
    q, source, qlabel = query_embedding(header, text, text_encoder)
    if q.shape[0] != m.embedding_dim:
        raise LilmapsError(f"the query embedding has dimension {q.shape[0]}, the map's "
                           f"features {m.embedding_dim}")
    own_i = own_label(header.label_embeddings, q, qlabel)
    score, rel, valid, own = score_points(m, points, q, header.label_embeddings, own_i,
                                          batch_size=batch_size)
    if not valid.any():
        raise LilmapsError("the map decodes no feature at any shown point")
    top = select_top(score, valid, None)
    region, region_t, median = scored_region(score, valid, top)
    spacing = point_spacing(points) if spacing is None else spacing
    clusters = cluster_top_points(points, region, score, rel, own, 1.8 * spacing,
                                  base=median)[:max_clusters]
    threshold = float(score[region].min()) if region.any() else float("inf")
    colors = cosine_colors(np.where(valid, score, np.nan), threshold)
    return QueryView(text=text, source=source,
                     own_label=header.label_names[own_i] if own_i is not None else "",
                     colors=colors, threshold=threshold, n_region=int(region.sum()),
                     boxes=cluster_boxes(clusters, spacing / 2))


def build_scene(m: SemanticMap, dataset: Any | None = None, options: ViewOptions | None = None
                ) -> ViewScene:
    """The shown points and their classes: the dataset's labelled GT points when it has any
    (with their GT), else the map's occupied points; the dataset's camera frustums. With a
    dataset, points are classified against its labels (as ``eval`` does), else the map's."""
    options = options or ViewOptions()
    header = m.header
    names, emb = list(header.label_names), np.asarray(header.label_embeddings, np.float32)
    gt = None
    if dataset is not None and (np.asarray(dataset.gt_labels) >= 0).any():
        labelled = np.asarray(dataset.gt_labels) >= 0
        all_points = np.asarray(dataset.gt_points, np.float32)[labelled]
        all_gt = np.asarray(dataset.gt_labels, np.int64)[labelled]
        names, emb = list(dataset.label_names), np.asarray(dataset.label_embeddings, np.float32)
        source = "gt"
    else:
        all_points = np.asarray(m.occupied_points(), np.float32)
        all_gt = None
        source = "map"
    if dataset is not None and emb.shape[1] != m.embedding_dim:
        raise InputFormatError(
            f"the map's features have dimension {m.embedding_dim}, the dataset's label "
            f"embeddings {emb.shape[1]} (was the map built from another dataset?)",
            path=dataset.path, field="labels/embeddings")
    if all_points.shape[0] == 0:
        raise LilmapsError("the map is empty (no occupied points)")
    idx = subsample(all_points.shape[0], options.max_points, options.seed)
    points = all_points[idx]
    if all_gt is not None:
        gt = all_gt[idx]
    pred = predict_labels(m, points, emb, options.batch_size)
    scene = ViewScene(points=points, n_total=int(all_points.shape[0]), source=source,
                      label_names=names, label_embeddings=emb, pred=pred, gt=gt,
                      spacing=point_spacing(points))
    if dataset is not None:
        scene.frustums = camera_frustums(dataset.poses, options.max_frustums)
        scene.fov, scene.aspect = camera_fov(dataset.intrinsics, dataset.width, dataset.height)
    return scene


def initial_camera(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(position, look_at)``: a view from above and to the side of the points' bounding
    box, far enough to see all of it."""
    lo, hi = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
    centre = (lo + hi) / 2.0
    size = max(float(np.linalg.norm(hi - lo)), 1e-3)
    return centre + size * np.array([0.0, -0.8, 0.9]), centre


# -- the viser side ------------------------------------------------------------------------
class MapViewer:
    """Pushes a :class:`ViewScene` into a ``viser.ViserServer`` and answers its controls:
    the colouring dropdown, the query box (run when typing pauses, or by *Search*) and
    *Clear query*."""

    def __init__(self, server: Any, m: SemanticMap, scene: ViewScene, title: str,
                 options: ViewOptions | None = None) -> None:
        self.server, self.m, self.scene = server, m, scene
        self.options = options or ViewOptions()
        self._lock = threading.Lock()  # one query at a time; callbacks run in a thread pool
        self._boxes: list[Any] = []
        self._query: QueryView | None = None
        self._timer: threading.Timer | None = None
        self._timer_lock = threading.Lock()
        # an all-world point size: about one cell of the shown points
        self._point_size = float(max(scene.spacing, 1e-4))
        server.scene.set_up_direction("+z")
        position, look_at = initial_camera(scene.points)
        server.initial_camera.position = tuple(position)
        server.initial_camera.look_at = tuple(look_at)
        self._cloud = server.scene.add_point_cloud(
            "/points", scene.points, scene.colors("prediction"),
            point_size=self._point_size, point_shading="flat", precision="float32")
        self._add_frustums()
        self._build_gui(title)

    def _add_frustums(self) -> None:
        s = self.scene
        extent = float(np.linalg.norm(np.ptp(s.points, axis=0))) if len(s.points) else 1.0
        scale = float(np.clip(0.03 * extent, 0.02, 0.5))
        for i, f in enumerate(s.frustums):
            self.server.scene.add_camera_frustum(
                f"/cameras/{i}", fov=s.fov, aspect=s.aspect, scale=scale,
                thickness=scale / 20, color=FRUSTUM_COLOR, wxyz=f.wxyz, position=f.position,
                cast_shadow=False, receive_shadow=False)

    def _build_gui(self, title: str) -> None:
        gui, s = self.server.gui, self.scene
        shown = (f"{len(s.points)} of {s.n_total}" if len(s.points) < s.n_total
                 else f"{s.n_total}")
        where = "labelled GT points" if s.source == "gt" else "occupied points"
        gui.add_markdown(f"**{html.escape(title)}**  \n{shown} {where}"
                         + (f", {len(s.frustums)} cameras" if s.frustums else ""))
        self._mode = gui.add_dropdown("Colour by", list(s.modes), initial_value="prediction")
        self._mode.on_update(lambda _: self._show_mode(self._mode.value))
        # (not a viser form: a form's Enter can commit a stale value and drop the rest)
        self._text = gui.add_text("Query", "", hint="a label name or any text; it runs "
                                  "when you stop typing")
        search = gui.add_button("Search")
        self._text.on_update(lambda _: self._schedule_query())
        search.on_click(lambda _: self._schedule_query(force=True))
        clear = gui.add_button("Clear query")
        clear.on_click(lambda _: self.clear_query())
        self._status = gui.add_markdown("")
        self._legend = gui.add_html(self._legend_for("prediction"))

    def _legend_for(self, mode: str) -> str:
        s = self.scene
        if mode == "errors" and s.gt is not None:
            return errors_legend_html(s.gt, s.pred)
        labels = s.gt if mode == "GT" and s.gt is not None else s.pred
        return legend_html(s.legend(mode), int((labels < 0).sum()))

    def _show_mode(self, mode: str) -> None:
        with self._lock:
            self._remove_boxes()
            self._query = None
            self._cloud.colors = self.scene.colors(mode)
            self._legend.content = self._legend_for(mode)
            self._status.content = ""

    def _remove_boxes(self) -> None:
        for b in self._boxes:
            b.remove()
        self._boxes = []

    def _schedule_query(self, force: bool = False) -> None:
        """Run the query box's text once it has been quiet for :data:`QUERY_DELAY`."""
        with self._timer_lock:
            if self._timer is not None:
                self._timer.cancel()
            self._timer = threading.Timer(QUERY_DELAY, self._query_box_text, (force,))
            self._timer.daemon = True
            self._timer.start()

    def _query_box_text(self, force: bool) -> None:
        text = self._text.value
        if not force and self._query is not None and self._query.text == text:
            return
        self.run_query(text)

    def run_query(self, text: str) -> QueryView | None:
        """Recolour by ``text``; an error is shown in the panel, not raised."""
        if not text.strip():
            self.clear_query()
            return None
        with self._lock:
            self._status.content = f"searching for *{html.escape(text)}* ..."
            try:
                view = query_view(self.m, self.m.header, self.scene.points, text,
                                  spacing=self.scene.spacing,
                                  max_clusters=self.options.max_clusters,
                                  text_encoder=self.options.text_encoder,
                                  batch_size=self.options.batch_size)
            except LilmapsError as e:
                self._status.content = f"**error:** {html.escape(str(e))}"
                return None
            self._remove_boxes()
            self._query = view
            self._cloud.colors = view.colors
            if view.boxes:
                segments, colors = box_edges(view.boxes)
                self._boxes.append(self.server.scene.add_line_segments(
                    "/query/clusters", segments, colors,
                    thickness=max(self.scene.spacing / 5, 1e-4)))
            self._status.content = (f"*{html.escape(text)}* ({html.escape(view.source)}): "
                                    f"{html.escape(view.summary())}")
            self._legend.content = cosine_legend_html(view.threshold)
            return view

    def clear_query(self) -> None:
        self._show_mode(self._mode.value)


# -- serving -------------------------------------------------------------------------------
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def check_can_listen(host: str, port: int) -> None:
    """A :class:`LilmapsError` (exit 2) naming the reason when ``host:port`` cannot be
    listened on: a port in use, a host name that does not resolve, an address that is not
    this machine's. Port 0 asks for any free port."""
    import errno
    import socket

    if not 0 <= int(port) <= 65535:
        raise LilmapsError(f"--port must be in 0..65535, got {port}")
    try:
        infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise LilmapsError(f"--host {host!r} does not resolve to an address of this "
                           f"machine ({e})") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(address)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise LilmapsError(f"port {port} on {host} is in use (another lilmaps view?); "
                                   "pass another --port, or --port 0 for any free one"
                                   ) from None
            raise LilmapsError(f"cannot listen on {host}:{port} ({e.strerror or e}); "
                               "--host must be an address of this machine") from None


def require_viser() -> Any:
    """The ``viser`` module; a :class:`DependencyError` when it is not installed."""
    try:
        import viser
    except ImportError as e:
        raise DependencyError(f"lilmaps view needs viser ({e}), a dependency of lilmaps: "
                              "pip install 'viser>=1.0'") from e
    return viser


def make_server(host: str, port: int) -> Any:
    """A started ``viser.ViserServer`` on ``host:port`` (checked first), quiet."""
    import contextlib
    import io

    check_can_listen(host, port)
    viser = require_viser()
    with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own URL panel
        return viser.ViserServer(host=host, port=int(port), verbose=False)


def server_url(host: str, port: int) -> str:
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}"
