"""Stop requests (SIGTERM, Ctrl-C) that cannot be lost.

Python runs a signal handler between two bytecodes of the main thread, wherever it is. When
that is inside a finaliser (a weakref callback, a ``__del__`` the garbage collector calls),
the exception the handler raises is printed as "Exception ignored" and swallowed, and the
run would go on to write its results as if nothing had happened. So the handler also
records the request, and the library's safe points (:func:`raise_if_stopped`: every
progress report and every atomic rename) raise it again: a stop request always stops the
run before it writes another output. Python would also print the swallowed raise with its
traceback; :func:`quiet_swallowed_stops` (installed with the handlers) leaves that out, as
the request is not lost, and passes every other unraisable exception on.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C's KeyboardInterrupt (so every
    ``except KeyboardInterrupt`` and ``finally`` cleans up the same way)."""


_pending: int | None = None  # the signal of a stop request not yet delivered


def _exception(signum: int) -> KeyboardInterrupt:
    return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def on_stop_signal(signum: int, frame: Any) -> None:
    """The handler for SIGTERM and SIGINT: record the request, then raise it."""
    global _pending
    _pending = signum
    raise _exception(signum)


def raise_if_stopped() -> None:
    """Raise a stop request whose first raise was swallowed; no-op otherwise."""
    if _pending is not None:
        raise _exception(_pending)


def clear() -> None:
    """Forget the request once it has been handled (the command's exit)."""
    global _pending
    _pending = None


@contextmanager
def quiet_swallowed_stops() -> Iterator[None]:
    """While active, a stop request that a finaliser swallowed (a KeyboardInterrupt raised
    by :func:`on_stop_signal` and recorded as pending) is not printed as "Exception
    ignored" with a traceback; anything else goes to the previous ``sys.unraisablehook``."""
    previous: Callable[[Any], object] = sys.unraisablehook

    def hook(unraisable: Any) -> None:
        if _pending is not None and isinstance(unraisable.exc_value, KeyboardInterrupt):
            return  # raised again at the next safe point
        previous(unraisable)

    sys.unraisablehook = hook
    try:
        yield
    finally:
        sys.unraisablehook = previous
