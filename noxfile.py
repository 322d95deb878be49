"""nox sessions: ``nox -s tests`` and ``nox -s lint`` (``bash setup.sh`` does the same set-up
as the ``tests`` session, into ``.venv``)."""

from __future__ import annotations

import shutil
import subprocess

import nox

nox.options.sessions = ["lint", "tests"]


def _has_nvidia_gpu() -> bool:
    if shutil.which("nvidia-smi") is None:
        return False
    return subprocess.run(["nvidia-smi", "-L"], capture_output=True).returncode == 0


def _install(session: nox.Session) -> None:
    # CPU machines take the CPU build of torch first (a local wheel on the project's machines);
    # with a GPU, torch comes as an ordinary dependency.
    if not _has_nvidia_gpu():
        session.install("torch==2.13.0")
    session.install("-e", ".[dev]")


@nox.session
def tests(session: nox.Session) -> None:
    _install(session)
    session.run("pytest", "-q", *session.posargs)


@nox.session
def lint(session: nox.Session) -> None:
    session.install("ruff")
    session.run("ruff", "check", "src", "tests", "benchmarks", "data_prep", "noxfile.py")


@nox.session
def benchmarks(session: nox.Session) -> None:
    _install(session)
    for script in ("bench_prepare.py", "bench_mapping.py"):
        session.run("python", f"benchmarks/{script}", *session.posargs)
    session.run("python", "benchmarks/bench_unique.py")
