"""``prepare``: synthetic scenes end to end into the dataset store; atomic; the CLI."""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lilmaps_cli.cli import app
from lilmaps_cli.config import PrepareOptions
from lilmaps_cli.datasets import prepare as prep
from lilmaps_cli.datasets.source_options import VlmapsOptions
from lilmaps_cli.datasets.sources import parse_source_spec
from lilmaps_cli.datasets.store import open_dataset
from lilmaps_cli.datasets.synthetic import WORLD_OFFSET
from lilmaps_cli.errors import LilmapsError
from lilmaps_cli.geometry import is_rigid
from lilmaps_cli.labels import natural_name
from lilmaps_cli.scenes.apartment import build_apartment
from lilmaps_cli.scenes.semnoise import boundary_mask

TINY = PrepareOptions(frames=5, width=48, height=36, density=150.0)


class HashEncoder:
    """A deterministic stand-in text encoder: 8-D vectors from a hash of the prompted text."""

    spec = "hash"
    dim = 8

    def __init__(self, prompt: str = "{}") -> None:
        self.prompt = prompt

    def encode(self, texts: list[str]) -> np.ndarray:
        rows = []
        for t in texts:
            h = hashlib.sha256(self.prompt.format(t).encode()).digest()
            rows.append(np.frombuffer(h[:32], np.uint8)[:8].astype(np.float32) - 127.5)
        x = np.array(rows, np.float32).reshape(-1, 8)
        return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.fixture
def hash_encoder(monkeypatch):
    monkeypatch.setattr(prep, "make_encoder", lambda spec, prompt: HashEncoder(prompt))


@pytest.fixture(scope="module")
def studio_table(tmp_path_factory) -> Path:
    """A text-encoder table (real ``table:`` format) holding the studio's label names."""
    names = build_apartment("studio").mesh.label_names
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(len(names), 16)).astype(np.float32)
    path = tmp_path_factory.mktemp("table") / "studio.npz"
    np.savez(path, labels=np.array(names), embeddings=emb)
    return path


def test_prepare_studio_end_to_end(tmp_path, hash_encoder):
    out = tmp_path / "studio.h5"
    seen = []
    summary = prep.prepare_dataset("synthetic:studio", out, replace(TINY, prompt="a {} here"),
                                   on_progress=lambda d, t, s: seen.append((d, t)))
    assert seen == [(i, 5) for i in range(1, 6)]
    assert summary.frames == 5 and (summary.width, summary.height) == (48, 36)
    assert summary.source == "synthetic:studio" and summary.path == out
    with open_dataset(out) as ds:
        assert ds.source == "synthetic:studio" and ds.n_frames == 5
        assert (ds.width, ds.height) == (48, 36)
        assert ds.text_encoder == "hash" and ds.prompt == "a {} here"
        mp = ds.extra["mpcat40_names"]
        assert ds.label_names == [natural_name(n) for n in mp] == summary.labels
        assert all("_" not in n for n in ds.label_names) and len(ds.label_names) >= 20
        assert ds.extra["label_source"] == "mpcat40" and ds.extra["sem_noise"] == 0.1
        np.testing.assert_allclose(ds.label_embeddings, HashEncoder("a {} here").encode(
            ds.label_names), rtol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(ds.label_embeddings, axis=1), 1.0, rtol=1e-5)
        area = build_apartment("studio").mesh.face_areas().sum()
        assert len(ds.gt_points) == pytest.approx(area * 150.0, abs=2)
        assert ds.gt_labels.min() >= 0 and ds.gt_labels.max() < len(ds.label_names)
        assert ds.has_rgb and ds.has_semantic
        for fr in ds.frames():
            # 1.5 m above the floor, which the world frame puts at WORLD_OFFSET's z
            assert is_rigid(fr.pose) and fr.pose[2, 3] == pytest.approx(1.5 + WORLD_OFFSET[2])
            assert fr.depth.shape == (36, 48) and (fr.depth > 0).mean() > 0.99
            assert fr.semantic.min() >= -1 and fr.semantic.max() < len(ds.label_names)
            assert fr.rgb.shape == (36, 48, 3) and fr.rgb.max() > 0


