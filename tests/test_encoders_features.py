"""Per-pixel features from a file (``--encoder features:PATH``) and ``lilmaps encode``,
against hand-written feature files with planted values."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from lilmaps_cli.cli import app
from lilmaps_cli.config import InputConfig, MappingConfig
from lilmaps_cli.datasets.store import DatasetHeader, Frame, open_dataset, write_dataset
from lilmaps_cli.encoders.encode import encode_dataset, spec_with_device
from lilmaps_cli.encoders.features import FeaturesFile, FeaturesWriter, check_features_file
from lilmaps_cli.encoders.input_variants import make_input_source
from lilmaps_cli.encoders.per_pixel import make_pixel_encoder
from lilmaps_cli.encoders.simulated import SimulatedEncoder
from lilmaps_cli.errors import InputFormatError, LilmapsError
from lilmaps_cli.geometry import backproject

# a tiny camera: 8 x 6 pixels, fx = fy = 4, principal point at the image centre
W, H, T, D = 8, 6, 3, 4
KMAT = np.array([[4.0, 0, 4.0], [0, 4.0, 3.0], [0, 0, 1]])
NAMES = ["wall", "floor", "bed", "sofa"]


def _embeddings(dim: int = D) -> np.ndarray:
    e = np.random.default_rng(5).normal(size=(len(NAMES), dim)).astype(np.float32)
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def _dataset(path: Path, *, width=W, height=H, frames=T, dim=D, kmat=KMAT, gt=None,
             rgb=False) -> Path:
    pts, labs = gt if gt is not None else (np.zeros((1, 3), np.float32), np.zeros(1, np.int32))
    hdr = DatasetHeader(source="test:features", label_names=NAMES,
                        label_embeddings=_embeddings(dim), gt_points=pts, gt_labels=labs,
                        intrinsics=kmat, width=width, height=height)
    rng = np.random.default_rng(1)
    frs = [Frame(i, np.eye(4), np.ones((height, width), np.float32),
                 None, rng.integers(0, 255, (height, width, 3), dtype=np.uint8) if rgb else None)
           for i in range(frames)]
    write_dataset(path, hdr, frs)
    return path


def planted(t=T, h=3, w=2, d=D) -> np.ndarray:
    """features[t, i, j] = (t + 1, i + 1, j + 1, 10): every cell of every frame distinct."""
    f = np.zeros((t, h, w, d), np.float32)
    f[..., 0] = np.arange(1, t + 1)[:, None, None]
    f[..., 1] = np.arange(1, h + 1)[None, :, None]
    f[..., 2] = np.arange(1, w + 1)[None, None, :]
    f[..., 3] = 10.0
    return f


def write_features(path: Path, feats, valid=None, *, fmt="lilmaps-features", version=1,
                   encoder="hand-written", dtype=None) -> Path:
    with h5py.File(path, "w") as f:
        if fmt is not None:
            f.attrs["format"] = fmt
        if version is not None:
            f.attrs["version"] = version
        if encoder is not None:
            f.attrs["encoder"] = encoder
        if feats is not None:
            f.create_dataset("features", data=np.asarray(feats, dtype or np.asarray(feats).dtype))
        if valid is not None:
            f.create_dataset("valid", data=valid)
    return path


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


@pytest.fixture()
def ds_path(tmp_path: Path) -> Path:
    return _dataset(tmp_path / "d.h5")


# -- the pixel -> cell rule and the valid mask ------------------------------------------------
def test_each_pixel_takes_its_nearest_cell(ds_path: Path, tmp_path: Path) -> None:
    feats = planted()
    valid = np.ones((T, 3, 2), bool)
    valid[1, 0, 1] = False  # masked: no feature, whatever the file holds there
    feats[1, 0, 1] = np.nan
    path = write_features(tmp_path / "f.h5", feats, valid)
    with open_dataset(ds_path) as ds:
        src = make_input_source(ds, InputConfig(variant="encoder", encoder=f"features:{path}",
                                                pixel_stride=1))
        for t in range(T):
            pc = src(ds.frame(t))
            # pixel (v, u) of the 6 x 8 image -> cell (floor(v * 3 / 6), floor(u * 2 / 8))
            _, rows, cols = backproject(np.ones((H, W), np.float32), KMAT, np.eye(4), 1)
            ci, cj = rows // 2, cols // 4
            keep = ~((t == 1) & (ci == 0) & (cj == 1))
            assert len(pc) == int(keep.sum()) == (H * W if t != 1 else H * W - 2 * 4)
            expect = np.stack([np.full(keep.sum(), t + 1.0), ci[keep] + 1.0, cj[keep] + 1.0,
                               np.full(keep.sum(), 10.0)], 1)
            np.testing.assert_allclose(pc.features, _unit(expect), rtol=0, atol=1e-6)
        # hand-checked corners: pixel (0, 0) -> cell (0, 0); (5, 7) -> (2, 1); (2, 3) -> (1, 0)
        pc = src(ds.frame(2))
        pix = {(int(r), int(c)): k for k, (r, c) in enumerate(zip(rows, cols, strict=True))}
        for (v, u), cell in {(0, 0): (3, 1, 1), (5, 7): (3, 3, 2), (2, 3): (3, 2, 1)}.items():
            np.testing.assert_allclose(pc.features[pix[(v, u)]],
                                       _unit(np.array([*cell, 10.0])), atol=1e-6)


def test_cells_need_not_divide_the_image(ds_path: Path, tmp_path: Path) -> None:
    # 4 x 3 cells on a 6 x 8 image: rows 0,1 -> 0; 2 -> 1; 3,4 -> 2; 5 -> 3 (floor(v * 4 / 6))
    path = write_features(tmp_path / "f.h5", planted(h=4, w=3))
    with FeaturesFile(path, frames=T, dim=D) as ff:
        assert (ff.info.height, ff.info.width, ff.info.dim) == (4, 3, D)
    with open_dataset(ds_path) as ds:
        src = make_input_source(ds, InputConfig(variant="encoder", encoder=f"features:{path}",
                                                pixel_stride=1))
        pc = src(ds.frame(0))
        _, rows, cols = backproject(np.ones((H, W), np.float32), KMAT, np.eye(4), 1)
        got_i = np.rint(pc.features[:, 1] / pc.features[:, 3] * 10).astype(int) - 1
        got_j = np.rint(pc.features[:, 2] / pc.features[:, 3] * 10).astype(int) - 1
        assert got_i.tolist() == [[0, 0, 1, 2, 2, 3][r] for r in rows]
        assert got_j.tolist() == [[0, 0, 0, 1, 1, 1, 2, 2][c] for c in cols]


def test_scale_dtype_and_zero_cells(ds_path: Path, tmp_path: Path) -> None:
    feats = planted()
    feats[0, 2, 0] = 0.0  # all zero: no feature, even without a valid mask
    a = write_features(tmp_path / "a.h5", feats)
    b = write_features(tmp_path / "b.h5", feats * 1000, dtype=np.float16)  # not normalised
    with open_dataset(ds_path) as ds:
        pcs = [make_input_source(ds, InputConfig(variant="encoder", encoder=f"features:{p}",
                                                 pixel_stride=1))(ds.frame(0)) for p in (a, b)]
    assert len(pcs[0]) == len(pcs[1]) == H * W - 2 * 4
    np.testing.assert_allclose(pcs[0].features, pcs[1].features, atol=1e-3)
    with FeaturesFile(b) as ff:
        f0, ok = ff.read(0)
        assert ff.info.dtype == "float16" and f0.dtype == np.float32
        assert ok.tolist() == [[True, True], [True, True], [False, True]]
        assert f0[1, 1].tolist() == [1000.0, 2000.0, 2000.0, 10000.0]


def test_frames_are_read_one_at_a_time(ds_path: Path, tmp_path: Path, monkeypatch) -> None:
    path = write_features(tmp_path / "f.h5", planted())
    with FeaturesFile(path, frames=T, dim=D, check_values=False) as ff:
        reads = []
        real = ff._feats

        class Spy:
            def __getitem__(self, key):
                reads.append(key)
                return real[key]

        ff._feats = Spy()
        f1, _ = ff.read(1)
        assert reads == [1] and f1.shape == (3, 2, D)


# -- checks on open -----------------------------------------------------------------------------
@pytest.mark.parametrize("case, field, message", [
    ("format", "format", "not a lilmaps features file"),
    ("version", "attrs[version]", "written by a newer lilmaps"),
    ("encoder", "encoder", "missing attribute 'encoder'"),
    ("missing", "features", "missing features file array"),
    ("ndim", "features", r"expected a \(T, h, w, D\) array"),
    ("dtype", "features", "expected float values, got int32"),
    ("float64", "features", "expected float16 or float32 values, got float64"),
    ("frames", "features", "2 frames, the dataset has 3"),
    ("dim", "features", "features are 5-D, the dataset's label embeddings are 4-D"),
    ("valid_shape", "valid", r"2 cell rows \(shape \(3, 2, 3\)\), but features has 3"),
    ("valid_dtype", "valid", "expected bool values, got float32"),
    ("nan", "features", r"non-finite feature .* first at index \(2, 1, 0\)"),
])
def test_a_bad_file_is_one_line_naming_file_and_field(ds_path, tmp_path, case, field,
                                                      message) -> None:
    f, valid, kw = planted(), None, {}
    if case == "format":
        kw["fmt"] = "lilmaps-dataset"
    elif case == "version":
        kw["version"] = 2
    elif case == "encoder":
        kw["encoder"] = None
    elif case == "missing":
        f = None
    elif case == "ndim":
        f = f[..., 0]
    elif case == "dtype":
        f = f.astype(np.int32)
    elif case == "float64":
        f = f.astype(np.float64)
    elif case == "frames":
        f = f[:2]
    elif case == "dim":
        f = planted(d=5)
    elif case == "valid_shape":
        valid = np.ones((T, 2, 3), bool)
    elif case == "valid_dtype":
        valid = np.ones((T, 3, 2), np.float32)
    elif case == "nan":
        f[1, 0, 0, 2] = np.inf
        f[1, 2, 1, 0] = np.nan
        valid = np.ones((T, 3, 2), bool)
        valid[1, 0, 0] = False  # masked: allowed
    path = write_features(tmp_path / "bad.h5", f, valid, **kw)
    with open_dataset(ds_path) as ds, pytest.raises(InputFormatError, match=message) as e:
        make_pixel_encoder(f"features:{path}", ds)
    text = str(e.value)
    assert "\n" not in text and str(path) in text and f"field '{field}'" in text
    if case == "nan":
        assert "frame 1" in text


def test_missing_or_non_hdf5_file_and_empty_spec(ds_path: Path, tmp_path: Path) -> None:
    (tmp_path / "x.h5").write_text("not hdf5")
    with open_dataset(ds_path) as ds:
        with pytest.raises(InputFormatError, match="no such features file"):
            make_pixel_encoder(f"features:{tmp_path / 'none.h5'}", ds)
        with pytest.raises(InputFormatError, match="not an HDF5 file"):
            make_pixel_encoder(f"features:{tmp_path / 'x.h5'}", ds)
        with pytest.raises(LilmapsError, match="expected features:PATH"):
            make_pixel_encoder("features:", ds)


# -- the writer and lilmaps encode ------------------------------------------------------------
def _scene(tmp_path: Path, frames: int = 4, name: str = "scene.h5", rgb: bool = False
           ) -> Path:
    """64 x 48 frames of a wall 2 m ahead: left half 'wall', right half 'bed' (GT points every
    2 cm), so the simulated encoder has something to read."""
    w, h = 64, 48
    k = np.array([[32.0, 0, 32.0], [0, 32.0, 24.0], [0, 0, 1]])
    xs, ys = np.meshgrid(np.arange(-2.2, 2.2, 0.02), np.arange(-1.6, 1.6, 0.02))
    pts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 2.0)], 1).astype(np.float32)
    labs = np.where(pts[:, 0] < 0, 0, 2).astype(np.int32)
    path = tmp_path / name
    hdr = DatasetHeader(source="test:scene", label_names=NAMES,
                        label_embeddings=_embeddings(16), gt_points=pts, gt_labels=labs,
                        intrinsics=k, width=w, height=h)
    frs = []
    for i in range(frames):
        pose = np.eye(4)
        pose[0, 3] = 0.05 * i
        depth = np.full((h, w), 2.0, np.float32)
        depth[:8] = 0.0  # no depth: the first row of cells has no feature
        image = np.random.default_rng(i).integers(0, 255, (h, w, 3), dtype=np.uint8)
        frs.append(Frame(i, pose, depth, None, image if rgb else None))
    write_dataset(path, hdr, frs)
    return path


def test_encode_stores_the_simulated_features(tmp_path: Path) -> None:
    scene = _scene(tmp_path)
    out = tmp_path / "feat.h5"
    s32 = encode_dataset(scene, "simulated:downscale=8", tmp_path / "f32.h5", seed=3,
                         dtype="float32")
    s16 = encode_dataset(scene, "simulated:downscale=8", out, seed=3)
    assert (s16.frames, s16.encoded, s16.resumed, s16.grid, s16.dim) == (4, 4, 0, (6, 8), 16)
    with open_dataset(scene) as ds, h5py.File(out) as f, h5py.File(tmp_path / "f32.h5") as g:
        info = check_features_file(f, out, frames=4, dim=16)
        assert (info.dtype, info.has_valid) == ("float16", True)
        assert f.attrs["format"] == "lilmaps-features" and f.attrs["version"] == 1
        assert "simulated:downscale=8" in f.attrs["encoder"] and "seed 3" in f.attrs["encoder"]
        assert "done" not in f and f["features"].chunks == (1, 6, 8, 16)
        enc = SimulatedEncoder(ds, make_pixel_encoder("simulated:downscale=8", ds).cfg, seed=3)
        for i in range(4):
            ref = enc.encode(ds.frame(i))
            assert np.array_equal(g["features"][i], ref)  # float32: exact
            assert np.array_equal(f["features"][i], ref.astype(np.float16))
            assert np.array_equal(f["valid"][i], np.any(ref != 0, axis=-1))
            assert not f["valid"][i][0].any() and f["valid"][i][1:].all()  # pixel rows 0-7: no depth
    assert not (tmp_path / "feat.h5.partial").exists()
    assert s32.file_bytes > s16.file_bytes


def test_encode_resumes_after_an_interruption(tmp_path: Path) -> None:
    scene = _scene(tmp_path, frames=5)
    whole = tmp_path / "whole.h5"
    encode_dataset(scene, "simulated", whole, seed=1)
    out = tmp_path / "f.h5"

    def stop_after_two(done, total, stats):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        encode_dataset(scene, "simulated", out, seed=1, on_progress=stop_after_two)
    assert not out.exists() and (tmp_path / "f.h5.partial").exists()
    with pytest.raises(InputFormatError, match="not a lilmaps features file"):
        FeaturesFile(tmp_path / "f.h5.partial")  # a partial file is not a features file
    s = encode_dataset(scene, "simulated", out, seed=1)
    assert (s.resumed, s.encoded) == (2, 3)
    with h5py.File(whole) as a, h5py.File(out) as b:
        assert np.array_equal(a["features"][()], b["features"][()])
        assert np.array_equal(a["valid"][()], b["valid"][()])
    # a partial file of other settings (another seed) is started afresh
    with pytest.raises(KeyboardInterrupt):
        encode_dataset(scene, "simulated", tmp_path / "g.h5", seed=2, on_progress=stop_after_two)
    s = encode_dataset(scene, "simulated", tmp_path / "g.h5", seed=1)
    assert (s.resumed, s.encoded) == (0, 5)


def test_a_partial_file_of_other_encoder_cells_is_started_afresh(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same spec with another cell grid (the simulated encoder's default cell before it
    followed the image size): the partial file is not continued, so no frame mixes grids."""
    import lilmaps_cli.encoders.simulated as sim

    scene = _scene(tmp_path, frames=4)

    def stop_after_two(done, total, stats):
        if done == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(sim, "CELLS_ACROSS", 8)  # 8 px cells on the 64 px wide frames
    with pytest.raises(KeyboardInterrupt):
        encode_dataset(scene, "simulated", tmp_path / "f.h5", seed=1, on_progress=stop_after_two)
    monkeypatch.undo()
    s = encode_dataset(scene, "simulated", tmp_path / "f.h5", seed=1)
    assert (s.resumed, s.encoded) == (0, 4)
    with h5py.File(tmp_path / "f.h5") as f:
        assert f["features"].shape[1:3] == (48, 64)


