"""eq. (1) through the frozen decoder's last layer in its Gram form (:mod:`.mapping.gram`):
the cosines and their gradient, the projected update targets and a whole written-out step
of each built-in decoder equal autograd's through the plain D-dim decoder (float64: to
rounding), and the mapper's frame gives the map the D-dim path gives."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from lilmaps_cli.mapping import frame
from lilmaps_cli.mapping.gram import (
    FrozenHead,
    frozen_cosine_grads,
    has_body,
    projected_update_targets,
)
from lilmaps_cli.mapping.update import RULES, unit_update_targets

F64 = torch.float64


def _layer(l_in: int, d_out: int, seed: int) -> nn.Linear:
    g = torch.Generator().manual_seed(seed)
    layer = nn.Linear(l_in, d_out).to(F64)
    with torch.no_grad():
        layer.weight.normal_(0.0, 0.5, generator=g)
        layer.bias.normal_(0.0, 0.5, generator=g)
    return layer


def _f64_head(layer: nn.Linear) -> FrozenHead:
    """A float64 Gram form (the class keeps float32 for the mapper's products)."""
    w, b = layer.weight.detach(), layer.bias.detach()
    return FrozenHead(w, b, w.t() @ w, w.t() @ b, w.t() @ b, b @ b)


@pytest.mark.parametrize(("l_in", "d_out"), [(12, 24), (24, 12), (16, 16)])
def test_gram_cosines_and_gradient_are_autograds(l_in, d_out):
    """cos(W z + b, t) and d cos / dz from (G, W^T b, |b|^2) and the projections
    (t W, t . b) equal autograd's through the layer and cosine_similarity, for a layer
    narrower, wider and as wide as its output."""
    layer = _layer(l_in, d_out, seed=l_in)
    head = _f64_head(layer)
    g = torch.Generator().manual_seed(1)
    z = torch.randn(30, l_in, generator=g, dtype=F64, requires_grad=True)
    t = nn.functional.normalize(torch.randn(30, d_out, generator=g, dtype=F64), dim=1)
    ref = nn.functional.cosine_similarity(layer(z), t, dim=1)
    (g_ref,) = torch.autograd.grad(ref.sum(), z)
    v, c = head.project(t)
    cos, gz = head.cosines_and_grad(z.detach(), v, c)
    torch.testing.assert_close(cos, ref.detach())
    torch.testing.assert_close(gz, g_ref)
    zf, q, z_wb, sq = head.output_stats(z.detach())
    assert torch.equal(zf, z.detach())
    y = layer(z).detach()
    torch.testing.assert_close(q, y @ head.weight)  # W^T y
    torch.testing.assert_close(sq, (y * y).sum(1))
    torch.testing.assert_close(z_wb + head.bb, y @ head.bias)


def test_frozen_head_of_a_float32_layer_in_bfloat16():
    """FrozenHead.of forms G in float32 and casts it; its bfloat16 cosines stay close to
    the float32 ones, and G is symmetric to the bit."""
    layer = _layer(32, 48, seed=2).float()
    h32, h16 = FrozenHead.of(layer), FrozenHead.of(layer, torch.bfloat16)
    assert h16.gram.dtype == torch.bfloat16 and h16.bb.dtype == torch.float32
    assert torch.equal(h32.gram, h32.gram.t())
    g = torch.Generator().manual_seed(3)
    z = torch.randn(20, 32, generator=g)
    v, c = h32.project(nn.functional.normalize(torch.randn(20, 48, generator=g), dim=1))
    cos32, g32 = h32.cosines_and_grad(z, v, c)
    cos16, g16 = h16.cosines_and_grad(z.to(torch.bfloat16), v, c)
    assert cos16.dtype == torch.float32
    torch.testing.assert_close(cos16, cos32, atol=0.03, rtol=0.03)
    torch.testing.assert_close(g16, g32, atol=0.03, rtol=0.05)


@pytest.mark.parametrize("rule", RULES)
def test_projected_targets_are_the_unit_targets_projected(rule):
    """The update's unit targets formed from the prediction's layer inputs alone (the
    prediction W z + b never formed) equal the D-dim unit targets, projected; first
    observations and a missing prediction take the measurement."""
    layer = _layer(10, 14, seed=5)
    head = _f64_head(layer)
    g = torch.Generator().manual_seed(6)
    z = torch.randn(40, 10, generator=g, dtype=F64)
    meas = torch.randn(40, 14, generator=g, dtype=F64) * 2.0
    n_obs = torch.randint(1, 4, (40,), generator=g)
    meas_sq = (meas * meas).sum(1)
    mv, mc = meas @ head.weight, meas @ head.bias
    for zp, pred in ((z, layer(z).detach()), (None, None)):
        want = unit_update_targets(rule, meas, pred, n_obs, meas_sq)
        v, c = projected_update_targets(rule, head, mv, mc, meas_sq, n_obs, zp)
        torch.testing.assert_close(v, want @ head.weight)
        torch.testing.assert_close(c, want @ head.bias)


@pytest.mark.parametrize("rule", ["ema", "mean", "none"])
def test_frame_projected_targets_blockwise_equal_the_unit_targets(rule):
    """The mapper's projected targets (blocks of _TARGET_CHUNK rows, the prediction asked
    only for rows observed before) equal its D-dim targets projected, row for row."""
    layer = _layer(6, 9, seed=7)
    head = _f64_head(layer)
    g = torch.Generator().manual_seed(8)
    rows = 2 * frame._TARGET_CHUNK + 77
    palette = torch.randn(5, 9, generator=g, dtype=F64)
    pal_idx = torch.randint(0, 5, (rows,), generator=g)
    n_obs = torch.randint(1, 4, (rows,), generator=g)
    z = torch.randn(rows, 6, generator=g, dtype=F64)

    def predict_z(r: torch.Tensor) -> torch.Tensor:
        assert bool((n_obs[r] > 1).all()), "asked for a row never observed"
        return z[r]

    def predict(r: torch.Tensor) -> torch.Tensor:
        return layer(z[r]).detach()

    want = frame.unit_targets(rule, palette, pal_idx, n_obs, predict,
                              torch.empty(rows, 9, dtype=F64))
    v, c = frame.projected_targets(rule, head, palette, pal_idx, n_obs, predict_z,
                                   torch.full((rows, 6), float("nan"), dtype=F64),
                                   torch.full((rows,), float("nan"), dtype=F64))
    torch.testing.assert_close(v, want @ head.weight)
    torch.testing.assert_close(c, want @ head.bias)


def test_sample_palette_keeps_the_used_entries_in_order():
    palette = np.arange(12, dtype=np.float32).reshape(6, 2)
    used, local = frame.sample_palette(np.array([4, 1, 4, 5, 1]), palette)
    np.testing.assert_array_equal(used, palette[[1, 4, 5]])
    np.testing.assert_array_equal(used[local], palette[[4, 1, 4, 5, 1]])


def _tables(m: int, with_f: bool, seed: int) -> frame.FrameTables:
    g = torch.Generator().manual_seed(seed)
    n_corners, n_levels = 40, 3
    local = torch.randint(0, n_corners, (60, n_levels * 8), generator=g)
    weights = torch.rand(60, n_levels * 8, generator=g, dtype=F64)
    weights[::7, :8] = 0.0  # points without a voxel on a level
    corners = torch.randn(n_corners, m, generator=g, dtype=F64)
    if not with_f:
        return frame.FrameTables(corners, [], local, weights, None, np.zeros(0, np.int64), None)
    return frame.FrameTables(corners, [], local, weights,
                             torch.randn(5, 12, generator=g, dtype=F64), np.arange(5),
                             torch.randint(0, 5, (60,), generator=g))


def _decoder(kind: str, seed: int) -> nn.Module:
    from lilmaps_cli.mapping.decoders.full import FullDecoder
    from lilmaps_cli.mapping.decoders.simple import SimpleDecoder

    g = torch.Generator().manual_seed(seed)
    dec = (FullDecoder(16, 8, 12, 24) if kind == "full" else SimpleDecoder(12, 10, 24)).to(F64)
    for p in dec.parameters():
        p.data.normal_(0.0, 0.5, generator=g)
        p.requires_grad_(False)
    return dec


@pytest.mark.parametrize("kind", ["full", "simple"])
@pytest.mark.parametrize("rows", [slice(3, 43), torch.arange(50, 90) % 60])
def test_eq1_step_through_the_gram_form_gives_autograds_gradients(kind, rows):
    """eq. (1)'s written-out step of each built-in decoder (its body, the Gram form of its
    last layer, the scatter into stale buffers): the loss and the corner and F gradients
    of autograd's backward through the interpolation, the D-dim decoder and
    cosine_similarity, for a slice of the sample and for rows that wrap around it."""
    dec = _decoder(kind, seed=2)
    assert has_body(dec)
    tables = _tables(dec.feature_size, kind == "full", seed=3)
    g = torch.Generator().manual_seed(4)
    unit = nn.functional.normalize(torch.randn(60, 24, generator=g, dtype=F64), dim=1)
    batch = 40
    corners = tables.corners.clone().requires_grad_(True)
    fv = None if tables.fvectors is None else tables.fvectors.clone().requires_grad_(True)
    e, f_b = frame.sample_inputs(tables, corners, fv, rows)
    ref = nn.functional.cosine_similarity(dec(e, f_b), unit[rows], dim=1).sum()
    (-ref / batch).backward()

    head = _f64_head(dec.head)
    v, c = unit @ head.weight, unit @ head.bias
    scale = -(torch.ones((), dtype=F64) / batch)
    corners_grad = torch.full_like(corners, 7.0)  # stale: overwritten
    f_grad = None if fv is None else torch.full_like(fv, 7.0)
    with torch.no_grad():
        e, f_b = frame.sample_inputs(tables, corners, fv, rows)
        cos_sum, ge, gf = frozen_cosine_grads(dec, head, e, f_b, frame._rows(v, rows),
                                              frame._rows(c, rows), scale)
        assert ge.dtype == F64 and (gf is None) == (fv is None)
        frame.scatter_sample_grads(tables, rows, ge, gf, corners_grad, f_grad)
    torch.testing.assert_close(cos_sum, ref.detach())
    torch.testing.assert_close(corners_grad, corners.grad)
    assert corners_grad.abs().sum() > 0
    if fv is not None:
        torch.testing.assert_close(f_grad, fv.grad)
        assert f_grad.abs().sum() > 0


def test_bf16_copy_of_the_simple_decoder_stays_close():
    """The bfloat16 copy's body with the bfloat16 Gram form: cosines and gradients close
    to float32's."""
    dec32 = _decoder("simple", seed=9).float()
    tables = _tables(12, False, seed=10)
    g = torch.Generator().manual_seed(11)
    unit = nn.functional.normalize(torch.randn(60, 24, generator=g), dim=1)
    e, _ = frame.sample_inputs(tables, tables.corners.float(), None, slice(0, 40))
    e = e.float()
    scale = -torch.ones(()) / 40
    out = {}
    for name, dec in (("fp32", dec32), ("bf16", frame.bf16_copy(dec32))):
        head = FrozenHead.of(dec32.head, next(dec.parameters()).dtype)
        v, c = head.project(unit[:40])
        out[name] = frozen_cosine_grads(dec, head, e, None, v, c, scale)
    assert out["bf16"][1].dtype == torch.float32
    assert abs(float(out["bf16"][0] - out["fp32"][0])) < 0.05 * 40
    torch.testing.assert_close(out["bf16"][1], out["fp32"][1], atol=0.05, rtol=0.05)


@pytest.mark.parametrize("kind", ["full", "simple"])
@pytest.mark.parametrize("bf16", [False, True])
def test_an_iteration_into_its_buffers_equals_the_allocating_one(kind, bf16):
    """eq. (1)'s iteration written into buffers made once (:class:`.frame.IterationBuffers`)
    gives the allocating pass's cosine sum and corner and F gradients bit for bit, batch
    after batch on the same buffers while the corner features and F vectors change
    between them (Adam's steps), and its results are the buffers, not new arrays."""
    dec32 = _decoder(kind, seed=12).float()
    dec = frame.bf16_copy(dec32) if bf16 else dec32
    head = FrozenHead.of(dec32.head, next(dec.parameters()).dtype)
    t64 = _tables(dec32.feature_size, kind == "full", seed=13)
    tables = frame.FrameTables(t64.corners.float(), [], t64.local, t64.weights.float(),
                               None if t64.fvectors is None else t64.fvectors.float(),
                               t64.f_rows, t64.f_local)
    g = torch.Generator().manual_seed(14)
    v, c = head.project(nn.functional.normalize(torch.randn(60, 24, generator=g), dim=1))
    corners, fv = tables.corners.clone(), None if tables.fvectors is None else tables.fvectors
    batch = 20
    bufs = frame.IterationBuffers.empty(dec, head, tables, batch)
    scale = -(torch.ones(()) / batch)
    grads = {name: (torch.zeros_like(corners), None if fv is None else torch.zeros_like(fv))
             for name in ("fresh", "bound")}
    for rows in (slice(0, 20), slice(20, 40), torch.arange(50, 70) % 60):
        got = {}
        for name, out in (("fresh", None), ("bound", bufs)):
            e, f_b = frame.sample_inputs(tables, corners, fv, rows, out)
            cos_sum, ge, gf = frozen_cosine_grads(
                dec, head, e, f_b, frame._rows(v, rows), frame._rows(c, rows), scale,
                None if out is None else out.body, None if out is None else out.head)
            frame.scatter_sample_grads(tables, rows, ge, gf, *grads[name], out)
            got[name] = (cos_sum, ge, gf, e)
        (cos_f, ge_f, gf_f, _), (cos_b, ge_b, gf_b, e_b) = got["fresh"], got["bound"]
        assert torch.equal(cos_f, cos_b) and torch.equal(ge_f, ge_b)
        assert e_b.data_ptr() == bufs.e.data_ptr()
        body_ge = bufs.body.ge_cast if bufs.body.ge_cast is not None else bufs.body.ge
        assert ge_b.data_ptr() == body_ge.data_ptr()
        for fresh, bound in zip(grads["fresh"], grads["bound"], strict=True):
            assert (fresh is None and bound is None) or torch.equal(fresh, bound)
        if fv is not None:
            assert torch.equal(gf_f, gf_b) and gf_f.abs().sum() > 0
        assert grads["bound"][0].abs().sum() > 0
        corners.add_(0.05 * torch.randn(corners.shape, generator=g))  # Adam's step
        if fv is not None:
            fv.mul_(1.01)
