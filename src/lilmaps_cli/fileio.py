"""Safe output: every file the tool writes appears under its final name only when complete
(:func:`atomic_path`), and no output may overwrite an input or another output, or go where
it cannot be written (:func:`check_outputs`, called by the commands before any work)."""

from __future__ import annotations

import contextlib
import errno
import os
import re
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import InputFormatError, LilmapsError, StorageError
from .signals import raise_if_stopped

if TYPE_CHECKING:
    import h5py


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, needed: int | None = None
                ) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` if the block succeeds.

    On an exception (or a kill) the temporary file is removed (or left under a hidden
    ``.name.*.tmp`` name) and an existing file at ``path`` is untouched. A write the storage
    refuses (disk full, quota, EIO), by whatever wrote the file, is one
    :class:`StorageError` naming ``path`` (and ``needed``, the file's size, when known).
    """
    final = Path(path)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp",
                                        dir=final.parent)
        os.close(fd)
    except OSError as e:
        if storage_errno(e) is None:
            raise
        raise storage_error(e, final) from None
    tmp = Path(tmp_name)
    try:
        yield tmp
        if tmp.exists():  # mkstemp creates 0600: give the file the umask's usual mode
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        raise_if_stopped()  # a stop request swallowed while writing: do not publish
        os.replace(tmp, final)
    except BaseException as e:
        written = tmp.stat().st_size if tmp.exists() else None
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        if storage_errno(e) is not None:  # whatever wrote it: numpy, matplotlib, text
            raise storage_error(e, final, needed=needed, written=written) from None
        raise


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    with atomic_path(path, needed=len(data)) as tmp:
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
        if storage_errno(e) is not None:  # the device failed, not the file's format
            raise storage_error(e, p, writing=False) from None
        raise InputFormatError(f"not an HDF5 file ({e})", path=p) from e


# -- storage faults ------------------------------------------------------------------------
#: the errnos that mean the storage failed, not the input (exit 6, :class:`StorageError`)
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EFBIG})
_STORAGE_REASONS = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is exceeded",
                    errno.EIO: "the device reported an I/O error (EIO)",
                    errno.EFBIG: "the file is larger than the file system allows"}


def storage_errno(exc: BaseException) -> int | None:
    """The storage errno behind ``exc`` (an OSError's errno, or the ``errno = N`` /
    strerror text h5py puts in its own OSError and RuntimeError), else None."""
    if isinstance(exc, LilmapsError):
        return None
    if isinstance(exc, OSError) and exc.errno in STORAGE_ERRNOS:
        return int(exc.errno)
    if isinstance(exc, OSError | RuntimeError):
        text = str(exc)
        found = re.search(r"errno = (\d+)", text)
        if found and int(found.group(1)) in STORAGE_ERRNOS:
            return int(found.group(1))
        for code in sorted(STORAGE_ERRNOS):
            if os.strerror(code).lower() in text.lower():
                return code
    return None


def free_bytes(folder: str | os.PathLike[str]) -> int | None:
    """Bytes an unprivileged writer may still use in ``folder``'s file system (None: unknown)."""
    try:
        st = os.statvfs(folder)
    except OSError:
        return None
    return int(st.f_bavail) * int(st.f_frsize)


def format_bytes(n: int) -> str:
    """``n`` bytes to three digits: 3.07 MB, 512 kB, 12 B."""
    for unit, size in (("GB", 1 << 30), ("MB", 1 << 20), ("kB", 1 << 10)):
        if n >= size:
            return f"{f'{n / size:#.3g}'.rstrip('.')} {unit}"
    return f"{n} B"


def storage_error(exc: BaseException, path: str | os.PathLike[str] | None, *,
                  needed: int | None = None,
                  written: int | None = None, writing: bool | None = True,
                  about: bool = False, freed: int = 0) -> StorageError:
    """The one-line :class:`StorageError` for ``exc`` on ``path``: why, and how much space
    the file needs (``needed``; ``about``: an estimate) or had taken (``written``), and how
    much is left where it goes (``freed``: what removing the temporary file gives back)."""
    code = storage_errno(exc) or errno.EIO
    folder = None if path is None else Path(path).parent
    verb = {True: "cannot write the file", False: "cannot read the file",
            None: "a read or write of the file failed"}[writing]
    text = f"{verb}: {_STORAGE_REASONS[code]}"
    space = []
    if needed:
        space.append(f"it needs {'about ' if about else ''}{format_bytes(needed)}")
    elif written:
        space.append(f"{format_bytes(written)} were written when it failed")
    free = (free_bytes(folder) if folder is not None
            and code in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG) else None)
    if free is not None:
        free += freed
        space.append(f"{format_bytes(free)} free in {folder}")
    return StorageError(text + (f" ({', '.join(space)})" if space else ""), path=path)


class _H5Sink:
    """The raw file under an HDF5 file being written (h5py's ``fileobj`` driver). A write
    the storage refuses (disk full, quota, EIO) is kept in memory instead and its error
    recorded, so HDF5 never sees a failed write and always closes the file: a close that
    fails leaves the file open inside HDF5, whose exit handler then crashes (SIGSEGV)
    closing it. The writer raises the recorded error once the file is closed."""

    def __init__(self, path: Path, mode: str) -> None:
        flags = os.O_RDWR | (os.O_CREAT | os.O_TRUNC if mode == "w" else 0)
        self.fd = os.open(path, flags, 0o600)
        self.pos = 0
        self.size = os.fstat(self.fd).st_size  # logical size, kept writes included
        self.on_disk = self.size
        self.error: OSError | None = None
        self._kept: list[tuple[int, bytes]] = []  # (offset, data) refused by the storage

    # the file-like API h5py's fileobj driver calls
    def seek(self, offset: int, whence: int = 0) -> int:
        self.pos = offset if whence == 0 else self.pos + offset if whence == 1 \
            else self.size + offset
        return self.pos

    def tell(self) -> int:
        return self.pos

    def read(self, n: int = -1) -> bytes:
        n = max(0, self.size - self.pos) if n < 0 else n
        buf = bytearray(n)
        got = self.readinto(buf)
        return bytes(buf[:got])

    def readinto(self, buf: Any) -> int:
        view = memoryview(buf).cast("B")
        n = max(0, min(len(view), self.size - self.pos))
        data = b""
        if self.pos < self.on_disk:
            try:
                data = os.pread(self.fd, min(n, self.on_disk - self.pos), self.pos)
            except OSError as e:
                if storage_errno(e) is None:
                    raise
                self.error = self.error or e
        view[:len(data)] = data
        view[len(data):] = bytes(len(view) - len(data))  # past the end reads as zeros
        for off, kept in self._kept:  # in write order: later writes win
            lo, hi = max(off, self.pos), min(off + len(kept), self.pos + n)
            if lo < hi:
                view[lo - self.pos:hi - self.pos] = kept[lo - off:hi - off]
        self.pos += n
        return n

    def write(self, data: Any) -> int:
        view = memoryview(data).cast("B")
        done = 0
        while self.error is None and done < len(view):
            try:
                done += os.pwrite(self.fd, view[done:], self.pos + done)
            except OSError as e:
                if storage_errno(e) is None:
                    raise
                self.error = e
        self.on_disk = max(self.on_disk, self.pos + done)
        if done < len(view):
            self._kept.append((self.pos + done, bytes(view[done:])))
        self.pos += len(view)
        self.size = max(self.size, self.pos)
        return len(view)

    def truncate(self, size: int | None = None) -> int:
        size = self.pos if size is None else size
        if self.error is None:
            try:
                os.ftruncate(self.fd, size)
                self.on_disk = size
            except OSError as e:
                if storage_errno(e) is None:
                    raise
                self.error = e
        self.on_disk = min(self.on_disk, size)
        self.size = size
        return size

    def flush(self) -> None:
        return None

    def allocated(self) -> int:
        """Bytes the file takes on the device (given back when it is removed)."""
        try:
            return int(os.fstat(self.fd).st_blocks) * 512 if self.fd >= 0 else 0
        except OSError:
            return 0

    def close(self) -> None:
        fd, self.fd = self.fd, -1  # once: a closed number may already name another file
        if fd >= 0:
            with contextlib.suppress(OSError):
                os.close(fd)


class H5Output:
    """An HDF5 file being written to ``tmp`` (a context manager yielding the h5py.File),
    closed deterministically however the block ends. A write the storage refused raises one
    :class:`StorageError` naming ``final`` (the file the user asked for) once the file is
    closed; a streaming writer calls :meth:`check` between steps to stop at the first
    refused write."""

    def __init__(self, tmp: str | os.PathLike[str], final: str | os.PathLike[str] | None = None,
                 mode: str = "w") -> None:
        self.tmp = Path(tmp)
        self.final = Path(final) if final is not None else self.tmp
        self.mode = mode
        self._sink: _H5Sink | None = None
        self._freed = 0
        self.file: h5py.File | None = None

    def __enter__(self) -> h5py.File:
        import h5py

        try:
            self._sink = _H5Sink(self.tmp, self.mode)
        except OSError as e:
            if storage_errno(e) is None:
                raise
            raise storage_error(e, self.final) from None
        try:
            self.file = h5py.File(self._sink, self.mode)
        except BaseException:
            self._sink.close()
            raise
        return self.file

    @property
    def failed(self) -> bool:
        return self._sink is not None and self._sink.error is not None

    @property
    def size(self) -> int:
        return 0 if self._sink is None else self._sink.size

    def check(self, *, needed: int | None = None, about: bool = False) -> None:
        """Raise the :class:`StorageError` of the first refused write, if there was one."""
        sink = self._sink
        if sink is not None and sink.error is not None:
            raise storage_error(sink.error, self.final, needed=needed or sink.size,
                                about=about, freed=sink.allocated() if sink.fd >= 0
                                else self._freed)

    def close(self) -> None:
        try:
            if self.file is not None and self.file.id.valid:
                self.file.close()
        finally:
            if self._sink is not None:
                if self._sink.fd >= 0:
                    self._freed = self._sink.allocated()
                self._sink.close()

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        self.close()
        if isinstance(exc, StorageError) or (exc is not None and not isinstance(exc, Exception)):
            return  # already the storage error, or Ctrl-C / SIGTERM
        if self.failed:
            self.check()  # (from inside the except of the block's error, if any)
        if exc is not None and storage_errno(exc) is not None:
            raise storage_error(exc, self.final) from None


def checksummable(shape: tuple[int, ...] | None, dtype: Any) -> bool:
    """HDF5 can put a checksum on the array: not a scalar, not variable-length (strings)."""
    import h5py
    import numpy as np

    if shape == () or dtype is None:
        return False
    dt = np.dtype(dtype)
    text = h5py.check_string_dtype(dt)
    return h5py.check_vlen_dtype(dt) is None and (text is None or text.length is not None)


def create_array(group: h5py.Group, name: str, data: Any = None, **kwargs: Any
                 ) -> h5py.Dataset:
    """``group.create_dataset`` with a fletcher32 checksum on each chunk where HDF5 allows
    one (chunked: the given ``chunks`` or h5py's guess), so that a flipped byte fails the
    read of its chunk."""
    import numpy as np

    dtype = kwargs.get("dtype", None if data is None else getattr(data, "dtype", None))
    if dtype is None and data is not None:
        dtype = np.asarray(data).dtype
    shape = kwargs.get("shape", None if data is None else np.shape(data))
    if checksummable(shape, dtype):
        kwargs.setdefault("chunks", True)
        kwargs["fletcher32"] = True
    return group.create_dataset(name, data=data, **kwargs)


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