def test_encode_some_frames_leaves_the_others_empty(tmp_path: Path) -> None:
    scene = _scene(tmp_path, frames=4)
    out = tmp_path / "f.h5"
    encode_dataset(scene, "simulated", out, frames=[0, 2], dtype="float32")
    with FeaturesFile(out, frames=4, dim=16) as ff:
        assert [bool(ff.read(i)[1].any()) for i in range(4)] == [True, False, True, False]


def test_writer_refuses_float16_overflow_and_nothing_written(tmp_path: Path) -> None:
    w = FeaturesWriter(tmp_path / "f.h5", frames=2, key="k", encoder="test")
    with pytest.raises(LilmapsError, match="float16's range"):
        w.write(0, np.full((1, 1, 2), 1e6, np.float32))
    with pytest.raises(LilmapsError, match="no frame was encoded"):
        w.finish()
    w.close()


def _h5_arrays(path: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    with h5py.File(path) as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset)
                     else None)
    return out


def test_features_map_exactly_like_the_encoder_they_came_from(tmp_path: Path) -> None:
    """Mapping from a float32 features file gives the very map the encoder itself gives."""
    from lilmaps_cli.mapping.mapper import run_mapping

    scene = _scene(tmp_path, frames=3)
    feats = tmp_path / "f.h5"
    encode_dataset(scene, "simulated", feats, seed=0, dtype="float32")
    maps = []
    for name, spec in (("direct", "simulated"), ("file", f"features:{feats}")):
        cfg = MappingConfig(map_iters=4, decoder_iters=3, batch_size=64, threads=1)
        cfg.inputs.variant, cfg.inputs.encoder = "encoder", spec
        s = run_mapping(scene, tmp_path / f"{name}.h5", cfg)
        maps.append((s.known_features, _h5_arrays(tmp_path / f"{name}.h5")))
    assert maps[0][0] == maps[1][0] > 0
    assert maps[0][1].keys() == maps[1][1].keys()
    for k in maps[0][1]:
        assert np.array_equal(maps[0][1][k], maps[1][1][k]), k