def test_semantic_noise_only_on_edges(tmp_path, hash_encoder):
    clean, noisy = tmp_path / "clean.h5", tmp_path / "noisy.h5"
    edges_only = replace(TINY, sem_segment_noise=0.0, frames=3)
    prep.prepare_dataset("synthetic:studio", clean, replace(edges_only, sem_noise=0.0))
    prep.prepare_dataset("synthetic:studio", noisy, replace(edges_only, sem_noise=0.5))
    with open_dataset(clean) as a, open_dataset(noisy) as b:
        assert b.extra["sem_noise"] == 0.5 and b.extra["sem_segment_noise"] == 0.0
        changed = 0
        for fa, fb in zip(a.frames(), b.frames(), strict=True):
            np.testing.assert_array_equal(fa.depth, fb.depth)
            diff = fa.semantic != fb.semantic
            assert not (diff & ~boundary_mask(fa.semantic, 1)).any()
            changed += int(diff.sum())
        assert changed > 0


def test_table_encoder_and_no_rgb(tmp_path, studio_table):
    out = tmp_path / "t.h5"
    opts = replace(TINY, frames=2, text_encoder=f"table:{studio_table}", with_rgb=False)
    summary = prep.prepare_dataset("synthetic:studio", out, opts)
    with open_dataset(out) as ds:
        assert ds.text_encoder.startswith("table:") and ds.embedding_dim == 16
        assert not ds.has_rgb and ds.n_frames == 2
    assert summary.embedding_dim == 16


class Boom(RuntimeError):
    pass


def _listing(folder: Path) -> list[str]:
    return sorted(os.listdir(folder))


def test_interrupted_prepare_leaves_no_file(tmp_path, monkeypatch, hash_encoder):
    out = tmp_path / "scene.h5"
    real = prep.load_source

    def failing_source(spec, opts):
        src = real(spec, opts)
        frames = src.frames

        def broken():
            for k, fr in enumerate(frames()):
                if k == 2:
                    raise Boom("renderer died")
                yield fr

        return replace(src, frames=broken)

    monkeypatch.setattr(prep, "load_source", failing_source)
    with pytest.raises(Boom):
        prep.prepare_dataset("synthetic:studio", out, TINY)
    assert _listing(tmp_path) == []
    # an existing file under the output name survives an interrupted rewrite untouched
    out.write_bytes(b"old contents")
    with pytest.raises(Boom):
        prep.prepare_dataset("synthetic:studio", out, TINY)
    assert out.read_bytes() == b"old contents" and _listing(tmp_path) == ["scene.h5"]


def test_ctrl_c_during_prepare_leaves_no_file(tmp_path, hash_encoder):
    def interrupt(done, total, stats):
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        prep.prepare_dataset("synthetic:studio", tmp_path / "x.h5", TINY, on_progress=interrupt)
    assert _listing(tmp_path) == []


def test_source_specs():
    def parsed(spec: str) -> tuple[str, str | None]:
        entry, arg = parse_source_spec(spec)
        return entry.name, arg

    assert parsed("synthetic") == ("synthetic", None)
    assert parsed("synthetic:large-house") == ("synthetic", "large-house")
    assert parsed("vlmaps:/data/seq_1") == ("vlmaps", "/data/seq_1")
    assert parsed("mesh:a:b.ply") == ("mesh", "a:b.ply")
    with pytest.raises(LilmapsError, match=r"synthetic\[:NAME\], vlmaps:DIR, scannet:DIR, mesh:PATH"):
        parse_source_spec("habitat:/x")
    with pytest.raises(LilmapsError, match="needs a path"):
        parse_source_spec("scannet")
    with pytest.raises(LilmapsError, match="unknown synthetic scene"):
        prep.load_source("synthetic:castle", TINY)
    with pytest.raises(LilmapsError, match="sem-noise"):
        prep.load_source("synthetic", replace(TINY, sem_noise=1.5))
    with pytest.raises(LilmapsError, match="sem-segment-noise"):
        prep.load_source("synthetic", replace(TINY, sem_segment_noise=-0.1))
    with pytest.raises(LilmapsError, match="frames"):
        prep.load_source("synthetic", replace(TINY, frames=0))


runner = CliRunner()


