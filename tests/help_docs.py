"""The option tables of docs/commands.md, made from the commands' own help.

Each command's table sits between ``<!-- options: NAME -->`` and ``<!-- /options -->``;
``python tests/help_docs.py`` rewrites every such block from ``lilmaps NAME --help``, and
tests/test_help.py fails while a block and the help disagree.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import typer

ROOT = Path(__file__).resolve().parents[1]
COMMANDS_MD = ROOT / "docs" / "commands.md"
BLOCK = re.compile(r"(<!-- options: (?P<name>[a-z-]+) -->\n)(?P<body>.*?)(<!-- /options -->)",
                   re.S)
DEFAULT = re.compile(r"\s*\(default (?P<value>[^()]*(?:\([^()]*\)[^()]*)*)\)")


def cli_commands() -> dict[str, Any]:
    """The click commands of ``lilmaps``, by name, as the app builds them."""
    from lilmaps_cli.cli import app

    return dict(typer.main.get_command(app).commands)  # type: ignore[attr-defined]


def help_params(command: Any) -> list[Any]:
    """The command's parameters as ``--help`` shows them (made readable), ``--help`` left
    out."""
    ctx = command.make_context(command.name, [], resilient_parsing=True)
    return [p for p in command.get_params(ctx) if p.name != "help" and not p.hidden]


def split_default(help_text: str) -> tuple[str, str | None]:
    """``("Random seed.", "0")`` from ``"Random seed (default 0)."``."""
    m = DEFAULT.search(help_text)
    if m is None:
        return help_text, None
    return (help_text[:m.start()] + help_text[m.end():]).strip(), m.group("value")


def _unescape(text: str) -> str:
    return text.replace("\\[", "[")


def option_row(param: Any) -> str:
    """``| `-o`, `--out PATH` | required | Map file (.h5) to write. |``"""
    names = [*param.opts, *param.secondary_opts]
    metavar = param.metavar or ""
    if isinstance(param, typer.core.TyperArgument):
        shown = f"`{metavar}`"
    else:
        long = [n for n in names if n.startswith("--")]
        short = [n for n in names if not n.startswith("--")]
        shown = ", ".join([f"`{n}`" for n in short]
                          + [f"`{n} {metavar}`" if metavar else f"`{n}`" for n in long])
    text, default = split_default(_unescape(param.help or ""))
    if param.required:
        default = "required"
    cell = "" if default is None else f"`{default}`" if default != "required" else default
    text = text.replace("|", "&#124;").replace("<", "&lt;")  # table cells, not HTML
    if "|" in shown:  # a code span cannot hold "|" in a table cell; HTML code can
        shown = re.sub(r"`([^`]*)`", r"<code>\1</code>", shown).replace("|", "&#124;")
    return f"| {shown} | {cell} | {text} |"


def options_table(command: Any) -> str:
    rows = ["| argument or option | default | meaning |", "|---|---|---|"]
    rows += [option_row(p) for p in help_params(command)]
    return "\n".join(rows) + "\n"


def rewrite(text: str, commands: dict[str, Any]) -> str:
    """``text`` with every options block made anew from the commands' help."""
    return BLOCK.sub(lambda m: m.group(1) + options_table(commands[m.group("name")])
                     + m.group(4), text)


def blocks(text: str) -> dict[str, str]:
    return {m.group("name"): m.group("body") for m in BLOCK.finditer(text)}


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "src"))
    COMMANDS_MD.write_text(rewrite(COMMANDS_MD.read_text(), cli_commands()))
    print(f"rewrote the option tables of {COMMANDS_MD}")
