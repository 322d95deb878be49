"""Algorithm 1 (adaptive decoder optimisation): Unique / Unknown with tau, no-op without new
features, replay keeps stored features, reconstruction of real CLIP label embeddings."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lilmaps_cli.config import DecoderConfig
from lilmaps_cli.mapping.adaptive import (
    AdaptiveMemory,
    new_features,
    optimize,
    unique_features,
    unknown_mask,
)
from lilmaps_cli.mapping.decoders.common import make_decoder

TAU = 0.02


def _at_distance(base: np.ndarray, other: np.ndarray, dist: float) -> np.ndarray:
    """A unit vector at cosine distance ``dist`` from unit ``base`` (in the base-other plane)."""
    o = other - (other @ base) * base
    o /= np.linalg.norm(o)
    c = 1.0 - dist
    return c * base + np.sqrt(1.0 - c * c) * o


@pytest.fixture
def basis() -> np.ndarray:
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(32, 32)))
    return q.T  # orthonormal rows


def test_unique_tau_boundaries(basis):
    a = basis[0]
    just_inside = _at_distance(a, basis[1], TAU * (1 - 1e-4))  # 1 - cos < tau: same
    just_outside = _at_distance(a, basis[2], TAU * (1 + 1e-4))  # 1 - cos >= tau: different
    feats = np.stack([a, just_inside, just_outside, a.copy()])
    np.testing.assert_array_equal(unique_features(feats, TAU), [0, 2])
    # scaling does not matter: cosine only
    np.testing.assert_array_equal(unique_features(feats * 3.0, TAU), [0, 2])
    assert unique_features(np.zeros((0, 32)), TAU).size == 0


def test_unique_is_greedy_in_order(basis):
    a = basis[0]
    b = _at_distance(a, basis[1], 0.6 * TAU)  # close to a
    c = _at_distance(b, basis[2], 0.6 * TAU)  # close to b, but 1 - cos(a, c) >= tau
    assert 1 - a @ c >= TAU
    np.testing.assert_array_equal(unique_features(np.stack([a, b, c]), TAU), [0, 2])
    np.testing.assert_array_equal(unique_features(np.stack([b, a, c]), TAU), [0])


def _greedy_reference(feats: np.ndarray, tau: float) -> list[int]:
    """Algorithm 1's Unique written as plainly as possible (float64, one feature at a time)."""
    x = feats / np.linalg.norm(feats, axis=1, keepdims=True)
    kept: list[int] = []
    for i in range(len(x)):
        if all(1.0 - x[i] @ x[k] >= tau for k in kept):
            kept.append(i)
    return kept


@pytest.mark.parametrize("block", [7, 64, 4096])
def test_unique_blockwise_equals_sequential_greedy(monkeypatch, block):
    import lilmaps_cli.mapping.adaptive as adaptive

    monkeypatch.setattr(adaptive, "_BLOCK", block)
    monkeypatch.setattr(adaptive, "_UNIQUE_BLOCK", block)
    rng = np.random.default_rng(3)
    centres = rng.normal(size=(12, 24))
    # clusters of near-duplicates (distances around tau) plus exact repeats, shuffled
    feats = np.repeat(centres, 15, axis=0) + rng.normal(scale=0.12, size=(180, 24))
    feats = np.concatenate([feats, feats[:20]])[rng.permutation(200)]
    ref = _greedy_reference(feats, TAU)
    assert 12 < len(ref) < 180  # the clusters really collapse, but not to one per cluster
    np.testing.assert_array_equal(unique_features(feats, TAU), ref)


def test_exact_duplicates_found_by_row_hash():
    from lilmaps_cli.mapping.adaptive import _first_of_equal_rows

    rng = np.random.default_rng(4)
    x = rng.normal(size=(50, 9)).astype(np.float32)
    x = np.concatenate([x, x[[3, 3, 17]], -x[:2]])[rng.permutation(55)]
    _, first = np.unique(x, axis=0, return_index=True)
    np.testing.assert_array_equal(_first_of_equal_rows(x), np.sort(first))
    assert len(_first_of_equal_rows(x)) == 52
    # tau = 0 keeps everything but the exact duplicates
    assert len(unique_features(x, 0.0)) == 52


