"""What every command shares: the console, error handling, progress bars, tables.

Errors: :func:`guarded` turns a :class:`LilmapsError` into one ``error:`` line and its exit
code (:mod:`lilmaps_cli.errors`), Ctrl-C into 130 and SIGTERM into 143 (both raise in the
main thread, so temporary files are removed on the way out; a request swallowed by a
finaliser is raised again at the next safe point, :mod:`lilmaps_cli.signals`); :class:`OneLineErrorsGroup`
does the same for typer/click's usage errors (exit 2, no usage box). Progress: a rich bar
on a terminal, plain lines every 10 % (and at least every 30 s) otherwise.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

from .. import signals
from ..errors import LilmapsError
from ..fileio import storage_errno, storage_error
from ..signals import Terminated

try:  # typer >= 0.24 carries its own copy of click
    from typer._click import exceptions as _click_errors
except ImportError:  # pragma: no cover - older typer on the real click
    import click.exceptions as _click_errors

console = Console(stderr=True, soft_wrap=True)  # messages never wrap inside a path
out = Console()  # results (tables) go to stdout

F = TypeVar("F", bound=Callable[..., Any])


def debug_enabled() -> bool:
    return os.environ.get("LILMAPS_DEBUG", "") not in ("", "0")


def print_error(message: str) -> None:
    """The one ``error:`` line (file text escaped: ``[clip]`` prints as ``[clip]``)."""
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)


def guarded(fn: F) -> F:
    """Turn a :class:`LilmapsError` into one red line and the error's exit code; a traceback
    only with ``--debug`` (or ``LILMAPS_DEBUG=1``). Ctrl-C exits 130, SIGTERM 143; an
    OSError of the storage (disk full, quota, EIO) that no writer translated exits 6."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        previous: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, signals.on_stop_signal)
            if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
                # (a SIGINT ignored, as in a background job, stays ignored)
                previous[signal.SIGINT] = signal.signal(signal.SIGINT, signals.on_stop_signal)
        try:
            with signals.quiet_swallowed_stops():
                return fn(*args, **kwargs)
        except LilmapsError as e:
            if debug_enabled():
                console.print_exception()
            print_error(str(e))
            raise typer.Exit(e.exit_code) from None
        except (OSError, RuntimeError) as e:
            if storage_errno(e) is None:
                raise
            if debug_enabled():  # a storage fault no writer translated: one line still
                console.print_exception()
            err = storage_error(e, getattr(e, "filename", None), writing=None)
            print_error(str(err))
            raise typer.Exit(err.exit_code) from None
        except Terminated:
            console.print("[yellow]terminated[/]")
            raise typer.Exit(143) from None
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/]")
            raise typer.Exit(130) from None
        finally:
            signals.clear()
            for signum, handler in previous.items():
                signal.signal(signum, handler)

    return wrapper  # type: ignore[return-value]


class OneLineErrorsGroup(typer.core.TyperGroup):
    """The app's group: a usage error (unknown option, a value typer cannot convert, a
    missing argument) is one ``error:`` line and exit 2, like every other error."""

    def main(self, args: Any = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, False, **extra)
        except _click_errors.UsageError as e:
            if type(e).__name__ == "NoArgsIsHelpError":
                typer.echo(e.format_message(), err=True)
                sys.exit(e.exit_code)
            hint = f" (see {e.ctx.command_path} --help)" if e.ctx is not None else ""
            print_error(e.format_message() + hint)
            sys.exit(2)
        except _click_errors.ClickException as e:
            print_error(e.format_message())
            sys.exit(e.exit_code)
        except typer.Abort:
            console.print("[yellow]interrupted[/]")
            sys.exit(130)
        sys.exit(rv if isinstance(rv, int) else 0)


class RateColumn(ProgressColumn):
    """Units per second of the task, e.g. '3.2 frames/s'."""

    def __init__(self, unit: str = "frames") -> None:
        super().__init__()
        self.unit = unit

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        return Text("" if speed is None else f"{speed:.2f} {self.unit}/s", style="cyan")


class StatsColumn(ProgressColumn):
    """The latest stats dict of the task, e.g. 'loss -0.95  known 21  voxels 12k'."""

    def render(self, task: Task) -> Text:
        stats: Mapping[str, float] = task.fields.get("stats", {})
        parts = []
        for k, v in stats.items():
            if isinstance(v, float) and not float(v).is_integer():
                parts.append(f"{k} {v:.4g}")
            else:
                n = int(v)
                parts.append(f"{k} {n / 1000:.1f}k" if n >= 10000 else f"{k} {n}")
        return Text("  ".join(parts), style="dim")


