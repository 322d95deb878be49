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


def build(cfg: DecoderConfig, feature_size: int, out_dim: int) -> SimpleDecoder:
    return SimpleDecoder(feature_size, cfg.hidden_size, out_dim)