def test_cli_prepare_writes_a_dataset(tmp_path, studio_table):
    out = tmp_path / "cli.h5"
    res = runner.invoke(app, ["prepare", "synthetic:studio", "-o", str(out), "--frames", "2",
                              "--resolution", "32x24", "--density", "100", "--seed", "3",
                              "--text-encoder", f"table:{studio_table}", "--no-rgb"])
    assert res.exit_code == 0, res.output
    assert "Prepared dataset" in res.output
    with open_dataset(out) as ds:
        assert ds.n_frames == 2 and (ds.width, ds.height) == (32, 24) and not ds.has_rgb
        assert ds.extra["seed"] == 3
        assert "gt_observed" in ds.extra  # synthetic: the GT the frames observe by default
        n_observed = len(ds.gt_labels)
    res = runner.invoke(app, ["prepare", "synthetic:studio", "-o", str(tmp_path / "all.h5"),
                              "--frames", "2", "--resolution", "32x24", "--density", "100",
                              "--seed", "3", "--text-encoder", f"table:{studio_table}",
                              "--no-rgb", "--gt-region", "all"])
    assert res.exit_code == 0, res.output
    with open_dataset(tmp_path / "all.h5") as ds:
        assert "gt_observed" not in ds.extra and len(ds.gt_labels) > 2 * n_observed


@pytest.mark.parametrize("args, message", [
    (["--resolution", "640-480"], "resolution"),
    (["--resolution", "0x10"], "resolution"),
    (["--intrinsics", "1,2,3"], "intrinsics"),
    (["--sem-noise", "2"], "sem-noise"),
    (["--world-offset", "0.01,0.01"], "world-offset"),
    (["--world-offset", "0,0,inf"], "world-offset"),
    (["--world-offset", "2000,0,0"], "world-offset"),
])
def test_cli_bad_input_is_one_line(tmp_path, args, message, monkeypatch):
    monkeypatch.setattr(prep, "make_encoder", lambda spec, prompt: HashEncoder(prompt))
    res = runner.invoke(app, ["prepare", "synthetic", "-o", str(tmp_path / "x.h5"), *args])
    assert res.exit_code == 2
    assert message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "x.h5").exists()


def test_cli_passes_reader_options(tmp_path, monkeypatch):
    captured = {}

    def fake_prepare(source, out, opts, on_progress=None):
        captured.update(source=source, out=out, opts=opts)
        return prep.PrepareSummary(Path(out), source, 1, 8, 6, 10, ["a"], 0.1, "hash", 8, 1.0)

    monkeypatch.setattr(prep, "prepare_dataset", fake_prepare)
    res = runner.invoke(app, ["prepare", "vlmaps:/data/seq", "-o", str(tmp_path / "v.h5"),
                              "--mesh", "/m/house.ply", "--category-mapping", "/m/cm.tsv",
                              "--intrinsics", "540,540,540,360", "--source-option",
                              "semantic_ids=instance", "--source-option", "camera_height=1.2",
                              "--scannet20", "--render", "--hfov", "70", "--prompt", "a {}",
                              "--world-offset", "0.01, -0.02,0.5"])
    assert res.exit_code == 0, res.output
    opts = captured["opts"]
    assert captured["source"] == "vlmaps:/data/seq"
    assert opts.source == VlmapsOptions(mesh="/m/house.ply", category_mapping="/m/cm.tsv",
                                        semantic_ids="instance", camera_height=1.2)
    assert opts.intrinsics == (540.0, 540.0, 540.0, 360.0)
    assert opts.world_offset == (0.01, -0.02, 0.5)
    assert opts.label_set == "scannet20"  # --scannet20 is --label-set scannet20
    assert opts.render and opts.hfov_deg == 70.0 and opts.prompt == "a {}"
    assert (opts.width, opts.height) == (640, 480) and opts.with_rgb
    # a reader flag or option the source does not take is a usage error naming it
    for args, message in [(["--label-names", "/m/n.txt"], "--label-names does not apply to "
                                                          "vlmaps sources"),
                          (["--source-option", "y_up=true"], "unknown option(s) ['y_up']"),
                          (["--source-option", "camera_height=high"], "is not float")]:
        res = runner.invoke(app, ["prepare", "vlmaps:/data/seq", "-o", str(tmp_path / "w.h5"),
                                  *args])
        assert res.exit_code == 2 and message in res.output, res.output
    res = runner.invoke(app, ["prepare", "synthetic", "-o", str(tmp_path / "s.h5"),
                              "--mesh", "/m/house.ply"])
    assert res.exit_code == 2 and "--mesh does not apply to synthetic sources" in res.output


