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


# -- the CLI -------------------------------------------------------------------------------

def _default_sigint() -> None:
    """The child's SIGINT as an interactive user's (a suite started in the background
    inherits SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _child_env(*, progress: bool) -> dict[str, str]:
    """A CLI subprocess's environment: it runs in the test's folder (where a core file would
    land) and imports this checkout's lilmaps_cli wherever that is."""
    import lilmaps_cli

    src = str(Path(lilmaps_cli.__file__).resolve().parents[1])
    path = os.pathsep.join(p for p in (src, os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, "LILMAPS_PROGRESS": "1" if progress else "0"}


def _one_error(output: str) -> str:
    """The one ``error:`` line of a failed command (and no traceback)."""
    assert "Traceback" not in output, output
    errors = [ln for ln in output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, output
    return errors[0]


def _leftovers(folder: Path) -> list[str]:
    """Temporary, checkpoint, lock and core files under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.suffix in (".lock", ".partial", ".tmp") or ".tmp" in p.name
                  or p.name.startswith("core"))


def _fake_run_cell(fail: str | None = None) -> Any:
    """A stand-in for :func:`runs.run_cell` (no mapping); cells of method ``fail`` raise."""
    from lilmaps_cli.errors import LilmapsError

    def run_cell(cell: CellSpec, workdir: str | Path, **kw: object) -> CellResult:
        if cell.method == fail:
            raise LilmapsError("no map today", path="x.h5")
        return CellResult.from_dict(fake_cell_job({"cell": cell.to_dict(),
                                                   "workdir": str(workdir)}, None))

    return run_cell


HOLD = """
import sys, time
from lilmaps_cli.locks import output_lock
with output_lock(sys.argv[1], "lilmaps eval --ablation scene.h5 -o out"):
    print("held", flush=True)
    time.sleep(120)
"""


@pytest.mark.slow
def test_two_ablations_on_one_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A second ablation on a folder in use is refused (exit 8, the holder named), the
    folder untouched; once the holder is killed its lock is taken over with a note."""
    import subprocess
    import sys

    from typer.testing import CliRunner

    from lilmaps_cli.cli import app
    from lilmaps_cli.locks import lock_path

    scene = wall_scene(tmp_path / "wall.h5")
    out = tmp_path / "abl"
    args = ["eval", "--ablation", str(scene), "-o", str(out), "--quick", "--taus", "0.02",
            "--other-labels", "scannet20"]
    monkeypatch.setattr(runs, "run_cell", _fake_run_cell())
    env = {"LILMAPS_PROGRESS": "0"}
    out.mkdir()
    (out / "notes.txt").write_text("kept as it is\n")
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        res = CliRunner().invoke(app, args, env=env)
        assert res.exit_code == 8, res.output
        line = _one_error(res.output)
        assert f"lock {lock_path(out)} held by pid {holder.pid} on " in line
        assert "lilmaps eval --ablation scene.h5 -o out" in line
        now = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
        assert now == {**before, lock_path(out): lock_path(out).read_bytes()}
    finally:
        holder.kill()  # as the OOM killer would: its lock file stays, its flock goes
        holder.wait()
    assert lock_path(out).exists()
    res = CliRunner().invoke(app, args, env=env)
    assert res.exit_code == 0, res.output
    assert f"note: took over the lock {lock_path(out)} left by pid {holder.pid}" in " ".join(
        res.output.split())
    assert (out / "notes.txt").read_text() == "kept as it is\n" and (out / "report.md").exists()
    assert _leftovers(tmp_path) == []


def test_a_grid_with_failed_cells_exits_7(tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    from lilmaps_cli.cli import app

    scene = wall_scene(tmp_path / "wall.h5")
    monkeypatch.setattr(runs, "run_cell", _fake_run_cell(fail="fusion3d"))
    res = CliRunner().invoke(app, ["eval", "--ablation", str(scene), "-o", str(tmp_path / "a"),
                                   "--quick", "--taus", "0.02", "--other-labels", "scannet20"],
                             env={"LILMAPS_PROGRESS": "0"})
    assert res.exit_code == 7, res.output
    line = _one_error(res.output)
    assert "3 of " in line and "cells failed" in line and "report.md" in line
    report = (tmp_path / "a" / "report.md").read_text()
    assert report.count("x.h5: no map today") == 3  # the GT, SEM and ENC Fusion3D cells
    assert _leftovers(tmp_path) == []


def _map_args(iters: int) -> list[str]:
    from fuzz_fixtures import MAP_ARGS

    return [str(iters) if MAP_ARGS[i - 1] == "--map-iters" else a
            for i, a in enumerate(MAP_ARGS)] + ["--input", "sem"]


@pytest.mark.slow
def test_two_maps_at_once_on_one_output(tmp_path: Path) -> None:
    """While one `lilmaps map -o m.h5` runs, a second on the same output is refused with
    exit 8 naming the lock and its holder; the first finishes and its map is valid."""
    import subprocess
    import sys

    from typer.testing import CliRunner

    import lilmaps_cli.mapping.mapper  # noqa: F401 - imported before the first run starts
    from fuzz_fixtures import make_dataset
    from lilmaps_cli.cli import app
    from lilmaps_cli.fileio import open_h5
    from lilmaps_cli.locks import lock_path
    from lilmaps_cli.validate import validate_map

    ds = make_dataset(tmp_path / "ds.h5")
    out = tmp_path / "m.h5"
    first = subprocess.Popen(  # about a second per frame
        [sys.executable, "-m", "lilmaps_cli", "map", str(ds), "-o", str(out),
         *_map_args(500)], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
        env=_child_env(progress=True), preexec_fn=_default_sigint, cwd=tmp_path)
    assert first.stderr is not None
    lines = []
    try:
        for line in first.stderr:  # the lock is held from before the first frame
            lines.append(line)
            if line.startswith("mapping: 1/3"):
                break
        before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
        res = CliRunner().invoke(app, ["map", str(ds), "-o", str(out), *_map_args(3)],
                                 env={"LILMAPS_PROGRESS": "0"})
        assert res.exit_code == 8, res.output
        line = _one_error(res.output)
        assert f"lock {lock_path(out)} held by pid {first.pid} on " in line, line
        assert f"lilmaps map {ds} -o {out}" in line
        assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    finally:
        rest = first.stderr.read()
        first.wait(timeout=120)
    assert first.returncode == 0, "".join(lines) + rest
    assert "error" not in rest and "Traceback" not in rest
    with open_h5(out, "map") as f:
        validate_map(f, out)  # header, arrays and every value
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds.h5", "m.h5"]


def test_a_lock_left_by_a_dead_run_is_taken_over(tmp_path: Path) -> None:
    import json
    import socket
    import subprocess

    from typer.testing import CliRunner

    from fuzz_fixtures import make_dataset
    from lilmaps_cli.cli import app
    from lilmaps_cli.locks import lock_path

    ds = make_dataset(tmp_path / "ds.h5")
    out = tmp_path / "m.h5"
    dead = subprocess.Popen(["true"])
    dead.wait()  # a pid that ran and is gone
    lock_path(out).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(),
                                          "command": "lilmaps map ds.h5 -o m.h5",
                                          "since": "2026-01-02T03:04:05+0000"}))
    res = CliRunner().invoke(app, ["map", str(ds), "-o", str(out), *_map_args(3)],
                             env={"LILMAPS_PROGRESS": "0"})
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert (f"note: took over the lock {lock_path(out)} left by pid {dead.pid} on "
            f"{socket.gethostname()} since 2026-01-02T03:04:05+0000 (lilmaps map ds.h5 -o "
            "m.h5), which is no longer running") in text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds.h5", "m.h5"]


