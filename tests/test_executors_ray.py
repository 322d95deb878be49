"""Executors give the same results: in this process, in spawn worker processes, as Ray
tasks on a local Ray instance (a toy job, and two real tiny cells of the ablation grid)."""

from __future__ import annotations

import math
import os
import signal
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.errors import DependencyError, LilmapsError
from lilmaps_cli.evaluation.executors import (
    Dependencies,
    JobEvents,
    ProcessExecutor,
    RayExecutor,
    SequentialExecutor,
    make_executor,
)


def toy_job(payload: Mapping[str, Any], on_progress: Any) -> dict[str, Any]:
    """Deterministic: a seeded random sum, with progress reports; fails on request."""
    if payload.get("count"):  # one line per run of this job
        with open(payload["count"], "a") as f:
            f.write("run\n")
    if payload.get("fail"):
        raise LilmapsError("asked to fail", field="fail")
    if payload.get("die"):  # a worker killed hard (out of memory, a signal)
        os._exit(3)
    if payload.get("die_once") and not Path(payload["die_once"]).exists():
        Path(payload["die_once"]).write_text("died")  # so its retry runs to the end
        os.kill(os.getpid(), signal.SIGKILL)
    rng = np.random.default_rng(int(payload["seed"]))
    total = 0.0
    for i in range(3):
        total += float(rng.normal(size=100).sum())
        if on_progress is not None:
            on_progress(i + 1, 3, {"partial": total})
    return {"seed": payload["seed"], "total": total}


def collect(executor: Any, jobs: list[tuple[str, Any]],
            after: Mapping[str, list[str]] | None = None) -> tuple[dict, dict, dict, list]:
    done: dict[str, Any] = {}
    errors: dict[str, str] = {}
    progress: dict[str, list[int]] = {}
    started: list[str] = []
    executor.run(toy_job, jobs, JobEvents(
        on_start=started.append,
        on_progress=lambda k, d, t, s: progress.setdefault(k, []).append(d),
        on_done=done.__setitem__, on_error=errors.__setitem__), after=after)
    return done, errors, progress, started


JOBS = [(f"job{i}", {"seed": i}) for i in range(4)] + [("bad", {"seed": 9, "fail": True})]


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    # Ray workers cannot import this test module: ship its functions by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_sequential_and_process_executors_agree() -> None:
    seq, seq_err, seq_prog, seq_started = collect(SequentialExecutor(), JOBS)
    assert set(seq) == {"job0", "job1", "job2", "job3"}
    assert seq_err == {"bad": "field 'fail': asked to fail"}
    assert seq_prog == {f"job{i}": [1, 2, 3] for i in range(4)}
    assert seq_started == [k for k, _ in JOBS]
    par, par_err, par_prog, par_started = collect(ProcessExecutor(2), JOBS)
    assert par == seq and par_err == seq_err
    assert par_prog == seq_prog  # progress crossed the process boundary, in order per job
    assert sorted(par_started) == sorted(seq_started)


# job -> the jobs it waits for: "late" waits for job0 and job1, "doomed" for the failing
# job, "doomed2" for "doomed" (a failure takes every job waiting for it down, transitively)
DAG_JOBS = [("late", {"seed": 5}), ("doomed2", {"seed": 7}), ("doomed", {"seed": 6}), *JOBS]
AFTER = {"late": ["job0", "job1"], "doomed": ["bad"], "doomed2": ["doomed"]}


def test_dependencies_hand_out_in_order_once_ready() -> None:
    deps = Dependencies(DAG_JOBS, AFTER)
    events = JobEvents(on_error=lambda k, m: errors.__setitem__(k, m))
    errors: dict[str, str] = {}
    assert deps.take() == ("job0", {"seed": 0})  # "late" and the doomed ones wait
    assert deps.take() == ("job1", {"seed": 1})
    deps.succeeded("job0")
    assert deps.take()[0] == "job2"
    deps.succeeded("job1")
    assert deps.take()[0] == "late"  # ready now: before the later jobs of the order
    assert deps.take()[0] == "job3" and deps.take()[0] == "bad" and deps.take() is None
    deps.failed("bad", events)
    assert errors == {"doomed": "required job bad did not finish",
                      "doomed2": "required job doomed did not finish"}
    assert len(deps) == 0 and deps.take() is None


