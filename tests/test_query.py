"""Query: scores, top points, clusters, the PLY and PNG files, label vs encoder embeddings."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from lilmaps_cli.baselines.common import SparseGridMap
from lilmaps_cli.colors import NO_PREDICTION, cosine_colors
from lilmaps_cli.errors import DependencyError, InputFormatError, LilmapsError
from lilmaps_cli.keys import pack_keys
from lilmaps_cli.mapheader import MapHeader
from lilmaps_cli.plyio import read_vertices, write_points
from lilmaps_cli.query import find_label, run_query
from lilmaps_cli.vectors import normalize_rows

CELL = 0.05
NAMES = ["floor", "sofa", "chair"]
D = 16


def _emb() -> np.ndarray:
    rng = np.random.default_rng(7)
    return normalize_rows(rng.normal(size=(3, D)))


def _scene_cells() -> tuple[np.ndarray, np.ndarray]:
    """(coords (M, 3), label (M,)): a 10 x 10 floor, a 3x3x3 sofa, a 2x2x2 chair and one
    stray sofa voxel."""
    floor = np.array([[i, j, 0] for i in range(10) for j in range(10)])
    sofa = np.array([[i, j, k] for i in range(2, 5) for j in range(2, 5) for k in range(1, 4)])
    chair = np.array([[i, j, k] for i in range(7, 9) for j in range(7, 9) for k in range(1, 3)])
    stray = np.array([[0, 9, 6]])
    coords = np.concatenate([floor, sofa, chair, stray])
    labels = np.r_[np.zeros(100), np.ones(27), np.full(8, 2), [1]].astype(int)
    return coords, labels


def _map(tmp_path=None, *, text_encoder="table:/nonexistent/labels.npz") -> SparseGridMap:
    coords, labels = _scene_cells()
    keys = pack_keys(coords)
    order = np.argsort(keys)
    # a little noise so that scores are not all ties
    rng = np.random.default_rng(0)
    feats = _emb()[labels] + 0.01 * rng.normal(size=(len(labels), D))
    header = MapHeader(kind="fusion3d", dataset_source="test", dataset_path="",
                       text_encoder=text_encoder, prompt="{}", label_names=NAMES,
                       label_embeddings=_emb())
    m = SparseGridMap(header, CELL, 3, keys[order], np.ones(len(keys), np.int64)[order],
                      feats[order].astype(np.float32))
    if tmp_path is not None:
        m.save(tmp_path / "map.h5")
    return m


def test_ply_roundtrip(tmp_path):
    pts = np.array([[0, 1, 2], [3.5, -1, 0]], np.float32)
    col = np.array([[255, 0, 0], [0, 10, 200]], np.uint8)
    write_points(tmp_path / "a.ply", pts, col, {"score": np.array([0.5, -0.25])})
    raw = (tmp_path / "a.ply").read_bytes()
    assert raw.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert b"element vertex 2\n" in raw and b"property float score\n" in raw
    v = read_vertices(tmp_path / "a.ply")
    np.testing.assert_array_equal(np.c_[v["x"], v["y"], v["z"]], pts)
    np.testing.assert_array_equal(np.c_[v["red"], v["green"], v["blue"]], col)
    np.testing.assert_array_equal(v["score"], [0.5, -0.25])
    # header + 2 * (3 floats + 3 bytes + 1 float)
    assert len(raw) == raw.index(b"end_header\n") + 11 + 2 * (12 + 3 + 4)


def test_query_label_clusters_ply_png(tmp_path):
    _map(tmp_path)
    res = run_query(tmp_path / "map.h5", "sofa", tmp_path / "sofa.ply", top_k=28,
                    png=tmp_path / "sofa.png")
    assert res.embedding_source == "label:sofa" and res.map_kind == "fusion3d"
    assert res.n_points == 136 and res.n_top == 28
    # the 28 sofa voxels are the top points
    top_pts = res.points[res.top]
    sofa_z = top_pts[:, 2] > 0.04
    assert sofa_z.all()
    # the stray voxel is a cluster of 1 < min size 3: one cluster, the 3x3x3 blob
    assert len(res.clusters) == 1
    c = res.clusters[0]
    assert c.size == 27 and c.rank == 1
    np.testing.assert_allclose(c.centroid, [3.5 * CELL, 3.5 * CELL, 2.5 * CELL], atol=1e-6)
    np.testing.assert_allclose(c.extent, [2 * CELL] * 3, atol=1e-6)
    assert c.mean_score > 0.99 and c.mean_relevancy > 0.1
    # PLY: every occupied point, coloured on the fixed cosine scale, grey below the
    # scored region's threshold; scores and the top points stored
    v = read_vertices(res.ply_path)
    assert len(v) == 136
    rgb = np.c_[v["red"], v["green"], v["blue"]]
    top = v["top"] > 0.5
    np.testing.assert_array_equal(top, res.top)
    np.testing.assert_allclose(v["score"], res.scores)
    assert v["score"][top].min() > v["score"][~top].max()
    assert (v["relevancy"][top] > 0).all() and (v["relevancy"][~top] < 0).all()
    above = res.scores >= res.region_threshold
    np.testing.assert_array_equal(rgb[above], cosine_colors(res.scores[above]))
    assert (rgb[~above] == NO_PREDICTION).all() and (~above).any()
    # a score of 1 is the scale's top colour whatever the map's own range
    np.testing.assert_array_equal(rgb[np.argmax(res.scores)], cosine_colors(np.ones(1))[0])
    png = (tmp_path / "sofa.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10000
    # with min size 1 the stray voxel is its own (smaller) cluster, ranked by mean score
    res = run_query(tmp_path / "map.h5", " SOFA", tmp_path / "s.ply", top_k=28,
                    min_cluster_size=1)
    assert {c.size for c in res.clusters} == {27, 1}
    assert [c.rank for c in res.clusters] == [1, 2]
    assert res.clusters[0].mean_score >= res.clusters[1].mean_score


def test_default_top_and_two_blobs(tmp_path):
    m = _map()
    res = run_query(m, "chair", tmp_path / "c.ply")  # object, not a file; default top 2 %
    assert res.n_top == 3  # ceil(0.02 * 136)
    res = run_query(m, "chair", tmp_path / "c.ply", top_k=8)
    assert len(res.clusters) == 1 and res.clusters[0].size == 8
    np.testing.assert_allclose(res.clusters[0].centroid, [8 * CELL, 8 * CELL, 2 * CELL],
                               atol=1e-6)
    res = run_query(m, "floor", tmp_path / "f.ply", top_k=1000)
    assert res.n_top == 136  # top_k is capped at the number of points


def test_ties_at_the_kth_score_are_all_top(tmp_path):
    m = _map()
    coords, labels = _scene_cells()
    order = np.argsort(pack_keys(coords))
    m.features = _emb()[labels[order]].astype(np.float32)  # exact label embeddings: ties
    res = run_query(m, "chair", tmp_path / "c.ply", top_k=3)
    assert res.n_top == 8 and len(res.clusters) == 1 and res.clusters[0].size == 8


def test_free_text_through_encoder(tmp_path, monkeypatch):
    chair = _emb()[2]
    made = {}

    class FakeEncoder:
        spec, dim, prompt = "fake", D, "{}"

        def encode(self, texts):
            return np.tile(chair, (len(texts), 1)).astype(np.float32)

    def make_text_encoder(spec, prompt="{}"):
        made["spec"], made["prompt"] = spec, prompt
        return FakeEncoder()

    fake = types.ModuleType("lilmaps_cli.encoders.text")
    fake.make_text_encoder = make_text_encoder
    monkeypatch.setitem(sys.modules, "lilmaps_cli.encoders.text", fake)
    m = _map(text_encoder="fake")
    res = run_query(m, "somewhere to sit", tmp_path / "q.ply", top_k=8)
    assert made == {"spec": "fake", "prompt": "{}"}
    assert res.embedding_source == "encoder:fake"
    assert res.clusters[0].size == 8  # the chair
    run_query(m, "somewhere to sit", tmp_path / "q.ply", text_encoder_override="other")
    assert made["spec"] == "other"
    # a label name never needs the encoder
    made.clear()
    run_query(m, "chair", tmp_path / "q.ply")
    assert made == {}
    FakeEncoder.encode = lambda self, texts: np.ones((len(texts), 3), np.float32)
    with pytest.raises(LilmapsError, match="3-dimensional"):
        run_query(m, "somewhere to sit", tmp_path / "q.ply")


def test_free_text_without_encoder_is_a_clear_error(tmp_path):
    _map(tmp_path)
    with pytest.raises(InputFormatError) as e:  # its table file is missing: exit 3
        run_query(tmp_path / "map.h5", "a place to sit", tmp_path / "q.ply")
    msg = str(e.value)
    assert "not one of the map's labels" in msg and "table:/nonexistent/labels.npz" in msg
    assert not (tmp_path / "q.ply").exists()
    with pytest.raises(LilmapsError, match="empty"):
        run_query(tmp_path / "map.h5", "  ", tmp_path / "q.ply")


def test_query_2d_grid_map(tmp_path):
    coords = np.array([[i, j] for i in range(6) for j in range(6)])
    labels = np.where((coords[:, 0] >= 3) & (coords[:, 1] >= 3), 1, 0)
    keys = pack_keys(coords)
    order = np.argsort(keys)
    header = MapHeader(kind="vlmaps2d", dataset_source="t", dataset_path="",
                       text_encoder="", prompt="{}", label_names=NAMES,
                       label_embeddings=_emb())
    heights = np.where(labels == 1, 0.8, 0.0).astype(np.float32)
    m = SparseGridMap(header, CELL, 2, keys[order], np.ones(36, np.int64),
                      _emb()[labels][order], heights=heights[order])
    res = run_query(m, "sofa", tmp_path / "q.ply", top_k=9, png=tmp_path / "q.png")
    assert len(res.clusters) == 1 and res.clusters[0].size == 9
    np.testing.assert_allclose(res.clusters[0].centroid, [4.5 * CELL, 4.5 * CELL, 0.8],
                               atol=1e-6)
    assert (tmp_path / "q.png").exists()


def test_find_label():
    assert find_label(NAMES, "chair") == 2
    assert find_label(NAMES, " Chair ") == 2
    assert find_label(NAMES, "a chair") is None


def test_free_text_with_the_real_minilm_encoder(tmp_path):
    from lilmaps_cli.encoders.text import make_text_encoder

    try:
        enc = make_text_encoder("minilm")
        emb = enc.encode(NAMES)
    except DependencyError as e:
        pytest.skip(f"minilm unavailable: {e}")
    coords, labels = _scene_cells()
    keys = pack_keys(coords)
    order = np.argsort(keys)
    header = MapHeader(kind="fusion3d", dataset_source="t", dataset_path="",
                       text_encoder="minilm", prompt="{}", label_names=NAMES,
                       label_embeddings=emb)
    m = SparseGridMap(header, CELL, 3, keys[order], np.ones(len(keys), np.int64),
                      emb[labels[order]].astype(np.float32))
    res = run_query(m, "a couch", tmp_path / "q.ply", top_k=27)
    assert res.embedding_source == "encoder:minilm"
    assert res.clusters[0].size == 27  # the sofa blob
    np.testing.assert_allclose(res.clusters[0].centroid, [3.5 * CELL, 3.5 * CELL, 2.5 * CELL],
                               atol=1e-6)
    assert res.clusters[0].mean_relevancy > 0  # 'a couch' beats floor and chair on the sofa
    assert res.own_label == "sofa" and res.clusters[0].is_query  # classified as sofa


def test_one_object_gives_one_cluster_whatever_the_top(tmp_path):
    # 3 top points inside the sofa: the scored region still covers the whole 3x3x3 blob
    # (every sofa voxel scores ~1, the median point ~ the floor's score), so the object is
    # one cluster of 27, not fragments of the top points; the stray sofa voxel is apart
    res = run_query(_map(), "sofa", tmp_path / "s.ply", top_k=3)
    assert res.n_top == 3
    assert len(res.clusters) == 1 and res.clusters[0].size == 27
    np.testing.assert_allclose(res.clusters[0].centroid, [3.5 * CELL, 3.5 * CELL, 2.5 * CELL],
                               atol=1e-6)
    assert int(res.region.sum()) == 28  # 27 + the stray voxel
    med = float(np.median(res.scores))
    assert res.region_threshold == pytest.approx(med + 0.5 * (res.scores.max() - med))
    # ranking by mass: the blob (27 points above the median) before the stray voxel
    res = run_query(_map(), "sofa", tmp_path / "s.ply", top_k=3, min_cluster_size=1)
    assert [c.size for c in res.clusters] == [27, 1]
    assert res.clusters[0].mass > res.clusters[1].mass > 0


def test_a_cluster_that_is_the_query_outranks_a_larger_one_that_only_scores_high(tmp_path):
    """A wall of 300 points whose feature is 0.6 sofa + 0.8 chair (orthonormal labels)
    scores 0.6 for "sofa", halfway above the floor's 0, so it lies in the scored region, and
    its mass (300 x 0.6) is far above the 27-point sofa's (27 x 1). It is classified as
    chair, though: the sofa, classified as sofa, is the best cluster; the wall is listed
    after it as one that only scores high."""
    from lilmaps_cli.query import query_summary

    emb = np.eye(3, D, dtype=np.float32)  # floor, sofa, chair: orthonormal
    floor = np.array([[i, j, 0] for i in range(20) for j in range(20)])
    sofa = np.array([[i, j, k] for i in range(2, 5) for j in range(2, 5) for k in range(1, 4)])
    wall = np.array([[15, j, k] for j in range(20) for k in range(1, 16)])
    coords = np.concatenate([floor, sofa, wall])
    feats = np.concatenate([np.tile(emb[0], (len(floor), 1)), np.tile(emb[1], (27, 1)),
                            np.tile(0.6 * emb[1] + 0.8 * emb[2], (len(wall), 1))])
    keys = pack_keys(coords)
    order = np.argsort(keys)
    header = MapHeader(kind="fusion3d", dataset_source="t", dataset_path="", text_encoder="",
                       prompt="{}", label_names=NAMES, label_embeddings=emb)
    m = SparseGridMap(header, CELL, 3, keys[order], np.ones(len(keys), np.int64),
                      feats[order].astype(np.float32))
    res = run_query(m, "sofa", tmp_path / "q.ply", top_k=27)
    assert [(c.size, c.is_query) for c in res.clusters] == [(27, True), (300, False)]
    assert res.clusters[1].mass > res.clusters[0].mass  # mass alone would rank the wall first
    assert res.clusters[0].query_share == 1.0 and res.clusters[1].query_share == 0.0
    assert (res.n_clusters, res.n_query_clusters, res.n_query_fragments) == (2, 1, 0)
    assert res.own_label == "sofa"
    assert query_summary(res) == ("1 cluster(s) are 'sofa' against the map's labels (most of "
                                  "their points classified as 'sofa'); 1 more only score high")
    d = res.to_dict()
    assert d["clusters"][0]["is_query"] and not d["clusters"][1]["is_query"]


def test_fragments_of_an_object_are_counted_apart(tmp_path):
    """The stray sofa voxel (1 point, under 5 % of the blob's 27) is a fragment, not a
    second sofa."""
    from lilmaps_cli.query import query_summary

    res = run_query(_map(), "sofa", tmp_path / "s.ply", top_k=3, min_cluster_size=1)
    assert [c.size for c in res.clusters] == [27, 1]
    assert (res.n_query_clusters, res.n_query_fragments) == (2, 1)
    assert query_summary(res).startswith("1 cluster(s) and 1 fragment(s) under 5 % of the "
                                         "largest one's points are 'sofa'")


def test_cli_query_writes_the_clusters_as_json(tmp_path):
    import json

    from typer.testing import CliRunner

    from lilmaps_cli.cli import app

    _map(tmp_path)
    js = tmp_path / "q.json"
    r = CliRunner().invoke(app, ["query", str(tmp_path / "map.h5"), "sofa", "-o",
                                 str(tmp_path / "q.ply"), "--top", "28", "--json", str(js)])
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert d["text"] == "sofa" and d["own_label"] == "sofa" and d["n_top"] == 28
    assert (d["n_clusters"], d["n_query_clusters"], d["n_query_fragments"]) == (1, 1, 0)
    (c,) = d["clusters"]
    assert c["size"] == 27 and c["is_query"] and c["query_share"] == 1.0
    assert "1 cluster(s) are 'sofa' against the map's labels" in " ".join(r.output.split())
