"""The demo's scene is reused only when it is today's: its GT restricted by today's
visibility rule, its world frame off the voxel grid."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset


def _write_scene(path: Path, gt_observed: dict[str, Any],
                 world_offset: list[float] | None = None) -> None:
    from lilmaps_cli.datasets.synthetic import WORLD_OFFSET

    offset = WORLD_OFFSET.tolist() if world_offset is None else world_offset
    header = DatasetHeader(source="synthetic:apartment", label_names=["wall"],
                           label_embeddings=np.eye(1, 4, dtype=np.float32),
                           gt_points=np.zeros((1, 3), np.float32),
                           gt_labels=np.zeros(1, np.int32),
                           intrinsics=np.array([[4.0, 0, 4], [0, 4, 3], [0, 0, 1]]), width=8,
                           height=6, extra={"gt_observed": gt_observed, "world_offset": offset})
    path.parent.mkdir(parents=True, exist_ok=True)
    write_dataset(path, header, [Frame(index=0, pose=np.eye(4),
                                       depth=np.ones((6, 8), np.float32))])


CURRENT = {"kept": 1, "total": 1, "tol": 0.01, "test": "depth-plane"}


@pytest.mark.parametrize("record, offset, reused", [
    ({"kept": 1, "total": 1, "tol": 0.05}, None, False),  # the earlier rule: no name, 5 cm
    ({"kept": 1, "total": 1, "tol": 0.05, "test": "depth-plane"}, None, False),  # other tol
    (CURRENT, [0.0, 0.0, 0.0], False),  # the design frame: floor and ceiling on voxel faces
    (CURRENT, None, True),
])
def test_demo_scene_reused_only_when_it_is_todays(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, record: dict[str, Any],
        offset: list[float] | None, reused: bool) -> None:
    from lilmaps_cli.commands import demo
    from lilmaps_cli.datasets import prepare

    calls: list[Any] = []

    def fake_prepare(source: str, path: Path, opts: Any, on_progress: Any = None) -> Any:
        calls.append(opts)
        _write_scene(Path(path), {"kept": 1, "total": 1, "tol": opts.gt_tol,
                                  "test": "depth-plane"})
        return prepare.PrepareSummary(path=Path(path), source=source, frames=1, width=8,
                                      height=6, n_gt_points=1, labels=["wall"], seconds=0.0)

    monkeypatch.setattr(prepare, "prepare_dataset", fake_prepare)
    path = tmp_path / f"scene_{demo.QUICK.name}_s0" / "apartment.h5"
    _write_scene(path, record, offset)
    assert demo.prepare_demo_scene(tmp_path, demo.QUICK) == path
    assert len(calls) == (0 if reused else 1)
    if calls:
        assert calls[0].gt_region == "observed" and calls[0].gt_tol == 0.01
    assert demo._current_scene(path, 0.01)