def test_unknown_tau_boundaries(basis):
    known = basis[:2]
    cands = np.stack([_at_distance(basis[0], basis[5], TAU * (1 - 1e-4)),
                      _at_distance(basis[1], basis[6], TAU * (1 + 1e-4)),
                      basis[3]])
    np.testing.assert_array_equal(unknown_mask(cands, known, TAU), [False, True, True])
    np.testing.assert_array_equal(unknown_mask(cands, known[:0], TAU), [True, True, True])
    # tau = 0: nothing is the same as anything (1 - cos < 0 never holds)
    assert unknown_mask(known, known, 0.0).all()
    assert not unknown_mask(known, known, 1e-6).any()


def _setup(kind: str, dim: int, seed: int = 0, m: int = 16, f_size: int = 512):
    gen = torch.Generator().manual_seed(seed)
    dcfg = DecoderConfig(kind=kind, f_size=f_size)
    dec = make_decoder(dcfg, m, dim, gen)
    mem = AdaptiveMemory.empty(dim, m, f_size if kind == "full" else 0)
    return dec, mem, gen


def _weights(dec):
    return {k: v.clone() for k, v in dec.state_dict().items()}


def test_no_op_without_new_features(matterport_clip):
    _, emb = matterport_clip
    dec, mem, gen = _setup("full", emb.shape[1])
    first = optimize(dec, mem, emb[:5], tau=TAU, iters=5, lr=1e-3, generator=gen)
    assert first.new_features == 5 and first.loss is not None
    w, state = _weights(dec), gen.get_state().clone()
    snapshot = (mem.features.clone(), mem.encodings.clone(), mem.fvectors.clone(),
                mem.f_index.clone())
    # the same features again, near-duplicates of them, and an empty input: nothing new
    near = emb[:5] + 1e-4 * np.random.default_rng(0).normal(size=emb[:5].shape)
    for feats in (emb[:5], near.astype(np.float32), emb[:0]):
        res = optimize(dec, mem, feats, tau=TAU, iters=5, lr=1e-3, generator=gen)
        assert res.new_features == 0 and res.loss is None
    assert all(torch.equal(w[k], v) for k, v in dec.state_dict().items())
    assert torch.equal(gen.get_state(), state)  # no random numbers drawn
    for a, b in zip(snapshot, (mem.features, mem.encodings, mem.fvectors, mem.f_index),
                    strict=True):
        assert torch.equal(a, b)


def test_new_features_and_shared_f_initialisation(matterport_clip):
    _, emb = matterport_clip
    dec, mem, gen = _setup("full", emb.shape[1])
    optimize(dec, mem, emb[:4], tau=TAU, iters=0, lr=1e-3, generator=gen)
    assert mem.fvectors.shape == (1, 512) and mem.f_index.tolist() == [0, 0, 0, 0]
    fresh = torch.Generator().manual_seed(0)
    make_decoder(DecoderConfig(), 16, emb.shape[1], fresh)  # replay the draws of _setup
    torch.randn((4, 16), generator=fresh)
    assert torch.equal(mem.fvectors[0], torch.randn((1, 512), generator=fresh)[0])  # random
    optimize(dec, mem, emb[2:9], tau=TAU, iters=0, lr=1e-3, generator=gen)
    assert len(mem) == 9 and mem.f_index.tolist() == [0] * 4 + [1] * 5  # ONE new F
    assert torch.equal(mem.fvectors[1], mem.fvectors[:1].mean(0))  # mean of the stored
    assert new_features(mem, emb, TAU).shape == (len(emb) - 9, emb.shape[1])


@pytest.mark.parametrize("kind,m", [("full", 16), ("simple", 96)])
def test_reconstructs_every_known_clip_feature(matterport_clip, kind, m):
    labels, emb = matterport_clip
    dec, mem, gen = _setup(kind, emb.shape[1], m=m)
    chunks = [emb[:7], emb[5:14], emb[14:]]  # incremental, with overlap
    stored = None
    for chunk in chunks:
        res = optimize(dec, mem, chunk, tau=TAU, iters=100, lr=1e-3, generator=gen)
        assert res.new_features > 0
        if stored is not None:  # replayed memory is not optimised
            n = len(stored[0])
            assert torch.equal(mem.features[:n], stored[0])
            assert torch.equal(mem.encodings[:n], stored[1])
            assert torch.equal(mem.fvectors[: len(stored[2])], stored[2])
        stored = (mem.features.clone(), mem.encodings.clone(), mem.fvectors.clone())
    assert len(mem) == len(labels)
    with torch.no_grad():
        f = mem.fvectors[mem.f_index] if kind == "full" else None
        pred = torch.nn.functional.normalize(dec(mem.encodings, f), dim=1).numpy()
    known = mem.features.numpy()
    cos = (pred * known).sum(1)
    assert cos.min() > 0.99, dict(zip(labels, cos.round(4), strict=True))
    np.testing.assert_array_equal((pred @ known.T).argmax(1), np.arange(len(known)))


