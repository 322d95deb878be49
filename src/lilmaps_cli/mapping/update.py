"""Measurement update: the training target of eq. (1) for each point (paper Section 3.3).

``meas`` is the point's measured language feature, ``pred`` the map's prediction at the
point *before* this frame's optimisation (L2-normalised here: all losses are cosines, so
only its direction matters), ``n`` the observation number of the point's finest voxel
counting this frame (``n == 1``: the voxel was never observed before, so there is no map
prediction and every rule returns the measurement).

- ``ema`` (default): ``alpha * pred + (1 - alpha) * meas`` with ``alpha = d / (0.5 + d)``
  and ``d = 1 - cos(meas, pred)``: the more a measurement disagrees with the map, the
  less it moves it (the paper's text; d in [0, 2] gives alpha in [0, 0.8]).
- ``ema-printed``: the formula as printed, ``alpha = c / (0.5 + c)`` with
  ``c = cos(meas, pred)``. For c < 0 the printed formula leaves [0, 1) (negative, and a
  pole at c = -0.5), so c is clamped at 0 there: a measurement opposed to the map replaces it.
  alpha lies in [0, 2/3].
- ``mean``: the running mean of eq. (2), ``(n - 1) / n * pred + meas / n``.
- ``none``: the measurement itself (the paper's LiLMaps*).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

RULES = ("ema", "ema-printed", "mean", "none")


def ema_alpha(meas: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """alpha = d / (0.5 + d), d = 1 - cos(meas, pred); shape (N,)."""
    d = 1.0 - F.cosine_similarity(meas, pred, dim=-1, eps=1e-8)
    d = d.clamp(min=0.0)
    return d / (0.5 + d)


def ema_printed_alpha(meas: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """alpha = c / (0.5 + c), c = max(cos(meas, pred), 0); shape (N,)."""
    c = F.cosine_similarity(meas, pred, dim=-1, eps=1e-8).clamp(min=0.0)
    return c / (0.5 + c)


def update_targets(rule: str, meas: torch.Tensor, pred: torch.Tensor | None,
                   n_obs: torch.Tensor) -> torch.Tensor:
    """Targets (N, D) for measurements ``meas`` (N, D), predictions ``pred`` (N, D) (may be
    None for ``none`` or when no point has been observed before) and observation numbers
    ``n_obs`` (N,) >= 1 counting this observation."""
    if rule not in RULES:
        raise ValueError(f"unknown update rule {rule!r} ({', '.join(RULES)})")
    if rule == "none" or pred is None:
        return meas
    pred = F.normalize(pred, dim=-1, eps=1e-12)
    first = n_obs <= 1
    if rule == "mean":
        n = n_obs.to(meas.dtype).clamp(min=1.0)[:, None]
        return (n - 1.0) / n * pred + meas / n
    alpha = ema_alpha(meas, pred) if rule == "ema" else ema_printed_alpha(meas, pred)
    alpha = torch.where(first, torch.zeros_like(alpha), alpha)[:, None]
    return alpha * pred + (1.0 - alpha) * meas
