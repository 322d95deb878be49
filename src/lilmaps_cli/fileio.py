"""Safe output: every file the tool writes appears under its final name only when complete
(:func:`atomic_path`), and no output may overwrite an input or another output, or go where
it cannot be written (:func:`check_outputs`, called by the commands before any work)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import InputFormatError, LilmapsError
from .signals import raise_if_stopped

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
        raise_if_stopped()  # a stop request swallowed while writing: do not publish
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


PathLike = str | os.PathLike[str]


def _same(a: Path, b: Path) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _check_folder(folder: Path, output: Path, label: str) -> None:
    """``folder`` exists, is a folder, and a file can be created in it."""
    if not folder.exists():
        raise LilmapsError(f"{label}: the folder {folder} does not exist", path=output)
    if not folder.is_dir():
        raise LilmapsError(f"{label}: {folder} is not a folder", path=output)
    try:  # a real probe: permissions, read-only mounts and quotas alike
        fd, probe = tempfile.mkstemp(prefix=".lilmaps-probe-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise LilmapsError(f"{label}: cannot write in the folder {folder} "
                           f"({e.strerror or type(e).__name__})", path=output) from None


def check_outputs(outputs: Mapping[str, PathLike | None],
                  inputs: Mapping[str, PathLike | None] | None = None, *,
                  folders: Iterable[str] = ()) -> None:
    """Refuse, before any work and with one line (:class:`LilmapsError`, exit 2), outputs
    that would lose a file or cannot be written.

    ``outputs`` / ``inputs`` map a label (the option, e.g. ``"-o"``, ``"the dataset"``) to a
    path (None: not given). An output file must not be a folder, and its folder must exist
    and be writable; an output named in ``folders`` is a directory (made if missing, under
    a writable existing parent). No output may be the same file (realpath, or the same
    inode) as an input or as another output.
    """
    folder_labels = set(folders)
    given = {k: Path(v) for k, v in outputs.items() if v is not None}
    sources = {k: Path(v) for k, v in (inputs or {}).items() if v is not None}
    for label, out in given.items():
        if label in folder_labels:
            if out.exists() and not out.is_dir():
                raise LilmapsError(f"{label} must be a folder, but it is a file", path=out)
            parent = out
            while not parent.exists() and parent != parent.parent:
                parent = parent.parent
            _check_folder(parent if parent.exists() else Path("."), out, label)
            continue
        if out.is_dir():
            raise LilmapsError(f"{label} names a folder; give a file name", path=out)
        _check_folder(out.parent if str(out.parent) else Path("."), out, label)
    for label, out in given.items():
        for src_label, src in sources.items():
            if _same(out, src):
                raise LilmapsError(f"{label} is the same file as {src_label} ({src}); "
                                   "choose another output name", path=out)
        for other_label, other in given.items():
            if other_label != label and _same(out, other):
                raise LilmapsError(f"{label} and {other_label} are the same file; give "
                                   "them different names", path=out)


def read_text(path: PathLike, *, field: str | None = None, frame: int | None = None) -> str:
    """A small text input file as str; unreadable or not UTF-8 (a binary file) is an
    :class:`InputFormatError` naming the file, never its raw bytes."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputFormatError(f"cannot read the file ({e.strerror or type(e).__name__})",
                               path=p, field=field, frame=frame) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputFormatError(f"not a UTF-8 text file (byte {e.start} is not text; a binary "
                               "file?)", path=p, field=field, frame=frame) from None
