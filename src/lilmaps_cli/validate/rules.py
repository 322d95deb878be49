"""Value and attribute rules of the file validators.

A value rule takes ``(data, checked)`` and returns ``None`` when the data is fine, else one
line saying what is wrong (the caller adds the file, the array and the frame). Rules must
work on a whole array and on any block of its rows (one frame, a chunk), so each row is
judged on its own. :meth:`Checked.locate` words where the first bad value is.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .core import AttrRule, Checked, ValueRule, shown


def finite(noun: str = "value") -> ValueRule:
    """No NaN or infinity."""

    def rule(data: np.ndarray, chk: Checked) -> str | None:
        if data.dtype.kind != "f":
            return None
        bad = ~np.isfinite(data)
        return f"non-finite {noun} (NaN or inf): {chk.locate(bad)}" if bad.any() else None

    return rule


def non_negative(noun: str = "value") -> ValueRule:
    """No value below zero (NaN is :func:`finite`'s business)."""

    def rule(data: np.ndarray, chk: Checked) -> str | None:
        with np.errstate(invalid="ignore"):
            bad = data < 0
        return f"negative {noun}: {chk.locate(bad)}" if bad.any() else None

    return rule


def index_range(size: str, noun: str, low: int = 0) -> ValueRule:
    """Integer indices in ``[low, dims[size])`` (``low`` -1 allows "none")."""

    def rule(data: np.ndarray, chk: Checked) -> str | None:
        n = chk.dims.get(size, 0)
        bad = (data < low) | (data >= n)
        if not bad.any():
            return None
        first = data[tuple(np.argwhere(bad)[0])]
        return (f"{noun} {int(first)} out of range {low}..{n - 1}: {chk.locate(bad)}")

    return rule


def rigid_pose(atol: float = 1e-3) -> ValueRule:
    """A 4x4 camera-to-world rigid transform per row: finite, orthonormal rotation with
    determinant +1, last row 0 0 0 1."""

    def rule(data: np.ndarray, chk: Checked) -> str | None:
        p = np.asarray(data, np.float64).reshape(-1, 4, 4)
        if not np.isfinite(p).all():
            return "pose is not finite (NaN or inf)"
        last = np.abs(p[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max()
        if last > atol:
            row = p[int(np.argmax(np.abs(p[:, 3] - [0, 0, 0, 1]).max(axis=1))), 3]
            return (f"pose is not rigid: last row is {' '.join(f'{v:g}' for v in row)}, "
                    "not 0 0 0 1")
        r = p[:, :3, :3]
        err = np.abs(r @ np.transpose(r, (0, 2, 1)) - np.eye(3)).max(axis=(1, 2))
        if (err > atol).any():
            return (f"pose is not rigid: its rotation is not orthonormal "
                    f"(|R R^T - I| = {float(err.max()):.3g})")
        if (np.linalg.det(r) < 0).any():
            return "pose is not rigid: its rotation is a reflection (determinant -1)"
        return None

    return rule


def camera_matrix() -> ValueRule:
    """Pinhole intrinsics: finite, fx and fy > 0, last row 0 0 1."""

    def rule(data: np.ndarray, chk: Checked) -> str | None:
        k = np.asarray(data, np.float64)
        if not np.isfinite(k).all():
            return "intrinsics are not finite (NaN or inf)"
        if not (k[0, 0] > 0 and k[1, 1] > 0):
            return f"intrinsics need fx, fy > 0, got fx {k[0, 0]:g}, fy {k[1, 1]:g}"
        if np.abs(k[2] - [0.0, 0.0, 1.0]).max() > 1e-9:
            return f"intrinsics' last row is {' '.join(f'{v:g}' for v in k[2])}, not 0 0 1"
        return None

    return rule


def nonzero_rows(noun: str = "row") -> ValueRule:
    """No all-zero row (a feature that points nowhere)."""

    def rule(data: np.ndarray, chk: Checked) -> str | None:
        if data.ndim < 2 or data.shape[-1] == 0:
            return None
        bad = ~np.any(data.reshape(-1, data.shape[-1]) != 0, axis=1)
        return f"all-zero {noun}: {chk.locate(bad)}" if bad.any() else None

    return rule


def names() -> ValueRule:
    """Label names: non-empty and distinct."""

    def rule(data: np.ndarray, chk: Checked) -> str | None:
        seen: dict[str, int] = {}
        for i, name in enumerate(data.reshape(-1).tolist()):
            if not str(name).strip():
                return f"label name {i} is empty"
            if name in seen:
                return f"label name {shown(name)} appears twice (entries {seen[name]} and {i})"
            seen[name] = i
        return None

    return rule


def strictly_increasing(noun: str = "keys") -> ValueRule:
    """Sorted and unique (the searchsorted lookups of the grid maps need it)."""

    def rule(data: np.ndarray, chk: Checked) -> str | None:
        if data.shape[0] < 2:
            return None
        bad = np.zeros(data.shape[0], bool)
        bad[1:] = np.diff(data.astype(np.int64)) <= 0
        return f"{noun} are not sorted and unique: {chk.locate(bad)}" if bad.any() else None

    return rule


# -- attributes ------------------------------------------------------------------------------
def at_least(low: float) -> AttrRule:
    def rule(value: Any, chk: Checked) -> str | None:
        return None if value >= low else f"must be >= {low:g}, got {value}"

    return rule


def positive_finite() -> AttrRule:
    def rule(value: Any, chk: Checked) -> str | None:
        return None if np.isfinite(value) and value > 0 else f"must be finite and > 0, " \
                                                             f"got {value}"

    return rule


def version_at_most(version: int) -> AttrRule:
    def rule(value: Any, chk: Checked) -> str | None:
        if value > version:
            return (f"written by a newer lilmaps (file version {value}, this one reads up to "
                    f"{version})")
        return None if value >= 1 else f"version must be >= 1, got {value}"

    return rule


def one_of(choices: tuple[str, ...], noun: str) -> AttrRule:
    def rule(value: Any, chk: Checked) -> str | None:
        if value in choices:
            return None
        return f"unknown {noun} {shown(value)} (known: {', '.join(choices)})"

    return rule


def equals(expected: Any, noun: str) -> AttrRule:
    def rule(value: Any, chk: Checked) -> str | None:
        return None if value == expected else f"{noun} is {shown(value)}, expected " \
                                              f"{shown(expected)}"

    return rule
