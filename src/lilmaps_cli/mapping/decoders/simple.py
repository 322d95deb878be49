"""An MLP over the point encoding only (m = 96 in the paper, no F), the architecture of
OpenScene's head used for the paper's Table 2::

    out = FC2(relu(FC1(e)))
"""

from __future__ import annotations

import torch
from torch import nn

from ...config import DecoderConfig


class SimpleDecoder(nn.Module):
    """out = FC2(relu(FC1(e))): corner features only, no F vectors."""

    def __init__(self, feature_size: int, hidden_size: int, out_dim: int) -> None:
        super().__init__()
        self.feature_size, self.f_size, self.out_dim = feature_size, 0, out_dim
        self.fc1 = nn.Linear(feature_size, hidden_size)
        self.fc2 = nn.Linear(hidden_size, out_dim)

    def forward(self, e: torch.Tensor, f: torch.Tensor | None = None) -> torch.Tensor:
        return self.fc2(torch.relu(self.fc1(e)))

    @property
    def head(self) -> nn.Linear:
        """The last layer (FC2): frozen in eq. (1), it runs in its Gram form
        (:mod:`...gram`)."""
        return self.fc2

    def frozen_body(self, e: torch.Tensor, f: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.dtype]]:
        """The MLP up to its last layer with the weights constants (eq. (1)): ``z =
        relu(FC1(e))`` (B, H) in the weights' dtype (a bfloat16 copy computes in bfloat16),
        and what :meth:`frozen_body_grads` needs of the pass."""
        w1, b1 = self.fc1.weight.detach(), self.fc1.bias.detach()
        h = torch.addmm(b1, e.detach().to(w1.dtype), w1.t()).relu_()
        return h, (h, e.dtype)

    def frozen_body_grads(self, saved: tuple[torch.Tensor, torch.dtype], gz: torch.Tensor
                          ) -> tuple[torch.Tensor, None]:
        """The gradient for ``e`` (in its dtype) of the pass :meth:`frozen_body` saved,
        given ``gz`` = d/dz (B, H); no F."""
        h, e_dtype = saved
        w1 = self.fc1.weight.detach()
        gh = torch.ops.aten.threshold_backward(gz.to(w1.dtype), h, 0)
        return (gh @ w1).to(e_dtype), None


def build(cfg: DecoderConfig, feature_size: int, out_dim: int) -> SimpleDecoder:
    return SimpleDecoder(feature_size, cfg.hidden_size, out_dim)
