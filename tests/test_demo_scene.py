"""The demo's scene is reused only when its GT was restricted by today's visibility rule."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset


def _write_scene(path: Path, gt_observed: dict[str, Any]) -> None:
    header = DatasetHeader(source="synthetic:apartment", label_names=["wall"],
                           label_embeddings=np.eye(1, 4, dtype=np.float32),
                           gt_points=np.zeros((1, 3), np.float32),
                           gt_labels=np.zeros(1, np.int32),
                           intrinsics=np.array([[4.0, 0, 4], [0, 4, 3], [0, 0, 1]]), width=8,
                           height=6, extra={"gt_observed": gt_observed})
    path.parent.mkdir(parents=True, exist_ok=True)
    write_dataset(path, header, [Frame(index=0, pose=np.eye(4),
                                       depth=np.ones((6, 8), np.float32))])


@pytest.mark.parametrize("record, reused", [
    ({"kept": 1, "total": 1, "tol": 0.05}, False),  # the earlier rule: no test name, 5 cm
    ({"kept": 1, "total": 1, "tol": 0.05, "test": "depth-plane"}, False),  # another tol
    ({"kept": 1, "total": 1, "tol": 0.01, "test": "depth-plane"}, True),
])
def test_demo_scene_reused_only_under_the_current_visibility_test(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, record: dict[str, Any],
        reused: bool) -> None:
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
    _write_scene(path, record)
    assert demo.prepare_demo_scene(tmp_path, demo.QUICK) == path
    assert len(calls) == (0 if reused else 1)
    if calls:
        assert calls[0].gt_region == "observed" and calls[0].gt_tol == 0.01
    assert demo._current_visibility_test(path, 0.01)