def test_spec_with_device() -> None:
    assert spec_with_device("maskclip:ViT-B-16:openai", "cuda") == \
        "maskclip:ViT-B-16:openai,device=cuda"
    assert spec_with_device("maskclip:ViT-B-16:openai,device=cpu", "cuda") == \
        "maskclip:ViT-B-16:openai,device=cpu"
    assert spec_with_device("maskclip:ViT-B-16:openai", "auto") == "maskclip:ViT-B-16:openai"
    assert spec_with_device("simulated:noise=0", "cuda") == "simulated:noise=0"


def test_encode_command(tmp_path: Path) -> None:
    scene = _scene(tmp_path, frames=2)
    runner = CliRunner()
    out = tmp_path / "f.h5"
    r = runner.invoke(app, ["encode", str(scene), "-o", str(out), "--encoder",
                            "simulated:noise=0.05", "--seed", "4"])
    assert r.exit_code == 0, r.output
    assert "48 x 64 x 16 float16" in r.output  # 64 px wide: 1 px per cell
    with FeaturesFile(out, frames=2, dim=16) as ff:
        assert ff.info.encoder.startswith("simulated:noise=0.05")
    r = runner.invoke(app, ["map", str(scene), "-o", str(tmp_path / "m.h5"), "--input",
                            "encoder", "--encoder", f"features:{out}", "--map-iters", "2",
                            "--decoder-iters", "2", "--threads", "1"])
    assert r.exit_code == 0, r.output
    for args, code, text in (
            (["--encoder", f"features:{out}"], 2, "lilmaps encode runs simulated"),
            (["--dtype", "float64"], 2, "float16 or float32"),
            (["--encoder", "simulated:nope=1"], 2, "unknown option")):
        r = runner.invoke(app, ["encode", str(scene), "-o", str(tmp_path / "x.h5"), *args])
        assert r.exit_code == code and text in r.output, r.output
    # a features file for another dataset (other frame count) is one clear line
    other = _scene(tmp_path, frames=3, name="other.h5")
    r = runner.invoke(app, ["map", str(other), "-o", str(tmp_path / "m2.h5"), "--input",
                            "encoder", "--encoder", f"features:{out}"])
    assert r.exit_code == 3 and "2 frames, the dataset has 3" in r.output, r.output