def test_dependencies_reject_unknown_jobs_and_report_cycles() -> None:
    with pytest.raises(ValueError, match="not in this run: ghost"):
        Dependencies(JOBS, {"job0": ["ghost"]})
    with pytest.raises(ValueError, match="unique"):
        Dependencies([("a", {}), ("a", {})])
    errors: dict[str, str] = {}
    deps = Dependencies([("a", {}), ("b", {}), ("c", {})], {"a": ["b"], "b": ["a"]})
    assert deps.take() == ("c", {}) and deps.take() is None
    deps.stuck(JobEvents(on_error=errors.__setitem__))
    assert set(errors) == {"a", "b"} and "waits for b" in errors["a"] and len(deps) == 0


@pytest.mark.parametrize("make", [SequentialExecutor, lambda: ProcessExecutor(2)],
                         ids=["sequential", "processes"])
def test_executors_respect_dependencies(make: Any) -> None:
    done, errors, _, started = collect(make(), DAG_JOBS, AFTER)
    assert set(done) == {"job0", "job1", "job2", "job3", "late"}
    assert done["late"] == toy_job({"seed": 5}, None)
    assert errors == {"bad": "field 'fail': asked to fail",
                      "doomed": "required job bad did not finish",
                      "doomed2": "required job doomed did not finish"}
    assert "doomed" not in started and "doomed2" not in started
    # a job starts only after the jobs it waits for (their results arrived first)
    assert started.index("late") > max(started.index("job0"), started.index("job1"))


def test_a_worker_that_always_dies_fails_its_job_only() -> None:
    """A job whose worker dies runs once more on a fresh worker; dying again fails that job
    (and the jobs waiting for it), with the exit named; every other job is done."""
    jobs = [("die", {"seed": 0, "die": True}), *[(f"job{i}", {"seed": i}) for i in range(4)]]
    retried: list[tuple[str, str]] = []
    done: dict[str, Any] = {}
    errors: dict[str, str] = {}
    ProcessExecutor(2).run(toy_job, jobs, JobEvents(
        on_done=done.__setitem__, on_error=errors.__setitem__,
        on_retry=lambda k, why: retried.append((k, why))), after={"job3": ["die"]})
    assert set(done) == {"job0", "job1", "job2"}
    assert done["job1"] == toy_job({"seed": 1}, None)
    assert errors == {"die": "worker exited with code 3, also on its retry",
                      "job3": "required job die did not finish"}
    assert retried == [("die", "worker exited with code 3")]


def test_make_executor_choices() -> None:
    assert isinstance(make_executor("local"), SequentialExecutor)
    assert isinstance(make_executor("local", jobs=3), ProcessExecutor)
    with pytest.raises(LilmapsError, match="unknown executor"):
        make_executor("slurm")
    with pytest.raises(LilmapsError, match="at least 1"):
        make_executor("local", jobs=0)


def test_missing_ray_is_a_dependency_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(DependencyError, match=r"lilmaps-cli\[ray\]"):
        RayExecutor()


def test_ray_executor_matches_local(ray_local: Any) -> None:
    seq, seq_err, _, _ = collect(SequentialExecutor(), JOBS)
    ray_done, ray_err, ray_prog, started = collect(RayExecutor(num_cpus=1), JOBS)
    assert ray_done == seq
    assert ray_err == {"bad": "field 'fail': asked to fail"}
    assert ray_prog == {} and sorted(started) == sorted(k for k, _ in JOBS)
    dag_seq, dag_seq_err, _, _ = collect(SequentialExecutor(), DAG_JOBS, AFTER)
    dag_done, dag_err, _, dag_started = collect(RayExecutor(num_cpus=1), DAG_JOBS, AFTER)
    assert dag_done == dag_seq and dag_err == dag_seq_err
    assert dag_started.index("late") > max(dag_started.index("job0"), dag_started.index("job1"))
    assert ray_local.is_initialized()  # an instance it did not start is left running


