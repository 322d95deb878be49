"""End to end: a tiny analytic scene (a room with three boxes, ray-cast depth frames, real
CLIP label embeddings) mapped with ``gt`` input; accuracy, the map file, resume after an
interruption (also after SIGKILL), decoder variants, and the ``lilmaps map`` command."""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lilmaps_cli.config import MappingConfig, to_dict
from lilmaps_cli.datasets.store import Dataset, DatasetHeader, Frame, write_dataset
from lilmaps_cli.errors import LilmapsError
from lilmaps_cli.geometry import intrinsics_from_hfov, look_at
from lilmaps_cli.mapping.mapfile import MapState
from lilmaps_cli.mapping.mapper import run_mapping
from lilmaps_cli.mapping.resume import partial_path
from lilmaps_cli.maps import SemanticMap, load_map

LABELS = ["wall", "floor", "ceiling", "table", "sofa", "cabinet"]
ROOM = (3.0, 2.5, 2.2)
BOXES = [((0.5, 0.4, 0.0), (1.3, 1.0, 0.7), 3), ((1.8, 1.7, 0.0), (2.8, 2.4, 0.8), 4),
         ((2.4, 0.1, 0.0), (2.95, 0.6, 1.2), 5)]
N_FRAMES = 6


# -- the scene: axis-aligned labelled rectangles ----------------------------------------------
def _rectangles() -> list[tuple[int, float, tuple[float, float], tuple[float, float], int]]:
    """(normal axis, plane coordinate, range on the 1st other axis, on the 2nd, label)."""
    x, y, z = ROOM
    rects = [(2, 0.0, (0, x), (0, y), 1), (2, z, (0, x), (0, y), 2),
             (0, 0.0, (0, y), (0, z), 0), (0, x, (0, y), (0, z), 0),
             (1, 0.0, (0, x), (0, z), 0), (1, y, (0, x), (0, z), 0)]
    for lo, hi, lab in BOXES:
        rects.append((2, hi[2], (lo[0], hi[0]), (lo[1], hi[1]), lab))
        for k in (0, 1):
            o = [a for a in (0, 1, 2) if a != k]
            for v in (lo[k], hi[k]):
                rects.append((k, v, (lo[o[0]], hi[o[0]]), (lo[o[1]], hi[o[1]]), lab))
    return rects


def _gt_points(spacing: float = 0.025) -> tuple[np.ndarray, np.ndarray]:
    pts, labs = [], []
    for k, v, (a0, a1), (b0, b1), lab in _rectangles():
        o = [a for a in (0, 1, 2) if a != k]
        ga, gb = np.meshgrid(np.arange(a0 + spacing / 2, a1, spacing),
                             np.arange(b0 + spacing / 2, b1, spacing), indexing="ij")
        p = np.zeros((ga.size, 3))
        p[:, k], p[:, o[0]], p[:, o[1]] = v, ga.ravel(), gb.ravel()
        if k == 2 and v == 0.0:  # no floor under the boxes
            for lo, hi, _ in BOXES:
                p = p[~((p[:, 0] > lo[0]) & (p[:, 0] < hi[0])
                        & (p[:, 1] > lo[1]) & (p[:, 1] < hi[1]))]
        pts.append(p)
        labs.append(np.full(len(p), lab, np.int32))
    return np.concatenate(pts).astype(np.float32), np.concatenate(labs)


