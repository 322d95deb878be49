"""Fuzz suite: generated bad inputs across every command, run in-process through
the real ``lilmaps`` app (typer's CliRunner; signals in a subprocess: test_fuzz_signals.py).

Every case asserts: the documented exit code (2 usage/option, 3 bad or missing file,
5 non-finite computation); exactly one ``error:`` line, naming the file, the field and the
frame where the case has them; no traceback; every file that existed before is
byte-identical afterwards; and no file was added (no temporary file, no partial output).
Inputs are tiny (a 3-frame 16x12 dataset, maps of every kind built from it once).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fuzz_fixtures import (
    MAP_ARGS,
    N_FRAMES,
    D,
    H,
    W,
    corrupt_bytes,
    del_attr,
    delete,
    edit_h5,
    make_baseline_map,
    make_dataset,
    make_lilmaps_map,
    replace,
    set_attr,
    set_values,
    snapshot,
    truncate,
)
from lilmaps_cli.cli import app

BASE = ("ds.h5", "map.h5", "f3.h5", "v2.h5", "table.npz")


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)  # for this module only: later modules compare maps with
    # subprocesses that run with torch's default thread count
    d = tmp_path_factory.mktemp("fuzz-base")
    ds = make_dataset(d / "ds.h5")
    make_lilmaps_map(ds, d / "map.h5")
    make_baseline_map(ds, d / "f3.h5", "fusion3d")
    make_baseline_map(ds, d / "v2.h5", "vlmaps2d")
    rng = np.random.default_rng(0)
    np.savez(d / "table.npz", labels=np.array(["floor", "wall", "table", "sofa"]),
             embeddings=rng.normal(size=(4, D)).astype(np.float32))
    yield d
    torch.set_num_threads(threads_before)


@dataclass
class Case:
    """One bad input: ``make(folder)`` writes it next to copies of the base files; ``args``
    is the command line (``{ds}``, ``{map}``, ``{bad}``, ``{d}``... are paths in the
    folder); ``names`` must all appear in the error line (formatted the same way)."""

    id: str
    args: list[str]
    code: int
    names: tuple[str, ...] = ()
    make: Callable[[Path], None] | None = None
    pre: Callable[[Path], None] | None = None  # state the folder needs (not the bad input)
    env: dict[str, str] = field(default_factory=dict)


CASES: list[Case] = []


def case(*args: object, **kw: object) -> None:
    CASES.append(Case(*args, **kw))  # type: ignore[arg-type]


# -- bad prepared datasets ----------------------------------------------------------------------
def _ds_edit(fn: Callable[[h5py.File], None]) -> Callable[[Path], None]:
    return lambda d: (edit_h5(d / "ds.h5", d / "bad.h5", fn), None)[1]


def _write_names_bytes(f: h5py.File) -> None:
    del f["labels/names"]
    f.create_dataset("labels/names", data=np.array([b"floor", b"w\xffll", b"table"], "S5"))


def _group_pose(f: h5py.File) -> None:
    del f["frames/pose"]
    f.create_group("frames/pose")


def _zero_frames(f: h5py.File) -> None:
    for key, shape in (("frames/pose", (0, 4, 4)), ("frames/depth", (0, H, W)),
                       ("frames/semantic", (0, H, W)), ("frames/rgb", (0, H, W, 3))):
        dtype = f[key].dtype
        del f[key]
        f.create_dataset(key, shape=shape, dtype=dtype)


def _pose(frame: int, how: str) -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        p = f["frames/pose"][()]
        if how == "nan":
            p[frame, 0, 3] = np.nan
        elif how == "scale":
            p[frame, :3, :3] *= 1.5
        elif how == "last row":
            p[frame, 3] = [0, 0, 1, 1]
        elif how == "reflection":
            p[frame, :3, 0] *= -1
        elif how == "shear":
            p[frame, 0, 1] += 0.3
        replace("frames/pose", p)(f)

    return fn


def _frames(key: str, n: int) -> Callable[[h5py.File], None]:
    return lambda f: replace(key, f[key][()][:n])(f)


#: (id, surgery, field the error names, frame or None)
DATASET_BAD: list[tuple[str, Callable[[h5py.File], None], str, int | None]] = [
    ("format-wrong", set_attr("format", "lilmaps-map"), "format", None),
    ("format-missing", del_attr("format"), "format", None),
    ("format-bytes", set_attr("format", np.bytes_(b"\x89PNG\r\n")), "format", None),
    ("version-newer", set_attr("version", 99), "attrs[version]", None),
    ("version-text", set_attr("version", "one"), "attrs[version]", None),
    ("source-missing", del_attr("source"), "source", None),
    ("source-number", set_attr("source", 3), "attrs[source]", None),
    ("extra-not-json", set_attr("extra", "{bad json"), "attrs[extra]", None),
    ("extra-json-list", set_attr("extra", "[1, 2]"), "attrs[extra]", None),
    ("prompt-number", set_attr("prompt", 1.5), "attrs[prompt]", None),
    ("no-names", delete("labels/names"), "labels/names", None),
    ("no-embeddings", delete("labels/embeddings"), "labels/embeddings", None),
    ("no-gt-points", delete("gt/points"), "gt/points", None),
    ("no-gt-labels", delete("gt/labels"), "gt/labels", None),
    ("no-intrinsics", delete("camera/intrinsics"), "camera/intrinsics", None),
    ("no-pose", delete("frames/pose"), "frames/pose", None),
    ("no-depth", delete("frames/depth"), "frames/depth", None),
    ("names-int", replace("labels/names", np.arange(3)), "labels/names", None),
    ("names-2d", replace("labels/names", np.array([["a", "b", "c"]] * 2, dtype=object).astype(
        h5py.string_dtype())), "labels/names", None),
    ("names-not-utf8", _write_names_bytes, "labels/names", None),
    ("names-duplicate", replace("labels/names", np.array(["floor", "wall", "floor"],
                                                         dtype=h5py.string_dtype())),
     "labels/names", None),
    ("names-empty", replace("labels/names", np.array(["floor", " ", "table"],
                                                     dtype=h5py.string_dtype())),
     "labels/names", None),
    ("names-vs-embeddings", replace("labels/embeddings", np.ones((4, D), np.float32)),
     "labels/embeddings", None),
    ("embedding-nan", set_values("labels/embeddings", (1, 2), np.nan), "labels/embeddings",
     None),
    ("embedding-inf", set_values("labels/embeddings", (0, 0), np.inf), "labels/embeddings",
     None),
    ("embedding-zero-row", set_values("labels/embeddings", 2, 0.0), "labels/embeddings", None),
    ("embeddings-1d", replace("labels/embeddings", np.ones(3, np.float32)),
     "labels/embeddings", None),
    ("embeddings-int", replace("labels/embeddings", np.ones((3, D), np.int32)),
     "labels/embeddings", None),
    ("embeddings-no-dims", replace("labels/embeddings", np.ones((3, 0), np.float32)),
     "labels/embeddings", None),
    ("gt-labels-short", lambda f: replace("gt/labels", f["gt/labels"][()][:-1])(f),
     "gt/labels", None),
    ("gt-points-2-columns", lambda f: replace("gt/points", f["gt/points"][()][:, :2])(f),
     "gt/points", None),
    ("gt-labels-float", lambda f: replace("gt/labels", f["gt/labels"][()].astype(np.float32)
                                          )(f), "gt/labels", None),
    ("gt-label-out-of-range", set_values("gt/labels", 5, 7), "gt/labels", None),
    ("gt-label-below-minus-one", set_values("gt/labels", 0, -3), "gt/labels", None),
    ("intrinsics-nan", set_values("camera/intrinsics", (0, 0), np.nan), "camera/intrinsics",
     None),
    ("intrinsics-fx-zero", set_values("camera/intrinsics", (0, 0), 0.0), "camera/intrinsics",
     None),
    ("intrinsics-negative-fy", set_values("camera/intrinsics", (1, 1), -5.0),
     "camera/intrinsics", None),
    ("intrinsics-last-row", set_values("camera/intrinsics", (2, 0), 1.0), "camera/intrinsics",
     None),
    ("intrinsics-3x4", replace("camera/intrinsics", np.eye(3, 4)), "camera/intrinsics", None),
    ("width-missing", del_attr("width", on="camera/intrinsics"), "camera/intrinsics", None),
    ("width-text", set_attr("width", "16", on="camera/intrinsics"), "attrs[width]", None),
    ("height-zero", set_attr("height", 0, on="camera/intrinsics"), "attrs[height]", None),
    ("image-vs-intrinsics", set_attr("height", 10, on="camera/intrinsics"), "frames/depth",
     None),
    ("image-wider-than-intrinsics", set_attr("width", 20, on="camera/intrinsics"),
     "frames/depth", None),
    ("poses-more-than-depth", lambda f: replace("frames/pose", np.concatenate(
        [f["frames/pose"][()], f["frames/pose"][()][:1]]))(f), "frames/depth", None),
    ("semantic-fewer-frames", _frames("frames/semantic", 2), "frames/semantic", None),
    ("rgb-fewer-frames", _frames("frames/rgb", 1), "frames/rgb", None),
    ("rgb-4-channels", lambda f: replace("frames/rgb", np.zeros((N_FRAMES, H, W, 4), np.uint8)
                                         )(f), "frames/rgb", None),
    ("rgb-float", lambda f: replace("frames/rgb", np.zeros((N_FRAMES, H, W, 3), np.float32)
                                    )(f), "frames/rgb", None),
    ("semantic-float", lambda f: replace("frames/semantic", np.zeros((N_FRAMES, H, W),
                                                                     np.float32))(f),
     "frames/semantic", None),
    ("depth-int", lambda f: replace("frames/depth", np.ones((N_FRAMES, H, W), np.int16))(f),
     "frames/depth", None),
    ("pose-3x4", lambda f: replace("frames/pose", f["frames/pose"][()][:, :3])(f),
     "frames/pose", None),
    ("pose-nan", _pose(1, "nan"), "frames/pose", 1),
    ("pose-scaled", _pose(2, "scale"), "frames/pose", 2),
    ("pose-last-row", _pose(0, "last row"), "frames/pose", 0),
    ("pose-reflection", _pose(1, "reflection"), "frames/pose", 1),
    ("pose-sheared", _pose(2, "shear"), "frames/pose", 2),
    ("pose-is-a-group", _group_pose, "frames/pose", None),
    ("no-frames", _zero_frames, "frames/pose", None),
    ("no-labels", lambda f: (replace("labels/names", np.array([], dtype=h5py.string_dtype()))(f),
                             replace("labels/embeddings", np.zeros((0, D), np.float32))(f)),
     "labels/names", None),
]

#: how each command opens a dataset: (command id, args, also catches lazily read GT arrays)
DATASET_COMMANDS = [
    ("info", ["info", "{bad}"]),
    ("map", ["map", "{bad}", "-o", "{d}/out.h5", *MAP_ARGS]),
    ("eval", ["eval", "{map}", "--dataset", "{bad}"]),
]
for _id, _fn, _field, _frame in DATASET_BAD:
    for _cmd, _args in DATASET_COMMANDS:
        _names = ("bad.h5", _field) + ((f"frame {_frame}",) if _frame is not None else ())
        case(f"dataset-{_id}-{_cmd}", _args, 3, _names, make=_ds_edit(_fn))

for _cmd in ("info", "map", "eval"):  # GT points: checked when read (info reads their extent)
    _args = dict(DATASET_COMMANDS)[_cmd]
    case(f"dataset-gt-point-nan-{_cmd}", _args, 3, ("bad.h5", "gt/points", "row 3"),
         make=_ds_edit(set_values("gt/points", (3, 1), np.nan)))
    case(f"dataset-gt-point-inf-{_cmd}", _args, 3, ("bad.h5", "gt/points"),
         make=_ds_edit(set_values("gt/points", (0, 2), -np.inf)))

# per-frame checks run as `map` reads each frame
for _id, _key, _index, _value, _extra in [
        ("depth-nan", "frames/depth", (1, 2, 3), np.nan, []),
        ("depth-inf", "frames/depth", (2, 0, 0), np.inf, []),
        ("depth-negative", "frames/depth", (1, 5, 5), -1.0, []),
        ("semantic-out-of-range", "frames/semantic", (2, 1, 1), 7, ["--input", "sem"]),
        ("semantic-below-minus-one", "frames/semantic", (1, 0, 0), -4, ["--input", "sem"])]:
    case(f"frame-{_id}-map", ["map", "{bad}", "-o", "{d}/out.h5", *MAP_ARGS, *_extra], 3,
         ("bad.h5", _key, f"frame {_index[0]}", f"row {_index[1]}, column {_index[2]}"),
         make=_ds_edit(set_values(_key, _index, _value)))
case("frame-all-depth-zero-map", ["map", "{bad}", "-o", "{d}/out.h5", *MAP_ARGS], 3,
     ("bad.h5", "frames/depth", "nothing to map"),
     make=_ds_edit(lambda f: replace("frames/depth", np.zeros((N_FRAMES, H, W), np.float32))(f)))

# damaged files, for every command that opens a dataset
for _id, _make in [
        ("truncated-half", lambda d: (truncate(d / "ds.h5", d / "bad.h5", 0.5), None)[1]),
        ("truncated-tenth", lambda d: (truncate(d / "ds.h5", d / "bad.h5", 0.1), None)[1]),
        ("empty-file", lambda d: ((d / "bad.h5").write_bytes(b""), None)[1]),
        ("not-hdf5", lambda d: ((d / "bad.h5").write_bytes(b"\x00\xffGARBAGE\x1b[31m" * 99),
                                None)[1]),
        ("superblock-garbage", lambda d: (corrupt_bytes(d / "ds.h5", d / "bad.h5", 0.0, 64),
                                          None)[1])]:
    for _cmd, _args in DATASET_COMMANDS:
        case(f"dataset-{_id}-{_cmd}", _args, 3, ("bad.h5",), make=_make)
for _cmd, _args in DATASET_COMMANDS:
    case(f"dataset-missing-{_cmd}", _args, 3, ("bad.h5", "no such"))
    case(f"dataset-is-folder-{_cmd}", _args, 3, ("bad.h5",),
         make=lambda d: (d / "bad.h5").mkdir())


# -- bad map files ------------------------------------------------------------------------------
def _map_edit(src: str, fn: Callable[[h5py.File], None]) -> Callable[[Path], None]:
    return lambda d: (edit_h5(d / src, d / "bad.h5", fn), None)[1]


def _first_decoder_weight(f: h5py.File) -> str:
    return "decoder/" + sorted(f["decoder"].keys())[-1]


def _nan_decoder(f: h5py.File) -> None:
    set_values(_first_decoder_weight(f), (0, 0), np.nan)(f)


def _shuffle_keys(f: h5py.File) -> None:
    k = f["grid/keys"][()]
    replace("grid/keys", k[::-1].copy())(f)


MAP_BAD: list[tuple[str, str, Callable[[h5py.File], None], str]] = [
    ("format-wrong", "map.h5", set_attr("format", "lilmaps-mapx"), "format"),
    ("format-missing", "map.h5", del_attr("format"), "format"),
    ("kind-unknown", "map.h5", set_attr("kind", "octomap"), "attrs[kind]"),
    ("kind-missing", "map.h5", del_attr("kind"), "kind"),
    ("config-not-json", "map.h5", set_attr("config", "{'tau': 0.02"), "attrs[config]"),
    ("config-missing", "map.h5", del_attr("config"), "config"),
    ("config-unknown-key", "map.h5", set_attr("config", '{"taux": 1}'), "attrs[config]"),
    ("config-json-string", "map.h5", set_attr("config", '"full"'), "attrs[config]"),
    ("stats-not-json", "map.h5", set_attr("stats", "nan nan"), "attrs[stats]"),
    ("no-names", "map.h5", delete("labels/names"), "labels/names"),
    ("embedding-nan", "map.h5", set_values("labels/embeddings", (0, 1), np.nan),
     "labels/embeddings"),
    ("corner-features-nan", "map.h5", set_values("octree/level_1/corner_features", (2, 1),
                                                 np.nan), "octree/level_1/corner_features"),
    ("corner-features-width", "map.h5", lambda f: replace(
        "octree/level_0/corner_features", f["octree/level_0/corner_features"][()][:, :2])(f),
     "octree/level_0/corner_features"),
    ("corner-features-rows", "map.h5", lambda f: replace(
        "octree/level_0/corner_features", f["octree/level_0/corner_features"][()][1:])(f),
     "octree/level_0/corner_features"),
    ("fvectors-inf", "map.h5", set_values("octree/fvectors", (0, 0), np.inf),
     "octree/fvectors"),
    ("fvectors-missing", "map.h5", delete("octree/fvectors"), "octree/fvectors"),
    ("decoder-weight-nan", "map.h5", _nan_decoder, "decoder/"),
    ("memory-features-nan", "map.h5", set_values("memory/features", (0, 0), np.nan),
     "memory/features"),
    ("memory-encodings-rows", "map.h5", lambda f: replace(
        "memory/encodings", f["memory/encodings"][()][1:])(f), "memory/encodings"),
    ("f-index-out-of-range", "map.h5", set_values("memory/f_index", 0, 99), "memory/f_index"),
    ("level-missing", "map.h5", delete("octree/level_1"), "octree/level_1"),
    ("level-mismatch", "map.h5", set_attr("level", 7, on="octree/level_0"),
     "octree/level_0.attrs[level]"),
    ("fine-counts-short", "map.h5", lambda f: replace(
        "octree/fine_counts", f["octree/fine_counts"][()][1:])(f), "octree/fine_counts"),
    ("fine-counts-negative", "map.h5", set_values("octree/fine_counts", 0, -1),
     "octree/fine_counts"),
    ("decoder-kind", "map.h5", set_attr("kind", "simple", on="decoder"), "decoder.attrs[kind]"),
    ("decoder-hidden", "map.h5", set_attr("hidden_size", 3, on="decoder"),
     "decoder.attrs[hidden_size]"),
    ("embedding-dim", "map.h5", set_attr("embedding_dim", 5, on="lilmaps"),
     "lilmaps.attrs[embedding_dim]"),
    ("no-lilmaps-group", "map.h5", delete("lilmaps"), "lilmaps"),
    ("rng-not-json", "map.h5", set_attr("numpy_rng", "{", on="lilmaps"),
     "lilmaps.attrs[numpy_rng]"),
    ("frames-done-negative", "map.h5", set_attr("frames_done", -2, on="lilmaps"),
     "lilmaps.attrs[frames_done]"),
    ("fusion-arrays-disagree", "f3.h5", lambda f: replace(
        "grid/features", f["grid/features"][()][1:])(f), "grid/features"),
    ("fusion-counts-disagree", "f3.h5", lambda f: replace(
        "grid/counts", f["grid/counts"][()][:3])(f), "grid/counts"),
    ("fusion-features-nan", "f3.h5", set_values("grid/features", (3, 2), np.nan),
     "grid/features"),
    ("fusion-keys-unsorted", "f3.h5", _shuffle_keys, "grid/keys"),
    ("fusion-cell-size-zero", "f3.h5", set_attr("cell_size", 0.0, on="grid"),
     "grid.attrs[cell_size]"),
    ("fusion-ndim-2", "f3.h5", set_attr("ndim", 2, on="grid"), "grid.attrs[ndim]"),
    ("fusion-no-grid", "f3.h5", delete("grid"), "grid"),
    ("fusion-features-dim", "f3.h5", lambda f: replace(
        "grid/features", f["grid/features"][()][:, :3])(f), "grid/features"),
    ("fusion-config-not-baseline", "f3.h5", set_attr("config", '{"tau": 0.02}'),
     "attrs[config]"),
    ("vlmaps-heights-nan", "v2.h5", set_values("grid/heights", 1, np.nan), "grid/heights"),
    ("vlmaps-heights-short", "v2.h5", lambda f: replace(
        "grid/heights", f["grid/heights"][()][1:])(f), "grid/heights"),
]
MAP_COMMANDS = [
    ("info", ["info", "{bad}"]),
    ("eval", ["eval", "{bad}", "--dataset", "{ds}"]),
    ("query", ["query", "{bad}", "floor", "-o", "{d}/q.ply"]),
]
for _id, _src, _fn, _field in MAP_BAD:
    for _cmd, _args in MAP_COMMANDS:
        case(f"map-{_id}-{_cmd}", _args, 3, ("bad.h5", _field), make=_map_edit(_src, _fn))
for _id, _make in [
        ("truncated", lambda d: (truncate(d / "map.h5", d / "bad.h5", 0.6), None)[1]),
        ("garbage", lambda d: ((d / "bad.h5").write_bytes(os.urandom(3000)), None)[1])]:
    for _cmd, _args in MAP_COMMANDS:
        case(f"map-{_id}-{_cmd}", _args, 3, ("bad.h5",), make=_make)
case("map-missing-query", ["query", "{d}/none.h5", "floor", "-o", "{d}/q.ply"], 3,
     ("none.h5", "no such"))
case("map-missing-eval", ["eval", "{d}/none.h5", "--dataset", "{ds}"], 3, ("none.h5", "no such"))
case("map-dataset-given-as-map-query", ["query", "{ds}", "floor", "-o", "{d}/q.ply"], 3,
     ("ds.h5", "format"))
case("eval-other-dataset", ["eval", "{map}", "--dataset", "{bad}"], 2,
     ("bad.h5", "synthetic:other", "--allow-other-dataset"),
     make=lambda d: (make_dataset(d / "bad.h5", source="synthetic:other"), None)[1])
case("eval-other-label-names", ["eval", "{map}", "--dataset", "{bad}"], 2,
     ("bad.h5", "labels/names", "'table' in the map, 'sofa' here"),
     make=lambda d: (make_dataset(d / "bad.h5", names=["floor", "wall", "sofa"]), None)[1])
case("eval-no-labelled-gt", ["eval", "{map}", "--dataset", "{bad}"], 3,
     ("bad.h5", "gt/labels", "no labelled GT point"),
     make=_ds_edit(lambda f: replace("gt/labels", np.full(f["gt/labels"].shape, -1,
                                                          np.int32))(f)))
case("eval-labels-without-gt", ["eval", "{map}", "--dataset", "{bad}", "--labels", "table"], 2,
     ("bad.h5", "--labels"),
     make=_ds_edit(lambda f: replace("gt/labels", np.zeros(f["gt/labels"].shape, np.int32))(f)))
case("eval-unknown-label", ["eval", "{map}", "--dataset", "{ds}", "--labels", "piano"], 2,
     ("ds.h5", "piano"))
case("map-resume-nothing", ["map", "{ds}", "-o", "{d}/none.h5", "--resume"], 3,
     ("none.h5", "nothing to resume"))
case("map-resume-baseline", ["map", "{ds}", "-o", "{f3}", "--resume"], 3,
     ("f3.h5", "Fusion3D map, not a LiLMaps map"))
case("map-decoder-init-baseline", ["map", "{ds}", "-o", "{d}/out.h5", *MAP_ARGS,
                                   "--decoder-init", "{v2}"], 3,
     ("v2.h5", "VLMaps2D map, not a LiLMaps map"))
case("map-decoder-init-corrupt", ["map", "{ds}", "-o", "{d}/out.h5", *MAP_ARGS,
                                  "--decoder-init", "{bad}"], 3, ("bad.h5", "decoder/"),
     make=_map_edit("map.h5", _nan_decoder))
case("map-resume-corrupt", ["map", "{ds}", "-o", "{bad}", "--resume"], 3,
     ("bad.h5", "attrs[config]"), make=_map_edit("map.h5", set_attr("config", "[")))


# -- bad options (exit 2, one line naming the option) -------------------------------------------
MAP = ["map", "{ds}", "-o", "{d}/out.h5"]
for _opt, _value, _name in [
        ("--tau", "5", "--tau"), ("--tau", "0", "--tau"), ("--tau", "-0.1", "--tau"),
        ("--tau", "nan", "--tau"), ("--tau", "inf", "--tau"), ("--tau", "abc", "--tau"),
        ("--levels", "10,9", "--levels"), ("--levels", "9,9", "--levels"),
        ("--levels", "8,x", "--levels"), ("--levels", ",", "--levels"),
        ("--levels", "8,9,99", "--levels"),
        ("--pixel-stride", "0", "--pixel-stride"), ("--pixel-stride", "-2", "--pixel-stride"),
        ("--seed", "-1", "--seed"), ("--seed", str(2**64), "--seed"),
        ("--lr-features", "inf", "--lr-features"), ("--lr-features", "0", "--lr-features"),
        ("--lr-features", "nan", "--lr-features"), ("--lr-decoder", "-1e-3", "--lr-decoder"),
        ("--lr-decoder", "-inf", "--lr-decoder"), ("--batch-size", "0", "--batch-size"),
        ("--map-iters", "-1", "--map-iters"), ("--decoder-iters", "-5", "--decoder-iters"),
        ("--leaf-size", "0", "--leaf-size"), ("--leaf-size", "nan", "--leaf-size"),
        ("--feature-size", "0", "--feature-size"), ("--f-size", "0", "--f-size"),
        ("--frame-step", "0", "--frame-step"), ("--max-frames", "0", "--max-frames"),
        ("--checkpoint-every", "-1", "--checkpoint-every"), ("--threads", "-1", "--threads"),
        ("--input", "lidar", "--input"), ("--update", "median", "--update"),
        ("--decoder", "huge", "--decoder"), ("--precision", "fp8", "--precision"),
        ("--encoder", "", "--encoder"), ("--map-iters", "1.5", "--map-iters"),
        ("--bogus", "1", "--bogus")]:
    case(f"option-map{_opt}={_value}", [*MAP, _opt, _value], 2, (_name,))
case("option-map-missing-output", ["map", "{ds}"], 2, ("-o",))
case("option-map-missing-dataset", ["map"], 2, ("DATASET",))
case("option-map-device", [*MAP, *MAP_ARGS[:-4], "--device", "tpu"], 2, ("tpu",))


def _toml(text: str) -> Callable[[Path], None]:
    return lambda d: ((d / "bad.toml").write_bytes(text.encode("latin-1")), None)[1]


for _id, _text, _code, _names in [
        ("syntax", "tau = = 1\n", 3, ("bad.toml",)),
        ("unknown-key", "taux = 1\n", 3, ("bad.toml", "taux")),
        ("wrong-type", 'map_iters = "many"\n', 2, ("map_iters",)),
        ("out-of-range", "tau = 7.0\n", 2, ("--tau",)),
        ("levels-decreasing", "[octree]\nlevels = [10, 9]\n", 2, ("--levels",)),
        ("not-utf8", "tau = 0.02 # \xff\xfe\n", 3, ("bad.toml",)),
        ("nested-wrong-type", "[octree]\nleaf_size = \"big\"\n", 2, ("octree.leaf_size",))]:
    case(f"config-{_id}", [*MAP, "--config", "{d}/bad.toml"], _code, _names, make=_toml(_text))
case("config-missing", [*MAP, "--config", "{d}/none.toml"], 3, ("none.toml", "no such"))
case("config-folder", [*MAP, "--config", "{d}/sub"], 3, ("sub",),
     make=lambda d: (d / "sub").mkdir())
case("decoder-init-missing", [*MAP, "--decoder-init", "{d}/none.h5"], 3, ("none.h5",))

Q = ["query", "{map}", "floor", "-o", "{d}/q.ply"]
for _opt, _value in [("--top", "0"), ("--top", "-3"), ("--clusters", "0"),
                     ("--clusters", "-1"), ("--top", "many")]:
    case(f"option-query{_opt}={_value}", [*Q, _opt, _value], 2, (_opt,))
case("option-query-empty-text", ["query", "{map}", "   ", "-o", "{d}/q.ply"], 2, ("empty",))
case("option-query-missing-text", ["query", "{map}"], 2, ("TEXT",))

E = ["eval", "--ablation", "{ds}", "-o", "{d}/abl"]
for _opt, _value in [("--jobs", "0"), ("--jobs", "-2"), ("--max-frames", "0"),
                     ("--map-iters", "0"), ("--decoder-iters", "0"), ("--seed", "-1"),
                     ("--seeds", "-1"), ("--seeds", "1,1"), ("--seeds", "0,x"),
                     ("--seeds", ","), ("--taus", "0"), ("--taus", "0.02,5"), ("--taus", "x"),
                     ("--taus", "nan"), ("--executor", "slurm")]:
    case(f"option-ablation{_opt}={_value}", [*E, _opt, _value], 2, (_opt,))
case("option-ablation-ray-cpus", [*E, "--executor", "ray", "--ray-num-cpus", "0"], 2,
     ("--ray-num-cpus",))
case("option-ablation-bad-encoder", [*E, "--encoder", " "], 2, ("--encoder",))
case("option-eval-no-dataset", ["eval", "{map}"], 2, ("--dataset",))
case("option-eval-two-maps", ["eval", "{map}", "{f3}", "--dataset", "{ds}"], 2, ("MAP.h5",))
case("option-eval-json-with-ablation", [*E, "--json", "{d}/x.json"], 2, ("--json",))
case("option-eval-ablation-only", ["eval", "{map}", "--dataset", "{ds}", "--jobs", "2"], 2,
     ("--jobs",))

P = ["prepare", "synthetic", "-o", "{d}/p.h5"]
for _opt, _value in [("--frames", "0"), ("--frames", "-1"), ("--hfov", "0"), ("--hfov", "180"),
                     ("--hfov", "nan"), ("--density", "0"), ("--density", "-1"),
                     ("--density", "inf"), ("--sem-noise", "2"), ("--sem-noise", "-0.5"),
                     ("--sem-segment-noise", "1.5"), ("--seed", "-1"),
                     ("--resolution", "0x0"), ("--resolution", "abc"),
                     ("--resolution", "99999x10"), ("--intrinsics", "nan,1,1,1"),
                     ("--intrinsics", "1,2"), ("--intrinsics", "0,1,1,1"),
                     ("--gt-region", "visible")]:
    case(f"option-prepare{_opt}={_value}", [*P, _opt, _value], 2,
         (_opt.lstrip("-") if _opt in ("--resolution", "--intrinsics") else _opt,))
for _spec in ("bogus:x", "vlmaps:", "scannet", "mesh:"):
    case(f"option-prepare-source-{_spec}", ["prepare", _spec, "-o", "{d}/p.h5"], 2,
         (_spec.rstrip(":"),))
for _opt, _value in [("--jobs", "0"), ("--seeds", "-1"), ("--seeds", "2,2"),
                     ("--scenes", "0")]:
    case(f"option-demo{_opt}={_value}", ["demo", "-o", "{d}/demo", _opt, _value], 2, (_opt,))
case("option-demo-full-quick", ["demo", "-o", "{d}/demo", "--full", "--quick"], 2, ("--full",))
case("option-unknown-command", ["mapp", "{ds}"], 2, ("mapp",))


# -- bad paths: nothing lost ----------------------------------------------------------------------
def _link(src: str, name: str, hard: bool = False) -> Callable[[Path], None]:
    def make(d: Path) -> None:
        (os.link if hard else os.symlink)(d / src, d / name)

    return make


def _readonly_folder(d: Path) -> None:
    (d / "ro").mkdir()
    os.chmod(d / "ro", 0o555)


RO = "/sys" if os.geteuid() == 0 else "{d}/ro"  # root writes through chmod: a read-only mount
for _id, _args, _names, _make in [
        ("map-o-is-dataset", ["map", "{ds}", "-o", "{ds}"], ("ds.h5", "the dataset"), None),
        ("map-o-symlink-to-dataset", ["map", "{ds}", "-o", "{d}/link.h5"],
         ("link.h5", "the dataset"), _link("ds.h5", "link.h5")),
        ("map-o-hardlink-to-dataset", ["map", "{ds}", "-o", "{d}/hard.h5"],
         ("hard.h5", "the dataset"), _link("ds.h5", "hard.h5", hard=True)),
        ("map-o-dotdot-dataset", ["map", "{ds}", "-o", "{d}/sub/../ds.h5"],
         ("ds.h5", "the dataset"), lambda d: (d / "sub").mkdir()),
        ("map-o-is-folder", ["map", "{ds}", "-o", "{d}"], ("folder",), None),
        ("map-o-missing-folder", ["map", "{ds}", "-o", "{d}/no/such/out.h5"],
         ("does not exist",), None),
        ("map-o-readonly-folder", ["map", "{ds}", "-o", RO + "/out.h5"], ("cannot write",),
         _readonly_folder),
        ("map-o-is-config", ["map", "{ds}", "-o", "{d}/c.toml", "--config", "{d}/c.toml"],
         ("c.toml", "--config"), lambda d: ((d / "c.toml").write_text("tau = 0.02\n"), None)[1]),
        ("map-o-is-decoder-init", ["map", "{ds}", "-o", "{map}", "--decoder-init", "{map}"],
         ("map.h5", "--decoder-init"), None),
        ("map-partial-without-resume", ["map", "{ds}", "-o", "{d}/out.h5", *MAP_ARGS],
         ("out.h5.partial", "--resume"),
         lambda d: (shutil.copyfile(d / "map.h5", d / "out.h5.partial"), None)[1]),
        ("eval-json-is-map", ["eval", "{map}", "--dataset", "{ds}", "--json", "{map}"],
         ("map.h5", "--json"), None),
        ("eval-json-is-dataset", ["eval", "{map}", "--dataset", "{ds}", "--json", "{ds}"],
         ("ds.h5", "--json"), None),
        ("eval-json-is-folder", ["eval", "{map}", "--dataset", "{ds}", "--json", "{d}"],
         ("--json",), None),
        ("eval-json-readonly", ["eval", "{map}", "--dataset", "{ds}", "--json", RO + "/m.json"],
         ("cannot write",), _readonly_folder),
        ("query-o-is-map", ["query", "{map}", "floor", "-o", "{map}"], ("map.h5", "-o"), None),
        ("query-png-is-map", ["query", "{map}", "floor", "-o", "{d}/q.ply", "--png", "{map}"],
         ("map.h5", "--png"), None),
        ("query-o-is-png", ["query", "{map}", "floor", "-o", "{d}/q.out", "--png", "{d}/q.out"],
         ("q.out", "--png"), None),
        ("query-json-is-map", ["query", "{map}", "floor", "-o", "{d}/q.ply", "--json", "{map}"],
         ("map.h5", "--json"), None),
        ("query-json-is-o", ["query", "{map}", "floor", "-o", "{d}/q.ply", "--json", "{d}/q.ply"],
         ("q.ply", "--json"), None),
        ("query-o-missing-folder", ["query", "{map}", "floor", "-o", "{d}/none/q.ply"],
         ("does not exist",), None),
        ("query-o-is-folder", ["query", "{map}", "floor", "-o", "{d}"], ("folder",), None),
        ("ablation-o-is-file", ["eval", "--ablation", "{ds}", "-o", "{ds}"], ("ds.h5", "-o"),
         None),
        ("ablation-o-readonly", ["eval", "--ablation", "{ds}", "-o", RO + "/abl"],
         ("cannot write",), _readonly_folder),
        ("demo-o-is-file", ["demo", "-o", "{ds}"], ("ds.h5", "folder"), None),
        ("prepare-o-is-label-names", ["prepare", "mesh:{d}/m.ply", "-o", "{d}/names.txt",
                                      "--label-names", "{d}/names.txt"],
         ("names.txt", "--label-names"),
         lambda d: ((d / "names.txt").write_text("floor\n"), None)[1]),
        ("prepare-o-is-mesh", ["prepare", "vlmaps:{d}", "-o", "{d}/m.ply", "--mesh", "{d}/m.ply"],
         ("m.ply", "--mesh"), lambda d: ((d / "m.ply").write_text("ply\n"), None)[1]),
        ("prepare-o-is-source-mesh", ["prepare", "mesh:{d}/m.ply", "-o", "{d}/m.ply"],
         ("m.ply", "SOURCE"), lambda d: ((d / "m.ply").write_text("ply\n"), None)[1]),
        ("prepare-o-is-table", ["prepare", "synthetic", "-o", "{d}/table.npz",
                                "--text-encoder", "table:{d}/table.npz"],
         ("table.npz", "table"), None),
        ("prepare-o-is-category-mapping", ["prepare", "vlmaps:{d}", "-o", "{d}/c.tsv",
                                           "--category-mapping", "{d}/c.tsv"],
         ("c.tsv", "--category-mapping"), lambda d: ((d / "c.tsv").write_text("x\n"), None)[1]),
        ("prepare-o-missing-folder", ["prepare", "synthetic", "-o", "{d}/none/p.h5"],
         ("does not exist",), None),
        ("prepare-o-is-folder", ["prepare", "synthetic", "-o", "{d}"], ("folder",), None)]:
    case(f"path-{_id}", _args, 2, _names, make=_make)


# -- label tables and text inputs -------------------------------------------------------------------
def _npz(**arrays: object) -> Callable[[Path], None]:
    return lambda d: (np.savez(d / "bad.npz", **arrays), None)[1]  # type: ignore[arg-type]


TABLE = ["prepare", "synthetic", "-o", "{d}/p.h5", "--text-encoder", "table:{d}/bad.npz"]
for _id, _make, _names in [
        ("garbage", lambda d: ((d / "bad.npz").write_bytes(b"PK\x03\x04\xff" * 50), None)[1],
         ("bad.npz", "not a readable")),
        ("empty", lambda d: ((d / "bad.npz").write_bytes(b""), None)[1], ("bad.npz",)),
        ("truncated", lambda d: (truncate(d / "table.npz", d / "bad.npz", 0.5), None)[1],
         ("bad.npz",)),
        ("npy-not-npz", lambda d: (np.save(d / "bad.npy", np.ones(3)),
                                   os.replace(d / "bad.npy", d / "bad.npz"), None)[2],
         ("bad.npz",)),
        ("no-embeddings", _npz(labels=np.array(["a"]), vectors=np.ones((1, 3))),
         ("bad.npz", "embeddings")),
        ("no-labels", _npz(embeddings=np.ones((1, 3))), ("bad.npz", "labels")),
        ("pickled-labels", _npz(labels=np.array([{"a": 1}], dtype=object),
                                embeddings=np.ones((1, 3))), ("bad.npz", "not a readable")),
        ("labels-2d", _npz(labels=np.array([["a", "b"]]), embeddings=np.ones((1, 3))),
         ("bad.npz", "labels")),
        ("labels-numbers", _npz(labels=np.arange(2), embeddings=np.ones((2, 3))),
         ("bad.npz", "labels")),
        ("rows-disagree", _npz(labels=np.array(["a", "b"]), embeddings=np.ones((3, 4))),
         ("bad.npz", "embeddings")),
        ("nan-row", _npz(labels=np.array(["a", "b"]), embeddings=np.array([[1.0, np.nan],
                                                                          [1.0, 0.0]])),
         ("bad.npz", "embeddings", "row 0")),
        ("zero-row", _npz(labels=np.array(["a", "b"]), embeddings=np.array([[1.0, 2.0],
                                                                           [0.0, 0.0]])),
         ("bad.npz", "embeddings", "row 1")),
        ("text-embeddings", _npz(labels=np.array(["a"]), embeddings=np.array([["x", "y"]])),
         ("bad.npz", "embeddings"))]:
    case(f"table-{_id}-prepare", TABLE, 3, _names, make=_make)
case("table-missing-prepare", [*TABLE[:-1], "table:{d}/none.npz"], 3, ("none.npz", "no such"))
case("table-missing-query", ["query", "{map}", "a desk lamp", "-o", "{d}/q.ply",
                             "--text-encoder", "table:{d}/none.npz"], 3, ("none.npz",))
case("table-garbage-query", ["query", "{map}", "a desk lamp", "-o", "{d}/q.ply",
                             "--text-encoder", "table:{d}/bad.npz"], 3, ("bad.npz",),
     make=lambda d: ((d / "bad.npz").write_bytes(b"\x00" * 100), None)[1])
case("table-garbage-ablation", [*E, "--other-labels", "{d}/bad.npz"], 3, ("bad.npz",),
     make=lambda d: ((d / "bad.npz").write_bytes(b"\x00" * 100), None)[1])


def _vlmaps_seq(d: Path, *, poses: bytes | None = None, drop: str | None = None) -> None:
    seq = d / "seq"
    for sub in ("rgb", "depth", "semantic"):
        (seq / sub).mkdir(parents=True)
    for i in range(3):
        (seq / "rgb" / f"{i:06d}.png").write_bytes(b"")
        np.save(seq / "depth" / f"{i:06d}.npy", np.ones((H, W), np.float32))
        np.save(seq / "semantic" / f"{i:06d}.npy", np.zeros((H, W), np.int32))
    (seq / "poses.txt").write_bytes(poses if poses is not None else b"0 0 0 0 0 0 1\n" * 3)
    if drop:
        (seq / drop).unlink()


V = ["prepare", "vlmaps:{d}/seq", "-o", "{d}/p.h5", "--text-encoder", "table:{table}",
     "--mesh", "{d}/none.ply"]
case("vlmaps-missing-depth-frame", V, 3, ("depth/000001.npy missing (rgb/ has 000001.png)",
                                          "frame 1"),
     make=lambda d: _vlmaps_seq(d, drop="depth/000001.npy"))
case("vlmaps-missing-semantic-frame", V, 3, ("semantic/000002.npy missing", "frame 2"),
     make=lambda d: _vlmaps_seq(d, drop="semantic/000002.npy"))
case("vlmaps-binary-poses", V, 3, ("poses.txt", "UTF-8"),
     make=lambda d: _vlmaps_seq(d, poses=b"\x89PNG\r\n\x1a\n\xff\xfe" * 3))
case("vlmaps-no-folder", ["prepare", "vlmaps:{d}/none", "-o", "{d}/p.h5", "--text-encoder",
                          "table:{table}"], 3, ("none", "no such folder"))
case("mesh-binary-label-names", ["prepare", "mesh:{d}/m.ply", "-o", "{d}/p.h5",
                                 "--text-encoder", "table:{table}", "--label-names",
                                 "{d}/names.txt"], 3, ("names.txt", "UTF-8"),
     make=lambda d: ((d / "names.txt").write_bytes(b"\xff\xfe\x00floor\n"),
                     (d / "m.ply").write_text("ply\n"), None)[2])


# -- non-finite values during mapping: exit 5, frame and stage named ---------------------------------
case("nan-eq1-lr", [*MAP, *MAP_ARGS, "--lr-features", "1e38"], 5,
     ("ds.h5", "frame 0", "eq. (1)", "nothing was written"))
case("nan-algorithm1-lr", [*MAP, *MAP_ARGS, "--lr-decoder", "1e38", "--decoder-iters", "20"],
     5, ("ds.h5", "frame 0", "Algorithm 1"))
case("nan-existing-map-kept", ["map", "{ds}", "-o", "{map}", *MAP_ARGS, "--lr-features",
                               "1e38", "--checkpoint-every", "1"], 5, ("ds.h5", "frame 0"))


# -- the runner -------------------------------------------------------------------------------------
def _fmt(text: str, d: Path) -> str:
    return text.format(d=d, ds=d / "ds.h5", map=d / "map.h5", f3=d / "f3.h5", v2=d / "v2.h5",
                       bad=d / "bad.h5", table=d / "table.npz")


def run_case(c: Case, base: Path, folder: Path) -> None:
    d = folder / "case"
    d.mkdir()
    for name in BASE:
        shutil.copyfile(base / name, d / name)
    if c.make is not None:
        c.make(d)
    args = [_fmt(a, d) for a in c.args]
    before = snapshot(d)
    try:
        res = CliRunner().invoke(app, args, env={"LILMAPS_PROGRESS": "0", **c.env})
    finally:
        if (d / "ro").exists():
            os.chmod(d / "ro", 0o755)
    out = res.output
    assert "Traceback" not in out, out
    assert isinstance(res.exception, SystemExit) or res.exception is None, repr(res.exception)
    assert res.exit_code == c.code, f"exit {res.exit_code}, expected {c.code}:\n{out}"
    errors = [ln for ln in out.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, out
    line = errors[0]
    for name in c.names:
        assert _fmt(name, d) in line, f"{name!r} not in {line!r}"
    assert line.isprintable(), repr(line)  # no raw bytes, no control characters
    after = snapshot(d)
    assert after == before, (f"files changed or added: "
                             f"{sorted(set(after.items()) ^ set(before.items()))}")


@pytest.mark.parametrize("c", CASES, ids=[c.id for c in CASES])
def test_bad_input(c: Case, base: Path, tmp_path: Path) -> None:
    run_case(c, base, tmp_path)


def test_enough_cases() -> None:
    assert len(CASES) >= 150
    assert len({c.id for c in CASES}) == len(CASES)
    commands = {c.args[0] for c in CASES}
    assert {"prepare", "map", "eval", "query", "info", "demo"} <= commands


def test_nan_mid_run_keeps_the_last_good_checkpoint(base: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A run that diverges at frame 2 (its learning rate blown up there) stops with exit 5
    naming frame 2 and eq. (1); the checkpoint after frame 1 stays, the old map too."""
    from lilmaps_cli.mapping import mapper
    from lilmaps_cli.mapping.mapfile import MapState

    d = tmp_path
    for name in ("ds.h5", "map.h5"):
        shutil.copyfile(base / name, d / name)
    real = mapper.map_frame
    seen: list[int] = []

    def diverge_at_frame_2(state, lpc, stage=None):  # type: ignore[no-untyped-def]
        seen.append(1)
        if len(seen) == 3:
            state.cfg.lr_features = 1e38
        return real(state, lpc, stage)

    monkeypatch.setattr(mapper, "map_frame", diverge_at_frame_2)
    before = snapshot(d)
    res = CliRunner().invoke(app, ["map", str(d / "ds.h5"), "-o", str(d / "map.h5"), *MAP_ARGS,
                                   "--checkpoint-every", "1"], env={"LILMAPS_PROGRESS": "0"})
    assert res.exit_code == 5, res.output
    line = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(line) == 1 and "frame 2" in line[0] and "eq. (1)" in line[0], res.output
    assert "the last good checkpoint map.h5.partial is kept" in line[0]
    after = snapshot(d)
    assert {k: after[k] for k in before} == before and set(after) - set(before) == {
        "map.h5.partial"}
    state, _ = MapState.load(d / "map.h5.partial")
    assert state.frames_done == 2


def test_missing_dependencies_exit_4_with_the_hint_intact(base: Path, tmp_path: Path) -> None:
    """A missing model or device is exit 4, its install hint printed verbatim (rich markup
    escaped: ``[clip]`` survives)."""
    import importlib.util

    cases = []
    if importlib.util.find_spec("open_clip") is None:
        cases.append(Case("no-open-clip", ["prepare", "synthetic", "-o", "{d}/p.h5",
                                           "--text-encoder", "openclip:ViT-B-32:openai"], 4,
                          ("pip install 'lilmaps-cli[clip]'",)))
    if not torch.cuda.is_available():
        cases.append(Case("no-cuda", [*MAP, *MAP_ARGS[:-4], "--device", "cuda"], 4, ("cuda",)))
    if not cases:
        pytest.skip("open_clip and CUDA are both available here")
    for i, c in enumerate(cases):
        (tmp_path / str(i)).mkdir()
        run_case(c, base, tmp_path / str(i))
