"""Unit tests of the validators' pieces (the fuzz suite drives them through the commands)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lilmaps_cli.errors import LilmapsError, NumericalError
from lilmaps_cli.mapping.frame import require_finite
from lilmaps_cli.validate import rules as r
from lilmaps_cli.validate.core import Checked, shown
from lilmaps_cli.validate.options import check_types, integer, number


def _chk(**dims: int) -> Checked:
    chk = Checked.__new__(Checked)
    chk.dims = dict(dims)
    return chk


def test_rules_name_the_first_bad_value() -> None:
    depth = np.ones((3, 4), np.float32)
    depth[1, 2] = np.nan
    depth[2, 0] = np.inf
    assert r.finite("depth")(depth, _chk()) == ("non-finite depth (NaN or inf): 2 values, "
                                                "first at row 1, column 2")
    depth = np.ones((3, 4), np.float32)
    depth[2, 3] = -0.5
    assert r.non_negative("depth")(depth, _chk()) == ("negative depth: 1 value, first at "
                                                      "row 2, column 3")
    labels = np.array([0, -1, 2, 3, -2])
    assert r.index_range("K", "label", low=-1)(labels, _chk(K=3)) == (
        "label 3 out of range -1..2: 2 values, first at index 3")
    assert r.strictly_increasing()(np.array([1, 5, 5, 9]), _chk()) == (
        "keys are not sorted and unique: 1 value, first at index 2")


def test_rigid_pose_rule() -> None:
    rule = r.rigid_pose()
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    assert rule(pose, _chk()) is None
    assert rule(np.stack([pose, pose]), _chk()) is None
    scaled = pose.copy()
    scaled[:3, :3] *= 2
    assert "not orthonormal" in rule(scaled, _chk())
    mirrored = pose.copy()
    mirrored[0, 0] = -1
    assert "reflection" in rule(mirrored, _chk())
    lifted = pose.copy()
    lifted[3, 2] = 1
    assert rule(lifted, _chk()) == "pose is not rigid: last row is 0 0 1 1, not 0 0 0 1"


def test_shown_never_passes_raw_bytes() -> None:
    assert shown(b"\x89PNG\r\n") == "<6 bytes>"
    assert shown("a\x1b[31mb") == "'a\\x1b[31mb'"
    assert shown("x" * 50, limit=5) == "'xxxxx...'"


def test_require_finite_one_check_for_nan_and_inf() -> None:
    ok = torch.ones(1000, 16)
    require_finite("eq. (1)", "feature", ok, torch.tensor(0.5))
    require_finite("eq. (1)", "feature", torch.full((4,), 3e38))  # finite, its sum overflows
    for bad in (float("nan"), float("inf"), float("-inf")):
        t = ok.clone()
        t[7, 3] = bad
        with pytest.raises(NumericalError, match="eq. \\(1\\) produced a non-finite feature"):
            require_finite("eq. (1)", "feature", torch.tensor(0.5), t)


def test_option_ranges() -> None:
    number("--tau", 2.0, low=0, high=2, low_open=True)
    with pytest.raises(LilmapsError, match=r"^--tau must be in \(0, 2\], got 0$"):
        number("--tau", 0.0, low=0, high=2, low_open=True)
    with pytest.raises(LilmapsError, match="finite"):
        number("--lr", float("inf"), low=0, low_open=True)
    with pytest.raises(LilmapsError, match="must be an integer"):
        integer("--jobs", 1.5, low=1)
    integer("--max-frames", None, low=1)  # not given


def test_config_types() -> None:
    from lilmaps_cli.config import MappingConfig

    cfg = MappingConfig()
    check_types(cfg)
    cfg.octree.levels = (8, "9")  # type: ignore[assignment]
    with pytest.raises(LilmapsError, match="octree.levels"):
        check_types(cfg)
