"""The paper's decoder (Section 3.1). Two layers expand the point encoding ``e`` (m) into
the element-wise scaling vector ``s`` (L) of the coarse voxel's F vector; the last layer
maps ``s * F`` to the language feature (D)::

    h = relu(FC1(e));  s = FC2(h);  out = FC3(s * F)
"""

from __future__ import annotations

import torch
from torch import nn

from ...config import DecoderConfig


class FullDecoder(nn.Module):
    """h = relu(FC1(e)); s = FC2(h); out = FC3(s * F)."""

    def __init__(self, feature_size: int, hidden_size: int, f_size: int, out_dim: int) -> None:
        super().__init__()
        self.feature_size, self.f_size, self.out_dim = feature_size, f_size, out_dim
        self.fc1 = nn.Linear(feature_size, hidden_size)
        self.fc2 = nn.Linear(hidden_size, f_size)
        self.fc3 = nn.Linear(f_size, out_dim)

    def forward(self, e: torch.Tensor, f: torch.Tensor | None = None) -> torch.Tensor:
        assert f is not None, "the full decoder needs F vectors"
        s = self.fc2(torch.relu(self.fc1(e)))
        return self.fc3(s * f)


def build(cfg: DecoderConfig, feature_size: int, out_dim: int) -> FullDecoder:
    return FullDecoder(feature_size, cfg.hidden_size, cfg.f_size, out_dim)
