"""The mapper's Adam (:mod:`lilmaps_cli.mapping.adam`): torch.optim.Adam's fused update bit
for bit, without torch.optim's import of torch._dynamo."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from lilmaps_cli.mapping.adam import FusedAdam, make_adam


def _params(seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(shape, generator=g).requires_grad_(True)
            for shape in ((40, 16), (7, 512), (64,))]


def _run(opt_cls, steps: int = 6) -> list[torch.Tensor]:  # type: ignore[no-untyped-def]
    a, b, c = _params(0)
    groups = [{"params": [a, b], "lr": 3e-2}, {"params": [c], "lr": 1e-3}]
    opt = opt_cls(groups)
    g = torch.Generator().manual_seed(1)
    for i in range(steps):
        opt.zero_grad(set_to_none=True)
        for p in (a, b, c):
            p.grad = torch.randn(p.shape, generator=g) * (i + 1)
        if i == 2:
            b.grad = None  # a parameter without a gradient is not stepped
        if i == 3:
            a.grad.zero_()  # a zero gradient still moves it (the moments)
        opt.step()
    return [a.detach(), b.detach(), c.detach()]


def test_fused_adam_equals_torch_optims_fused_adam_bit_for_bit() -> None:
    ours = _run(lambda groups: FusedAdam(groups, lr=1e-2))
    ref = _run(lambda groups: torch.optim.Adam(groups, lr=1e-2, fused=True))
    start = _params(0)
    for o, r, s in zip(ours, ref, start, strict=True):
        assert torch.equal(o, r)
        assert not torch.equal(o, s)  # it moved


def test_fused_adam_sees_every_change_of_a_parameters_gradient() -> None:
    """A loop that writes its gradients into the same buffers every step (Algorithm 1's)
    has FusedAdam reuse its kernel lists; a gradient replaced by a new tensor, set to None
    (not stepped) or given back, and a group's new lr, are each seen at the next step:
    torch.optim's fused Adam bit for bit throughout."""
    def run(opt_cls):  # type: ignore[no-untyped-def]
        a, b, c = _params(3)
        opt = opt_cls([{"params": [a, b], "lr": 3e-2}, {"params": [c], "lr": 1e-3}])
        buffers = [torch.zeros_like(p) for p in (a, b, c)]
        for p, buf in zip((a, b, c), buffers, strict=True):
            p.grad = buf
        g = torch.Generator().manual_seed(1)
        for i in range(8):
            for buf in buffers:
                buf.copy_(torch.randn(buf.shape, generator=g))
            if i == 3:
                b.grad = torch.randn(b.shape, generator=g)  # a new tensor from now on
            if i == 4:
                opt.param_groups[1]["lr"] = 5e-3
            if i == 5:
                c.grad = None
            if i == 6:
                c.grad = buffers[2]
            opt.step()
        return [a.detach(), b.detach(), c.detach()]

    ours = run(lambda groups: FusedAdam(groups, lr=1e-2))
    ref = run(lambda groups: torch.optim.Adam(groups, lr=1e-2, fused=True))
    for o, r, s in zip(ours, ref, _params(3), strict=True):
        assert torch.equal(o, r)
        assert not torch.equal(o, s)


def test_the_fused_update_is_adam() -> None:
    """One parameter, three steps, against Adam written out (Kingma & Ba, with PyTorch's
    bias correction and eps outside the square root)."""
    p = torch.tensor([1.0, -2.0, 0.5], requires_grad=True)
    opt = FusedAdam([p], lr=0.1)
    grads = [torch.tensor([0.3, -1.0, 2.0]), torch.tensor([0.1, 0.0, -0.5]),
             torch.tensor([1.0, 1.0, 1.0])]
    x, m, v = p.detach().clone().double(), torch.zeros(3, dtype=torch.float64), \
        torch.zeros(3, dtype=torch.float64)
    for t, gr in enumerate(grads, start=1):
        p.grad = gr.clone()
        opt.step()
        gd = gr.double()
        m = 0.9 * m + 0.1 * gd
        v = 0.999 * v + 0.001 * gd * gd
        x = x - 0.1 * (m / (1 - 0.9 ** t)) / ((v / (1 - 0.999 ** t)).sqrt() + 1e-8)
    torch.testing.assert_close(p.detach().double(), x, rtol=1e-6, atol=1e-7)


def test_make_adam_takes_the_fused_kernel_on_cpu_and_keeps_groups_lrs() -> None:
    a, b, _ = _params(2)
    opt = make_adam([{"params": [a], "lr": 0.5}, {"params": [b]}], 1e-3)
    assert isinstance(opt, FusedAdam)
    assert [g["lr"] for g in opt.param_groups] == [0.5, 1e-3]


@pytest.mark.slow
def test_the_mappers_adam_does_not_import_torch_dynamo() -> None:
    """torch.optim.Adam's first construction imports torch._dynamo (about 2 s); the mapper's
    optimiser, made and stepped, does not."""
    code = (
        "import sys, torch\n"
        "from lilmaps_cli.mapping.adam import make_adam\n"
        "p = torch.zeros(4, requires_grad=True)\n"
        "opt = make_adam([p], 1e-3)\n"
        "p.grad = torch.ones(4)\n"
        "opt.step()\n"
        "print('torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_stepping_leading_rows_is_exact_while_the_rest_has_had_no_gradient() -> None:
    """eq. (1)'s Adam steps only the rows its batches have touched so far (a growing
    prefix): while the other rows have had only zero gradients, the result equals
    torch.optim's step of every row bit for bit (parameters and moments); and the rows
    after the prefix are indeed left out (a gradient there is not applied)."""
    def run(opt_cls, leading: bool, leak: bool = False):  # type: ignore[no-untyped-def]
        a, b = _params(5)[:2]
        opt = opt_cls([{"params": [a], "lr": 3e-2}, {"params": [b], "lr": 1e-2}])
        a.grad, b.grad = torch.zeros_like(a), torch.zeros_like(b)
        g = torch.Generator().manual_seed(2)
        for i, (ka, kb) in enumerate([(3, 1), (3, 2), (10, 2), (25, 5), (25, 5), (40, 7)]):
            a.grad[:ka] = torch.randn((ka, a.shape[1]), generator=g)
            b.grad[:kb] = torch.randn((kb, b.shape[1]), generator=g) * (i + 1)
            if leak:
                a.grad[ka:] = 1.0
            if leading:
                opt.step({a: ka, b: kb})
            else:
                opt.step()
        moments = [opt.state[p][k].clone() for p in (a, b) for k in ("exp_avg", "exp_avg_sq")]
        return [a.detach().clone(), b.detach().clone(), *moments]

    ours = run(lambda groups: FusedAdam(groups, lr=1e-2), leading=True)
    ref = run(lambda groups: torch.optim.Adam(groups, lr=1e-2, fused=True), leading=False)
    for o, r in zip(ours, ref, strict=True):
        assert torch.equal(o, r)
    start = _params(5)[0]
    leaked = run(lambda groups: FusedAdam(groups, lr=1e-2), leading=True, leak=True)[0]
    assert torch.equal(leaked[25:], ours[0][25:]) and not torch.equal(ours[0], start)
    assert torch.equal(leaked[:3], ours[0][:3])
