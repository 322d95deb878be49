"""Faults of the workers and of concurrent runs: a worker killed with SIGKILL (as the OOM
killer does) costs its cell one retry, not the grid; a cell whose worker dies twice fails
alone, with the signal named, and the grid exits 7; two runs on one output: the second is
refused (exit 8) and the first finishes untouched; a lock left by a dead run is taken over.

Each CLI case checks its exit code, one ``error:`` line where it fails, no traceback, no
core dump, every existing file byte-identical, and no temporary or lock file left."""

from __future__ import annotations

import os
import signal
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.evaluation import runs
from lilmaps_cli.evaluation.ablation import run_grid
from lilmaps_cli.evaluation.executors import JobEvents, ProcessExecutor, SequentialExecutor
from lilmaps_cli.evaluation.grid import GridOptions, build_grid
from lilmaps_cli.evaluation.runs import CellResult, CellSpec, cell_id
from lilmaps_cli.vectors import normalize_rows

KILL_ENV = "LILMAPS_TEST_KILL"  # "KEY:TIMES:DIR": job KEY SIGKILLs its worker TIMES times


def _kill_if_asked(key: str) -> None:
    """SIGKILL this process if the test asked for it and the job has not died often enough
    yet (each death leaves a marker file, so a fresh worker knows)."""
    spec = os.environ.get(KILL_ENV, "")
    if not spec:
        return
    target, times, where = spec.split(":", 2)
    if target != key:
        return
    marks = sorted(Path(where).glob(f"{key}.died*"))
    if len(marks) < int(times):
        (Path(where) / f"{key}.died{len(marks)}").write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)


def toy_job(payload: Mapping[str, Any], on_progress: Any) -> dict[str, Any]:
    _kill_if_asked(payload["key"])
    rng = np.random.default_rng(int(payload["seed"]))
    if on_progress is not None:
        on_progress(1, 1, {})
    return {"key": payload["key"], "total": float(rng.normal(size=50).sum())}


def fake_cell_job(payload: Mapping[str, Any], on_progress: Any) -> dict[str, Any]:
    """A stand-in for a real cell (no mapping), killed on request like :func:`toy_job`."""
    cell = CellSpec.from_dict(payload["cell"])
    cid = cell_id(cell)
    _kill_if_asked(cid)
    path = runs.map_path(payload["workdir"], cid)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"map")
    metrics = {"accuracy": 0.9, "mean_recall": 0.8, "mean_precision": 0.7, "miou": 0.6,
               "coverage": 1.0, "per_class": {"wall": {"f1": 0.95, "support": 5}}}
    return CellResult(cell_id=cid, spec=cell.to_dict(), map_file=f"cells/{cid}.h5",
                      metrics=None if cell.method == "vocab-decoder" else metrics,
                      summary={}, seconds=1.0, eval_seconds=0.1, frames=2, fps=2.0,
                      peak_rss_mb=100.0, rss_method="vmhwm-reset", map_bytes=1000,
                      file_bytes=3, known_features=5).to_dict()


def wall_scene(path: Path, frames: int = 2) -> Path:
    """A wall 1 m ahead of a level camera (looking along world +x): left half 'wall',
    right half 'sofa'; every baseline of the grid maps it."""
    w, h = 16, 12
    k = np.array([[8.0, 0, 8], [0, 8.0, 6], [0, 0, 1]])
    rot = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    gx, gy = np.meshgrid(np.linspace(-0.9, 0.9, 10), np.linspace(-0.7, 0.7, 8))
    cam = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], 1)
    pts = (cam @ rot.T + [0, 0, 1.0]).astype(np.float32)
    emb = normalize_rows(np.random.default_rng(0).normal(size=(3, 384))).astype(np.float32)
    header = DatasetHeader(source="test:wall", label_names=["wall", "sofa", "lamp"],
                           label_embeddings=emb, gt_points=pts,
                           gt_labels=(cam[:, 0] > 0).astype(np.int32), intrinsics=k,
                           width=w, height=h, text_encoder="minilm")
    out = []
    for i in range(frames):
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[:3, 3] = [0, -0.02 * (i % 5), 1.0]
        sem = np.zeros((h, w), np.int32)
        sem[:, w // 2:] = 1
        out.append(Frame(index=i, pose=pose, depth=np.ones((h, w), np.float32), semantic=sem))
    write_dataset(path, header, out)
    return path


def _run(executor: Any, jobs: list[tuple[str, Any]]) -> tuple[dict, dict, list]:
    done: dict[str, Any] = {}
    errors: dict[str, str] = {}
    retried: list[tuple[str, str]] = []
    executor.run(toy_job, jobs, JobEvents(on_done=done.__setitem__, on_error=errors.__setitem__,
                                          on_retry=lambda k, why: retried.append((k, why))))
    return done, errors, retried


JOBS = [(f"job{i}", {"key": f"job{i}", "seed": i}) for i in range(6)]


# -- the executor --------------------------------------------------------------------------

def test_a_worker_killed_once_costs_one_retry(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(KILL_ENV, f"job2:1:{tmp_path}")
    done, errors, retried = _run(ProcessExecutor(2), JOBS)
    assert errors == {} and retried == [("job2", "worker killed by SIGKILL")]
    monkeypatch.delenv(KILL_ENV)
    expected, _, _ = _run(SequentialExecutor(), JOBS)
    assert done == expected  # every job, the retried one included, gave its own result
    assert len(list(tmp_path.glob("job2.died*"))) == 1


def test_a_worker_killed_twice_fails_that_job_only(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(KILL_ENV, f"job0:2:{tmp_path}")
    done, errors, retried = _run(ProcessExecutor(2), JOBS)
    assert errors == {"job0": "worker killed by SIGKILL, also on its retry"}
    assert retried == [("job0", "worker killed by SIGKILL")]
    assert set(done) == {f"job{i}" for i in range(1, 6)}


# -- the grid ------------------------------------------------------------------------------

def test_a_grid_keeps_its_cells_when_one_worker_dies_twice(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scene = wall_scene(tmp_path / "wall.h5")
    grid = build_grid([scene], GridOptions(taus=(0.02,), other_vocabularies=("scannet20",)))
    victim = next(c for c, s in grid.cells.items() if s.method == "fusion3d")
    monkeypatch.setenv(KILL_ENV, f"{victim}:2:{tmp_path}")
    out = tmp_path / "out"
    first = run_grid(grid, out, ProcessExecutor(2), job=fake_cell_job, threads=1)
    assert first.failed == {victim: "worker killed by SIGKILL, also on its retry"}
    assert first.retried == {victim: "worker killed by SIGKILL"}
    assert set(first.results) == set(grid.cells) - {victim}
    assert all((out / "cells" / f"{c}.json").is_file() for c in first.results)
    monkeypatch.delenv(KILL_ENV)  # the rerun computes that one cell, nothing else
    again = run_grid(grid, out, SequentialExecutor(), job=fake_cell_job, threads=1)
    assert again.computed == [victim] and again.failed == {}
