"""What every command shares: the console, error handling, progress bars, tables.

Errors: :func:`guarded` turns a :class:`LilmapsError` into one ``error:`` line and its exit
code (:mod:`lilmaps_cli.errors`), Ctrl-C into 130 and SIGTERM into 143 (both raise in the
main thread, so temporary files are removed on the way out; a request swallowed by a
finaliser is raised again at the next safe point, :mod:`lilmaps_cli.signals`); :class:`OneLineErrorsGroup`
does the same for typer/click's usage errors (exit 2, no usage box). Help: every command's
``--help`` reads the same way (:class:`ReadableHelpCommand`). Progress: a rich bar on a
terminal, plain lines every 10 % (and at least every 30 s) otherwise.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import os
import signal
import sys
import threading
import time
import typing
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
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


@contextlib.contextmanager
def locked_output(out: Any) -> Iterator[Any]:
    """Hold the advisory lock of the output ``out`` (:mod:`lilmaps_cli.locks`) while the
    block runs; a lock a dead run left is taken over with a yellow note."""
    import shlex

    from ..locks import output_lock

    command = shlex.join(["lilmaps", *sys.argv[1:]])
    command = command if len(command) <= 200 else command[:197] + "..."
    with output_lock(out, command, on_note=lambda note: console.print(
            f"[yellow]note:[/] {escape(note)}", highlight=False)) as path:
        yield path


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


#: the metavar of each value type, so that help reads ``--out PATH``, not ``<path>``
METAVARS: dict[Any, str] = {Path: "PATH", int: "N", float: "X", str: "TEXT"}


def value_metavar(param: Any) -> str:
    """PATH, N, X or TEXT for a parameter's value type ('' for a flag, which takes none);
    a lower bound joins it (``N>=1``), since typer's own range note reads ``[x>=1]``."""
    if getattr(param, "is_bool_flag", False):
        return ""
    annotation = param.type_descriptor.annotation
    element = typing.get_args(annotation)[0] if typing.get_origin(annotation) is list \
        else annotation
    name = METAVARS.get(element, "TEXT")
    low, high = getattr(param, "min", None), getattr(param, "max", None)
    if low is not None and high is None:
        name += f">={low}"
    elif high is not None:
        name += f" in [{'' if low is None else low}, {high}]"
    return name


def default_text(param: Any) -> str | None:
    """The default as help states it, or None where there is none worth stating (no
    default, an unset flag); a flag pair names its default side (``--sweep-full-runs``)."""
    default = param.default
    if getattr(param, "is_bool_flag", False):
        if default is None or not param.secondary_opts:
            return None
        return param.opts[-1] if default else param.secondary_opts[-1]
    if default is None or default == () or callable(default):
        return None
    if isinstance(default, (list, tuple)):
        return ",".join(str(v) for v in default)
    return str(default)


def with_default(help_text: str, default: str | None) -> str:
    """``help_text`` ending in the one default style: ``... (default X).``"""
    if default is None or "(default" in help_text:
        return help_text
    text = help_text.rstrip()
    stop = "." if text.endswith(".") else ""
    return f"{text.rstrip('.')} (default {default}){stop}"


class _ReadableArgument(typer.core.TyperArgument):
    """An argument named by its metavar (``DATASET``) in usage and help, typed ``PATH``."""

    def display_type_rich(self, ctx: Any) -> str | None:
        return value_metavar(self)

    def _usage_display_name(self) -> str:
        name = self.display_name_raw if self.required else f"[{self.display_name_raw}]"
        return name + ("..." if self.nargs != 1 else "")


class _ReadableOption(typer.core.TyperOption):
    def _get_number_range_help_str(self) -> str | None:
        return None  # the bound is in the metavar (N>=1)


def make_readable(param: Any) -> None:
    """One parameter's help in the project's style: a readable metavar, help text shown as
    written (never read as rich markup: ``[--ablation]`` stays), the default stated once."""
    if getattr(param, "_lilmaps_readable", False):
        return
    param._lilmaps_readable = True
    if isinstance(param, typer.core.TyperArgument):
        if param.metavar is None:
            param.metavar = (param.name or "").upper()
        param.__class__ = _ReadableArgument
    elif isinstance(param, typer.core.TyperOption):
        if param.metavar is None:
            param.metavar = value_metavar(param)
        param.help = with_default(param.help or "", default_text(param))
        param.show_default = False
        param.__class__ = _ReadableOption
    if param.help:
        param.help = escape(param.help)


class ReadableHelpCommand(typer.core.TyperCommand):
    """A command whose ``--help`` reads as the project's style says: flags without a type,
    PATH / N / X / TEXT metavars, each default once as ``(default X)``, text as written."""

    def get_params(self, ctx: Any) -> list[Any]:
        params = super().get_params(ctx)
        for param in params:  # --help itself is made here, on each call
            make_readable(param)
        return params


class OneLineErrorsGroup(typer.core.TyperGroup):
    """The app's group: a usage error (unknown option, a value typer cannot convert, a
    missing argument) is one ``error:`` line and exit 2, like every other error. Every
    command in it gets :class:`ReadableHelpCommand`'s help."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        for command in self.commands.values():
            if type(command) is typer.core.TyperCommand:
                command.__class__ = ReadableHelpCommand
                if command.help:
                    command.help = escape(command.help)
                    if command.short_help is None:  # the list of commands: one paragraph,
                        first = inspect.cleandoc(command.help).split("\n\n")[0]  # reflowed
                        command.short_help = " ".join(first.split())

    def get_params(self, ctx: Any) -> list[Any]:
        params = super().get_params(ctx)
        for param in params:  # lilmaps --debug, --version, --help
            make_readable(param)
        return params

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
        # a description is markup, as in rich's Progress: its plain text, printed as data
        desc = Text.from_markup(t["description"]).plain.strip()
        parts = [f"{desc}: {int(done)}"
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
