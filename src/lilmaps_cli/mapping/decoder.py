"""Language decoders (paper Section 3.1 and Table 2).

``full``: the paper's decoder. Two layers expand the point encoding ``e`` (m) into the
element-wise scaling vector ``s`` (L) of the coarse voxel's F vector; the last layer maps
``s * F`` to the language feature (D)::

    h = relu(FC1(e));  s = FC2(h);  out = FC3(s * F)

``simple``: an MLP over the point encoding only (m = 96 in the paper, no F), the
architecture of OpenScene's head used for the paper's Table 2::

    out = FC2(relu(FC1(e)))

Weights are initialised from an explicit ``torch.Generator`` (PyTorch's default
Kaiming-uniform bounds) so that a seeded run is reproducible, and are saved as plain arrays
(:func:`decoder_arrays`), never pickled.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ..config import DecoderConfig


def _init_linear(layer: nn.Linear, generator: torch.Generator) -> None:
    bound = 1.0 / math.sqrt(layer.in_features)
    with torch.no_grad():
        w = torch.rand(layer.weight.shape, generator=generator) * 2 * bound - bound
        b = torch.rand(layer.bias.shape, generator=generator) * 2 * bound - bound
        layer.weight.copy_(w)
        layer.bias.copy_(b)


class FullDecoder(nn.Module):
    """h = relu(FC1(e)); s = FC2(h); out = FC3(s * F)."""

    uses_f = True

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


class SimpleDecoder(nn.Module):
    """out = FC2(relu(FC1(e))): corner features only, no F vectors."""

    uses_f = False

    def __init__(self, feature_size: int, hidden_size: int, out_dim: int) -> None:
        super().__init__()
        self.feature_size, self.f_size, self.out_dim = feature_size, 0, out_dim
        self.fc1 = nn.Linear(feature_size, hidden_size)
        self.fc2 = nn.Linear(hidden_size, out_dim)

    def forward(self, e: torch.Tensor, f: torch.Tensor | None = None) -> torch.Tensor:
        return self.fc2(torch.relu(self.fc1(e)))


Decoder = FullDecoder | SimpleDecoder


def encoding_size(cfg: DecoderConfig, octree_feature_size: int) -> int:
    """m: the octree's corner feature size (full) or ``simple_feature_size`` (simple)."""
    return cfg.simple_feature_size if cfg.kind == "simple" else octree_feature_size


def make_decoder(cfg: DecoderConfig, feature_size: int, out_dim: int,
                 generator: torch.Generator) -> Decoder:
    """A freshly initialised decoder for encodings of size ``feature_size`` and language
    features of size ``out_dim``."""
    dec: Decoder
    if cfg.kind == "full":
        dec = FullDecoder(feature_size, cfg.hidden_size, cfg.f_size, out_dim)
    elif cfg.kind == "simple":
        dec = SimpleDecoder(feature_size, cfg.hidden_size, out_dim)
    else:
        raise ValueError(f"unknown decoder kind {cfg.kind!r} (full, simple)")
    for layer in dec.modules():
        if isinstance(layer, nn.Linear):
            _init_linear(layer, generator)
    return dec


def set_trainable(dec: nn.Module, trainable: bool) -> None:
    for p in dec.parameters():
        p.requires_grad_(trainable)


def decoder_arrays(dec: nn.Module) -> dict[str, np.ndarray]:
    """The decoder's weights as plain float32 arrays (for the map file)."""
    return {k: v.detach().cpu().numpy().astype(np.float32) for k, v in dec.state_dict().items()}


def load_decoder_arrays(dec: nn.Module, arrays: dict[str, np.ndarray]) -> None:
    """Load weights written by :func:`decoder_arrays`; shapes must match exactly."""
    own = dec.state_dict()
    if set(own) != set(arrays):
        raise ValueError(f"decoder weights {sorted(arrays)} do not match {sorted(own)}")
    for k, v in own.items():
        if tuple(v.shape) != tuple(arrays[k].shape):
            raise ValueError(f"decoder weight {k} has shape {arrays[k].shape}, "
                             f"expected {tuple(v.shape)}")
    dec.load_state_dict({k: torch.from_numpy(np.asarray(a, np.float32)) for k, a in arrays.items()})


def decoder_nbytes(dec: nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in dec.parameters())
