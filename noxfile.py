"""nox sessions.

- ``lint``: ruff over the whole tree.
- ``tests``: the pytest suite (``nox -s tests -- -k octree`` passes arguments to pytest).
- ``docs``: the site under docs/ built with mkdocs-material in ``--strict`` mode (a broken
  link or anchor fails it), and the README's relative links checked.
- ``benchmarks``: the speed and memory benchmarks (JSON + markdown into ``benchmarks/out/``,
  or the folder ``LILMAPS_BENCH_OUT`` names).
- ``clip`` (not a default session): MaskCLIP end to end on real open_clip ViTs built with
  random weights (the ``clip``-marked tests); installs torch 2.14.1 + torchvision 0.29.1 +
  open_clip_torch, several GB (``nox -R -s clip`` reuses the environment).

``nox -s lint tests docs`` is the README's test command and what CI runs. Virtual environments are
reused between runs (``reuse_venv``), so a second run installs nothing new. On a machine
without an NVIDIA GPU the sessions that need torch install its CPU build first, exactly as
``setup.sh`` does for ``.venv``.
"""

from __future__ import annotations

import os
import shutil
import subprocess

import nox

nox.options.sessions = ["lint", "tests", "docs"]
nox.options.reuse_venv = "yes"

RUFF = "ruff==0.17.7"  # pinned: a new ruff release must not turn CI red on its own
MKDOCS_MATERIAL = "mkdocs-material==9.8.3"  # pinned like ruff, for the same reason
CPU_TORCH = "torch==2.13.0"  # a local CPU wheel on the project's machines
LINT_PATHS = ("src", "tests", "benchmarks", "data_prep", "noxfile.py")


def _has_nvidia_gpu() -> bool:
    if shutil.which("nvidia-smi") is None:
        return False
    return subprocess.run(["nvidia-smi", "-L"], capture_output=True).returncode == 0


def _torch_spec() -> str | None:
    """The torch to install before the package, as ``setup.sh`` chooses it:
    ``LILMAPS_TORCH`` if set (``skip`` = none), nothing with a GPU (torch then comes as an
    ordinary dependency, its CUDA build), the CPU build otherwise."""
    spec = os.environ.get("LILMAPS_TORCH", "")
    if spec:
        return None if spec == "skip" else spec
    return None if _has_nvidia_gpu() else CPU_TORCH


def _install(session: nox.Session) -> None:
    spec = _torch_spec()
    if spec is not None:
        session.install(spec)
    session.install("-e", ".[dev]")


@nox.session
def lint(session: nox.Session) -> None:
    session.install(RUFF)
    session.run("ruff", "check", *LINT_PATHS)


@nox.session
def tests(session: nox.Session) -> None:
    _install(session)
    session.run("python", "-m", "pytest", "-q", *session.posargs,
                env={"PIP_DISABLE_PIP_VERSION_CHECK": "1"})


@nox.session
def docs(session: nox.Session) -> None:
    session.install(MKDOCS_MATERIAL)
    site = os.path.join(session.create_tmp(), "site")  # the build is a check, not an output
    session.run("mkdocs", "build", "--strict", "--site-dir", site,
                env={"NO_MKDOCS_2_WARNING": "1"})
    session.run("python", "tests/check_readme_links.py")


@nox.session
def benchmarks(session: nox.Session) -> None:
    _install(session)
    for script in ("bench_prepare.py", "bench_mapping.py", "bench_unique.py",
                   "bench_encoder.py", "bench_integrity.py"):
        session.run("python", f"benchmarks/{script}", *session.posargs)


#: the one torch / torchvision pair with which open_clip imports offline here: torchvision
#: 0.28 (for torch 2.13) is a CUDA build that fails on the CPU torch build with
#: "operator torchvision::nms does not exist"
CLIP_STACK = ("torch==2.14.1", "torchvision==0.29.1", "open_clip_torch")


@nox.session
def clip(session: nox.Session) -> None:
    """The ``clip``-marked tests (MaskCLIP end to end on open_clip ViTs built with random
    weights). Installs the torch stack above (several GB); reuse the venv with ``nox -R``."""
    session.install(*CLIP_STACK)
    session.install("-e", ".", "pytest")
    session.run("pytest", "-q", "-m", "clip", *session.posargs)
