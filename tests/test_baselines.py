"""Baselines: exact keys, exact running means, decode/inside/nbytes, files, height filter,
and builds from a tiny dataset written with the store."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lilmaps_cli.baselines.build import build_baseline
from lilmaps_cli.baselines.common import (
    SparseGridMap,
    SparseMeanAccumulator,
    load_grid_map,
    point_keys,
)
from lilmaps_cli.baselines.vlmaps2d import height_filter
from lilmaps_cli.config import BaselineConfig, InputConfig, from_dict
from lilmaps_cli.datasets.schedule import frame_schedule
from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.encoders.pointcloud import LanguagePointCloud
from lilmaps_cli.errors import InputFormatError, LilmapsError
from lilmaps_cli.evaluation.metrics import evaluate_map
from lilmaps_cli.geometry import backproject, intrinsics_from_hfov, look_at
from lilmaps_cli.keys import pack_keys, unpack_keys
from lilmaps_cli.mapheader import MapHeader
from lilmaps_cli.maps import load_map
from lilmaps_cli.vectors import normalize_rows


def test_keys_roundtrip_and_range():
    rng = np.random.default_rng(0)
    for ndim in (2, 3):
        c = rng.integers(-(1 << 19), 1 << 19, size=(1000, ndim))
        np.testing.assert_array_equal(unpack_keys(pack_keys(c), ndim), c)
        assert np.unique(pack_keys(c)).size == np.unique(c, axis=0).shape[0]
    # lexicographic order is kept
    keys = pack_keys(np.array([[-1, 5, 0], [0, -7, 0], [0, 0, -1], [0, 0, 0]]))
    assert np.all(np.diff(keys) > 0)
    with pytest.raises(LilmapsError, match="too large"):
        pack_keys(np.array([[1 << 20, 0, 0]]))
    # points are binned by floor(p / cell)
    k = point_keys(np.array([[0.049, -0.001, 0.05]], np.float32), 0.05, 3)
    np.testing.assert_array_equal(unpack_keys(k, 3), [[0, -1, 1]])


def test_accumulator_exact_means():
    acc = SparseMeanAccumulator(2, capacity=1)
    palette = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    acc.add(np.array([5, 5, 7]), np.array([0, 1, 1]), palette)
    acc.add(np.array([7, 3]), np.array([0, 0]), palette)
    keys, counts, means, mx = acc.finalize()
    np.testing.assert_array_equal(keys, [3, 5, 7])
    np.testing.assert_array_equal(counts, [1, 2, 2])
    np.testing.assert_array_equal(means, [[1.0, 0.0], [0.5, 0.5], [0.5, 0.5]])
    assert mx is None


def test_accumulator_matches_reference_over_many_frames():
    rng = np.random.default_rng(1)
    d = 6
    acc = SparseMeanAccumulator(d, track_max=True, capacity=2)
    ref_sum: dict[int, np.ndarray] = {}
    ref_n: dict[int, int] = {}
    ref_max: dict[int, float] = {}
    for _ in range(7):
        n = int(rng.integers(0, 60))
        keys = rng.integers(-20, 20, size=n)
        palette = normalize_rows(rng.normal(size=(5, d)))
        index = rng.integers(0, 5, size=n)
        vals = rng.normal(size=n).astype(np.float32)
        acc.add(keys, index, palette, values=vals)
        for k, i, v in zip(keys.tolist(), index.tolist(), vals.tolist(), strict=True):
            ref_sum[k] = ref_sum.get(k, 0.0) + palette[i]
            ref_n[k] = ref_n.get(k, 0) + 1
            ref_max[k] = max(ref_max.get(k, -np.inf), v)
    keys, counts, means, mx = acc.finalize()
    assert keys.tolist() == sorted(ref_sum)
    np.testing.assert_array_equal(counts, [ref_n[k] for k in keys.tolist()])
    np.testing.assert_allclose(means, [ref_sum[k] / ref_n[k] for k in keys.tolist()],
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(mx, [ref_max[k] for k in keys.tolist()], rtol=1e-6)


def _header(kind: str, d: int) -> MapHeader:
    return MapHeader(kind=kind, dataset_source="test", dataset_path="", text_encoder="minilm",
                     prompt="{}", label_names=[f"l{i}" for i in range(d)],
                     label_embeddings=np.eye(d, dtype=np.float32))


def test_grid_map_decode_inside_nbytes_occupied():
    cell = 0.05
    coords = np.array([[0, 0, 0], [1, 0, 0], [-1, 2, 3]])
    feats = np.array([[2.0, 0, 0], [0, 0.5, 0.5], [0, 0, 3]], np.float32)
    order = np.argsort(pack_keys(coords))
    m = SparseGridMap(_header("fusion3d", 3), cell, 3, pack_keys(coords)[order],
                      np.array([1, 2, 3])[order], feats[order])
    pts = np.array([[0.01, 0.02, 0.03], [0.06, 0.0, 0.049], [-0.01, 0.11, 0.17],
                    [0.5, 0.5, 0.5]], np.float32)
    np.testing.assert_array_equal(m.inside(pts), [True, True, True, False])
    dec = m.decode(pts, batch_size=3)
    s = np.sqrt(0.5)
    np.testing.assert_allclose(dec, [[1, 0, 0], [0, s, s], [0, 0, 1], [0, 0, 0]], atol=1e-6)
    assert m.nbytes() == 3 * 8 + 3 * 8 + 3 * 3 * 4
    occ = m.occupied_points()
    np.testing.assert_allclose(np.sort(occ, axis=0),
                               np.sort((coords + 0.5) * cell, axis=0), atol=1e-6)
    # 2D: a point is decoded through the cell under it; occupied points sit at the height
    m2 = SparseGridMap(_header("vlmaps2d", 3), cell, 2, pack_keys(np.array([[0, 0]])),
                       np.array([4]), np.array([[0, 1.0, 0]], np.float32),
                       heights=np.array([0.8], np.float32))
    np.testing.assert_array_equal(m2.inside(np.array([[0.01, 0.01, -3.0], [0.01, 0.06, 0]])),
                                  [True, False])
    np.testing.assert_allclose(m2.occupied_points(), [[0.025, 0.025, 0.8]])
    assert m2.nbytes() == 8 + 8 + 3 * 4 + 4


def test_height_filter():
    lpc = LanguagePointCloud(np.array([[0, 0, 0.0], [0, 0, 1.9], [0, 0, 2.1]], np.float32),
                             np.zeros(3, np.int64), np.eye(2, dtype=np.float32))
    pose = np.eye(4)
    pose[2, 3] = 1.5
    frame = Frame(0, pose, np.zeros((2, 2), np.float32))
    # VLMaps' rule: drop points more than 0.5 m above the camera
    kept = height_filter(BaselineConfig(), None)(lpc, frame)
    np.testing.assert_allclose(kept.points[:, 2], [0.0, 1.9])
    kept = height_filter(BaselineConfig(max_height=1.0), 0.5)(lpc, frame)
    np.testing.assert_allclose(kept.points[:, 2], [0.0])


def test_frame_schedule():
    assert frame_schedule(10) == list(range(10))
    assert frame_schedule(10, 3) == [0, 3, 6, 9]
    assert frame_schedule(10, 2, 3) == [0, 2, 4]


# -- a tiny dataset: a floor seen from above twice, a ceiling seen from below --------------
W, H, D = 8, 6, 16
FLOOR_Z, CEIL_Z = 0.025, 2.525  # at voxel centres (no rounding at voxel borders)


def _emb() -> np.ndarray:
    rng = np.random.default_rng(3)
    return normalize_rows(rng.normal(size=(3, D)))


def _poses() -> list[np.ndarray]:
    down = look_at(np.array([0.0, 0.0, FLOOR_Z + 2.0]), np.array([0.0, 0.0, FLOOR_Z]))
    up = look_at(np.array([0.0, 0.0, CEIL_Z - 2.0]), np.array([0.0, 0.0, CEIL_Z]))
    return [down, down, up]


def _write_scene(path: Path) -> dict[str, np.ndarray]:
    k = intrinsics_from_hfov(W, H, 90.0)
    depth = np.full((H, W), 2.0, np.float32)
    poses = _poses()
    floor_pts, _, _ = backproject(depth, k, poses[0])
    ceil_pts, _, _ = backproject(depth, k, poses[2])
    sem = [np.full((H, W), 0, np.int32), np.full((H, W), 1, np.int32),
           np.full((H, W), 2, np.int32)]
    gt_points = np.concatenate([floor_pts, ceil_pts])
    gt_labels = np.r_[np.zeros(len(floor_pts)), np.full(len(ceil_pts), 2)].astype(np.int32)
    header = DatasetHeader(source="test:tiny", label_names=["floor", "rug", "ceiling"],
                           label_embeddings=_emb(), gt_points=gt_points, gt_labels=gt_labels,
                           intrinsics=k, width=W, height=H, text_encoder="table:x.npz",
                           prompt="a {}")
    frames = [Frame(i, poses[i], depth, semantic=sem[i]) for i in range(3)]
    write_dataset(path, header, frames)
    return {"floor": floor_pts, "ceiling": ceil_pts}


def _cfg(**kw) -> BaselineConfig:
    return BaselineConfig(inputs=InputConfig(variant="sem", pixel_stride=1), **kw)


def test_fusion3d_two_views_mean_and_file(tmp_path):
    ds = tmp_path / "tiny.h5"
    pts = _write_scene(ds)
    out = tmp_path / "f3d.h5"
    calls = []
    summary = build_baseline("fusion3d", ds, out, _cfg(),
                             on_progress=lambda d, t, s: calls.append((d, t, dict(s))))
    assert summary.frames == 3 and [c[:2] for c in calls] == [(1, 3), (2, 3), (3, 3)]
    assert calls[-1][2]["cells"] == 2 * W * H
    m = load_map(out)
    assert isinstance(m, SparseGridMap) and m.header.kind == "fusion3d"
    assert m.header.label_names == ["floor", "rug", "ceiling"]
    assert m.header.text_encoder == "table:x.npz" and m.header.prompt == "a {}"
    assert m.header.dataset_source == "test:tiny"
    assert from_dict(BaselineConfig, m.header.config) == _cfg()
    assert m.header.stats["frames"] == 3 and m.header.stats["seed"] == 0
    emb = _emb()
    # floor voxels: one point labelled floor (frame 0) and one labelled rug (frame 1)
    assert len(m) == 2 * W * H and set(m.counts.tolist()) == {1, 2}
    dec = m.decode(pts["floor"])
    np.testing.assert_allclose(dec, np.tile(normalize_rows(emb[0] + emb[1]), (W * H, 1)),
                               atol=1e-6)
    fl = m.inside(pts["floor"])
    assert fl.all()
    row, _ = m.lookup(pts["floor"])
    np.testing.assert_allclose(m.features[row], np.tile((emb[0] + emb[1]) / 2, (W * H, 1)),
                               atol=1e-7)
    np.testing.assert_allclose(m.decode(pts["ceiling"]), np.tile(emb[2], (W * H, 1)),
                               atol=1e-6)
    assert not m.inside(np.array([[0.0, 0.0, 1.0]], np.float32))[0]
    assert summary.map_bytes == m.nbytes() == len(m) * (8 + 8 + 4 * D)
    assert summary.peak_rss_mb > 0 and summary.fps > 0
    # eval through the file: ceiling right; floor points are mean(floor, rug) -> floor or rug
    res = evaluate_map(out, ds).to_dict()
    assert res["coverage"] == 1.0 and res["map_kind"] == "fusion3d"
    assert res["per_class"]["ceiling"]["recall"] == 1.0


def test_fp16_storage_halves_the_feature_bytes(tmp_path):
    import h5py

    ds = tmp_path / "tiny.h5"
    pts = _write_scene(ds)
    summary = build_baseline("fusion3d", ds, tmp_path / "h.h5", _cfg(storage="fp16"))
    with h5py.File(tmp_path / "h.h5", "r") as f:
        assert f["grid/features"].dtype == np.float16
    m = load_map(tmp_path / "h.h5")
    assert summary.map_bytes == m.nbytes() == len(m) * (8 + 8 + 2 * D)
    # (floor + rug) / 2 and the ceiling, decoded from half precision: within its rounding
    build_baseline("fusion3d", ds, tmp_path / "f.h5", _cfg())
    full = load_map(tmp_path / "f.h5")
    np.testing.assert_allclose(m.decode(pts["floor"]), full.decode(pts["floor"]), atol=2e-3)
    with pytest.raises(LilmapsError, match="storage"):
        build_baseline("fusion3d", ds, tmp_path / "x.h5", _cfg(storage="int8"))


def test_vlmaps2d_drops_ceiling_and_decodes_columns(tmp_path):
    ds = tmp_path / "tiny.h5"
    pts = _write_scene(ds)
    out = tmp_path / "v2d.h5"
    summary = build_baseline("vlmaps2d", ds, out, _cfg())
    m = load_map(out)
    assert m.header.kind == "vlmaps2d"
    # ceiling points are 2 m above the camera that saw them: dropped; the floor is seen twice
    assert len(m) == W * H and set(m.counts.tolist()) == {2}
    np.testing.assert_allclose(m.heights, FLOOR_Z, atol=1e-5)
    np.testing.assert_allclose(m.occupied_points()[:, 2], FLOOR_Z, atol=1e-5)
    emb = _emb()
    # a ceiling GT point is decoded through the floor cell under it
    expected = np.tile(normalize_rows(emb[0] + emb[1]), (W * H, 1))
    np.testing.assert_allclose(m.decode(pts["ceiling"]), expected, atol=1e-6)
    assert m.inside(pts["ceiling"]).all()
    assert summary.map_bytes == W * H * (8 + 8 + 4 * D + 4)
    res = evaluate_map(out, ds).to_dict()
    assert res["coverage"] == 1.0 and res["per_class"]["ceiling"]["recall"] == 0.0
    # with a ceiling cut far above the floor the ceiling is kept (and averaged in)
    out2 = tmp_path / "v2d_high.h5"
    build_baseline("vlmaps2d", ds, out2, _cfg(max_height=5.0))
    assert set(load_map(out2).counts.tolist()) == {3}


def test_frame_selection_and_errors(tmp_path):
    ds = tmp_path / "tiny.h5"
    _write_scene(ds)
    out = tmp_path / "f3d.h5"
    s = build_baseline("fusion3d", ds, out, _cfg(max_frames=2))
    m = load_map(out)
    assert s.frames == 2 and len(m) == W * H  # the ceiling frame was not used
    s = build_baseline("fusion3d", ds, out, _cfg(frame_step=2))
    assert s.frames == 2 and len(load_map(out)) == 2 * W * H  # frames 0 and 2
    with pytest.raises(LilmapsError, match="unknown baseline 'octomap' \\(fusion3d, vlmaps2d\\)"):
        build_baseline("octomap", ds, out, _cfg())
    with pytest.raises(InputFormatError, match="expected 'vlmaps2d'"):
        load_grid_map(out, "vlmaps2d")
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())


def test_gt_input_variant_builds(tmp_path):
    # the gt variant: each pixel takes its nearest GT point's label -> exact labels
    ds = tmp_path / "tiny.h5"
    pts = _write_scene(ds)
    out = tmp_path / "f3d.h5"
    build_baseline("fusion3d", ds, out, BaselineConfig(inputs=InputConfig(pixel_stride=1)))
    m = load_map(out)
    np.testing.assert_allclose(m.decode(pts["floor"]), np.tile(_emb()[0], (W * H, 1)),
                               atol=1e-6)
    res = evaluate_map(m, ds).to_dict()
    assert res["accuracy"] == 1.0 and res["miou"] == 1.0
