"""Adam for the mapper's loops: PyTorch's fused Adam kernel, called directly.

Both optimisations of a frame step an Adam optimiser hundreds of times: eq. (1) over the
frame's corner features and F vectors (``map_iters`` steps), Algorithm 1 over the decoder,
the new encodings and the new F (``decoder_iters`` steps per decoder step). ``torch.optim.Adam``
costs twice outside its kernel: its first construction in a process imports
``torch._dynamo`` (seconds, for the ``disable`` decorators on its methods; paid by every
``lilmaps map`` run and every ablation worker), and each ``step()`` runs tens of microseconds of Python
(hooks, the per-group bookkeeping, grouping tensors by device) around one kernel call.

:class:`FusedAdam` keeps what ``torch.optim.Adam(params, lr, fused=True)`` computes, bit for
bit (the same kernel, ``torch._fused_adam_``, on the same state: the first and second
moments, zeroed lazily at a parameter's first gradient, and a float32 step counter per
parameter; betas 0.9 / 0.999, eps 1e-8, no weight decay), and only that: parameter groups
with their own ``lr``, ``step()`` and ``zero_grad()``. Parameters whose ``.grad`` is None are
skipped in a step, as ``torch.optim`` skips them. :func:`make_adam` falls back to
``torch.optim.Adam`` where the kernel is missing (an old PyTorch) or the parameters live on a
device it does not serve.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Protocol

import torch

BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults, the paper's optimiser settings
EPS = 1e-8
FUSED_DEVICES = ("cpu", "cuda")


class Stepper(Protocol):
    """What the mapper's loops use of an optimiser."""

    def step(self) -> Any: ...

    def zero_grad(self, set_to_none: bool = True) -> None: ...


def _groups(params: Sequence[torch.Tensor] | Sequence[dict[str, Any]], lr: float
            ) -> list[dict[str, Any]]:
    if params and isinstance(params[0], dict):
        return [{"params": list(g["params"]), "lr": float(g.get("lr", lr))}
                for g in params]  # type: ignore[union-attr]
    return [{"params": list(params), "lr": float(lr)}]


class FusedAdam:
    """``torch.optim.Adam(params, lr=lr, fused=True)``'s update without ``torch.optim``
    (see the module's docstring)."""

    def __init__(self, params: Sequence[torch.Tensor] | Sequence[dict[str, Any]], lr: float):
        self.param_groups = _groups(params, lr)
        self.state: dict[torch.Tensor, dict[str, torch.Tensor]] = {}
        self._plan: list[list[list[list[torch.Tensor]]]] | None = None  # see step()
        self._plan_grads: list[torch.Tensor | None] = []

    def _state(self, p: torch.Tensor) -> dict[str, torch.Tensor]:
        st = self.state.get(p)
        if st is None:
            st = {"step": torch.zeros((), dtype=torch.float32, device=p.device),
                  "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                  "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
            self.state[p] = st
        return st

    def _batches(self) -> list[list[list[list[torch.Tensor]]]]:
        """Per group, the kernel's tensor lists: one set per (device, dtype), as
        torch.optim groups them, of the parameters that have a gradient."""
        out = []
        for group in self.param_groups:
            batches: dict[tuple[torch.device, torch.dtype], list[list[torch.Tensor]]] = {}
            for p in group["params"]:
                if p.grad is None:
                    continue
                st = self._state(p)
                lists = batches.setdefault((p.device, p.dtype), [[], [], [], [], []])
                for dst, t in zip(lists, (p, p.grad, st["exp_avg"], st["exp_avg_sq"],
                                          st["step"]), strict=True):
                    dst.append(t)
            out.append(list(batches.values()))
        return out

    @torch.no_grad()
    def step(self, rows: Mapping[torch.Tensor, int] | None = None) -> None:
        """One Adam step of every parameter with a gradient. The kernel's lists are built
        once and reused while every parameter keeps the same gradient tensor (a loop that
        writes its gradients into the same buffers every iteration: Algorithm 1's, eq.
        (1)'s), rebuilt when one changes (a new tensor, or None after ``zero_grad``).

        ``rows``: for parameters in it, only their leading rows (dim 0) are stepped. The
        caller guarantees the other rows have had only zero gradients so far: then their
        moments are zero, and a step leaves a row with zero moments and a zero gradient
        unchanged (parameter and moments to the bit), so skipping them is exact."""
        grads = [p.grad for group in self.param_groups for p in group["params"]]
        if self._plan is None or len(grads) != len(self._plan_grads) or any(
                g is not h for g, h in zip(grads, self._plan_grads, strict=True)):
            self._plan, self._plan_grads = self._batches(), grads
        for group, batches in zip(self.param_groups, self._plan, strict=True):
            for ps, gs, m, v, steps in batches:
                if rows:
                    ps, gs, m, v = _leading(rows, ps, gs, m, v)
                torch._foreach_add_(steps, 1)
                torch._fused_adam_(ps, gs, m, v, [], steps, amsgrad=False, lr=group["lr"],
                                   beta1=BETAS[0], beta2=BETAS[1], weight_decay=0.0, eps=EPS,
                                   maximize=False, grad_scale=None, found_inf=None)

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.zero_()


def _leading(rows: Mapping[torch.Tensor, int], ps: list[torch.Tensor], *others: list[torch.Tensor]
             ) -> tuple[list[torch.Tensor], ...]:
    """The kernel's lists with each parameter in ``rows`` (and its gradient and moments)
    cut to its leading rows."""
    cut = [rows.get(p) for p in ps]
    return tuple([t if k is None else t[:k] for t, k in zip(lst, cut, strict=True)]
                 for lst in (ps, *others))


def step_rows(optimizer: Stepper, rows: Mapping[torch.Tensor, int]) -> None:
    """``optimizer.step()``, stepping only the leading ``rows[p]`` rows of each parameter
    ``p`` in ``rows`` where the optimiser can (:meth:`FusedAdam.step`: the rows after them
    must have had only zero gradients); ``torch.optim`` steps them all, to the same
    values."""
    if isinstance(optimizer, FusedAdam):
        optimizer.step(rows)
    else:
        optimizer.step()


def fused_kernel_serves(params: Iterable[torch.Tensor]) -> bool:
    """Whether :class:`FusedAdam` can step ``params``: the kernel exists in this PyTorch
    and every parameter is a floating-point tensor on a device it serves."""
    return hasattr(torch, "_fused_adam_") and all(
        p.device.type in FUSED_DEVICES and p.is_floating_point() for p in params)


def make_adam(params: Sequence[torch.Tensor] | Sequence[dict[str, Any]], lr: float
              ) -> Stepper:
    """Adam with PyTorch's defaults for ``params`` (tensors, or groups with their own
    ``lr``): :class:`FusedAdam` where the fused kernel serves them, else ``torch.optim.Adam``
    (fused where the build supports it; numerically the same algorithm)."""
    groups = _groups(params, lr)
    if fused_kernel_serves(p for g in groups for p in g["params"]):
        return FusedAdam(groups, lr)
    try:
        return torch.optim.Adam(groups, lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(groups, lr=lr)
