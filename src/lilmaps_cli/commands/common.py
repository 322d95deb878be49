"""What every command shares: the console, error handling, progress bars, tables."""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Callable, Iterator, Mapping
from typing import Any, TypeVar

import typer
from rich.console import Console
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

from ..errors import LilmapsError

console = Console(stderr=True)
out = Console()  # results (tables) go to stdout

F = TypeVar("F", bound=Callable[..., Any])


def debug_enabled() -> bool:
    return os.environ.get("LILMAPS_DEBUG", "") not in ("", "0")


def guarded(fn: F) -> F:
    """Turn a :class:`LilmapsError` into one red line and the error's exit code; a traceback
    only with ``--debug`` (or ``LILMAPS_DEBUG=1``). Ctrl-C exits 130."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except LilmapsError as e:
            if debug_enabled():
                console.print_exception()
            console.print(f"[bold red]error:[/] {e}", highlight=False, soft_wrap=True)
            raise typer.Exit(e.exit_code) from None
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/]")
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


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


def make_progress(unit: str = "frames") -> Progress:
    return Progress(
        SpinnerColumn(), TextColumn("[bold]{task.description}"), BarColumn(),
        MofNCompleteColumn(), RateColumn(unit), TimeElapsedColumn(), TextColumn("eta"),
        TimeRemainingColumn(), StatsColumn(), console=console, transient=False,
        disable=not sys.stderr.isatty() and os.environ.get("LILMAPS_PROGRESS") == "0",
    )


@contextlib.contextmanager
def progress_task(description: str, unit: str = "frames"
                  ) -> Iterator[Callable[[int, int, Mapping[str, float]], None]]:
    """A rich progress bar and the ``on_progress`` callback that drives it."""
    with make_progress(unit) as progress:
        task = progress.add_task(description, total=None, stats={})

        def on_progress(done: int, total: int, stats: Mapping[str, float]) -> None:
            progress.update(task, completed=done, total=total, stats=dict(stats))

        yield on_progress