def test_gt_region_observed_keeps_exactly_the_points_some_frame_sees(tmp_path, hash_encoder):
    from lilmaps_cli.datasets.observed import observed_mask, observed_record

    full, observed = tmp_path / "full.h5", tmp_path / "observed.h5"
    prep.prepare_dataset("synthetic:studio", full, TINY)
    summary = prep.prepare_dataset("synthetic:studio", observed,
                                   replace(TINY, gt_region="observed"))
    with open_dataset(full) as a, open_dataset(observed) as b:
        keep = observed_mask(a)  # the same rule, applied afterwards to the full GT
        assert 0 < keep.sum() < len(keep)  # five frames see part of the studio
        np.testing.assert_array_equal(b.gt_points, a.gt_points[keep])
        np.testing.assert_array_equal(b.gt_labels, a.gt_labels[keep])
        assert b.extra["gt_observed"] == observed_record(int(keep.sum()), len(keep), 0.01)
        assert summary.n_gt_points == int(keep.sum())
        np.testing.assert_array_equal(b.poses, a.poses)  # frames untouched
    with pytest.raises(LilmapsError, match="gt-region"):
        prep.prepare_dataset("synthetic:studio", tmp_path / "x.h5",
                             replace(TINY, gt_region="some"))
    assert not (tmp_path / "x.h5").exists()


def test_no_large_plane_of_a_prepared_scene_lies_on_a_voxel_face(tmp_path, hash_encoder):
    """The design frame puts the floor at z = 0 and the ceiling at 2.6 m, multiples of the
    5 cm voxel: there the back-projected points fell on either side of a voxel face by the
    last bit of the depth's rounding, and which cells a map observed (so its coverage)
    depended on the machine. In the dataset's frame (``WORLD_OFFSET``) a nudge of the
    depth points by 0.3 micrometres leaves every observed cell of every level as it is."""
    from lilmaps_cli.baselines.common import point_keys
    from lilmaps_cli.geometry import backproject, share_on_voxel_faces
    from lilmaps_cli.scenes.trajectory import floor_height

    out = tmp_path / "studio.h5"
    prep.prepare_dataset("synthetic:studio", out, replace(TINY, frames=3, density=400.0))
    design = build_apartment("studio").mesh
    with open_dataset(out) as ds:
        assert ds.extra["world_offset"] == pytest.approx(list(WORLD_OFFSET))
        gt = ds.gt_points.astype(np.float64)
        floor = floor_height(design) + WORLD_OFFSET[2]
        assert gt[:, 2].min() == pytest.approx(floor, abs=1e-6)  # the floor, moved
        pts = np.concatenate([backproject(f.depth, ds.intrinsics, f.pose, 1)[0]
                              for f in ds.frames()])
    for cell in (0.05, 0.1, 0.2):
        # points on a voxel face only by chance (uniform: 0.02 % within 5 micrometres of
        # one on an axis; in the design frame 39 % on z)
        assert max(share_on_voxel_faces(gt, cell)) < 1e-3, cell
        gt_keys = point_keys(gt, cell, 3)
        covered = np.isin(gt_keys, point_keys(pts, cell, 3)).mean()
        for axis in range(3):
            for nudge in (3e-7, -3e-7):
                moved = pts.copy()
                moved[:, axis] += np.float32(nudge)
                cov = np.isin(gt_keys, point_keys(moved, cell, 3)).mean()
                assert abs(cov - covered) < 2e-3, (cell, axis, nudge, cov, covered)