def test_optimize_is_reproducible(matterport_clip):
    _, emb = matterport_clip
    outs = []
    for _ in range(2):
        dec, mem, gen = _setup("full", emb.shape[1], seed=3)
        optimize(dec, mem, emb[:6], tau=TAU, iters=10, lr=1e-3, generator=gen)
        outs.append((mem.encodings, dec.fc3.weight.detach()))
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])


def test_a_step_without_iterations_adds_the_features_and_reports_finite_losses(
        matterport_clip):
    """N_opt = 0: the new features join the memory at their initial encodings, the
    decoder is left as it was, and the step's losses are finite numbers (no replay ran)."""
    _, emb = matterport_clip
    dec, mem, gen = _setup("full", emb.shape[1], seed=3)
    optimize(dec, mem, emb[:4], tau=TAU, iters=5, lr=1e-3, generator=gen)
    before = [p.detach().clone() for p in dec.parameters()]
    res = optimize(dec, mem, emb[4:8], tau=TAU, iters=0, lr=1e-3, generator=gen)
    assert res.new_features == 4 and len(mem) == 8
    assert np.isfinite(res.loss) and np.isfinite(res.loss_f)
    assert all(torch.equal(a, p) for a, p in zip(before, dec.parameters(), strict=True))


# -- the replay: batched, exact, optionally bf16 ---------------------------------------------
def test_cosine_sum_and_its_gradient_are_the_cosine_similaritys():
    from lilmaps_cli.mapping.adaptive import _CosineSum

    g = torch.Generator().manual_seed(0)
    pred = torch.randn(7, 5, generator=g, dtype=torch.float64, requires_grad=True)
    unit = torch.nn.functional.normalize(torch.randn(7, 5, generator=g, dtype=torch.float64),
                                         dim=1)
    assert torch.autograd.gradcheck(lambda p: _CosineSum.apply(p, unit), (pred,))
    ours = _CosineSum.apply(pred, unit)
    (g_ours,) = torch.autograd.grad(ours, pred)
    ref = torch.nn.functional.cosine_similarity(pred, unit, dim=1).sum()
    (g_ref,) = torch.autograd.grad(ref, pred)
    torch.testing.assert_close(ours, ref)
    torch.testing.assert_close(g_ours, g_ref)


def _straightforward_step(dec, mem, new, iters, lr, gen):
    """Algorithm 1's optimisation as the paper writes it, one batch of every known + new
    feature through the decoder per iteration (the reference for the batched replay)."""
    from lilmaps_cli.mapping.adaptive import cosine_loss

    n, m = len(new), mem.encodings.shape[1]
    enc = torch.randn((n, m), generator=gen).requires_grad_(True)
    mean_f = mem.mean_f()
    fvec = (torch.randn((1, mem.fvectors.shape[1]), generator=gen) if mean_f is None
            else mean_f.reshape(1, -1).clone()).requires_grad_(True)
    for p in dec.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam([enc, fvec, *dec.parameters()], lr=lr)  # the paper's optimiser
    feats = torch.cat([mem.features, torch.from_numpy(new)])
    f_index = torch.cat([mem.f_index, torch.full((n,), len(mem.fvectors))])
    for _ in range(iters):
        all_f = torch.cat([mem.fvectors, fvec])
        pred = dec(torch.cat([mem.encodings, enc]), all_f.index_select(0, f_index))
        perm = torch.randperm(all_f.shape[0], generator=gen)
        loss = cosine_loss(feats, pred) + cosine_loss(all_f, all_f.index_select(0, perm))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return enc.detach(), fvec.detach()


