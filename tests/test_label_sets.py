"""Label sets (``prepare --label-set``): the built-in mappings, TSV files, and prepare end to end
with the real readers and the built-in CLIP tables, offline.

Expectations are written out by hand from the public sources the mapping files cite:
OpenScene's Matterport3D preprocessing keeps nyu40 ids 1-12, 14, 16, 22, 24, 28, 33, 34, 36,
39 (39 = "other", 22 = ceiling); the ScanNet benchmark keeps the same ids without 22.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from typer.testing import CliRunner

from lilmaps_cli.cli import app
from lilmaps_cli.config import PrepareOptions
from lilmaps_cli.datasets.label_sets import (
    BUILTIN_LABEL_SETS,
    apply_label_set,
    label_key,
    load_label_set,
    read_label_set_tsv,
)
from lilmaps_cli.datasets.nyu40 import NYU40_NAMES
from lilmaps_cli.datasets.source import SceneSource
from lilmaps_cli.datasets.store import Frame, open_dataset
from lilmaps_cli.encoders.text import make_text_encoder
from lilmaps_cli.errors import InputFormatError, LilmapsError
from lilmaps_cli.labels import MPCAT40, natural_name

runner = CliRunner()

MATTERPORT21 = ["wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window",
                "bookshelf", "picture", "counter", "desk", "curtain", "refrigerator",
                "shower curtain", "toilet", "sink", "bathtub", "other", "ceiling"]
# OpenScene's MATTERPORT_CLASS_REMAP, written out: nyu40 id -> class
OPENSCENE_NYU40 = {1: "wall", 2: "floor", 3: "cabinet", 4: "bed", 5: "chair", 6: "sofa",
                   7: "table", 8: "door", 9: "window", 10: "bookshelf", 11: "picture",
                   12: "counter", 14: "desk", 16: "curtain", 22: "ceiling", 24: "refrigerator",
                   28: "shower curtain", 33: "toilet", 34: "sink", 36: "bathtub", 39: "other"}
# mpcat40 -> matterport21 (two thirds of the class's raw categories, through their nyu40id)
MPCAT40_TO_MP21 = {"wall": "wall", "floor": "floor", "chair": "chair", "door": "door",
                   "table": "table", "picture": "picture", "cabinet": "cabinet",
                   "window": "window", "sofa": "sofa", "bed": "bed", "curtain": "curtain",
                   "sink": "sink", "ceiling": "ceiling", "toilet": "toilet",
                   "bathtub": "bathtub", "counter": "counter", "gym_equipment": "other",
                   "seating": "other", "furniture": "other"}


# -- the built-in sets ---------------------------------------------------------------------

def test_builtin_classes_are_the_clip_tables_labels():
    assert list(load_label_set("matterport21").classes) == MATTERPORT21
    assert list(load_label_set("scannet20").classes) == MATTERPORT21[:20]
    for name, table in (("matterport21", "matterport21-vitb32"),
                        ("scannet20", "scannet20-vitl14-336")):
        assert list(load_label_set(name).classes) == make_text_encoder(f"clip:{table}").labels
    assert set(BUILTIN_LABEL_SETS) == {"matterport21", "scannet20", "mpcat40", "nyu40"}


def test_nyu40_ids_map_as_openscene_and_the_scannet_benchmark():
    mp21, sc20 = load_label_set("matterport21"), load_label_set("scannet20")
    for i, name in NYU40_NAMES.items():
        assert mp21.target(name) == OPENSCENE_NYU40.get(i), (i, name)
        assert sc20.target(name) == (OPENSCENE_NYU40.get(i) if i != 22 else None), (i, name)
    # ScanNet's raw spellings
    assert mp21.target("otherfurniture") == sc20.target("otherfurniture") == "other"
    assert mp21.target("nightstand") is None and mp21.target("Shower_Curtain") == "shower curtain"


def test_every_mpcat40_class_is_mapped():
    mp21, sc20 = load_label_set("matterport21"), load_label_set("scannet20")
    for name in MPCAT40:
        assert mp21.target(name) == MPCAT40_TO_MP21.get(name), name
        want = MPCAT40_TO_MP21.get(name)
        assert sc20.target(name) == (None if want == "ceiling" else want), name
    names = [natural_name(n) for n in MPCAT40[1:41]]
    classes, lut = mp21.map_names(names)
    # what mpcat40 cannot reach: bookshelf, desk, refrigerator, shower curtain
    assert set(MATTERPORT21) - set(classes) == {"bookshelf", "desk", "refrigerator",
                                                "shower curtain"}
    assert classes == [c for c in MATTERPORT21 if c in set(MPCAT40_TO_MP21.values())]
    assert lut[names.index("tv monitor")] == -1
    assert classes[lut[names.index("seating")]] == "other"


def test_identity_sets_and_unknown_categories():
    classes, lut = load_label_set("mpcat40").map_names(["tv_monitor", "chest of drawers"])
    assert classes == ["chest of drawers", "tv monitor"] and lut.tolist() == [1, 0]
    classes, lut = load_label_set("nyu40").map_names(["otherfurniture", "wall"])
    assert classes == ["wall", "other furniture"] and lut.tolist() == [1, 0]
    with pytest.raises(LilmapsError, match=r"does not list the source's categories "
                                           r"\['cushion', 'armchair'\]"):
        load_label_set("nyu40").map_names(["wall", "cushion", "armchair"])
    with pytest.raises(LilmapsError, match="unknown label set 'matterport20'.*matterport21"):
        load_label_set("matterport20")
    assert label_key(" TV_monitor") == label_key("tv-monitor") == label_key("tvmonitor")


# -- TSV files -----------------------------------------------------------------------------

def test_tsv_label_set(tmp_path):
    path = tmp_path / "mine.tsv"
    path.write_text("# my mapping\nsource_name\ttarget_name\n\nCushion\tpillow\n"
                    "tv_monitor\tmonitor\nbed\t\nchair\tchair\nstool\tchair\nvoid\tunlabelled\n"
                    "tv monitor\tmonitor\n", encoding="utf-8")
    ls = load_label_set(str(path))
    assert ls.classes == ("pillow", "monitor", "chair") and ls.path == path.resolve()
    assert ls.name == str(path.resolve())
    classes, lut = ls.map_names(["stool", "bed", "cushion", "tv monitor", "void"])
    assert classes == ["pillow", "monitor", "chair"] and lut.tolist() == [2, -1, 0, 1, -1]


@pytest.mark.parametrize("text, match", [
    ("wall wall\n", "line 1: expected source_name<TAB>target_name"),
    ("wall\twall\nfloor\n", "line 2: expected source_name<TAB>target_name"),
    ("a\tb\tc\n", "line 1: expected"),
    ("wall\twall\nWall\tfloor\n", r"line 2: 'Wall' is mapped twice \('wall' -> wall, now -> floor\)"),
    ("wall\t\nfloor\t\n", "maps nothing onto a class"),
    ("\tb\n", "line 1: empty source name"),
])
def test_tsv_errors_name_the_line(tmp_path, text, match):
    path = tmp_path / "bad.tsv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InputFormatError, match=match) as err:
        read_label_set_tsv(path)
    assert str(path) in str(err.value)


def test_tsv_missing_file(tmp_path):
    with pytest.raises(InputFormatError, match="no such label set file"):
        load_label_set(str(tmp_path / "none.tsv"))


# -- applying a label set to a source -------------------------------------------------------

def _toy_source(semantic: list[np.ndarray]) -> SceneSource:
    def frames() -> Iterator[Frame]:
        for k, sem in enumerate(semantic):
            yield Frame(k, np.eye(4), np.ones(sem.shape, np.float32), semantic=sem)

    return SceneSource(
        spec="toy", label_names=["wall", "cushion", "table", "tv monitor"],
        gt_points=np.zeros((6, 3), np.float32),
        gt_labels=np.array([0, 1, 2, 3, -1, 2], np.int32), intrinsics=np.eye(3), width=2,
        height=3, n_frames=len(semantic), frames=frames, extra={"reader": "toy"})


def test_apply_remaps_gt_and_frames():
    sem = np.array([[0, 1], [2, 3], [-1, 0]], np.int32)
    out = apply_label_set(_toy_source([sem]), load_label_set("matterport21"))
    assert out.label_names == ["wall", "table"]  # cushion, tv monitor -> unlabelled
    assert out.gt_labels.tolist() == [0, -1, 1, -1, -1, 1] and out.gt_labels.dtype == np.int32
    (fr,) = list(out.frames())
    assert fr.semantic.tolist() == [[0, -1], [1, -1], [-1, 0]]
    assert out.extra == {"reader": "toy", "label_set_mapping": {
        "wall": "wall", "cushion": None, "table": "table", "tv monitor": None}}
    bad = apply_label_set(_toy_source([np.array([[0, 4]], np.int32)]),
                          load_label_set("matterport21"))
    with pytest.raises(InputFormatError, match="holds label 4, out of range for 4 labels"):
        list(bad.frames())


def test_apply_with_nothing_left_is_an_error(tmp_path):
    path = tmp_path / "t.tsv"
    path.write_text("wall\t\ncushion\t\ntable\t\ntv monitor\t\nsofa\tsofa\n")
    with pytest.raises(InputFormatError, match="no category of the source"):
        apply_label_set(_toy_source([]), load_label_set(str(path)))


# -- prepare end to end, offline, with the real readers and built-in CLIP tables -----------

def _clip_rows(table: str, names: list[str]) -> np.ndarray:
    return make_text_encoder(f"clip:{table}").encode(names)


def _prepare(args: list[str]) -> None:
    res = runner.invoke(app, ["prepare", *args])
    assert res.exit_code == 0, res.output


def test_vlmaps_matterport21_with_the_builtin_clip_table(tmp_path):
    from lilmaps_cli.datasets.vlmaps import load_vlmaps_source
    from test_readers_vlmaps import opts_for
    from test_readers_vlmaps import write_scene as write_vlmaps_scene

    seq, mesh, mapping, *_ = write_vlmaps_scene(tmp_path, width=32, height=24)
    src = load_vlmaps_source(seq, opts_for(mesh, mapping))
    assert src.label_names == ["wall", "floor", "table", "ceiling", "tv monitor"]
    out = tmp_path / "mp.h5"
    common = [f"vlmaps:{seq}", "--mesh", str(mesh), "--category-mapping", str(mapping),
              "--density", "400", "--text-encoder", "clip:matterport21-vitb32"]
    # the symptom without a label set: tv monitor is not a matterport21 class
    res = runner.invoke(app, ["prepare", *common, "-o", str(tmp_path / "no.h5")])
    assert res.exit_code == 2 and "['tv monitor']" in res.output
    assert "--label-set matterport21" in res.output
    _prepare([*common, "-o", str(out), "--label-set", "matterport21"])
    lut = np.array([0, 1, 2, 3, -1])  # wall, floor, table, ceiling; tv monitor unlabelled
    with open_dataset(out) as ds:
        assert ds.label_names == ["wall", "floor", "table", "ceiling"]
        assert ds.label_set == "matterport21" and ds.text_encoder == "clip:matterport21-vitb32"
        np.testing.assert_allclose(ds.label_embeddings,
                                   _clip_rows("matterport21-vitb32", ds.label_names), atol=1e-6)
        np.testing.assert_array_equal(ds.gt_labels, np.where(src.gt_labels >= 0,
                                                             lut[src.gt_labels], -1))
        assert (ds.gt_labels == -1).sum() == (src.gt_labels == 4).sum() > 0
        for fr, raw in zip(ds.frames(), src.frames(), strict=True):
            np.testing.assert_array_equal(fr.semantic, np.where(raw.semantic >= 0,
                                                                lut[raw.semantic], -1))
        assert ds.extra["label_set_mapping"] == {"wall": "wall", "floor": "floor",
                                                 "table": "table", "ceiling": "ceiling",
                                                 "tv monitor": None}
    res = runner.invoke(app, ["info", str(out)])
    assert res.exit_code == 0 and "label set" in res.output and "matterport21" in res.output


def test_vlmaps_with_a_tsv_label_set(tmp_path):
    from lilmaps_cli.datasets.vlmaps import load_vlmaps_source
    from test_readers_vlmaps import opts_for
    from test_readers_vlmaps import write_scene as write_vlmaps_scene

    seq, mesh, mapping, *_ = write_vlmaps_scene(tmp_path, width=32, height=24)
    tsv = tmp_path / "mine.tsv"
    tsv.write_text("# tv as 'other', no ceiling\nsource_name\ttarget_name\ntv_monitor\tother\n"
                   "wall\twall\nfloor\tfloor\ntable\ttable\nceiling\t\n", encoding="utf-8")
    out = tmp_path / "tsv.h5"
    _prepare([f"vlmaps:{seq}", "--mesh", str(mesh), "--category-mapping", str(mapping),
              "--density", "400", "--text-encoder", "clip:matterport21-vitb32",
              "--label-set", str(tsv), "-o", str(out)])
    src = load_vlmaps_source(seq, opts_for(mesh, mapping))
    lut = np.array([1, 2, 3, -1, 0])  # classes in the file's order: other, wall, floor, table
    with open_dataset(out) as ds:
        assert ds.label_names == ["other", "wall", "floor", "table"]
        assert ds.label_set == str(tsv.resolve())
        np.testing.assert_array_equal(ds.gt_labels, np.where(src.gt_labels >= 0,
                                                             lut[src.gt_labels], -1))
        np.testing.assert_allclose(ds.label_embeddings,
                                   _clip_rows("matterport21-vitb32", ds.label_names), atol=1e-6)


def test_scannet_scannet20_and_its_alias(tmp_path):
    from lilmaps_cli.datasets.scannet import load_scannet_source
    from test_readers_scannet import write_scene as write_scannet_scene

    root, *_ = write_scannet_scene(tmp_path)
    src = load_scannet_source(root, PrepareOptions(density=300.0))
    assert src.label_names == ["wall", "floor", "table", "blinds", "ceiling"]
    a, b, c = tmp_path / "a.h5", tmp_path / "b.h5", tmp_path / "c.h5"
    common = [f"scannet:{root}", "--density", "300"]
    _prepare([*common, "--label-set", "scannet20", "--text-encoder", "clip:scannet20-vitb32",
              "-o", str(a)])
    _prepare([*common, "--scannet20", "--text-encoder", "clip:scannet20-vitb32", "-o", str(b)])
    _prepare([*common, "--label-set", "matterport21", "--text-encoder",
              "clip:matterport21-vitb32", "-o", str(c)])
    sc20 = np.array([0, 1, 2, -1, -1])  # blinds (13) and ceiling (22) are not evaluated
    mp21 = np.array([0, 1, 2, -1, 3])  # OpenScene keeps the ceiling
    with open_dataset(a) as da, open_dataset(b) as db, open_dataset(c) as dc:
        assert da.label_names == db.label_names == ["wall", "floor", "table"]
        assert da.label_set == db.label_set == "scannet20"
        np.testing.assert_array_equal(da.gt_labels, np.where(src.gt_labels >= 0,
                                                             sc20[src.gt_labels], -1))
        np.testing.assert_array_equal(da.gt_labels, db.gt_labels)
        np.testing.assert_allclose(da.label_embeddings,
                                   _clip_rows("scannet20-vitb32", da.label_names), atol=1e-6)
        fa, raw = da.frame(1), list(src.frames())[1]
        np.testing.assert_array_equal(fa.semantic, np.where(raw.semantic >= 0,
                                                            sc20[raw.semantic], -1))
        assert dc.label_names == ["wall", "floor", "table", "ceiling"]
        np.testing.assert_array_equal(dc.gt_labels, np.where(src.gt_labels >= 0,
                                                             mp21[src.gt_labels], -1))
    res = runner.invoke(app, ["prepare", *common, "--scannet20", "--label-set", "nyu40",
                              "-o", str(tmp_path / "x.h5")])
    assert res.exit_code == 2 and "contradicts" in res.output


def test_synthetic_matterport21_with_the_builtin_clip_table(tmp_path):
    from lilmaps_cli.datasets import prepare as prep

    out = tmp_path / "studio.h5"
    _prepare(["synthetic:studio", "--frames", "3", "--resolution", "48x36", "--density", "150",
              "--label-set", "matterport21", "--text-encoder", "clip:matterport21-vitb32",
              "--gt-region", "all", "-o", str(out)])  # every GT point, as load_source has
    src = prep.load_source("synthetic:studio", PrepareOptions(frames=3, width=48, height=36,
                                                              density=150.0))
    studio = ["wall", "floor", "chair", "door", "table", "picture", "cabinet", "cushion",
              "window", "sofa", "bed", "curtain", "plant", "sink", "ceiling", "toilet", "stool",
              "towel", "mirror", "bathtub", "counter", "lighting", "shelving", "blinds",
              "seating", "appliances", "clothes", "objects"]
    assert src.label_names == studio
    classes = ["wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window",
               "picture", "counter", "curtain", "toilet", "sink", "bathtub", "other", "ceiling"]
    target = {"wall": "wall", "floor": "floor", "chair": "chair", "door": "door",
              "table": "table", "picture": "picture", "cabinet": "cabinet", "window": "window",
              "sofa": "sofa", "bed": "bed", "curtain": "curtain", "sink": "sink",
              "ceiling": "ceiling", "toilet": "toilet", "bathtub": "bathtub",
              "counter": "counter", "seating": "other"}
    lut = np.array([classes.index(target[n]) if n in target else -1 for n in studio])
    with open_dataset(out) as ds:
        assert ds.label_names == classes and ds.label_set == "matterport21"
        np.testing.assert_array_equal(ds.gt_labels, np.where(src.gt_labels >= 0,
                                                             lut[src.gt_labels], -1))
        np.testing.assert_allclose(ds.label_embeddings,
                                   _clip_rows("matterport21-vitb32", classes), atol=1e-6)
        for fr, raw in zip(ds.frames(), src.frames(), strict=True):
            np.testing.assert_array_equal(fr.semantic, np.where(raw.semantic >= 0,
                                                                lut[raw.semantic], -1))


def test_mesh_names_file_with_matterport21(tmp_path):
    from fixtures_readers import box_rects, rects_to_mesh
    from lilmaps_cli.plyio import write_ply

    verts, faces, cats = rects_to_mesh(box_rects((0, 0, 0), (4, 3, 2.5), 1))  # 6 x 8 faces
    cats[:8], cats[8:16], cats[16:24], cats[24:32] = 2, 0, 3, 4
    ply = tmp_path / "room.ply"
    write_ply(ply, verts, faces, face_properties={"label": cats.astype(np.int32)})
    names = tmp_path / "names.txt"
    names.write_text("unlabeled\nwall\nfloor\ncushion\notherfurniture\n")
    own = tmp_path / "own.npz"  # a table with the mesh's own names, for the unmapped run
    np.savez(own, labels=np.array(["wall", "floor", "cushion", "otherfurniture"]),
             embeddings=np.random.default_rng(0).normal(size=(4, 8)).astype(np.float32))
    common = [f"mesh:{ply}", "--label-names", str(names), "--frames", "2", "--resolution",
              "32x24", "--density", "50"]
    _prepare([*common, "--text-encoder", f"table:{own}", "-o", str(tmp_path / "raw.h5")])
    _prepare([*common, "--label-set", "matterport21", "--text-encoder",
              "clip:matterport21-vitb32", "-o", str(tmp_path / "mp.h5")])
    lut = np.array([0, 1, -1, 2])  # wall, floor, cushion -> unlabelled, otherfurniture -> other
    with open_dataset(tmp_path / "raw.h5") as raw, open_dataset(tmp_path / "mp.h5") as ds:
        assert raw.label_names == ["wall", "floor", "cushion", "otherfurniture"]
        assert ds.label_names == ["wall", "floor", "other"] and ds.label_set == "matterport21"
        assert (raw.gt_labels == 2).sum() > 0
        np.testing.assert_array_equal(ds.gt_labels, np.where(raw.gt_labels >= 0,
                                                             lut[raw.gt_labels], -1))
        for a, b in zip(raw.frames(), ds.frames(), strict=True):
            np.testing.assert_array_equal(b.semantic, np.where(a.semantic >= 0,
                                                               lut[a.semantic], -1))