def test_world_offset_moves_poses_and_gt_points_and_nothing_else(tmp_path, hash_encoder):
    """--world-offset adds its metres to every pose and GT point (any source: it moves the
    SceneSource); the images are the same. Minus the built-in WORLD_OFFSET it gives back the
    design frame, with the floor on voxel faces, which the dataset caution then names."""
    from lilmaps_cli.geometry import share_on_voxel_faces
    from lilmaps_cli.validate.dataset import voxel_face_caution

    opts = replace(TINY, frames=2)
    here, back = tmp_path / "here.h5", tmp_path / "back.h5"
    prep.prepare_dataset("synthetic:studio", here, opts)
    d = tuple(-float(v) for v in WORLD_OFFSET)
    prep.prepare_dataset("synthetic:studio", back, replace(opts, world_offset=d))
    with open_dataset(here) as a, open_dataset(back) as b:
        np.testing.assert_allclose(b.gt_points.astype(np.float64),
                                   a.gt_points.astype(np.float64) + d, atol=1e-6)
        np.testing.assert_array_equal(b.gt_labels, a.gt_labels)
        np.testing.assert_allclose(b.poses[:, :3, 3], a.poses[:, :3, 3] + d, atol=1e-12)
        np.testing.assert_array_equal(b.poses[:, :3, :3], a.poses[:, :3, :3])
        for fa, fb in zip(a.frames(), b.frames(), strict=True):
            np.testing.assert_array_equal(fb.depth, fa.depth)
            np.testing.assert_array_equal(fb.semantic, fa.semantic)
        assert b.extra["world_offset"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
        rooms_a, rooms_b = a.extra["rooms"], b.extra["rooms"]
        assert rooms_b[0]["lo"] == pytest.approx(np.add(rooms_a[0]["lo"], d[:2]), abs=1e-4)
        assert voxel_face_caution(a.gt_points, here) is None
        assert share_on_voxel_faces(b.gt_points, 0.05)[2] > 0.2  # the floor, on the grid
        caution = voxel_face_caution(b.gt_points, back)
        assert caution is not None and caution.startswith(f"{back}: ")
        on_z = re.search(r" z (\d+\.\d) % of the GT points", caution)  # (a wall on x too)
        assert on_z is not None and float(on_z.group(1)) > 20, caution
        assert "--world-offset 0.0123,0.0123,0.0123" in caution


def test_share_on_voxel_faces_counts_planes_on_the_grid_not_chance():
    from lilmaps_cli.geometry import share_on_voxel_faces

    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 5, (100_000, 3))
    pts[:30_000, 2] = 0.0  # a floor at z = 0
    pts[30_000:40_000, 2] = np.float32(2.6)  # a ceiling: 51.999996 cells in float32
    pts[40_000:50_000, 0] = 1.0 + 4e-6  # a wall within the tolerance of x = 1
    share = share_on_voxel_faces(pts, 0.05)
    assert share[2] == pytest.approx(0.4, abs=1e-3)
    assert share[0] == pytest.approx(0.1, abs=1e-3)  # the wall; chance adds ~2e-4
    assert share[1] < 1e-3  # only chance: 2 x 5e-6 / 0.05
    assert share_on_voxel_faces(pts + 0.0123, 0.05)[2] < 1e-3  # moved off the grid
    assert share_on_voxel_faces(np.zeros((0, 3)), 0.05) == [0.0, 0.0, 0.0]


def test_moved_world_of_any_source():
    """A source without a world offset of its own (a reader's) gets one; zero moves nothing;
    frames are moved as they stream, their images the same objects."""
    from lilmaps_cli.datasets.source import SceneSource, moved_world
    from lilmaps_cli.datasets.store import Frame

    depth = np.ones((2, 3), np.float32)
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    src = SceneSource(spec="mesh:/m.ply", label_names=["floor"],
                      gt_points=np.zeros((4, 3), np.float32), gt_labels=np.zeros(4, np.int32),
                      intrinsics=np.eye(3), width=3, height=2, n_frames=1,
                      frames=lambda: iter([Frame(0, pose, depth)]), extra={"reader": "mesh"})
    assert moved_world(src, (0.0, 0.0, 0.0)) is src
    m = moved_world(src, (0.5, 0.0, -0.25))
    assert m.gt_points.dtype == np.float32
    np.testing.assert_array_equal(m.gt_points, [[0.5, 0.0, -0.25]] * 4)
    assert m.extra == {"reader": "mesh", "world_offset": [0.5, 0.0, -0.25]}
    (frame,) = list(m.frames())
    np.testing.assert_array_equal(frame.pose[:3, 3], [1.5, 2.0, 2.75])
    assert frame.depth is depth and pose[0, 3] == 1.0  # the source's own pose untouched