def test_ray_retries_a_task_whose_worker_died(ray_local: Any, tmp_path: Path) -> None:
    """Ray's own retry (max_retries): a task whose worker is SIGKILLed once runs again and
    succeeds; one whose worker dies every time fails alone, named as a lost worker; a
    Python error is not retried."""
    marker = tmp_path / "died-once"
    jobs = [("once", {"seed": 1, "die_once": str(marker)}), ("always", {"seed": 2, "die": True}),
            ("bad", {"seed": 3, "fail": True, "count": str(tmp_path / "bad-runs")}),
            ("fine", {"seed": 4})]
    done, errors, _, _ = collect(RayExecutor(num_cpus=1), jobs)
    assert marker.read_text() == "died"
    assert done == {"once": toy_job({"seed": 1}, None), "fine": toy_job({"seed": 4}, None)}
    assert errors == {"always": "Ray worker lost (WorkerCrashedError), also on its 1 retry",
                      "bad": "field 'fail': asked to fail"}
    assert (tmp_path / "bad-runs").read_text() == "run\n"  # an exception is its answer


# -- two real cells -------------------------------------------------------------------------

def plane_scene(path: Path) -> Path:
    """A wall 1 m in front of the camera: left half 'wall', right half 'sofa'; two frames
    from slightly different positions; GT points on the visible part of the wall."""
    w, h = 64, 48
    k = np.array([[32.0, 0, 32], [0, 32.0, 24], [0, 0, 1]])
    gx, gy = np.meshgrid(np.linspace(-0.9, 0.9, 60), np.linspace(-0.7, 0.7, 48))
    pts = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], 1).astype(np.float32)
    labels = (pts[:, 0] > 0).astype(np.int32)
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(3, 16)).astype(np.float32)
    header = DatasetHeader(source="test:plane", label_names=["wall", "sofa", "lamp"],
                           label_embeddings=emb, gt_points=pts, gt_labels=labels,
                           intrinsics=k, width=w, height=h)
    frames = []
    for i in range(2):
        pose = np.eye(4)
        pose[0, 3] = 0.05 * i
        sem = np.zeros((h, w), np.int32)
        sem[:, w // 2:] = 1
        frames.append(Frame(index=i, pose=pose, depth=np.ones((h, w), np.float32),
                            semantic=sem))
    write_dataset(path, header, frames)
    return path


def test_real_cells_on_ray_equal_local(ray_local: Any, tmp_path: Path) -> None:
    pytest.importorskip("lilmaps_cli.mapping.mapper")
    from lilmaps_cli.config import InputConfig, MappingConfig
    from lilmaps_cli.evaluation.ablation import run_grid
    from lilmaps_cli.evaluation.grid import GridOptions, build_grid

    scene = plane_scene(tmp_path / "plane.h5")
    opts = GridOptions(inputs=("gt",), updates=("ema",), baselines=("fusion3d",),
                       sweep_inputs=(), decoders=False, max_frames=2, map_iters=40,
                       decoder_iters=30, device="cpu",
                       base=MappingConfig(inputs=InputConfig(pixel_stride=1)))
    grid = build_grid([scene], opts)
    assert [c.method for c in grid.cells.values()] == ["lilmaps", "fusion3d"]
    local = run_grid(grid, tmp_path / "local", SequentialExecutor(), threads=1)
    remote = run_grid(grid, tmp_path / "ray", RayExecutor(num_cpus=1), threads=1)
    pool = run_grid(grid, tmp_path / "pool", ProcessExecutor(2), threads=1)
    assert local.failed == {} and remote.failed == {} and pool.failed == {}
    for cid, other in ((c, o) for c in grid.cells for o in (remote, pool)):
        a, b = local.results[cid], other.results[cid]
        assert a.metrics is not None and b.metrics is not None
        for key in ("accuracy", "mean_recall", "mean_precision", "miou", "coverage"):
            assert a.metrics[key] == b.metrics[key], (cid, key)
        assert a.metrics["per_class"] == b.metrics["per_class"]
        assert (a.map_bytes, a.known_features, a.frames) == (b.map_bytes, b.known_features,
                                                             b.frames)
        assert a.frames == 2 and math.isfinite(a.seconds) and a.peak_rss_mb > 0
    lil = next(c for c, s in grid.cells.items() if s.method == "lilmaps")
    a, b, c = local.results[lil], remote.results[lil], pool.results[lil]
    # bit-identical optimisation
    assert a.summary["final_loss"] == b.summary["final_loss"] == c.summary["final_loss"]
    assert a.metrics["accuracy"] > 0.9 and a.known_features == 2