def test_batched_replay_equals_the_straightforward_step(matterport_clip):
    """Every known feature is replayed in every iteration: the batched replay (old and new
    features in two batches, F rows gathered once, fused cosines) is the same computation
    as one batch of all features per iteration, to float32 rounding."""
    _, emb = matterport_clip
    dec, mem, gen = _setup("full", emb.shape[1], seed=2)
    optimize(dec, mem, emb[:12], tau=TAU, iters=20, lr=1e-3, generator=gen)
    ref_dec = make_decoder(DecoderConfig(), 16, emb.shape[1], torch.Generator())
    ref_dec.load_state_dict(dec.state_dict())
    ref_mem = AdaptiveMemory(mem.features.clone(), mem.encodings.clone(),
                             mem.fvectors.clone(), mem.f_index.clone())
    ref_gen = torch.Generator()
    ref_gen.set_state(gen.get_state())
    new = new_features(mem, emb[12:], TAU)
    optimize(dec, mem, emb[12:], tau=TAU, iters=30, lr=1e-3, generator=gen)
    enc, fvec = _straightforward_step(ref_dec, ref_mem, new, 30, 1e-3, ref_gen)
    assert torch.equal(gen.get_state(), ref_gen.get_state())  # the same random draws
    torch.testing.assert_close(mem.encodings[12:], enc, atol=1e-5, rtol=0)
    torch.testing.assert_close(mem.fvectors[-1:], fvec, atol=1e-5, rtol=0)
    for k, v in dec.state_dict().items():
        torch.testing.assert_close(v, ref_dec.state_dict()[k], atol=1e-5, rtol=0)


def test_bf16_replay_keeps_the_reconstruction(matterport_clip):
    """bfloat16 products in the replay: the same memory, and the decoder reconstructs the
    known features as well as in float32 (mean cosine within 0.002, worst within 0.01)."""
    _, emb = matterport_clip
    rng = np.random.default_rng(0)
    # 120 encoder-like features: label embeddings mixed pairwise, a little noise
    a, b, w = rng.integers(0, len(emb), 120), rng.integers(0, len(emb), 120), rng.random(120)
    feats = (w[:, None] * emb[a] + (1 - w[:, None]) * emb[b]
             + rng.normal(scale=0.01, size=(120, emb.shape[1]))).astype(np.float32)
    recon = {}
    for bf16 in (False, True):
        dec, mem, gen = _setup("full", emb.shape[1], seed=1)
        for chunk in (feats[:70], feats[70:]):
            optimize(dec, mem, chunk, tau=TAU, iters=60, lr=1e-3, generator=gen, bf16=bf16)
        with torch.no_grad():
            pred = dec(mem.encodings, mem.fvectors.index_select(0, mem.f_index))
            recon[bf16] = (torch.nn.functional.cosine_similarity(pred, mem.features).numpy(),
                           mem.features.clone())
    assert torch.equal(recon[False][1], recon[True][1])
    fp32, bf16 = recon[False][0], recon[True][0]
    assert fp32.mean() > 0.9
    assert abs(bf16.mean() - fp32.mean()) < 0.002 and bf16.min() > fp32.min() - 0.01


def test_bf16_applies_only_to_steps_with_enough_rows(matterport_clip):
    """A step replaying fewer than BF16_MIN_ROWS features runs in float32 even with
    ``bf16`` (equal to the byte to the float32 step); a larger one runs its products in
    bfloat16 (another result, with about the same loss)."""
    from lilmaps_cli.mapping.adaptive import BF16_MIN_ROWS

    _, emb = matterport_clip
    rng = np.random.default_rng(3)
    feats = (emb[rng.integers(0, len(emb), BF16_MIN_ROWS + 10)]
             + rng.normal(scale=0.05, size=(BF16_MIN_ROWS + 10, emb.shape[1]))
             ).astype(np.float32)
    for rows, equal in ((BF16_MIN_ROWS - 10, True), (BF16_MIN_ROWS + 10, False)):
        out, loss = {}, {}
        for bf16 in (False, True):
            dec, mem, gen = _setup("full", emb.shape[1], seed=4)
            res = optimize(dec, mem, feats[:rows], tau=TAU, iters=5, lr=1e-3, generator=gen,
                           bf16=bf16)
            assert res.new_features == rows
            out[bf16] = torch.cat([p.detach().reshape(-1) for p in dec.parameters()])
            loss[bf16] = res.loss
        assert torch.equal(out[False], out[True]) == equal
        assert abs(loss[True] - loss[False]) < 0.01