class PlainProgress:
    """Progress as plain lines for logs (stderr not a terminal): a task prints when it
    crosses each 10 % of its total, finishes, or every ``interval`` seconds, e.g.
    ``mapping: 30/300 frames (10%)  2.10 frames/s  loss -0.95  known 21``. The rate is
    this run's: it counts from the task's first update (a resumed map's first count holds
    the frames mapped before). The subset of rich's Progress API the commands use."""

    def __init__(self, unit: str = "frames", interval: float = 30.0,
                 enabled: bool = True) -> None:
        self.console = console
        self.unit, self.interval, self.enabled = unit, interval, enabled
        self._tasks: dict[int, dict[str, Any]] = {}
        self._next_id = 0  # never reused: a removed task's id must not name a later task

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def add_task(self, description: str, total: float | None = None, completed: int = 0,
                 **fields: Any) -> int:
        tid, self._next_id = self._next_id, self._next_id + 1
        self._tasks[tid] = {"description": description, "total": total, "completed": completed,
                            "fields": fields, "base": None, "last_time": time.monotonic(),
                            "last_decile": -1}
        return tid

    def update(self, task: int, *, completed: float | None = None, total: float | None = None,
               advance: float | None = None, **fields: Any) -> None:
        t = self._tasks.get(task)
        if t is None:
            return
        if total is not None:
            t["total"] = total
        if completed is not None:
            t["completed"] = completed
        if advance is not None:
            t["completed"] += advance
        t["fields"].update(fields)
        self._maybe_print(t)

    def advance(self, task: int, advance: float = 1) -> None:
        self.update(task, advance=advance)

    def remove_task(self, task: int) -> None:
        self._tasks.pop(task, None)

    def _maybe_print(self, t: dict[str, Any]) -> None:
        total, done = t["total"], t["completed"]
        now = time.monotonic()
        if t["base"] is None:  # the rate counts from the first update: a resumed run's
            t["base"] = (done, now)  # first count includes work done before it started
        decile = int(10 * done / total) if total else -1
        if not (decile > t["last_decile"] or now - t["last_time"] >= self.interval):
            return
        t["last_decile"], t["last_time"] = max(decile, t["last_decile"]), now
        if not self.enabled:
            return
        unit = t["fields"].get("unit", self.unit)
        parts = [f"{t['description'].strip()}: {int(done)}"
                 + (f"/{int(total)} {unit} ({100 * done / total:.0f}%)" if total else f" {unit}")]
        base_done, base_time = t["base"]
        if done > base_done and now > base_time:
            parts.append(f"{(done - base_done) / (now - base_time):.2f} {unit}/s")
        stats = t["fields"].get("stats") or {}
        parts += [f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                  for k, v in stats.items() if not (isinstance(v, float) and v != v)]
        self.console.print(escape("  ".join(parts)), highlight=False, soft_wrap=True)


def progress_enabled() -> bool:
    return os.environ.get("LILMAPS_PROGRESS") != "0"


def make_progress(unit: str = "frames") -> Progress | PlainProgress:
    """A rich progress bar on a terminal, :class:`PlainProgress` lines otherwise."""
    if not console.is_terminal:
        return PlainProgress(unit, enabled=progress_enabled())
    return Progress(
        SpinnerColumn(), TextColumn("[bold]{task.description}"), BarColumn(),
        MofNCompleteColumn(), RateColumn(unit), TimeElapsedColumn(), TextColumn("eta"),
        TimeRemainingColumn(), StatsColumn(), console=console, transient=False,
        disable=not progress_enabled(),
    )


@contextlib.contextmanager
def progress_task(description: str, unit: str = "frames", *, lazy: bool = False
                  ) -> Iterator[Callable[[int, int, Mapping[str, float]], None]]:
    """A rich progress bar and the ``on_progress`` callback that drives it. ``lazy``: the
    bar appears at the first call only, so a step that may have nothing to do (its result
    cached) shows no empty bar."""
    with contextlib.ExitStack() as stack:
        bar: list[Any] = []  # (progress, task) once started

        def start() -> None:
            progress = stack.enter_context(make_progress(unit))
            bar.extend((progress, progress.add_task(description, total=None, stats={})))

        def on_progress(done: int, total: int, stats: Mapping[str, float]) -> None:
            if not bar:
                start()
            progress, task = bar
            progress.update(task, completed=done, total=total, stats=dict(stats))

        if not lazy:
            start()
        yield on_progress
