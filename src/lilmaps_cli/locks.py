"""Advisory locks on outputs, so that two runs never write one map or one results folder.

A run that writes ``OUT`` (a map and its ``.partial`` checkpoint, or an ablation folder)
first takes ``OUT.lock`` beside it (:func:`output_lock`): the lock file is opened (made if
missing) and locked with ``flock``, which the kernel releases when the process ends however
it ends, so a lock can never outlive its run. The file's content (JSON: pid, host, command,
start time) is only for the message a second run prints when it is refused
(:class:`~lilmaps_cli.errors.OutputLockedError`, exit 8). A lock file whose lock is free
was left by a run that died (SIGKILL, a power cut): it is taken over, with a note naming
that run. The file is removed when the run ends, on errors and on Ctrl-C/SIGTERM too.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from .errors import LilmapsError, OutputLockedError

LOCK_SUFFIX = ".lock"


def lock_path(out: str | os.PathLike[str]) -> Path:
    """The lock file of an output: ``MAP.h5`` -> ``MAP.h5.lock``, ``DIR`` -> ``DIR.lock``."""
    p = Path(out)
    return p.with_name(p.name.rstrip("/") + LOCK_SUFFIX)


@dataclass(frozen=True)
class LockHolder:
    """Who holds (or held) a lock, as its lock file says."""

    pid: int
    host: str
    command: str
    since: str  # local time with its UTC offset, ISO 8601 to the second

    @classmethod
    def me(cls, command: str) -> LockHolder:
        return cls(pid=os.getpid(), host=socket.gethostname(), command=command,
                   since=time.strftime("%Y-%m-%dT%H:%M:%S%z"))

    @classmethod
    def parse(cls, text: str) -> LockHolder | None:
        """The holder a lock file names; None for an empty or unreadable one."""
        try:
            d = json.loads(text)
            return cls(pid=int(d["pid"]), host=str(d["host"]), command=str(d["command"]),
                       since=str(d["since"]))
        except (ValueError, TypeError, KeyError):
            return None

    def describe(self) -> str:
        return f"pid {self.pid} on {self.host} since {self.since} ({self.command})"


def _read_holder(fd: int) -> LockHolder | None:
    os.lseek(fd, 0, os.SEEK_SET)
    return LockHolder.parse(os.read(fd, 65536).decode("utf-8", "replace"))


def _open_locked(path: Path) -> tuple[int, LockHolder | None]:
    """Open and ``flock`` the lock file; (fd, the holder its content names: the dead run
    that left it, if any). Another run holding it raises :class:`OutputLockedError`."""
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as e:
            raise LilmapsError(f"cannot create the lock file ({e.strerror or e})",
                               path=path) from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            who = holder.describe() if holder else "a run that is starting"
            raise OutputLockedError(f"the output is in use by another lilmaps: lock {path} "
                                    f"held by {who}; wait for it to finish or choose another "
                                    "output") from None
        except OSError as e:  # a file system without locks: say so, do not pretend
            os.close(fd)
            raise LilmapsError(f"cannot lock the output ({e.strerror or e})",
                               path=path) from e
        try:  # the file may have been removed by its last holder between open and flock
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd, _read_holder(fd)
        os.close(fd)


@contextlib.contextmanager
def output_lock(out: str | os.PathLike[str], command: str, *,
                on_note: Callable[[str], None] | None = None) -> Iterator[Path]:
    """Hold ``OUT.lock`` while the block runs (yields its path). A lock left by a run that
    is no longer alive is taken over, and ``on_note`` told which run that was."""
    path = lock_path(out)
    fd, stale = _open_locked(path)
    try:
        if stale is not None and on_note is not None:
            on_note(f"took over the lock {path} left by {stale.describe()}, which is no "
                    "longer running")
        me = json.dumps(LockHolder.me(command).__dict__)
        with contextlib.suppress(OSError):  # the content is for messages only (a full disk)
            os.ftruncate(fd, 0)
            os.pwrite(fd, me.encode(), 0)
        yield path
    finally:
        # removed while still locked, so no run can take it between the two steps
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)