def _full_decoder_and_rows(seed: int, rows: int = 700, m: int = 16, dim: int = 24,
                           dtype: torch.dtype = torch.float64):
    from lilmaps_cli.mapping.decoders.full import FullDecoder

    g = torch.Generator().manual_seed(seed)
    dec = FullDecoder(m, 8, 12, dim).to(dtype)
    for p in dec.parameters():
        p.data.normal_(0.0, 0.5, generator=g)
    e = torch.randn(rows, m, generator=g, dtype=dtype)
    table = torch.randn(5, 12, generator=g, dtype=dtype)
    f_index = torch.randint(0, 5, (rows,), generator=g)
    unit = torch.nn.functional.normalize(torch.randn(rows, dim, generator=g, dtype=dtype),
                                         dim=1)
    return dec, e, table, f_index, unit


def test_replay_cosine_sum_gives_the_learning_rows_their_gradient():
    """Algorithm 1's one-batch replay: the value and every gradient (weights; encodings and
    F table from ``grad_from`` on, none before) are autograd's of the plain decoder, over
    more rows than one block (700 > REPLAY_BLOCK) with the learning rows across blocks."""
    dec, e, table, f_index, unit = _full_decoder_and_rows(0)
    grad_from = 450
    e_ours, t_ours = e.clone().requires_grad_(True), table.clone().requires_grad_(True)
    ours = dec.cosine_sum(e_ours, t_ours, unit, torch.float64, f_index=f_index,
                          grad_from=grad_from)
    g_ours = torch.autograd.grad(ours, [*dec.parameters(), e_ours, t_ours])
    e_ref, t_ref = e.clone().requires_grad_(True), table.clone().requires_grad_(True)
    e_in = torch.cat([e_ref[:grad_from].detach(), e_ref[grad_from:]])
    f_rows = torch.cat([table.index_select(0, f_index[:grad_from]),
                        t_ref.index_select(0, f_index[grad_from:])])
    ref = torch.nn.functional.cosine_similarity(dec(e_in, f_rows), unit, dim=1).sum()
    g_ref = torch.autograd.grad(ref, [*dec.parameters(), e_ref, t_ref])
    torch.testing.assert_close(ours, ref)
    for a, b in zip(g_ours, g_ref, strict=True):
        torch.testing.assert_close(a.double(), b)
    assert not g_ours[-2][:grad_from].any()  # replayed rows: constants


@pytest.mark.parametrize("perm", [[2, 0, 3, 1], [3, 1, 0, 2], [0, 1, 2, 3], [1, 2, 0, 3]])
def test_f_regulariser_is_cosine_loss_with_its_gradient(perm):
    """Algorithm 1's loss_F written out: value and gradient for the new F (the last row)
    equal autograd's through cosine_loss, also where perm pairs the new F with itself."""
    from lilmaps_cli.mapping.adaptive import cosine_loss, f_regulariser

    g = torch.Generator().manual_seed(4)
    old = torch.randn(3, 10, generator=g, dtype=torch.float64)
    fvec = torch.randn(1, 10, generator=g, dtype=torch.float64, requires_grad=True)
    p = torch.tensor(perm)
    all_f = torch.cat([old, fvec])
    ref = cosine_loss(all_f, all_f.index_select(0, p))
    (g_ref,) = torch.autograd.grad(ref, fvec)
    unit = old / torch.linalg.vector_norm(old, dim=1, keepdim=True)
    value, grad = f_regulariser(unit, fvec.detach()[0], p)
    torch.testing.assert_close(value, ref.detach())
    torch.testing.assert_close(grad, g_ref[0])
    no_value, same_grad = f_regulariser(unit, fvec.detach()[0], p, value=False)
    assert no_value is None and torch.equal(same_grad, grad)
    if perm[-1] == 3:  # paired with itself: cos 1, no gradient
        assert grad.abs().max() < 1e-12


@pytest.mark.parametrize("rows, dtype", [(300, torch.float32), (700, torch.float32),
                                         (700, torch.bfloat16)])