def test_the_docs_example_writes_a_features_file_that_maps(tmp_path: Path) -> None:
    """docs/formats.md's 15-line export from any torch model returning (D, h, w) maps."""
    import torch

    readme = (Path(__file__).resolve().parents[1] / "docs" / "formats.md").read_text(
        encoding="utf-8")
    code = next(b for b in readme.split("```python")[1:] if "lilmaps-features example" in b)
    namespace: dict = {}
    exec(code.split("```")[0], namespace)  # the page's own example
    scene = _scene(tmp_path, frames=3, rgb=True)
    conv = torch.nn.Conv2d(3, 16, 8, stride=8)  # a stand-in encoder: (16, 6, 8) per image
    torch.nn.init.normal_(conv.weight, generator=torch.Generator().manual_seed(0))

    def model(x):
        return conv(x)[0]

    out = tmp_path / "f.h5"
    namespace["export_features"](model, dataset=str(scene), out=str(out), what="conv 8x8")
    with FeaturesFile(out, frames=3, dim=16) as ff, open_dataset(scene) as ds:
        assert (ff.info.height, ff.info.width, ff.info.encoder) == (6, 8, "conv 8x8")
        f1, ok = ff.read(1)
        rgb = torch.from_numpy(ds.frame(1).rgb).permute(2, 0, 1)[None].float() / 255
        with torch.no_grad():
            ref = model(rgb).permute(1, 2, 0).numpy()
        np.testing.assert_array_equal(f1, ref.astype(np.float16).astype(np.float32))
        assert ok.all()
        pc = make_input_source(ds, InputConfig(variant="encoder", encoder=f"features:{out}"))(
            ds.frame(1))
        assert len(pc) > 0 and pc.palette.shape[1] == 16
