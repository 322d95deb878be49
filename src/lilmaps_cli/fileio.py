"""Atomic output: every file the tool writes appears under its final name only when complete."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import InputFormatError

if TYPE_CHECKING:
    import h5py


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` if the block succeeds.

    On an exception (or a kill) the temporary file is removed (or left under a hidden
    ``.name.*.tmp`` name) and an existing file at ``path`` is untouched.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        if tmp.exists():  # mkstemp creates 0600: give the file the umask's usual mode
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def open_h5(path: str | os.PathLike[str], what: str) -> h5py.File:
    """Open an HDF5 file for reading; a missing file or one that is not HDF5 is an
    :class:`InputFormatError` naming the file (``what``: "dataset", "map", ...)."""
    import h5py

    p = Path(path)
    if not p.exists():
        raise InputFormatError(f"no such {what} file", path=p)
    try:
        return h5py.File(p, "r")
    except OSError as e:
        raise InputFormatError(f"not an HDF5 file ({e})", path=p) from e