def test_replay_grads_into_buffers_are_the_returned_grads(rows, dtype):
    """Algorithm 1 has the replay compute the weights' gradients into its flat gradient
    buffer: the same values as the returned tensors, bit for bit (one block and several;
    float32 products, written with ``out=``, and bfloat16 ones, copied), in the buffers
    given, whatever they held before."""
    dec, e, table, f_index, unit = _full_decoder_and_rows(6, rows=rows, dtype=torch.float32)
    scale = torch.tensor(-1.0 / rows)
    ec, tc = e.to(dtype), table.to(dtype)
    plain = dec.replay_cosine_grads(ec, tc, unit, dtype, f_index, rows // 2, scale)
    into = [torch.full_like(p, float("nan")) for p in dec.parameters()]
    got = dec.replay_cosine_grads(ec, tc, unit, dtype, f_index, rows // 2, scale, into)
    assert all(g is b for g, b in zip(got[1], into, strict=True))
    assert torch.equal(got[0], plain[0])
    for a, b in zip([*got[1], got[2], got[3]], [*plain[1], plain[2], plain[3]], strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("rows, dtype", [(300, torch.float32), (700, torch.float32),
                                         (700, torch.bfloat16)])
def test_a_bound_replay_pass_follows_its_arrays_updated_in_place(rows, dtype):
    """Algorithm 1 binds one replay pass to its arrays once and updates them in place
    between runs (Adam steps the weights, the encodings and F): every run equals a fresh
    replay of the current values bit for bit (one block and several; float32 products,
    and bfloat16 ones, whose cast of the weights it makes again at each run)."""
    dec, e, table, f_index, unit = _full_decoder_and_rows(8, rows=rows, dtype=torch.float32)
    scale, grad_from = torch.tensor(-1.0 / rows), rows // 2
    ec, tc = e.to(dtype), table.to(dtype)
    grads = [torch.full_like(p, float("nan")) for p in dec.parameters()]
    de, df = torch.full((rows - grad_from, e.shape[1]), float("nan")), torch.empty_like(table)
    replay = dec.replay_pass(ec, tc, unit, f_index, grad_from, dtype, scale, grads, de, df,
                             f_index[grad_from:])
    for _ in range(3):
        replay.run()
        total, ref_grads, ref_de, ref_df = dec.replay_cosine_grads(ec, tc, unit, dtype,
                                                                   f_index, grad_from, scale)
        assert torch.equal(replay.total(), total)
        for a, b in zip([*grads, de, df], [*ref_grads, ref_de[grad_from:], ref_df],
                        strict=True):
            assert torch.equal(a, b)
        with torch.no_grad():  # the next iteration's values, written in place
            for p in dec.parameters():
                p.mul_(0.9).add_(0.01)
            ec.mul_(1.1)
            tc.add_(0.05)


def test_a_step_leaves_the_decoder_owning_its_weights(matterport_clip):
    """Algorithm 1 steps the weights as views of one flat buffer; after the step each
    weight holds its own storage again (a copy or a save of the decoder holds no other
    weight's values), without a gradient."""
    _, emb = matterport_clip
    dec, mem, gen = _setup("full", emb.shape[1], seed=7)
    optimize(dec, mem, emb[:6], tau=TAU, iters=3, lr=1e-3, generator=gen)
    for p in dec.parameters():
        assert p.untyped_storage().nbytes() == p.numel() * p.element_size()
        assert p.grad is None
    assert mem.encodings.untyped_storage().nbytes() == mem.encodings.numel() * 4


def test_replay_grads_with_a_scale_are_the_scaled_loss_gradients():
    """Algorithm 1 passes the loss's -1/K into the replay: every gradient is that of the
    scaled sum (to rounding), the returned value the plain sum."""
    dec, e, table, f_index, unit = _full_decoder_and_rows(5)
    scale = torch.tensor(-1.0 / 700, dtype=torch.float64)
    plain = dec.replay_cosine_grads(e, table, unit, torch.float64, f_index, 450)
    scaled = dec.replay_cosine_grads(e, table, unit, torch.float64, f_index, 450, scale)
    torch.testing.assert_close(scaled[0], plain[0])
    for a, b in zip([*scaled[1], scaled[2], scaled[3]], [*plain[1], plain[2], plain[3]],
                    strict=True):
        torch.testing.assert_close(a, b * scale)
