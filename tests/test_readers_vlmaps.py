"""VLMaps/Habitat reader: the coordinate conversion, both layouts, labels, and every error.

The geometry test renders depth the way Habitat does, written out plainly here and
independently of the reader: Habitat loads the Matterport3D mesh (z up) rotated to y up,
``(x, y, z) -> (x, z, -y)``; the sensor sits 1.5 m above the agent base along the base's y
axis; a Habitat camera looks along its -z with y up; the depth sensor returns the z-depth.
The reader must bring every back-projected pixel back onto the Matterport3D mesh (< 1 cm).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from fixtures_readers import (
    Rect,
    box_rects,
    distance_to_rects,
    rects_to_mesh,
    write_category_mapping,
    write_house_segmentation_ply,
    write_vlmaps_sequence,
)
from lilmaps_cli.config import PrepareOptions
from lilmaps_cli.datasets.source_options import VlmapsOptions
from lilmaps_cli.datasets.vlmaps import (
    habitat_base_to_camera_poses,
    load_vlmaps_source,
    read_obj2cls,
)
from lilmaps_cli.errors import InputFormatError, LilmapsError
from lilmaps_cli.geometry import backproject, camera_matrix

# raw category index -> (raw name, mpcat40 index)
CATEGORIES = {1: ("wall", 1), 2: ("floor", 2), 3: ("ceiling", 17), 4: ("dining table", 5),
              5: ("tv", 22), 6: ("bed", 11)}
FLOOR_Z = 0.3


def room_rects() -> list[Rect]:
    """A room off the origin (floor at z = 0.3) with a table and a tv on a wall (Matterport)."""
    lo, hi = (-1.0, -3.5, FLOOR_Z), (2.0, -0.5, 2.8)
    sides = ("z0", "z1", "x0", "x1", "y0", "y1")
    rects = []
    for side, cat in zip(sides, (2, 3, 1, 1, 1, 1), strict=True):
        rects += box_rects(lo, hi, cat, skip=tuple(s for s in sides if s != side))
    rects += box_rects((0.2, -2.8, FLOOR_Z), (1.0, -2.0, 1.05), 4, skip=("z0",))
    rects.append(Rect((1.98, -2.5, 1.2), (0.0, 0.8, 0.0), (0.0, 0.0, 0.5), 5))
    return rects


# Habitat agent base poses: (position in Matterport coords, yaw about Habitat y, pitch)
BASES_MP = [((0.0, -1.2, FLOOR_Z), 0.3, 0.0), ((1.3, -1.0, FLOOR_Z), 2.2, 0.0),
            ((-0.4, -3.0, FLOOR_Z), -1.9, 0.0), ((0.5, -1.5, FLOOR_Z), 4.0, 0.15)]


def habitat_pose_rows() -> np.ndarray:
    rows = []
    for (x, y, z), yaw, pitch in BASES_MP:
        p_h = np.array([x, z, -y])  # Habitat loads Matterport (x, y, z) as (x, z, -y)
        q = (Rotation.from_euler("y", yaw) * Rotation.from_euler("x", pitch)).as_quat()  # xyzw
        rows.append([*p_h, *q])
    return np.array(rows)


def habitat_render(rects, pose_rows, width, height, hfov_deg=90.0):
    """Depth (z-depth, metres) and hit face per pixel, as a Habitat camera would see them."""
    verts_m, faces, cats = rects_to_mesh(rects)
    r_hm = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)  # mp3d -> habitat
    mesh_h = trimesh.Trimesh(verts_m @ r_hm.T, faces, process=False)
    f = (width / 2) / np.tan(np.deg2rad(hfov_deg) / 2)
    rows, cols = np.mgrid[0:height, 0:width]
    d_cam = np.stack([(cols.ravel() + 0.5 - width / 2) / f,
                      -(rows.ravel() + 0.5 - height / 2) / f,
                      -np.ones(width * height)], axis=1)  # x right, y up, looking along -z
    depths, hits = [], []
    for row in pose_rows:
        r_base = Rotation.from_quat(row[3:]).as_matrix()
        cam = row[:3] + r_base @ np.array([0.0, 1.5, 0.0])  # sensor 1.5 m up the base's y
        dirs = d_cam @ r_base.T
        loc, ray, tri = mesh_h.ray.intersects_location(np.tile(cam, (len(dirs), 1)), dirs,
                                                       multiple_hits=False)
        depth = np.zeros(width * height, np.float32)
        hit = np.full(width * height, -1)
        depth[ray] = -((loc - cam) @ r_base)[:, 2]  # z-depth along the camera's -z
        hit[ray] = tri
        depths.append(depth.reshape(height, width))
        hits.append(hit.reshape(height, width))
    return depths, hits, (verts_m, faces, cats)


def write_scene(tmp_path: Path, width=96, height=64, layout="master", semantic="class"):
    rects = room_rects()
    rows = habitat_pose_rows()
    depths, hits, (verts, faces, cats) = habitat_render(rects, rows, width, height)
    mp_of_cat = {c: mp for c, (_, mp) in CATEGORIES.items()}
    face_mp = np.array([mp_of_cat[c] for c in cats])
    sems, obj2cls = [], None
    for hit in hits:
        sem = np.where(hit >= 0, face_mp[np.maximum(hit, 0)], 0).astype(np.int32)
        sem[0, :] = 0  # void
        sem[1, :5] = 11  # bed: an mpcat40 class that is not in the mesh
        sems.append(sem)
    if semantic == "instance":
        obj2cls = {100 + mp: (mp, f"obj{mp}") for mp in (0, 1, 2, 5, 11, 17, 22)}
        sems = [(s + 100).astype(np.int32) for s in sems]
    seq = tmp_path / "5LpN3gDmAk7_1"
    write_vlmaps_sequence(seq, depths, rows, semantics=sems, layout=layout, obj2cls=obj2cls)
    mesh = write_house_segmentation_ply(
        tmp_path / "mp3d" / "5LpN3gDmAk7" / "house_segmentations" / "5LpN3gDmAk7.ply",
        verts, faces, cats)
    mapping = write_category_mapping(tmp_path / "mp3d" / "category_mapping.tsv",
                                     [(i, n, mp) for i, (n, mp) in CATEGORIES.items()])
    return seq, mesh, mapping, rects, hits, face_mp


def opts_for(mesh, mapping, **kw) -> PrepareOptions:
    src = VlmapsOptions(mesh=str(mesh), category_mapping=str(mapping), **kw.pop("source", {}))
    return PrepareOptions(density=400.0, source=src, **kw)


@pytest.mark.parametrize("layout,semantic", [("master", "class"), ("demo", "instance")])
def test_habitat_render_lands_on_mesh_within_1cm(tmp_path, layout, semantic):
    seq, mesh, mapping, rects, hits, face_mp = write_scene(tmp_path, layout=layout,
                                                           semantic=semantic)
    src = load_vlmaps_source(seq, opts_for(mesh, mapping))
    assert src.label_names == ["wall", "floor", "table", "ceiling", "tv monitor"]
    assert (src.width, src.height, src.n_frames) == (96, 64, 4)
    np.testing.assert_allclose(src.intrinsics, [[48, 0, 48], [0, 48, 32], [0, 0, 1]])
    # GT points lie on the mesh as given (the Matterport frame is the world frame)
    gt_dist, _ = distance_to_rects(src.gt_points, rects)
    assert gt_dist.max() < 1e-4 and len(src.gt_points) > 1000
    frames = list(src.frames())
    assert len(frames) == 4
    mp_to_name = {1: "wall", 2: "floor", 5: "table", 17: "ceiling", 22: "tv monitor"}
    n_checked = 0
    for k, fr in enumerate(frames):
        assert fr.pose.dtype == np.float64 and fr.pose.shape == (4, 4)
        pts, r, c = backproject(fr.depth, src.intrinsics, fr.pose)
        dist, _ = distance_to_rects(pts, rects)
        assert dist.max() < 0.01, f"frame {k}: {dist.max():.4f} m off the mesh"
        n_checked += len(pts)
        # camera 1.5 m above the floor for the upright bases, z up
        if BASES_MP[k][2] == 0.0:
            assert fr.pose[2, 3] == pytest.approx(FLOOR_Z + 1.5)
            assert abs(fr.pose[2, 2]) < 1e-9  # optical axis horizontal
        # semantic: indices into label_names; void and mesh-absent classes -> -1
        hit = hits[k]
        expected = np.full(hit.shape, -1)
        ok = hit >= 0
        expected[ok] = [src.label_names.index(mp_to_name[m]) for m in face_mp[hit[ok]]]
        expected[0, :] = -1
        expected[1, :5] = -1
        np.testing.assert_array_equal(fr.semantic, expected)
        assert fr.rgb.shape == (64, 96, 3) and fr.rgb.dtype == np.uint8
    assert n_checked > 4 * 96 * 64 * 0.9


def test_camera_pose_convention_by_hand():
    # Identity base at the Habitat origin: camera 1.5 m up (z in our world), looking along
    # Habitat -z = our +y; OpenCV x right = our +x, y down = our -z.
    pose = habitat_base_to_camera_poses(np.eye(4)[None])[0]
    np.testing.assert_allclose(pose[:3, 3], [0, 0, 1.5])
    np.testing.assert_allclose(pose[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    # a base turned 90 deg left (about Habitat +y) looks along Habitat -x = our -x
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("y", np.pi / 2).as_matrix()
    pose = habitat_base_to_camera_poses(turn[None])[0]
    np.testing.assert_allclose(pose[:3, 2], [-1, 0, 0], atol=1e-12)


def test_default_intrinsics_and_overrides():
    np.testing.assert_allclose(camera_matrix(1080, 720),
                               [[540, 0, 540], [0, 540, 360], [0, 0, 1]])
    np.testing.assert_allclose(camera_matrix(640, 480)[0, 0], 320)
    k = camera_matrix(640, 480, hfov_deg=60.0)
    assert k[0, 0] == pytest.approx(320 / np.tan(np.deg2rad(30)))
    k = camera_matrix(640, 480, intrinsics=(500, 510, 320.5, 240))
    np.testing.assert_allclose(k, [[500, 0, 320.5], [0, 510, 240], [0, 0, 1]])
    for bad in [(0, 510, 320, 240), (500, 510, 320)]:
        with pytest.raises(LilmapsError, match="intrinsics must be fx,fy,cx,cy"):
            camera_matrix(640, 480, intrinsics=bad)
    with pytest.raises(LilmapsError, match="--hfov must be within 1..179"):
        camera_matrix(640, 480, hfov_deg=180.0)


def test_obj2cls_format(tmp_path):
    p = tmp_path / "obj2cls_dict.txt"
    p.write_text("1: 1, wall\n17: 22, tv_monitor\n\n203: 39, objects\n")
    assert read_obj2cls(p) == {1: (1, "wall"), 17: (22, "tv_monitor"), 203: (39, "objects")}
    p.write_text("1 wall\n")
    with pytest.raises(InputFormatError, match="instance_id"):
        read_obj2cls(p)


def test_frames_option_and_lazy_frames(tmp_path):
    seq, mesh, mapping, *_ = write_scene(tmp_path, width=32, height=24)
    src = load_vlmaps_source(seq, opts_for(mesh, mapping, frames=2))
    assert src.n_frames == 2
    it = src.frames()
    assert not isinstance(it, list)
    assert [f.index for f in it] == [0, 1]
    assert src.extra["layout"] == "master" and src.extra["scene"] == "5LpN3gDmAk7"


def test_mesh_found_next_to_the_sequence(tmp_path):
    seq, mesh, mapping, *_ = write_scene(tmp_path, width=32, height=24)
    (seq / "house_segmentations").mkdir()
    (seq / "house_segmentations" / "5LpN3gDmAk7.ply").write_bytes(mesh.read_bytes())
    (seq / "category_mapping.tsv").write_bytes(mapping.read_bytes())
    src = load_vlmaps_source(seq, PrepareOptions(density=100.0))
    assert src.extra["mesh"].endswith("house_segmentations/5LpN3gDmAk7.ply")


# -- bad input: every error names the file, the frame and the field ------------------------

def _break(kind: str, seq: Path, mesh: Path, mapping: Path) -> tuple[Path | str, int | None, str]:
    """Damage the fixture; return (the path the error must name, frame, field)."""
    if kind == "missing depth folder":
        for p in (seq / "depth").iterdir():
            p.unlink()
        (seq / "depth").rmdir()
        return seq / "depth", None, "depth"
    if kind == "missing rgb folder":
        for p in (seq / "rgb").iterdir():
            p.unlink()
        (seq / "rgb").rmdir()
        return seq / "rgb", None, "rgb"
    if kind == "rgb count differs":
        (seq / "rgb" / "000003.png").unlink()
        return seq / "rgb", 3, "rgb"  # the missing frame is named
    if kind == "semantic count differs":
        (seq / "semantic" / "000002.npy").unlink()
        return seq / "semantic", 2, "semantic"
    if kind == "poses count differs":
        lines = (seq / "poses.txt").read_text().splitlines()
        (seq / "poses.txt").write_text("\n".join(lines[:3]))
        return seq / "poses.txt", None, "poses"
    if kind == "nan depth":
        d = np.load(seq / "depth" / "000002.npy")
        d[5, 7] = np.nan
        np.save(seq / "depth" / "000002.npy", d)
        return seq / "depth" / "000002.npy", 2, "depth"
    if kind == "negative depth":
        d = np.load(seq / "depth" / "000001.npy")
        d[3, 3] = -0.5
        np.save(seq / "depth" / "000001.npy", d)
        return seq / "depth" / "000001.npy", 1, "depth"
    if kind == "non-rigid pose":
        lines = (seq / "poses.txt").read_text().splitlines()
        vals = lines[2].split("\t")
        vals[3:7] = ["0.0", "0.5", "0.0", "0.5"]  # |q| = 0.707
        lines[2] = "\t".join(vals)
        (seq / "poses.txt").write_text("\n".join(lines))
        return seq / "poses.txt", 2, "pose"
    if kind == "nan pose":
        lines = (seq / "poses.txt").read_text().splitlines()
        lines[1] = lines[1].replace(lines[1].split("\t")[0], "nan", 1)
        (seq / "poses.txt").write_text("\n".join(lines))
        return seq / "poses.txt", 1, "pose"
    if kind == "unknown semantic id":
        s = np.load(seq / "semantic" / "000003.npy")
        s[4, 4] = 57
        np.save(seq / "semantic" / "000003.npy", s)
        return seq / "semantic" / "000003.npy", 3, "semantic"
    if kind == "image size differs":
        cv2.imwrite(str(seq / "rgb" / "000001.png"), np.zeros((20, 20, 3), np.uint8))
        return seq / "rgb" / "000001.png", 1, "rgb"
    if kind == "empty mesh":
        write_house_segmentation_ply(mesh, np.zeros((3, 3)), np.zeros((0, 3), int),
                                     np.zeros(0, int))
        return mesh, None, "face"
    if kind == "unknown mesh category":
        text = mapping.read_text().splitlines()
        mapping.write_text("\n".join(line for line in text if not line.startswith("4\t")))
        return mesh, None, "face.category_id"
    if kind == "mapping without mpcat40index":
        text = mapping.read_text().replace("mpcat40index", "mpcat_idx")
        mapping.write_text(text)
        return mapping, None, "mpcat40index"
    if kind == "no poses":
        (seq / "poses.txt").unlink()
        return seq, None, "poses"
    raise AssertionError(kind)


ERRORS = ["missing depth folder", "missing rgb folder", "rgb count differs",
          "semantic count differs", "poses count differs", "nan depth", "negative depth",
          "non-rigid pose", "nan pose", "unknown semantic id", "image size differs",
          "empty mesh", "unknown mesh category", "mapping without mpcat40index", "no poses"]


@pytest.mark.parametrize("kind", ERRORS)
def test_bad_input_names_file_frame_field(tmp_path, kind):
    seq, mesh, mapping, *_ = write_scene(tmp_path, width=24, height=16)
    where, frame, field = _break(kind, seq, mesh, mapping)
    with pytest.raises(InputFormatError) as info:
        src = load_vlmaps_source(seq, opts_for(mesh, mapping))
        for _ in src.frames():
            pass
    err = info.value
    assert Path(err.path) == Path(where), str(err)
    assert err.frame == frame, str(err)
    assert err.field == field, str(err)
    assert str(where) in str(err)


def test_demo_layout_unknown_instance_and_missing_pose(tmp_path):
    seq, mesh, mapping, *_ = write_scene(tmp_path, width=24, height=16, layout="demo",
                                         semantic="instance")
    s = np.load(seq / "semantic" / "5LpN3gDmAk7_1.npy")
    s[2, 2] = 999
    np.save(seq / "semantic" / "5LpN3gDmAk7_1.npy", s)
    src = load_vlmaps_source(seq, opts_for(mesh, mapping))
    with pytest.raises(InputFormatError, match="obj2cls") as info:
        list(src.frames())
    assert info.value.frame == 1 and info.value.field == "semantic"
    (seq / "pose" / "5LpN3gDmAk7_2.txt").unlink()
    with pytest.raises(InputFormatError) as info:
        load_vlmaps_source(seq, opts_for(mesh, mapping))
    assert info.value.field == "pose" and info.value.frame == 2
    assert info.value.message == "pose/5LpN3gDmAk7_2.txt missing (depth/ has 5LpN3gDmAk7_2.npy)"


def test_missing_mesh_is_a_clear_error(tmp_path):
    seq, *_ = write_scene(tmp_path, width=24, height=16)
    with pytest.raises(InputFormatError, match="--mesh") as info:
        load_vlmaps_source(seq, PrepareOptions())
    assert info.value.field == "mesh"


def test_master_layout_ignores_obj2cls_unless_asked(tmp_path):
    seq, mesh, mapping, *_ = write_scene(tmp_path, width=24, height=16)
    (seq / "obj2cls_dict.txt").write_text("1: 5, table\n")  # would remap walls to tables
    src = load_vlmaps_source(seq, opts_for(mesh, mapping))
    assert src.extra["semantic_ids"] == "class"
    with pytest.raises(InputFormatError, match="obj2cls"):
        list(load_vlmaps_source(seq, opts_for(mesh, mapping,
                                              source={"semantic_ids": "instance"})).frames())


def test_habitat_script_fails_clearly_without_habitat(tmp_path, capsys):
    import importlib.util

    if importlib.util.find_spec("habitat_sim") is not None:
        pytest.skip("habitat-sim is installed here")
    script = Path(__file__).resolve().parents[1] / "data_prep" / "render_habitat_vlmaps.py"
    spec = importlib.util.spec_from_file_location("render_habitat_vlmaps", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--scene", "x.glb", "--out", str(tmp_path / "o")]) == 2
    assert "habitat-sim" in capsys.readouterr().err
    # the trajectory helpers follow Habitat's conventions (forward = -z, yaw about +y)
    assert mod.heading(np.array([0.0, 0.0, -1.0])) == pytest.approx(0.0)
    q = mod.yaw_quaternion(mod.heading(np.array([1.0, 0.0, 0.0])))
    fwd = Rotation.from_quat(q).apply([0.0, 0.0, -1.0])
    np.testing.assert_allclose(fwd, [1.0, 0.0, 0.0], atol=1e-12)


def test_prepare_streams_a_vlmaps_sequence_into_the_store(tmp_path, monkeypatch):
    from lilmaps_cli.datasets import prepare
    from lilmaps_cli.datasets.store import open_dataset

    class Encoder:
        spec, dim, prompt = "fake", 4, "{}"

        def encode(self, texts):
            e = np.eye(4, dtype=np.float32)[[len(t) % 4 for t in texts]] + 0.1
            return e / np.linalg.norm(e, axis=1, keepdims=True)

    monkeypatch.setattr(prepare, "make_encoder", lambda spec, prompt: Encoder())
    seq, mesh, mapping, rects, *_ = write_scene(tmp_path, width=32, height=24)
    out = tmp_path / "scene.h5"
    summary = prepare.prepare_dataset(f"vlmaps:{seq}", out, opts_for(mesh, mapping))
    assert summary.frames == 4 and summary.labels[-1] == "tv monitor"
    with open_dataset(out) as ds:
        assert ds.n_frames == 4 and ds.has_semantic and ds.has_rgb
        assert ds.extra["reader"] == "vlmaps" and ds.extra["layout"] == "master"
        fr = ds.frame(2)
        pts, *_ = backproject(fr.depth, ds.intrinsics, fr.pose)
        assert distance_to_rects(pts, rects)[0].max() < 0.01