def _raycast(pose: np.ndarray, k: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.mgrid[0:h, 0:w]
    d_cam = np.stack([(cols + 0.5 - k[0, 2]) / k[0, 0], (rows + 0.5 - k[1, 2]) / k[1, 1],
                      np.ones((h, w))], -1).reshape(-1, 3)  # z = 1: ray parameter = depth
    d, o = d_cam @ pose[:3, :3].T, pose[:3, 3]
    best = np.full(len(d), np.inf)
    lab = np.full(len(d), -1, np.int32)
    for ax, v, (a0, a1), (b0, b1), label in _rectangles():  # loop over 21 rectangles
        oth = [a for a in (0, 1, 2) if a != ax]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (v - o[ax]) / d[:, ax]
        p = o + t[:, None] * d
        ok = ((t > 1e-6) & (t < best) & (p[:, oth[0]] >= a0) & (p[:, oth[0]] <= a1)
              & (p[:, oth[1]] >= b0) & (p[:, oth[1]] <= b1))
        best[ok], lab[ok] = t[ok], label
    depth = np.where(np.isfinite(best), best, 0.0).reshape(h, w).astype(np.float32)
    return depth, lab.reshape(h, w)


def _poses(n: int) -> list[np.ndarray]:
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = np.array([1.5 + 0.3 * np.cos(a), 1.25 + 0.3 * np.sin(a), 1.4])
        out.append(look_at(eye, eye + np.array([np.cos(a), np.sin(a), -0.6])))
    return out


@pytest.fixture(scope="module")
def scene(tmp_path_factory, matterport_clip):
    names, emb = matterport_clip
    emb = emb[[names.index(lab) for lab in LABELS]]
    w, h = 96, 72
    k = intrinsics_from_hfov(w, h, 90.0)
    pts, labs = _gt_points()
    frames = []
    for i, pose in enumerate(_poses(N_FRAMES)):
        depth, sem = _raycast(pose, k, w, h)
        frames.append(Frame(index=i, pose=pose, depth=depth, semantic=sem))
    path = tmp_path_factory.mktemp("scene") / "boxroom.h5"
    write_dataset(path, DatasetHeader(source="test:boxroom", label_names=LABELS,
                                      label_embeddings=emb, gt_points=pts, gt_labels=labs,
                                      intrinsics=k, width=w, height=h,
                                      text_encoder="table:test"), frames)
    return {"path": path, "points": pts, "labels": labs, "emb": emb}


def _cfg(**kw) -> MappingConfig:
    # a fixed thread count: maps built in this process and in the SIGKILLed child are
    # compared bit for bit, and float reductions depend on the number of threads
    cfg = MappingConfig(map_iters=30, batch_size=512, decoder_iters=100, device="cpu",
                        threads=2)
    for key, v in kw.items():
        setattr(cfg, key, v)
    return cfg


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory):
    """An uninterrupted run of the whole scene."""
    out = tmp_path_factory.mktemp("ref") / "map.h5"
    summary = run_mapping(scene["path"], out, _cfg())
    return out, summary


def _accuracy(m: SemanticMap, scene: dict) -> tuple[float, float]:
    inside = m.inside(scene["points"])
    feats = m.decode(scene["points"][inside], batch_size=4096)
    pred = (feats @ scene["emb"].T).argmax(axis=1)
    return float(np.mean(pred == scene["labels"][inside])), float(inside.mean())


