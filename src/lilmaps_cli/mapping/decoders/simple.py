"""An MLP over the point encoding only (m = 96 in the paper, no F), the architecture of
OpenScene's head used for the paper's Table 2::

    out = FC2(relu(FC1(e)))
"""

from __future__ import annotations

import torch
from torch import nn

from ...config import DecoderConfig
from .common import cosines_and_grad


class SimpleDecoder(nn.Module):
    """out = FC2(relu(FC1(e))): corner features only, no F vectors."""

    def __init__(self, feature_size: int, hidden_size: int, out_dim: int) -> None:
        super().__init__()
        self.feature_size, self.f_size, self.out_dim = feature_size, 0, out_dim
        self.fc1 = nn.Linear(feature_size, hidden_size)
        self.fc2 = nn.Linear(hidden_size, out_dim)

    def forward(self, e: torch.Tensor, f: torch.Tensor | None = None) -> torch.Tensor:
        return self.fc2(torch.relu(self.fc1(e)))

    def frozen_cosine_grads(self, e: torch.Tensor, f: torch.Tensor | None, unit: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor, None]:
        """``(cosine_similarity(self(e), unit).sum(), its gradient for e, None)`` with the
        decoder frozen, in one pass and without autograd (eq. (1)'s loop, :mod:`..frame`,
        carries the gradients itself): the products in the weights' dtype (a bfloat16 copy
        computes in bfloat16), the cosines and their gradient in float32."""
        w1, b1, w2, b2 = (t.detach() for t in (self.fc1.weight, self.fc1.bias,
                                               self.fc2.weight, self.fc2.bias))
        ec = e.detach().to(w1.dtype)
        h = torch.addmm(b1, ec, w1.t()).relu_()
        cos, gp = cosines_and_grad(torch.addmm(b2, h, w2.t()), unit)
        gh = torch.ops.aten.threshold_backward(gp.to(w1.dtype) @ w2, h, 0)
        return cos.sum(), (gh @ w1).to(e.dtype), None


def build(cfg: DecoderConfig, feature_size: int, out_dim: int) -> SimpleDecoder:
    return SimpleDecoder(feature_size, cfg.hidden_size, out_dim)
