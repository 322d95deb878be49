"""The ``lilmaps`` command line: a thin typer app over the library."""

from __future__ import annotations

import os

import typer

from . import __version__
from .commands.common import OneLineErrorsGroup

app = typer.Typer(
    name="lilmaps",
    help="Incremental implicit language maps (LiLMaps, WACV 2025): prepare scenes, map them "
    "frame by frame, evaluate against ground truth and baselines, query in natural language.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=OneLineErrorsGroup,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"lilmaps {__version__}")
        raise typer.Exit()


@app.callback()
def main_callback(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks on errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    if debug:
        os.environ["LILMAPS_DEBUG"] = "1"


def _register() -> None:
    from .commands import demo, encode, evaluate, info, mapcmd, prepare, query, report, view

    app.command("prepare")(prepare.prepare_command)
    app.command("encode")(encode.encode_command)
    app.command("map")(mapcmd.map_command)
    app.command("eval")(evaluate.eval_command)
    app.command("query")(query.query_command)
    app.command("view")(view.view_command)
    app.command("info")(info.info_command)
    app.command("demo")(demo.demo_command)
    app.command("report")(report.report_command)


_register()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
