"""Which torch device a run uses: the one place ``--device auto|cpu|cuda[:N]`` is resolved
(mapping, map loading and the maskclip encoder)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .errors import DependencyError, LilmapsError

if TYPE_CHECKING:
    import torch


def resolve_device(device: str) -> torch.device:
    """``auto`` (or empty) -> cuda if available else cpu; ``cuda`` without a GPU is an
    error; anything torch does not know is a usage error."""
    import torch

    if device in ("", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise DependencyError("--device cuda requested but torch sees no CUDA device")
    try:
        return torch.device(device)
    except RuntimeError as e:
        raise LilmapsError(f"unknown device {device!r} (auto, cpu, cuda)") from e