def _assert_same_map(a: Path, b: Path) -> None:
    sa, _ = MapState.load(a)
    sb, _ = MapState.load(b)
    assert sa.frames_done == sb.frames_done and sa.decoder_steps == sb.decoder_steps
    for la, lb in zip(sa.octree.levels, sb.octree.levels, strict=True):
        np.testing.assert_array_equal(la.voxels.keys, lb.voxels.keys)
        np.testing.assert_array_equal(la.corners.keys, lb.corners.keys)
        torch.testing.assert_close(la.features.data, lb.features.data, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(sa.octree.fvectors.data, sb.octree.fvectors.data,
                               atol=1e-6, rtol=1e-5)
    for (ka, va), (kb, vb) in zip(sa.decoder.state_dict().items(),
                                  sb.decoder.state_dict().items(), strict=True):
        assert ka == kb
        torch.testing.assert_close(va, vb, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(sa.memory.encodings, sb.memory.encodings, atol=1e-6, rtol=1e-5)
    np.testing.assert_array_equal(sa.counts.data, sb.counts.data)
    assert sa.rng.bit_generator.state == sb.rng.bit_generator.state


def test_gt_mapping_reaches_95_percent_accuracy(scene, reference):
    path, summary = reference
    assert summary.frames == N_FRAMES and summary.decoder_steps >= 1
    assert summary.known_features == len(LABELS) - 1  # the ceiling is never seen
    m = load_map(path)
    assert isinstance(m, SemanticMap) and m.header.kind == "lilmaps"
    assert m.header.label_names == LABELS and m.embedding_dim == scene["emb"].shape[1]
    acc, coverage = _accuracy(m, scene)
    assert coverage > 0.2
    assert acc >= 0.95, acc
    # zero rows outside the mapped region; occupied points are inside; size accounting
    far = np.array([[50.0, 50.0, 50.0], [-3.0, 1.0, 1.0]], np.float32)
    assert not m.inside(far).any() and not m.decode(far).any()
    occ = m.occupied_points()
    assert occ.shape == (summary.voxels_per_level[-1], 3) and m.inside(occ).all()
    assert m.nbytes() == summary.map_bytes > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("precision", ["fp32", "auto"])
def test_gt_mapping_on_cuda_reaches_the_cpu_accuracy(scene, reference, tmp_path, precision):
    """The whole mapper with ``--device cuda`` (the frame tables, Algorithm 1's flat
    buffers and every product on the GPU; allocation on the host): the same voxels as on
    the CPU and the same accuracy within a point (float reductions differ between the
    devices, so the maps are not equal bit for bit)."""
    out = tmp_path / "cuda.h5"
    summary = run_mapping(scene["path"], out, _cfg(device="cuda", precision=precision,
                                                   threads=0))
    assert summary.frames == N_FRAMES and summary.known_features == len(LABELS) - 1
    acc_gpu, cov_gpu = _accuracy(load_map(out), scene)
    acc_cpu, cov_cpu = _accuracy(load_map(reference[0]), scene)
    assert cov_gpu == cov_cpu
    assert acc_gpu >= 0.95 and abs(acc_gpu - acc_cpu) < 0.01, (acc_gpu, acc_cpu)


def test_resume_after_max_frames_matches_uninterrupted(scene, reference, tmp_path):
    out = tmp_path / "map.h5"
    first = run_mapping(scene["path"], out, _cfg(max_frames=3))
    assert first.frames == 3
    with pytest.raises(LilmapsError, match="different settings"):
        run_mapping(scene["path"], out, _cfg(tau=0.05), resume=True)
    second = run_mapping(scene["path"], out, _cfg(), resume=True)
    assert second.resumed_from == 3 and second.frames_this_run == N_FRAMES - 3
    _assert_same_map(out, reference[0])


CHILD = """
import json, sys
from lilmaps_cli.config import MappingConfig, from_dict
from lilmaps_cli.mapping.mapper import run_mapping
from lilmaps_cli.mapping.resume import partial_path
cfg = from_dict(MappingConfig, json.loads(sys.argv[3]))
run_mapping(sys.argv[1], sys.argv[2], cfg,
            on_progress=lambda done, total, stats: print("frame", done, flush=True))
"""


def test_resume_after_sigkill_matches_uninterrupted(scene, reference, tmp_path):
    out = tmp_path / "map.h5"
    cfg = _cfg(checkpoint_every=2)
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(scene["path"]), str(out),
                             json.dumps(to_dict(cfg))], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.strip() == "frame 3":  # between the checkpoints after frames 2 and 4
            os.kill(proc.pid, signal.SIGKILL)
            break
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    part = partial_path(out)
    assert not out.exists()  # checkpoints go to the side file, never to the map's name
    state, _ = MapState.load(part)  # the last checkpoint, intact
    assert state.frames_done % 2 == 0 and 2 <= state.frames_done < N_FRAMES
    with pytest.raises(LilmapsError, match="--resume"):  # a fresh run would lose it
        run_mapping(scene["path"], out, cfg)
    resumed = run_mapping(scene["path"], out, cfg, resume=True)
    assert resumed.resumed_from == state.frames_done
    assert not part.exists()  # the final rename removed it
    _assert_same_map(out, reference[0])


def test_pretrained_and_loaded_decoders_stay_frozen(scene, reference, tmp_path):
    pre = run_mapping(scene["path"], tmp_path / "pre.h5",
                      _cfg(decoder_init="pretrained", max_frames=2, map_iters=10))
    assert pre.decoder_steps == 1 and pre.known_features == len(LABELS)
    s2, _ = MapState.load(tmp_path / "pre.h5")
    s1 = MapState.new(_cfg(), scene["emb"].shape[1], "cpu")
    from lilmaps_cli.mapping import adaptive
    with Dataset(scene["path"]) as ds:  # the embeddings as stored (normalised) in the file
        emb = ds.label_embeddings
    adaptive.optimize(s1.decoder, s1.memory, emb, tau=0.02, iters=100, lr=1e-3,
                      generator=s1.torch_gen)  # the same pretraining, without mapping
    for a, b in zip(s1.decoder.parameters(), s2.decoder.parameters(), strict=True):
        assert torch.equal(a, b)  # mapping never touched the decoder
    ref_state, _ = MapState.load(reference[0])
    loaded = run_mapping(scene["path"], tmp_path / "init.h5",
                         _cfg(decoder_init=str(reference[0]), max_frames=2, map_iters=10))
    assert loaded.decoder_steps == 0 and loaded.known_features == len(ref_state.memory)
    s3, _ = MapState.load(tmp_path / "init.h5")
    for a, b in zip(ref_state.decoder.parameters(), s3.decoder.parameters(), strict=True):
        assert torch.equal(a, b)
    bad = _cfg(decoder_init=str(reference[0]), max_frames=1)
    bad.octree.feature_size = 8
    with pytest.raises(LilmapsError, match="incompatible"):
        run_mapping(scene["path"], tmp_path / "bad.h5", bad)


def test_simple_decoder_maps_without_f_vectors(scene, tmp_path):
    cfg = _cfg(max_frames=3)
    cfg.decoder.kind = "simple"
    summary = run_mapping(scene["path"], tmp_path / "simple.h5", cfg)
    state, _ = MapState.load(tmp_path / "simple.h5")
    assert state.octree.f_size == 0 and state.octree.feature_size == 96
    assert summary.known_features >= 3
    acc, _ = _accuracy(load_map(tmp_path / "simple.h5"), scene)
    assert acc > 0.8


def test_bf16_and_fp32_reach_the_same_accuracy_and_thread_option(scene, tmp_path):
    before = torch.get_num_threads()
    acc = {}
    for precision in ("bf16", "fp32"):
        summary = run_mapping(scene["path"], tmp_path / f"{precision}.h5",
                              _cfg(max_frames=3, precision=precision, threads=1))
        assert torch.get_num_threads() == before  # restored
        assert summary.frames == 3
        acc[precision], _ = _accuracy(load_map(tmp_path / f"{precision}.h5"), scene)
    assert min(acc.values()) >= 0.95, acc
    assert abs(acc["bf16"] - acc["fp32"]) <= 0.01, acc  # autocast costs no accuracy
    with pytest.raises(LilmapsError, match="precision"):
        run_mapping(scene["path"], tmp_path / "x.h5", _cfg(precision="fp8"))


def test_fp16_storage_halves_the_values_and_keeps_the_accuracy(scene, reference, tmp_path):
    import h5py

    path, summary = reference
    out = tmp_path / "fp16.h5"
    half = run_mapping(scene["path"], out, _cfg(storage="fp16"))
    with h5py.File(out, "r") as f:
        assert f["octree/level_0/corner_features"].dtype == np.float16
        assert f["octree/fvectors"].dtype == np.float16
        assert f["decoder/fc3.weight"].dtype == np.float16
        assert f["memory/encodings"].dtype == np.float32  # the replay memory stays
    full_map, half_map = load_map(path), load_map(out)
    n_values = sum(lv.features.data.numel() for lv in full_map.state.octree.levels)
    n_values += full_map.state.octree.fvectors.data.numel()
    n_values += sum(p.numel() for p in full_map.state.decoder.parameters())
    # same run (storage changes only the file): 2 bytes less for every stored value
    assert half.map_bytes == half_map.nbytes() == summary.map_bytes - 2 * n_values
    acc_full, _ = _accuracy(full_map, scene)
    acc_half, _ = _accuracy(half_map, scene)
    assert abs(acc_full - acc_half) <= 0.005, (acc_full, acc_half)


def _cli_app():
    try:
        from lilmaps_cli.cli import app
        return app
    except ImportError:  # other commands not written yet: a local app around map_command
        import typer

        from lilmaps_cli.commands.mapcmd import map_command

        app = typer.Typer()
        app.command("map")(map_command)
        app.command("noop")(lambda: None)  # keep "map" a subcommand
        return app


def test_map_command(scene, tmp_path):
    from typer.testing import CliRunner

    runner = CliRunner()
    app = _cli_app()
    out = tmp_path / "cli.h5"
    args = ["map", str(scene["path"]), "-o", str(out), "--map-iters", "10",
            "--decoder-iters", "30", "--batch-size", "256", "--levels", "9,10",
            "--max-frames", "2", "--device", "cpu", "--update", "mean"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "known features" in res.output and "voxels per level" in res.output
    state, header = MapState.load(out)
    assert state.cfg.octree.levels == (9, 10) and state.cfg.update == "mean"
    assert header.config["map_iters"] == 10 and state.frames_done == 2
    # resume keeps the stored settings and continues to the end
    res = runner.invoke(app, ["map", str(scene["path"]), "-o", str(out), "--resume",
                              "--max-frames", "3"])
    assert res.exit_code == 0, res.output
    assert MapState.load(out)[0].frames_done == 3
    res = runner.invoke(app, ["map", str(tmp_path / "missing.h5"), "-o", str(out)])
    assert res.exit_code == 3 and "no such dataset file" in res.output
    res = runner.invoke(app, ["map", str(scene["path"]), "-o", str(out), "--update", "median"])
    assert res.exit_code == 2 and "--update must be one of" in res.output


def test_build_config_from_toml_and_options(tmp_path):
    from lilmaps_cli.commands.mapcmd import build_config

    toml = tmp_path / "map.toml"
    toml.write_text('tau = 0.05\nmap_iters = 7\n[octree]\nlevels = [9, 10]\n'
                    '[decoder]\nkind = "simple"\n')
    cfg = build_config({"map_iters": 3, "feature_size": 48, "input": "sem"}, config_path=toml)
    assert (cfg.tau, cfg.map_iters, cfg.octree.levels) == (0.05, 3, (9, 10))
    assert cfg.decoder.kind == "simple" and cfg.decoder.simple_feature_size == 48
    assert cfg.octree.feature_size == 16 and cfg.inputs.variant == "sem"
    base = MappingConfig()
    cfg = build_config({"levels": "7,8", "feature_size": 8}, base=copy.deepcopy(base))
    assert cfg.octree.levels == (7, 8) and cfg.octree.feature_size == 8
    toml.write_text("taux = 1\n")
    with pytest.raises(LilmapsError, match="taux"):
        build_config({}, config_path=toml)
    with pytest.raises(LilmapsError, match="levels"):
        build_config({"levels": "8,x"})


def test_decoding_in_chunks_gives_one_calls_features(scene, reference):
    """``decode`` runs chunks of points (their encodings from one concatenation of the
    corner tables) and the decoder in blocks of DECODE_BLOCK rows: the features of one
    ``decode_tensor`` call over every point, and zero rows outside the map."""
    from lilmaps_cli.mapping.mapfile import DECODE_BLOCK

    m = load_map(reference[0])
    pts = scene["points"]
    assert len(pts) > DECODE_BLOCK
    with torch.no_grad():
        whole, inside = m.state.decode_tensor(pts)
    for batch in (997, len(pts)):
        np.testing.assert_allclose(m.decode(pts, batch_size=batch), whole.numpy(),
                                   atol=1e-6, rtol=1e-5)
    assert inside.any() and not whole[~inside].any()


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_gram_form_maps_what_the_plain_decoder_maps(scene, tmp_path, monkeypatch, precision):
    """eq. (1) through its Gram form (:mod:`lilmaps_cli.mapping.gram`, what the built-in
    decoders run) and through the plain D-dim decoder with autograd (what a decoder
    without a body gets) build the same map up to rounding, which Adam amplifies (it moves
    every parameter by about lr = 0.03 a step whatever its gradient's size, so a gradient
    near 0 may flip its sign).

    In fp32: after three iterations of one frame all but 0.1 % of the corner features' and
    F vectors' values within 1e-3 (a wrong gradient would move most by a step). In bf16
    the two forms round their products to 8 significant bits in different places, and
    the small gradients of a first frame flip often (measured: 34-87 % of the values
    beyond 1e-3, 5-14 % beyond a step): there only the bound of two steps an iteration
    holds. In both, after three frames the same voxels and observation counts and the same
    accuracy (the precision is pinned: ``auto`` would be fp32 on one machine and bf16 on
    another)."""
    from lilmaps_cli.mapping import frame

    def both(name: str, **kw) -> tuple[MapState, MapState, list[float]]:
        gram, plain = tmp_path / f"gram_{name}.h5", tmp_path / f"plain_{name}.h5"
        run_mapping(scene["path"], gram, _cfg(precision=precision, **kw))
        with monkeypatch.context() as mp:
            mp.setattr(frame, "has_body", lambda decoder: False)
            run_mapping(scene["path"], plain, _cfg(precision=precision, **kw))
        acc = [_accuracy(load_map(p), scene)[0] for p in (gram, plain)]
        return MapState.load(gram)[0], MapState.load(plain)[0], acc

    sa, sb, _ = both("short", max_frames=1, map_iters=3)
    pairs = [(la.features.data, lb.features.data)
             for la, lb in zip(sa.octree.levels, sb.octree.levels, strict=True)]
    pairs.append((sa.octree.fvectors.data, sb.octree.fvectors.data))
    for a, b in pairs:  # a gradient near 0 may flip its sign: up to a step apart
        apart = (a - b).abs()  # fp32 rounding leaves a few values beyond 1e-3
        if precision == "fp32":
            assert float((apart > 1e-3).float().mean()) < 1e-3
        assert float(apart.max()) < 2 * 3 * sa.cfg.lr_features
    sa, sb, acc = both("long", max_frames=3)
    np.testing.assert_array_equal(sa.counts.data, sb.counts.data)
    for la, lb in zip(sa.octree.levels, sb.octree.levels, strict=True):
        np.testing.assert_array_equal(la.corners.keys, lb.corners.keys)
    assert acc[0] >= 0.95 and abs(acc[0] - acc[1]) <= 0.01, acc
