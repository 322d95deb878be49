"""MaskCLIP end to end on real open_clip ViTs built with random weights (``pretrained=None``):
the code path is the real one, only the weights are not. ``nox -s clip`` installs the one
torch / torchvision / open_clip combination that imports offline here and runs these; in the
default suite they skip (open_clip does not import beside the CPU torch build)."""

from __future__ import annotations

import copy
from pathlib import Path

import h5py
import numpy as np
import pytest

pytestmark = pytest.mark.clip
open_clip = pytest.importorskip("open_clip")
torch = pytest.importorskip("torch")

from typer.testing import CliRunner  # noqa: E402

from lilmaps_cli.cli import app  # noqa: E402
from lilmaps_cli.config import InputConfig  # noqa: E402
from lilmaps_cli.datasets.store import (  # noqa: E402
    DatasetHeader,
    Frame,
    open_dataset,
    write_dataset,
)
from lilmaps_cli.encoders.features import FeaturesWriter, check_features_file  # noqa: E402
from lilmaps_cli.encoders.input_variants import make_input_source  # noqa: E402
from lilmaps_cli.encoders.maskclip import (  # noqa: E402
    MaskClipEncoder,
    tokens_before_last_block,
)
from lilmaps_cli.geometry import backproject  # noqa: E402

ARCHS = {"ViT-B-32": 32, "ViT-B-16": 16}


@pytest.fixture(scope="module", params=list(ARCHS))
def vit(request):
    """(arch, patch, the model's image tower) with open_clip's random initialisation."""
    torch.manual_seed(0)
    model = open_clip.create_model(request.param, pretrained=None)
    return request.param, ARCHS[request.param], model.visual.eval()


def _frame(h: int, w: int, index: int = 0, seed: int = 0) -> Frame:
    rgb = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    return Frame(index, np.eye(4), np.full((h, w), 2.0, np.float32), None, rgb)


def test_feature_map_shape_per_patch_size(vit) -> None:
    arch, patch, visual = vit
    enc = MaskClipEncoder(visual, name=f"maskclip:{arch}:random", short_side=64)
    assert enc.patch == (patch, patch) and enc.dim == 512
    # 48 x 64 image, short side 64: input 64 x 85 -> multiples of the patch
    out = enc.encode(_frame(48, 64))
    expect = {32: (2, 3), 16: (4, 5)}[patch]
    assert out.shape == (*expect, 512) and out.dtype == np.float32
    assert np.isfinite(out).all()
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-5)
    # the default input is twice the model's training size on the short side
    default = MaskClipEncoder(visual, name=arch)
    assert default.short_side == 448


