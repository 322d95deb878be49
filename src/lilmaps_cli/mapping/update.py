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

Every rule is ``a * pred_n + b * meas`` with one pair of numbers per point
(:func:`update_coefficients`, ``pred_n`` the unit prediction), so eq. (1)'s unit targets come
in two passes over the rows (:func:`unit_update_targets`) rather than one per operation, and
from row sums alone (:func:`unit_update_coefficients`): the mapper forms them as the
decoder's frozen last layer sees them, never in D dimensions (:mod:`.gram`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

RULES = ("ema", "ema-printed", "mean", "none")


def _alpha_from_cos(rule: str, cos: torch.Tensor) -> torch.Tensor:
    if rule == "ema":  # alpha = d / (0.5 + d), d = 1 - cos
        d = (1.0 - cos).clamp(min=0.0)
        return d / (0.5 + d)
    c = cos.clamp(min=0.0)  # "ema-printed": alpha = c / (0.5 + c), c = max(cos, 0)
    return c / (0.5 + c)


def ema_alpha(meas: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """alpha = d / (0.5 + d), d = 1 - cos(meas, pred); shape (N,)."""
    return _alpha_from_cos("ema", F.cosine_similarity(meas, pred, dim=-1, eps=1e-8))


def ema_printed_alpha(meas: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """alpha = c / (0.5 + c), c = max(cos(meas, pred), 0); shape (N,)."""
    return _alpha_from_cos("ema-printed", F.cosine_similarity(meas, pred, dim=-1, eps=1e-8))


def _check(rule: str) -> None:
    if rule not in RULES:
        raise ValueError(f"unknown update rule {rule!r} ({', '.join(RULES)})")


def update_coefficients(rule: str, cos: torch.Tensor, n_obs: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(a, b)`` (N,) each: the target of a point is ``a * pred_n + b * meas``, given
    ``cos`` = cos(meas, pred) and the observation numbers ``n_obs`` (``n == 1``: no map
    prediction yet, so ``a = 0, b = 1``). ``rule`` is not ``none``."""
    if rule == "mean":
        n = n_obs.to(cos.dtype).clamp(min=1.0)
        return (n - 1.0) / n, 1.0 / n
    alpha = torch.where(n_obs <= 1, torch.zeros_like(cos), _alpha_from_cos(rule, cos))
    return alpha, 1.0 - alpha


def update_targets(rule: str, meas: torch.Tensor, pred: torch.Tensor | None,
                   n_obs: torch.Tensor) -> torch.Tensor:
    """Targets (N, D) for measurements ``meas`` (N, D), predictions ``pred`` (N, D) (may be
    None for ``none`` or when no point has been observed before) and observation numbers
    ``n_obs`` (N,) >= 1 counting this observation."""
    _check(rule)
    if rule == "none" or pred is None:
        return meas
    cos = F.cosine_similarity(meas, pred, dim=-1, eps=1e-8)
    a, b = update_coefficients(rule, cos, n_obs)
    return a[:, None] * F.normalize(pred, dim=-1, eps=1e-12) + b[:, None] * meas


def unit_update_coefficients(rule: str, dot: torch.Tensor | None, p_sq: torch.Tensor | None,
                             meas_sq: torch.Tensor, n_obs: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ca, cb)`` (N,) each such that ``ca * pred + cb * meas`` is the update's target
    scaled to unit length, from the row sums ``dot`` = ``meas . pred``, ``p_sq`` =
    ``|pred|^2`` and ``meas_sq`` = ``|meas|^2`` (``dot`` and ``p_sq`` None: no prediction,
    ``ca`` 0). The target's norm follows from ``|a pred_n + b meas|^2 = a^2 + b^2 |meas|^2 +
    2 a b meas . pred_n``, so neither the target nor ``pred_n`` is formed."""
    _check(rule)
    m_norm = meas_sq.clamp_min(0.0).sqrt()
    if rule == "none" or dot is None or p_sq is None:
        return torch.zeros_like(meas_sq), 1.0 / m_norm.clamp_min(1e-12)
    p_norm = p_sq.clamp_min(0.0).sqrt()
    # cos as F.cosine_similarity has it (eps 1e-8 on each norm), pred_n as F.normalize
    cos = dot / (m_norm.clamp_min(1e-8) * p_norm.clamp_min(1e-8))
    a, b = update_coefficients(rule, cos, n_obs)
    a_pred = a / p_norm.clamp_min(1e-12)  # a * pred_n = a_pred * pred
    t_sq = (a_pred * p_norm) ** 2 + b * b * meas_sq + 2.0 * a_pred * b * dot
    inv = 1.0 / t_sq.clamp_min(0.0).sqrt().clamp_min(1e-12)
    return a_pred * inv, b * inv


def unit_update_targets(rule: str, meas: torch.Tensor, pred: torch.Tensor | None,
                        n_obs: torch.Tensor, meas_sq: torch.Tensor) -> torch.Tensor:
    """``update_targets(...)`` scaled to unit rows (eq. (1)'s loss is a cosine), from the
    row sums ``meas . pred``, ``|pred|^2`` and the given ``meas_sq`` = ``|meas|^2`` (N,)
    (:func:`unit_update_coefficients`), so the rows are read twice and written once."""
    if rule == "none" or pred is None:
        _, cb = unit_update_coefficients(rule, None, None, meas_sq, n_obs)
        return meas * cb[:, None]
    ca, cb = unit_update_coefficients(rule, torch.linalg.vecdot(meas, pred),
                                      torch.linalg.vecdot(pred, pred), meas_sq, n_obs)
    return torch.addcmul(meas * cb[:, None], pred, ca[:, None])
