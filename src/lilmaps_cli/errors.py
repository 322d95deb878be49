"""User-facing errors.

Library code raises :class:`LilmapsError` (or a subclass) for bad input: the message is one
line that names what is wrong and where (file, frame, field). The CLI prints it and exits
with the error's ``exit_code``; a traceback is shown only with ``--debug``.

Exit codes, the same in every command: 2 bad usage or option value (:class:`LilmapsError`),
3 bad or missing input file (:class:`InputFormatError`), 4 missing dependency, model or
device (:class:`DependencyError`), 5 the computation produced a NaN or infinity
(:class:`NumericalError`), 6 an I/O error while reading or writing a file: disk full,
quota, EIO (:class:`StorageError`), 7 an ablation grid finished with failed cells
(:class:`CellsFailedError`), 8 the output is locked by another running lilmaps
(:class:`OutputLockedError`), 130 interrupted (Ctrl-C), 143 terminated (SIGTERM).
"""

from __future__ import annotations


class LilmapsError(Exception):
    """An error caused by the user's input or environment, not by a bug."""

    exit_code = 2

    def __init__(self, message: str, *, path: object | None = None, frame: int | None = None,
                 field: str | None = None) -> None:
        where = []
        if path is not None:
            where.append(str(path))
        if frame is not None:
            where.append(f"frame {frame}")
        if field is not None:
            where.append(f"field '{field}'")
        self.message = message
        self.path, self.frame, self.field = path, frame, field
        super().__init__(f"{': '.join([', '.join(where), message]) if where else message}")


class InputFormatError(LilmapsError):
    """A file or folder does not have the layout or content its format requires."""

    exit_code = 3


class DependencyError(LilmapsError):
    """An optional dependency, model or device is not available here."""

    exit_code = 4


class NumericalError(LilmapsError):
    """The computation produced a non-finite value (NaN or inf), e.g. a diverging
    optimisation: the run stops before anything non-finite is written."""

    exit_code = 5


class StorageError(LilmapsError):
    """The operating system failed a read or write (disk full, quota exceeded, EIO): the
    file is named, and so is the space needed or left where it is known."""

    exit_code = 6


class CellsFailedError(LilmapsError):
    """An ablation grid ran to its end but some of its cells failed (each named in the
    report); the cells that succeeded are kept."""

    exit_code = 7


class OutputLockedError(LilmapsError):
    """Another running lilmaps holds the lock of this output (its pid and host named)."""

    exit_code = 8
