"""An MLP over the point encoding only (m = 96 in the paper, no F), the architecture of
OpenScene's head used for the paper's Table 2::

    out = FC2(relu(FC1(e)))
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from ...config import DecoderConfig
from .common import cast_buffer, cast_into, relu_backward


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

    def body_buffers(self, rows: int, in_dtype: torch.dtype, f_dtype: torch.dtype,
                     device: torch.device | str) -> BodyBuffers:
        """Where :meth:`frozen_body` and :meth:`frozen_body_grads` write for ``rows`` rows
        of ``in_dtype`` encodings (``f_dtype`` unused: no F)."""
        dt = self.fc1.weight.dtype
        m, hid = self.feature_size, self.fc1.out_features

        def mat(width: int) -> torch.Tensor:
            return torch.empty((rows, width), dtype=dt, device=device)

        return BodyBuffers(cast_buffer((rows, m), in_dtype, dt, device), mat(hid),
                           cast_buffer((rows, hid), torch.float32, dt, device), mat(hid),
                           mat(m), cast_buffer((rows, m), dt, in_dtype, device))

    def frozen_body(self, e: torch.Tensor, f: torch.Tensor | None = None,
                    out: BodyBuffers | None = None) -> tuple[torch.Tensor, tuple]:
        """The MLP up to its last layer with the weights constants (eq. (1)): ``z =
        relu(FC1(e))`` (B, H) in the weights' dtype (a bfloat16 copy computes in bfloat16),
        and what :meth:`frozen_body_grads` needs of the pass; with ``out``
        (:meth:`body_buffers`), the pass and its backward write there."""
        buf = _NO_BUFFERS if out is None else out
        w1, b1 = self.fc1.weight.detach(), self.fc1.bias.detach()
        h = torch.addmm(b1, cast_into(e.detach(), w1.dtype, buf.e_cast), w1.t(),
                        out=buf.h).relu_()
        return h, (h, e.dtype, buf)

    def frozen_body_grads(self, saved: tuple, gz: torch.Tensor) -> tuple[torch.Tensor, None]:
        """The gradient for ``e`` (in its dtype) of the pass :meth:`frozen_body` saved,
        given ``gz`` = d/dz (B, H); no F."""
        h, e_dtype, buf = saved
        w1 = self.fc1.weight.detach()
        gh = relu_backward(cast_into(gz, w1.dtype, buf.gz_cast), h, buf.gh)
        return cast_into(torch.mm(gh, w1, out=buf.ge), e_dtype, buf.ge_cast), None


class BodyBuffers(NamedTuple):
    """Where :meth:`SimpleDecoder.frozen_body` and its backward write (B rows): the
    encodings' cast to the weights' dtype (None where they agree), ``h`` (B, H), d/dh's
    cast, d/dh through the relu, d/de and its cast back."""

    e_cast: torch.Tensor | None
    h: torch.Tensor | None
    gz_cast: torch.Tensor | None
    gh: torch.Tensor | None
    ge: torch.Tensor | None
    ge_cast: torch.Tensor | None


_NO_BUFFERS = BodyBuffers(*[None] * len(BodyBuffers._fields))


def build(cfg: DecoderConfig, feature_size: int, out_dim: int) -> SimpleDecoder:
    return SimpleDecoder(feature_size, cfg.hidden_size, out_dim)
