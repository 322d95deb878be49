"""Generic labelled meshes (``mesh:PATH``), the PLY module (plyfile) and the label-names formats."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from fixtures_readers import (
    box_rects,
    rects_to_mesh,
    write_category_mapping,
    write_house_segmentation_ply,
)
from lilmaps_cli.config import PrepareOptions
from lilmaps_cli.datasets.matterport import load_house_segmentation, read_category_mapping
from lilmaps_cli.datasets.meshsource import (
    load_labelled_mesh_file,
    load_mesh_source,
    read_label_names,
)
from lilmaps_cli.datasets.source_options import MeshOptions
from lilmaps_cli.errors import InputFormatError
from lilmaps_cli.plyio import read_ply, write_ply

TRI = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])


# -- PLY reader ----------------------------------------------------------------------------

@pytest.mark.parametrize("binary", [True, False])
def test_ply_keeps_face_and_vertex_properties(tmp_path, binary):
    p = tmp_path / "m.ply"
    write_ply(p, TRI, np.array([[0, 1, 2], [1, 3, 2]]),
              vertex_properties={"label": np.array([3, 3, 4, 4], np.uint16)},
              face_properties={"category_id": np.array([7, -1], np.int32),
                               "score": np.array([0.5, 0.25], np.float32)},
              binary=binary, comments=("test",))
    m = read_ply(p)
    assert m.format == ("binary_little_endian" if binary else "ascii")
    np.testing.assert_allclose(m.vertices, TRI)
    assert m.faces.tolist() == [[0, 1, 2], [1, 3, 2]]
    assert m.face_properties["category_id"].tolist() == [7, -1]
    assert m.face_properties["score"].tolist() == [0.5, 0.25]
    assert m.vertex_properties["label"].tolist() == [3, 3, 4, 4]
    assert m.vertex_properties["label"].dtype == np.uint16


def test_ply_big_endian_quads_and_mixed_polygons(tmp_path):
    head = ("ply\nformat binary_big_endian 1.0\nelement vertex 5\nproperty double x\n"
            "property double y\nproperty double z\nelement face 2\n"
            "property list uchar int vertex_indices\nproperty short label\nend_header\n")
    v = np.arange(15, dtype=">f8").tobytes()
    quad = np.array([4], ">u1").tobytes() + np.array([0, 1, 2, 3], ">i4").tobytes() + \
        np.array([9], ">i2").tobytes()
    tri = np.array([3], ">u1").tobytes() + np.array([1, 2, 4], ">i4").tobytes() + \
        np.array([-2], ">i2").tobytes()
    p = tmp_path / "be.ply"
    p.write_bytes(head.encode() + v + quad + tri)
    m = read_ply(p)
    np.testing.assert_allclose(m.vertices, np.arange(15).reshape(5, 3))
    # the quad is fan-triangulated, its property repeated; mixed lengths are read record by
    # record (they cannot be memory-mapped)
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 2, 4]]
    assert m.face_properties["label"].tolist() == [9, 9, -2]
    # quads alone
    head2 = head.replace("element face 2", "element face 1")
    p.write_bytes(head2.encode() + v + quad)
    assert read_ply(p).faces.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_ply_mixed_polygons_and_other_elements_are_kept(tmp_path):
    p = tmp_path / "poly.ply"
    p.write_text("ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 5\n"
                 "property float x\nproperty float y\nproperty float z\nelement face 3\n"
                 "property list uchar int vertex_indices\nproperty uchar part\n"
                 "element edge 1\nproperty int vertex1\nproperty int vertex2\n"
                 "property list uchar float weights\nend_header\n"
                 + "".join(f"{i} 0 0\n" for i in range(5))
                 + "5 0 1 2 3 4 7\n3 0 2 4 8\n4 1 2 3 4 9\n0 4 2 0.5 0.25\n")
    m = read_ply(p)
    # fans: (first, k, k + 1) per polygon, the face property repeated per triangle
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 2, 4], [1, 2, 3],
                                [1, 3, 4]]
    assert m.face_properties["part"].tolist() == [7, 7, 7, 8, 9, 9]
    edge = m.elements["edge"]
    assert (int(edge["vertex1"][0]), int(edge["vertex2"][0])) == (0, 4)
    assert edge["weights"][0].tolist() == [0.5, 0.25]
    assert m.comments == ["made by hand"] and m.format == "ascii"


@pytest.mark.parametrize("content,field,match", [
    (b"hello", "header", "magic"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n", "header",
     "end_header"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
     b"property float y\nproperty float z\nend_header\n" + b"\0" * 20, "vertex", "ends inside"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
     b"0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", "face.vertex_indices", "out of range"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n", "header",
     "line 4"),
])
def test_ply_errors(tmp_path, content, field, match):
    p = tmp_path / "bad.ply"
    p.write_bytes(content)
    with pytest.raises(InputFormatError, match=match) as info:
        read_ply(p)
    assert info.value.field == field and Path(info.value.path) == p


def test_house_segmentation_schema_is_read(tmp_path):
    verts, faces, cats = rects_to_mesh(box_rects((0, 0, 0), (2, 2, 2), 1))
    cats[:8] = 2
    cats[8:10] = -1
    cats[10:12] = 0
    ply = write_house_segmentation_ply(tmp_path / "h.ply", verts, faces, cats)
    raw = read_ply(ply)
    assert list(raw.face_properties) == ["material_id", "segment_id", "category_id"]
    assert list(raw.vertex_properties) == ["x", "y", "z", "nx", "ny", "nz", "tx", "ty", "red",
                                           "green", "blue"]
    mapping = write_category_mapping(tmp_path / "category_mapping.tsv",
                                     [(1, "wall", 1), (2, "floor", 2), (3, "stack of chairs", 3)])
    header = mapping.read_text().splitlines()[0].split("\t")
    assert header[0] == "index" and header[-2:] == ["mpcat40index", "mpcat40"]
    assert read_category_mapping(mapping).tolist() == [-1, 1, 2, 3]
    gt = load_house_segmentation(ply, mapping)
    assert gt.mesh.label_names == ["wall", "floor"]
    assert gt.mesh.face_labels[:8].tolist() == [1] * 8  # floor
    assert gt.mesh.face_labels[8:12].tolist() == [-1] * 4  # -1 and 0: unlabelled
    assert gt.mpcat40_to_label[[0, 1, 2, 3, 41]].tolist() == [-1, 0, 1, -1, -1]
    assert gt.mesh.face_colors is not None and gt.mesh.face_colors.dtype == np.uint8


# -- names files ---------------------------------------------------------------------------

@pytest.mark.parametrize("text,expected", [
    ("void\nwall\nfloor\ntv_monitor\n\n", {0: "void", 1: "wall", 2: "floor", 3: "tv monitor"}),
    ("# comment\n0 unlabeled\n1 wall\n5 dining table\n", {0: "unlabeled", 1: "wall",
                                                          5: "dining table"}),
    ("id\tname\tcolor\n1\twall\t#fff\n# c\n7\tkitchen_cabinet\t#000\n", {1: "wall",
                                                                       7: "kitchen cabinet"}),
    ("index\traw_category\n2\tbed\n", {2: "bed"}),
])
def test_label_names_formats(tmp_path, text, expected):
    p = tmp_path / "names.txt"
    p.write_text(text)
    assert read_label_names(p) == expected


# -- mesh sources --------------------------------------------------------------------------

def _room(tmp_path, prop="label", where="face", y_up=False):
    verts, faces, cats = rects_to_mesh(box_rects((0, 0, 0), (4, 3, 2.5), 1))
    cats[:8] = 2  # floor
    cats[8:16] = 0  # ceiling: "unlabeled" in the names file
    if y_up:
        verts = verts @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]).T  # z-up -> y-up
    p = tmp_path / "room.ply"
    if where == "face":
        write_ply(p, verts, faces, face_properties={prop: cats.astype(np.int32)})
    else:
        vlab = np.repeat(cats[::8], 9).astype(np.int32)
        write_ply(p, verts, faces, vertex_properties={prop: vlab})
    names = tmp_path / "names.txt"
    names.write_text("unlabeled\nwall\nfloor\n")
    return p, names


@pytest.mark.parametrize("prop,where", [("label", "face"), ("category_id", "face"),
                                        ("semantic", "vertex"), ("my_ids", "face")])
def test_mesh_source_labels_and_frames(tmp_path, prop, where):
    p, names = _room(tmp_path, prop, where)
    mo = MeshOptions(label_names=str(names), label_property="my_ids" if prop == "my_ids" else None)
    opts = PrepareOptions(frames=3, width=32, height=24, density=100.0, source=mo)
    src = load_mesh_source(p, opts)
    assert src.label_names == ["wall", "floor"]
    assert src.n_frames == 3 and (src.width, src.height) == (32, 24)
    assert set(np.unique(src.gt_labels).tolist()) == {-1, 0, 1}
    frames = list(src.frames())
    assert len(frames) == 3
    for fr in frames:
        assert fr.depth.shape == (24, 32) and fr.depth.dtype == np.float32
        assert fr.semantic.min() >= -1 and fr.semantic.max() <= 1
        assert (fr.depth > 0).mean() > 0.9  # inside a closed room


def test_y_up_mesh_is_rotated_to_z_up(tmp_path):
    p, names = _room(tmp_path, y_up=True)
    mesh = load_labelled_mesh_file(p, PrepareOptions(source=MeshOptions(label_names=str(names),
                                                                        y_up=True)))
    np.testing.assert_allclose(mesh.bounds(), [[0, 0, 0], [4, 3, 2.5]], atol=1e-6)
    floor = mesh.vertices[mesh.faces[mesh.face_labels == 1]]
    assert np.allclose(floor[..., 2], 0.0, atol=1e-6)


def test_glb_scene_parts_are_labels(tmp_path):
    chair = trimesh.creation.box((0.5, 0.5, 0.9))
    table = trimesh.creation.box((1.2, 0.8, 0.75))
    table.apply_translation((2.0, 0, 0))
    scene = trimesh.Scene()
    scene.add_geometry(chair, geom_name="office_chair")
    scene.add_geometry(table, geom_name="table")
    p = tmp_path / "parts.glb"
    scene.export(p)
    mesh = load_labelled_mesh_file(p, PrepareOptions())
    assert mesh.label_names == ["office chair", "table"]
    assert (mesh.face_labels == 0).sum() == 12 and (mesh.face_labels == 1).sum() == 12
    centre = mesh.vertices[mesh.faces[mesh.face_labels == 1]].reshape(-1, 3).mean(0)
    assert abs(centre[0] - 2.0) < 1e-6


def _mesh_error(kind: str, tmp_path: Path):
    p, names = _room(tmp_path)
    extra = MeshOptions(label_names=str(names))
    if kind == "unknown label id":
        names.write_text("unlabeled\nwall\n")  # floor (2) not named
        return p, extra, p, "face.label"
    if kind == "empty mesh":
        write_ply(p, TRI, np.zeros((0, 3), int), face_properties={"label": np.zeros(0, np.int32)})
        return p, extra, p, "face"
    if kind == "no names file":
        return p, MeshOptions(), p, "label_names"
    if kind == "missing names file":
        return p, MeshOptions(label_names=str(tmp_path / "nope.txt")), tmp_path / "nope.txt", \
            "label_names"
    if kind == "no label property":
        write_ply(p, TRI, np.array([[0, 1, 2]]))
        return p, extra, p, "label_property"
    if kind == "float labels":
        write_ply(p, TRI, np.array([[0, 1, 2]]),
                  face_properties={"label": np.array([1.5], np.float32)})
        return p, extra, p, "face.label"
    if kind == "nothing labelled":
        names.write_text("unlabeled\nvoid\nunknown\n")
        return p, extra, p, "face.label"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["unknown label id", "empty mesh", "no names file",
                                  "missing names file", "no label property", "float labels",
                                  "nothing labelled"])
def test_mesh_errors_name_file_and_field(tmp_path, kind):
    p, extra, where, field = _mesh_error(kind, tmp_path)
    with pytest.raises(InputFormatError) as info:
        load_mesh_source(p, PrepareOptions(frames=1, width=16, height=12, source=extra))
    assert Path(info.value.path) == where, str(info.value)
    assert info.value.field == field, str(info.value)


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_ply_reads_what_trimesh_writes(tmp_path, encoding):
    box = trimesh.creation.box((1.0, 2.0, 3.0))
    box.visual.face_colors = np.tile([10, 20, 30, 255], (len(box.faces), 1))
    p = tmp_path / "box.ply"
    p.write_bytes(box.export(file_type="ply", encoding=encoding))
    m = read_ply(p)
    np.testing.assert_allclose(m.vertices, box.vertices, atol=1e-6)
    np.testing.assert_array_equal(m.faces, box.faces)
    assert m.face_properties["red"].tolist() == [10] * 12


def test_a_cad_room_on_the_grid_is_cautioned_and_moved_off_it(tmp_path):
    """The user story of a CAD mesh: the room's floor, walls and ceiling lie on whole
    metres, so `info` and `map` caution that its coverage follows rounding; prepared again
    with --world-offset, the same room is off the grid and nothing is cautioned."""
    from typer.testing import CliRunner

    from lilmaps_cli.cli import app

    p, names = _room(tmp_path)
    table = tmp_path / "labels.npz"
    np.savez(table, labels=np.array(["wall", "floor"]),
             embeddings=np.eye(2, 8, dtype=np.float32))
    run = CliRunner().invoke
    outputs = {}
    for name, extra in (("cad", []), ("moved", ["--world-offset", "0.0123,0.0123,0.0123"])):
        ds = tmp_path / f"{name}.h5"
        r = run(app, ["prepare", f"mesh:{p}", "--label-names", str(names), "-o", str(ds),
                      "--frames", "2", "--resolution", "32x24", "--density", "100",
                      "--text-encoder", f"table:{table}", *extra])
        assert r.exit_code == 0, r.output
        info = run(app, ["info", str(ds)])
        mapped = run(app, ["map", str(ds), "-o", str(tmp_path / f"{name}_map.h5"), "--input",
                           "sem", "--map-iters", "2", "--decoder-iters", "2"])
        assert info.exit_code == 0 and mapped.exit_code == 0, mapped.output
        outputs[name] = [" ".join(o.output.split()) for o in (info, mapped)]
    for text in outputs["cad"]:
        assert "caution:" in text and "--world-offset 0.0123,0.0123,0.0123" in text
    assert "of the GT points lie on 5 cm voxel faces" in outputs["cad"][0]
    assert ", frame 0: " in outputs["cad"][1]
    for text in outputs["moved"]:
        assert "caution:" not in text