def test_tokens_match_open_clips_own_forward(vit) -> None:
    """The blocks before the last run exactly as in open_clip's own forward (batch-first or
    not), at the model's native size where no positional interpolation happens."""
    arch, patch, visual = vit
    if not hasattr(visual, "forward_intermediates"):
        pytest.skip("this open_clip has no forward_intermediates")
    img = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(1))
    n = len(visual.transformer.resblocks)
    with torch.no_grad():
        ours, grid = tokens_before_last_block(visual, img)
        ref = visual.forward_intermediates(img, indices=[n - 2], intermediates_only=True,
                                           normalize_intermediates=False, output_fmt="NLC",
                                           output_extra_tokens=True)
    assert grid == (224 // patch, 224 // patch)
    torch.testing.assert_close(ours[:, 1:], ref["image_intermediates"][0])
    torch.testing.assert_close(ours[:, :1], ref["image_intermediates_prefix"][0])


def test_a_feature_planted_in_one_patch_lands_on_that_patchs_pixels(vit, tmp_path) -> None:
    arch, patch, visual = vit
    visual = copy.deepcopy(visual)
    with torch.no_grad():  # no token mixing before the last block, no position signal:
        for blk in visual.transformer.resblocks[:-1]:  # a patch's feature is its pixels'
            blk.attn.out_proj.weight.zero_()
            blk.attn.out_proj.bias.zero_()
        visual.positional_embedding.zero_()
    h, w = 64, 96  # short side 64: the model sees the image at its own size
    gh, gw = h // patch, w // patch
    pi, pj = gh - 1, gw - 2  # the planted patch
    rgb = np.full((h, w, 3), 128, np.uint8)
    rgb[pi * patch:(pi + 1) * patch, pj * patch:(pj + 1) * patch] = np.random.default_rng(
        2).integers(0, 255, (patch, patch, 3))
    enc = MaskClipEncoder(visual, name=arch, short_side=64)
    feats = enc.encode(Frame(0, np.eye(4), np.full((h, w), 2.0, np.float32), None, rgb))
    assert feats.shape == (gh, gw, 512)
    others = np.ones((gh, gw), bool)
    others[pi, pj] = False
    np.testing.assert_allclose(feats[others], np.broadcast_to(feats[0, 0], (others.sum(), 512)),
                               atol=1e-4)
    assert float(feats[pi, pj] @ feats[0, 0]) < 0.99

    # through a features file and the encoder input: exactly the patch's pixels carry it
    ds_path = tmp_path / "d.h5"
    k = np.array([[48.0, 0, w / 2], [0, 48.0, h / 2], [0, 0, 1]])
    emb = np.random.default_rng(3).normal(size=(2, 512)).astype(np.float32)
    write_dataset(ds_path, DatasetHeader("test", ["a", "b"], emb, np.zeros((1, 3), np.float32),
                                         np.zeros(1, np.int32), k, w, h),
                  [Frame(0, np.eye(4), np.full((h, w), 2.0, np.float32))])
    writer = FeaturesWriter(tmp_path / "f.h5", frames=1, key="k", encoder=arch,
                            dtype="float32")
    writer.write(0, feats)
    path = writer.finish()
    with open_dataset(ds_path) as ds:
        pc = make_input_source(ds, InputConfig(variant="encoder", encoder=f"features:{path}",
                                               pixel_stride=1))(ds.frame(0))
    _, rows, cols = backproject(np.full((h, w), 2.0, np.float32), k, np.eye(4), 1)
    hit = pc.features @ feats[pi, pj] > 0.9999
    inside = ((rows // patch == pi) & (cols // patch == pj))
    assert hit.sum() == patch * patch and np.array_equal(hit, inside)


def test_batch_equals_single_images(vit) -> None:
    arch, _, visual = vit
    enc = MaskClipEncoder(visual, name=arch, short_side=64)
    frames = [_frame(48, 64, i, seed=i) for i in range(3)]
    batch = enc.encode_batch(frames)
    for fr, b in zip(frames, batch, strict=True):
        np.testing.assert_allclose(b, enc.encode(fr), atol=2e-5)
    assert not np.allclose(batch[0], batch[1])


def _rgb_dataset(path: Path, frames: int = 3, h: int = 48, w: int = 64) -> Path:
    k = np.array([[32.0, 0, w / 2], [0, 32.0, h / 2], [0, 0, 1]])
    emb = np.random.default_rng(4).normal(size=(3, 512)).astype(np.float32)
    hdr = DatasetHeader("test:rgb", ["wall", "floor", "chair"], emb,
                        np.zeros((1, 3), np.float32), np.zeros(1, np.int32), k, w, h,
                        text_encoder="openclip:ViT-B-32:random")
    frs = []
    for i in range(frames):
        fr = _frame(h, w, i, seed=10 + i)
        fr.pose = np.eye(4)
        fr.pose[0, 3] = 0.1 * i
        frs.append(fr)
    write_dataset(path, hdr, frs)
    return path


def test_lilmaps_encode_with_maskclip_writes_a_file_map_reads(tmp_path: Path) -> None:
    ds_path = _rgb_dataset(tmp_path / "d.h5")
    feats = tmp_path / "f.h5"
    runner = CliRunner()
    spec = "maskclip:ViT-B-32:random,short_side=64"
    r = runner.invoke(app, ["encode", str(ds_path), "--encoder", spec, "-o", str(feats),
                            "--device", "cpu", "--batch-size", "2"])
    assert r.exit_code == 0, r.output
    with h5py.File(feats) as f:
        info = check_features_file(f, feats, frames=3, dim=512)
        assert (info.height, info.width, info.dtype) == (2, 3, "float16")
        assert f["valid"][()].all() and spec in info.encoder
        stored = f["features"][()].astype(np.float32)
    np.testing.assert_allclose(np.linalg.norm(stored, axis=-1), 1.0, atol=2e-3)
    assert not np.allclose(stored[0], stored[1], atol=1e-2)  # each frame its own map
    m = tmp_path / "m.h5"
    r = runner.invoke(app, ["map", str(ds_path), "-o", str(m), "--input", "encoder",
                            "--encoder", f"features:{feats}", "--map-iters", "3",
                            "--decoder-iters", "3", "--threads", "1"])
    assert r.exit_code == 0, r.output
    from lilmaps_cli.mapheader import read_map_header

    with h5py.File(m) as f:
        stats = read_map_header(f, m).stats
    assert stats["frames"] == 3 and stats["known_features"] >= 1
