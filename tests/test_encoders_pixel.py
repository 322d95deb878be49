"""Per-pixel encoders: the simulated LSeg-like encoder, MaskCLIP and the spec factory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lilmaps_cli.config import InputConfig
from lilmaps_cli.datasets.store import DatasetHeader, Frame, open_dataset, write_dataset
from lilmaps_cli.encoders.input_variants import make_input_source
from lilmaps_cli.encoders.per_pixel import make_pixel_encoder
from lilmaps_cli.encoders.simulated import (
    SimulatedConfig,
    SimulatedEncoder,
    builtin_pairs,
    confusable_labels,
    dominant_neighbour,
    hashed_uniform,
    label_segments,
    resolved_downscale,
)
from lilmaps_cli.errors import DependencyError, InputFormatError, LilmapsError
from lilmaps_cli.geometry import intrinsics_from_hfov

W, H = 320, 240
KMAT = intrinsics_from_hfov(W, H, 90.0)  # fx = 160


@pytest.fixture(scope="module")
def clip_labels(matterport_clip):
    names, emb = matterport_clip
    return names, emb


def _dataset(path: Path, names, emb, *, semantic: bool = True, gt=None):
    pts, labs = gt if gt is not None else (np.zeros((1, 3), np.float32), np.zeros(1, np.int32))
    hdr = DatasetHeader(source="test", label_names=list(names), label_embeddings=emb,
                        gt_points=pts, gt_labels=labs, intrinsics=KMAT, width=W, height=H)
    fr = Frame(0, np.eye(4), np.ones((H, W), np.float32),
               np.zeros((H, W), np.int32) if semantic else None)
    write_dataset(path, hdr, [fr])
    return open_dataset(path)


@pytest.fixture(scope="module")
def ds(tmp_path_factory, clip_labels):
    names, emb = clip_labels
    d = _dataset(tmp_path_factory.mktemp("sim") / "d.h5", names, emb)
    yield d
    d.close()


def _box(dist: float, width_m: float, height_m: float) -> tuple[slice, slice]:
    """Pixel box of a centred, frontal rectangle of the given size at ``dist``."""
    fx = KMAT[0, 0]
    hw, hh = fx * width_m / dist / 2, fx * height_m / dist / 2
    return (slice(int(H / 2 - hh), int(H / 2 + hh)), slice(int(W / 2 - hw), int(W / 2 + hw)))


def wall_with_picture(names, dist: float, size=(1.6, 1.2), index: int = 0) -> Frame:
    depth = np.full((H, W), dist, np.float32)
    sem = np.full((H, W), names.index("wall"), np.int32)
    sem[_box(dist, *size)] = names.index("picture")
    return Frame(index, np.eye(4), depth, sem)


def tilted_bed(names, angle_deg: float, index: int = 0, dist: float = 2.5) -> Frame:
    """A plane through (0, 0, dist) whose normal is ``angle_deg`` off the optical axis;
    a bed in the central region, floor around it."""
    a = np.radians(angle_deg)
    n = np.array([0.0, np.sin(a), -np.cos(a)])
    v, u = np.mgrid[0:H, 0:W]
    ray = np.stack([(u + 0.5 - KMAT[0, 2]) / KMAT[0, 0], (v + 0.5 - KMAT[1, 2]) / KMAT[1, 1],
                    np.ones((H, W))], -1)
    with np.errstate(divide="ignore"):
        z = (n @ np.array([0.0, 0.0, dist])) / (ray @ n)
    depth = np.where((z > 0) & (z < 8), z, 0).astype(np.float32)
    sem = np.full((H, W), names.index("floor"), np.int32)
    sem[H // 4: 3 * H // 4, W // 4: 3 * W // 4] = names.index("bed")
    return Frame(index, np.eye(4), depth, sem)


def room(names, index: int = 0, shift: float = 0.0) -> Frame:
    """A wall at 3 m with a picture, a bed, a chair and a tiny object; floor below."""
    depth = np.full((H, W), 3.0, np.float32)
    sem = np.full((H, W), names.index("wall"), np.int32)
    dx = int(shift)
    sem[180:, :] = names.index("floor")
    depth[180:, :] = 2.0
    sem[40:90, 120 + dx:190 + dx] = names.index("picture")
    sem[140:240, 0 + dx:150 + dx] = names.index("bed")
    depth[140:240, 0 + dx:150 + dx] = 1.8
    sem[120:200, 220 + dx:260 + dx] = names.index("chair")
    depth[120:200, 220 + dx:260 + dx] = 2.4
    sem[20:24, 20:24] = names.index("other")
    depth[:8, :] = 0.0  # no depth: no feature (the first row of cells)
    return Frame(index, np.eye(4), depth, sem)


def _rate(enc: SimulatedEncoder, frames, true_label: int, read_label: int) -> float:
    """Fraction of frames in which the segment of ``true_label`` is read as ``read_label``."""
    hits = []
    for fr in frames:
        r = enc.read(fr)
        seg = r.seg_label == true_label
        assert seg.sum() == 1
        hits.append(bool(r.seg_read[seg][0] == read_label))
    return float(np.mean(hits))


# -- shape, determinism, zero cells ---------------------------------------------------------
def test_output_shape_normalisation_and_zero_cells(ds, clip_labels) -> None:
    names, _ = clip_labels
    enc = make_pixel_encoder("simulated", ds, seed=3)
    assert enc.name == "simulated" and enc.dim == 512
    f = enc.encode(room(names))
    assert f.shape == (60, 80, 512) and f.dtype == np.float32  # 80 cells across
    norms = np.linalg.norm(f, axis=-1)
    assert np.all((np.abs(norms - 1) < 1e-4) | (norms == 0))
    assert np.all(norms[:2] == 0)  # rows 0..7 have no depth: two cell rows of 4 px, empty
    assert np.all(norms[2:] > 0.99)


def test_deterministic_per_seed_and_frame(ds, clip_labels) -> None:
    names, _ = clip_labels
    a = make_pixel_encoder("simulated", ds, seed=1).encode(room(names, index=4))
    b = make_pixel_encoder("simulated", ds, seed=1).encode(room(names, index=4))
    c = make_pixel_encoder("simulated", ds, seed=2).encode(room(names, index=4))
    d = make_pixel_encoder("simulated", ds, seed=1).encode(room(names, index=5))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c) and not np.allclose(a, d)


def test_without_errors_argmax_is_the_majority_label_of_interior_cells(ds, clip_labels
                                                                       ) -> None:
    names, emb = clip_labels
    enc = make_pixel_encoder("simulated:confusion=0,miss=0,noise=0", ds, seed=0)
    fr = room(names)
    f = enc.encode(fr)
    gh, gw, _ = f.shape
    cells = fr.semantic.reshape(gh, H // gh, gw, W // gw).transpose(0, 2, 1, 3)
    cells = cells.reshape(gh, gw, -1)
    uniform = (cells == cells[..., :1]).all(-1)
    interior = np.zeros_like(uniform)  # a cell whose 3x3 neighbourhood is one label
    lab = cells[..., 0]
    for i in range(1, gh - 1):
        for j in range(1, gw - 1):
            block = lab[i - 1:i + 2, j - 1:j + 2]
            interior[i, j] = uniform[i - 1:i + 2, j - 1:j + 2].all() and (block == lab[i, j]).all()
    interior[:2] = False  # rows with invalid depth next to them
    assert interior.sum() > 300
    arg = np.argmax(f @ emb.T, axis=-1)
    np.testing.assert_array_equal(arg[interior], lab[interior])
    # without the view drift those features are exactly the label embeddings
    still = make_pixel_encoder("simulated:confusion=0,miss=0,noise=0,drift=0", ds, seed=0)
    np.testing.assert_allclose(still.encode(fr)[interior], emb[lab[interior]], atol=1e-5)
    # the drift moves a label's embedding by about drift^2 / 2 in cosine distance
    moved = 1 - np.sum(f[interior] * emb[lab[interior]], axis=-1)
    assert 0.01 < moved.mean() < 0.03


# -- the paper's failure modes ------------------------------------------------------------
def test_picture_read_as_wall_more_often_from_far(ds, clip_labels) -> None:
    names, emb = clip_labels
    enc = SimulatedEncoder(ds, SimulatedConfig(miss=0.0, coherence=0.0), seed=0)
    wall, pic = names.index("wall"), names.index("picture")
    near = _rate(enc, [wall_with_picture(names, 1.5, index=i) for i in range(60)], pic, wall)
    far = _rate(enc, [wall_with_picture(names, 5.0, index=i) for i in range(60)], pic, wall)
    assert near < 0.3 and far > 0.5 and far > near + 0.35
    # the probability itself grows with distance
    p = [float(enc.read(wall_with_picture(names, d)).p_pair[1]) for d in (1.0, 2.0, 3.5, 5.0)]
    assert p[0] < 0.05 and all(b > a for a, b in zip(p, p[1:], strict=False))
    # the misreading shows in the features: the picture's centre cell looks like wall
    hits = []
    for i in range(30):
        fr = wall_with_picture(names, 5.0, index=i)
        f = enc.encode(fr)
        hits.append(np.argmax(f[15, 20] @ emb.T) == wall)
    assert np.mean(hits) > 0.5


def test_bed_read_as_sofa_more_often_from_oblique_views(ds, clip_labels) -> None:
    names, _ = clip_labels
    enc = SimulatedEncoder(ds, SimulatedConfig(miss=0.0, coherence=0.0), seed=0)
    bed, sofa = names.index("bed"), names.index("sofa")
    frontal = _rate(enc, [tilted_bed(names, 0, index=i) for i in range(60)], bed, sofa)
    oblique = _rate(enc, [tilted_bed(names, 80, index=i) for i in range(60)], bed, sofa)
    assert frontal < 0.05 and oblique > 0.3
    readings = [enc.read(tilted_bed(names, a)) for a in (40, 55, 65, 80)]
    p = [float(r.p_pair[r.seg_label == bed][0]) for r in readings]
    assert p[0] == 0.0 and all(b > a for a, b in zip(p, p[1:], strict=False))
    r0, r1 = enc.read(tilted_bed(names, 0)), enc.read(tilted_bed(names, 65))
    ang0 = r0.seg_angle[r0.seg_label == bed][0]
    ang1 = r1.seg_angle[r1.seg_label == bed][0]
    assert ang0 < 20 and 55 < ang1 < 75  # normals from the depth image by finite differences


def test_small_objects_are_missed_more_than_large_ones(ds, clip_labels) -> None:
    names, _ = clip_labels
    enc = SimulatedEncoder(ds, SimulatedConfig(confusion=0.0, coherence=0.0), seed=0)
    wall, pic = names.index("wall"), names.index("picture")
    # 0.1 m at 3 m: about 30 of the 320x240 image's pixels, an eighth of the 256-pixel
    # threshold (16 cells of 4x4 pixels: 80 cells across)
    small = [wall_with_picture(names, 3.0, size=(0.1, 0.1), index=i) for i in range(60)]
    large = [wall_with_picture(names, 3.0, size=(1.5, 1.0), index=i) for i in range(60)]
    assert _rate(enc, small, pic, wall) > 0.6  # missed: reads as the wall it hangs on
    assert _rate(enc, large, pic, wall) == 0.0
    r = enc.read(small[0])
    assert r.seg_area[r.seg_label == pic][0] < 200 and r.p_miss[r.seg_label == pic][0] > 0.7


def test_errors_are_coherent_per_segment_and_across_frames(ds, clip_labels) -> None:
    names, _ = clip_labels
    wall, pic = names.index("wall"), names.index("picture")

    def picture_read(enc: SimulatedEncoder, fr: Frame) -> int:
        r = enc.read(fr)
        return int(r.seg_read[r.seg_label == pic][0])

    enc = SimulatedEncoder(ds, SimulatedConfig(miss=0.0, coherence=1.0), seed=0)
    frames = [wall_with_picture(names, 4.0, index=i) for i in range(20)]
    assert len({picture_read(enc, fr) for fr in frames}) == 1  # same object, same place
    # ... but over objects (seeds) the rate is still the model's probability
    r = enc.read(frames[0])
    p = float(r.p_pair[r.seg_label == pic][0])
    rates = [picture_read(SimulatedEncoder(ds, SimulatedConfig(miss=0.0, coherence=1.0),
                                           seed=s), frames[0]) == wall for s in range(200)]
    assert 0.3 < p < 0.8 and abs(np.mean(rates) - p) < 0.12
    # a misreading covers the whole segment
    inside = r.segment == np.flatnonzero(r.seg_label == pic)[0]
    assert len(np.unique(r.read[inside])) == 1


def test_features_of_one_object_stay_within_tau_and_few_are_unique(ds, clip_labels) -> None:
    names, _ = clip_labels
    enc = make_pixel_encoder("simulated", ds, seed=0)
    fr = room(names)
    f = enc.encode(fr)
    wall_cells = f[2:9, 25:40].reshape(-1, 512)  # interior of the wall, right of the picture
    d = 1 - wall_cells @ wall_cells.T
    assert d.max() < 0.02  # one object: within the paper's tau
    feats = np.concatenate([enc.encode(room(names, index=i, shift=3 * i)).reshape(-1, 512)
                            for i in range(8)])
    feats = feats[np.linalg.norm(feats, axis=1) > 0]
    kept: list[np.ndarray] = []
    for x in feats:  # greedy Unique with tau = 0.02 (Algorithm 1)
        if not kept or (1 - np.stack(kept) @ x).min() >= 0.02:
            kept.append(x)
    assert len(feats) > 9000 and 5 <= len(kept) < 0.05 * len(feats)


def test_view_drift_is_smooth_in_time_and_bounded(ds, clip_labels) -> None:
    _, emb = clip_labels
    enc = SimulatedEncoder(ds, SimulatedConfig(drift=0.2, drift_frames=30), seed=0)

    def dist(a, b):
        return 1 - np.sum(a * b, axis=1)

    e0, e1, e30 = (enc.view_embeddings(i) for i in (0, 1, 30))
    np.testing.assert_allclose(np.linalg.norm(e0, axis=1), 1, atol=1e-5)
    assert dist(e0, e1).max() < 0.002  # neighbouring frames: the same features
    assert 0.03 < dist(e0, e30).mean() < 0.05  # drift^2 = 0.04 one knot apart
    assert 0.015 < dist(e0, emb).mean() < 0.025  # drift^2 / 2 from the text embedding
    # each label still reads as itself
    assert (np.argmax(e30 @ emb.T, axis=1) == np.arange(len(emb))).all()
    np.testing.assert_array_equal(SimulatedEncoder(ds, SimulatedConfig(drift=0), seed=0)
                                  .view_embeddings(7), enc.embeddings)


# -- truth from GT points ----------------------------------------------------------------------
def test_truth_from_gt_points_without_semantic_images(tmp_path: Path, clip_labels) -> None:
    names, emb = clip_labels
    g = np.mgrid[-4:4:0.02, -3:3:0.02].reshape(2, -1).T
    pts = np.c_[g, np.full(len(g), 3.0)].astype(np.float32)  # the wall plane z = 3
    in_pic = (np.abs(g[:, 0]) < 0.8) & (np.abs(g[:, 1]) < 0.6)
    labs = np.where(in_pic, names.index("picture"), names.index("wall")).astype(np.int32)
    d = _dataset(tmp_path / "gt.h5", names, emb, semantic=False, gt=(pts, labs))
    try:
        enc = SimulatedEncoder(d, SimulatedConfig(confusion=0, miss=0), seed=0)
        sem_frame = wall_with_picture(names, 3.0)
        r = enc.read(Frame(0, np.eye(4), sem_frame.depth, None))
        expected = sem_frame.semantic[::2, ::2]
        assert np.mean(r.truth == expected) > 0.97
        far = Frame(1, np.eye(4), np.full((H, W), 6.0, np.float32), None)
        assert np.all(enc.read(far).truth == -1)  # nothing within the cut-off
        assert np.all(enc.encode(far) == 0)
    finally:
        d.close()


def test_truth_prefers_gt_points_to_noisy_semantic_images(tmp_path: Path, clip_labels) -> None:
    """A dataset's semantic images carry their own errors (the SEM input's): the encoder
    reads the GT points where they are, the semantic image only where they are not."""
    names, emb = clip_labels
    g = np.mgrid[-4:0:0.02, -3:3:0.02].reshape(2, -1).T  # GT covers the left half only
    pts = np.c_[g, np.full(len(g), 3.0)].astype(np.float32)
    labs = np.full(len(g), names.index("wall"), np.int32)
    d = _dataset(tmp_path / "gt.h5", names, emb, semantic=True, gt=(pts, labs))
    try:
        enc = SimulatedEncoder(d, SimulatedConfig(confusion=0, miss=0), seed=0)
        depth = np.full((H, W), 3.0, np.float32)
        wrong = np.full((H, W), names.index("door"), np.int32)  # the image says door
        truth = enc.read(Frame(0, np.eye(4), depth, wrong)).truth
        left, right = truth[:, : W // 4 - 2], truth[:, W // 4 + 2:]
        assert (left == names.index("wall")).all()
        assert (right == names.index("door")).all()
    finally:
        d.close()


# -- building blocks ----------------------------------------------------------------------
def test_builtin_pairs_match_names_present() -> None:
    target, driver = builtin_pairs(["Wall", "picture", "bed", "couch", "chair"])
    assert target.tolist() == [-1, 0, 3, -1, -1] and driver.tolist() == [0, 1, 2, 0, 0]
    target, _ = builtin_pairs(["picture", "bed", "chair"])
    assert (target == -1).all()


def test_confusable_labels_come_from_the_embeddings(clip_labels) -> None:
    names, emb = clip_labels
    cand, cum = confusable_labels(emb, 2)
    assert names.index("bed") in cand[names.index("sofa")]
    assert names.index("desk") in cand[names.index("table")]
    assert (cand != np.arange(len(names))[:, None]).all()
    np.testing.assert_allclose(cum[:, -1], 1.0)
    assert (np.diff(cum, axis=1) >= 0).all()


def test_segments_and_their_backgrounds() -> None:
    truth = np.array([[0, 0, 0, 0],
                      [0, 1, 1, 0],
                      [0, 0, 0, 2],
                      [3, 3, -1, 2]])
    seg, lab = label_segments(truth)
    assert len(lab) == 4 and sorted(lab.tolist()) == [0, 1, 2, 3]
    nb = dominant_neighbour(seg, len(lab))
    zero = seg[0, 0]
    assert nb[seg[1, 1]] == zero and nb[seg[3, 0]] == zero and nb[seg[2, 3]] == zero
    assert nb[zero] in (seg[1, 1], seg[2, 3], seg[3, 0])
    u = hashed_uniform(7, np.arange(1000))
    assert 0 < u.min() and u.max() < 1 and abs(u.mean() - 0.5) < 0.05
    np.testing.assert_array_equal(u, hashed_uniform(7, np.arange(1000)))


# -- factory and plumbing -------------------------------------------------------------------
def test_spec_options_and_errors(ds) -> None:
    enc = make_pixel_encoder("simulated:downscale=4,noise=0.05,confusion=0.1", ds, seed=0)
    assert isinstance(enc, SimulatedEncoder)
    assert enc.cfg.downscale == 4 and enc.cfg.noise == 0.05 and enc.grid == (60, 80)
    for spec, match in [("simulated:bogus=1", "unknown option"),
                        ("simulated:noise=lots", "not float"),
                        ("simulated:noise", "not key=value"),
                        ("simulated:miss=2", "invalid value for miss"),
                        ("lseg", "unknown per-pixel encoder"),
                        ("maskclip:ViT-B-16", "maskclip:ARCH:WEIGHTS")]:
        with pytest.raises(LilmapsError, match=match):
            make_pixel_encoder(spec, ds, seed=0)


def test_semantic_out_of_range_is_a_clear_error(ds, clip_labels) -> None:
    names, _ = clip_labels
    fr = room(names)
    fr.semantic[5, 5] = 99
    with pytest.raises(InputFormatError, match="out of range"):
        make_pixel_encoder("simulated", ds, seed=0).encode(fr)


def test_encoder_input_variant_uses_the_simulated_encoder(ds) -> None:
    src = make_input_source(ds, InputConfig(variant="encoder", encoder="simulated",
                                            pixel_stride=4), seed=0)
    pc = src(ds.frame(0))  # the stored frame: a wall at 1 m, all label 0
    assert len(pc) == (H // 4) * (W // 4)
    np.testing.assert_allclose(np.linalg.norm(pc.palette[np.unique(pc.index)], axis=1), 1,
                               atol=1e-5)
    assert (pc.features @ ds.label_embeddings.T).argmax(1).tolist() == [0] * len(pc)


def _open_clip_missing() -> bool:
    try:
        import open_clip  # noqa: F401
    except Exception:
        return True
    return False


@pytest.mark.skipif(not _open_clip_missing(), reason="open_clip is installed here")
def test_maskclip_without_open_clip_says_how_to_install(ds) -> None:
    with pytest.raises(DependencyError, match=r"pip install 'lilmaps-cli\[clip\]'"):
        make_pixel_encoder("maskclip:ViT-B-16:openai", ds, seed=0)


# -- MaskCLIP -----------------------------------------------------------------------------------
def _tiny_vit(torch, width=32, patch=8, image=32, layers=2, out=16, batch_first=False):
    """A stand-in with open_clip's VisionTransformer attribute layout (blocks of
    ``nn.MultiheadAttention``, sequence-first as in older open_clip releases or batch-first
    as in newer ones), randomly initialised from a fixed seed."""
    nn = torch.nn

    class Block(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.ln_1, self.ln_2 = nn.LayerNorm(width), nn.LayerNorm(width)
            self.attn = nn.MultiheadAttention(width, 4, batch_first=batch_first)
            self.mlp = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(),
                                     nn.Linear(2 * width, width))

        def forward(self, x):
            y = self.ln_1(x)
            x = x + self.attn(y, y, y, need_weights=False)[0]
            return x + self.mlp(self.ln_2(x))

    class Tower(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            g = image // patch
            self.image_size, self.patch_size, self.grid_size = (image, image), (patch, patch), (g, g)
            self.conv1 = nn.Conv2d(3, width, patch, patch, bias=False)
            self.class_embedding = nn.Parameter(torch.randn(width))
            self.positional_embedding = nn.Parameter(torch.randn(g * g + 1, width))
            self.ln_pre, self.ln_post = nn.LayerNorm(width), nn.LayerNorm(width)
            self.transformer = nn.Module()
            self.transformer.resblocks = nn.ModuleList([Block() for _ in range(layers)])
            if batch_first:
                self.transformer.batch_first = True
            self.proj = nn.Parameter(torch.randn(width, out))
            self.attn_pool = None

    torch.manual_seed(0)
    return Tower()


def test_maskclip_dense_features_with_a_stand_in_vit(clip_labels) -> None:
    torch = pytest.importorskip("torch")
    from lilmaps_cli.encoders.maskclip import (
        MaskClipEncoder,
        dense_clip_features,
        input_size,
        interpolate_pos_embed,
    )

    vit = _tiny_vit(torch)
    pos = vit.positional_embedding.detach()
    assert interpolate_pos_embed(pos, (4, 4), (4, 4)) is pos
    wide = interpolate_pos_embed(pos, (4, 4), (3, 5))
    assert wide.shape == (16, 32) and torch.equal(wide[0], pos[0])
    assert input_size(480, 640, 32, (8, 8)) == (32, 40)

    img = torch.randn(1, 3, 24, 40)
    f = dense_clip_features(vit, img)
    assert f.shape == (1, 3, 5, 16)
    # blocks that run batch-first (newer open_clip) give the same features
    torch.testing.assert_close(dense_clip_features(_tiny_vit(torch, batch_first=True), img), f)
    # MaskCLIP skips the last block's query-key attention: its q/k weights do not matter
    with torch.no_grad():
        vit.transformer.resblocks[-1].attn.in_proj_weight[:64].normal_()
    torch.testing.assert_close(dense_clip_features(vit, img), f)
    # ... but the earlier blocks' attention does
    with torch.no_grad():
        vit.transformer.resblocks[0].attn.in_proj_weight[:64].normal_()
    assert not torch.allclose(dense_clip_features(vit, img), f)

    enc = MaskClipEncoder(vit, name="maskclip:tiny:random", short_side=32)
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    out = enc.encode(Frame(0, np.eye(4), np.ones((H, W), np.float32), None, rgb))
    assert out.shape == (4, 5, 16) and out.dtype == np.float32 and enc.dim == 16
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-5)
    with pytest.raises(InputFormatError, match="RGB"):
        enc.encode(Frame(0, np.eye(4), np.ones((H, W), np.float32)))


def test_maskclip_with_a_random_open_clip_vit(ds, tmp_path: Path, clip_labels) -> None:
    open_clip = pytest.importorskip("open_clip")
    from lilmaps_cli.encoders.maskclip import MaskClipConfig, MaskClipEncoder, make_maskclip_encoder

    model = open_clip.create_model("ViT-B-32", pretrained=None)
    enc = MaskClipEncoder(model.visual, name="maskclip:ViT-B-32:random", short_side=64)
    rgb = np.zeros((H, W, 3), np.uint8)
    frame = Frame(0, np.eye(4), np.ones((H, W), np.float32), None, rgb)
    out = enc.encode(frame)
    assert out.shape == (2, 3, 512)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-4)
    # through the spec: random weights, 512-D like the dataset's CLIP label embeddings
    spec_enc = make_pixel_encoder("maskclip:ViT-B-32:random,short_side=64,device=cpu", ds, 0)
    assert spec_enc.encode(frame).shape == (2, 3, 512)
    names, emb = clip_labels
    small = _dataset(tmp_path / "d16.h5", names, np.eye(len(names), 16, dtype=np.float32))
    with pytest.raises(LilmapsError, match="512-D features"):
        make_maskclip_encoder("ViT-B-32", "random", small, MaskClipConfig(device="cpu"))
    small.close()


def test_maskclip_spec_plumbing_with_a_stub_open_clip(ds, monkeypatch) -> None:
    """``make_pixel_encoder("maskclip:...")`` end to end, with open_clip replaced by a stub
    whose model carries the stand-in ViT (512-D like the dataset's CLIP embeddings)."""
    torch = pytest.importorskip("torch")
    import sys
    import types

    calls = []

    class Model(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.visual = _tiny_vit(torch, out=512)

    stub = types.ModuleType("open_clip")
    stub.list_models = lambda: ["ViT-T-8"]

    def create_model(arch, pretrained=None, **kw):
        calls.append((arch, pretrained, kw))
        return Model()

    stub.create_model = create_model
    monkeypatch.setitem(sys.modules, "open_clip", stub)
    enc = make_pixel_encoder("maskclip:ViT-T-8:random,short_side=32,device=cpu", ds, seed=0)
    assert calls == [("ViT-T-8", None, {"device": "cpu"})]
    rgb = np.full((H, W, 3), 128, np.uint8)
    out = enc.encode(Frame(0, np.eye(4), np.ones((H, W), np.float32), None, rgb))
    assert out.shape == (4, 5, 512) and enc.dim == 512
    with pytest.raises(LilmapsError, match="unknown open_clip architecture"):
        make_pixel_encoder("maskclip:ViT-Q-1:random", ds, seed=0)
    with pytest.raises(LilmapsError, match="unknown option"):
        make_pixel_encoder("maskclip:ViT-T-8:random,size=3", ds, seed=0)


def test_cells_span_the_same_view_at_every_resolution(tmp_path, clip_labels) -> None:
    """The default cell follows the image width (80 cells across): one wall with a 0.3 m
    picture at 3 m, rendered at 160x120 and at 640x480, gives the same grid and the same
    miss probability for the picture (``small=32``: 0.67 % of the image), where a fixed
    8-pixel cell makes the low resolution a coarser encoder that misses it far more often;
    an explicit downscale keeps its pixels per cell."""
    names, emb = clip_labels
    assert resolved_downscale(0, 640) == 8 and resolved_downscale(0, 160) == 2
    assert resolved_downscale(0, 64) == 1 and resolved_downscale(5, 160) == 5
    p_miss, p_fixed, grids = [], [], []
    for w, h in ((160, 120), (640, 480)):
        kmat = intrinsics_from_hfov(w, h, 90.0)
        hdr = DatasetHeader(source="test", label_names=list(names), label_embeddings=emb,
                            gt_points=np.zeros((1, 3), np.float32),
                            gt_labels=np.zeros(1, np.int32), intrinsics=kmat, width=w,
                            height=h)
        depth = np.full((h, w), 3.0, np.float32)
        sem = np.full((h, w), names.index("wall"), np.int32)
        half = round(kmat[0, 0] * 0.15 / 3.0)  # half the picture's side in pixels
        sem[h // 2 - half:h // 2 + half, w // 2 - half:w // 2 + half] = names.index("picture")
        fr = Frame(0, np.eye(4), depth, sem)
        write_dataset(tmp_path / f"d{w}.h5", hdr, [fr])
        with open_dataset(tmp_path / f"d{w}.h5") as ds_w:
            for cfg, out in ((SimulatedConfig(small=32), p_miss),
                             (SimulatedConfig(small=32, downscale=8), p_fixed)):
                enc = SimulatedEncoder(ds_w, cfg, seed=0)
                r = enc.read(fr)
                out.append(float(r.p_miss[r.seg_label == names.index("picture")][0]))
                grids.append(enc.grid)
    assert grids == [(60, 80), (15, 20), (60, 80), (60, 80)]
    assert p_miss[0] == pytest.approx(0.45) and p_miss[1] == pytest.approx(0.45)
    assert p_fixed[1] == p_miss[1] and p_fixed[0] > 0.85  # 8-px cells at 160x120


def test_encoder_revisions_name_changes_of_the_features() -> None:
    from lilmaps_cli.encoders.per_pixel import encoder_revision

    assert encoder_revision("simulated") == encoder_revision(" simulated:noise=0 ") == 2
    assert encoder_revision("maskclip:ViT-B-16:openai") == 1
    assert encoder_revision("features:f.h5") == 1 and encoder_revision("nope:x") == 1