def test_the_lock_is_removed_on_errors_and_names_a_lock_being_taken(tmp_path: Path) -> None:
    """The lock goes with the block however it ends; a lock held but still empty (its
    holder just starting) is named as such."""
    import fcntl

    from lilmaps_cli.errors import OutputLockedError
    from lilmaps_cli.locks import lock_path, output_lock

    out = tmp_path / "x.h5"
    with pytest.raises(KeyboardInterrupt), output_lock(out, "lilmaps x"):
        assert lock_path(out).exists()
        raise KeyboardInterrupt
    assert not lock_path(out).exists()
    with open(lock_path(out), "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(OutputLockedError, match="held by a run that is starting"):
            with output_lock(out, "lilmaps y"):
                pass
    assert OutputLockedError.exit_code == 8


def _spawn_workers(parent: int) -> list[int]:
    """The pids of the multiprocessing workers (not its resource tracker) of ``parent``."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (stat.parent / "cmdline").read_bytes().decode(errors="replace")
        except (OSError, IndexError, ValueError):
            continue  # gone meanwhile
        if ppid == parent and "spawn_main" in cmdline:
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds workers in /proc")
def test_a_worker_killed_during_a_real_ablation_costs_one_retried_cell(tmp_path: Path) -> None:
    """`lilmaps eval --ablation --jobs 2` with one worker SIGKILLed mid-cell (as the OOM
    killer does): that cell runs again on a fresh worker, every cell ends done, exit 0."""
    import subprocess
    import sys
    import time

    scene = wall_scene(tmp_path / "wall.h5")
    out = tmp_path / "abl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "lilmaps_cli", "eval", "--ablation", str(scene), "-o", str(out),
         "--quick", "--jobs", "2", "--taus", "0.02", "--max-frames", "1", "--map-iters", "2",
         "--decoder-iters", "2", "--device", "cpu"],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        env=_child_env(progress=False), preexec_fn=_default_sigint, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        while not (workers := _spawn_workers(proc.pid)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert workers, "no worker process appeared"
        time.sleep(0.5)  # it holds its first cell (importing, or running it)
        os.kill(workers[0], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr and "error:" not in stderr
    text = " ".join(stderr.split())
    assert text.count("retry ") == 1, stderr
    assert "worker killed by SIGKILL; running it once more on a fresh worker" in text
    assert "failed" not in text
    cells = sorted((out / "cells").glob("*.json"))
    assert len(cells) == 22 and "ablation: 22 cells (0 already done)" in text
    assert _leftovers(tmp_path) == []
