"""``--help`` reads the same way in every command, and docs/commands.md says what it says."""

from __future__ import annotations

import dataclasses
import re

import pytest
from typer.testing import CliRunner

from help_docs import COMMANDS_MD, blocks, cli_commands, help_params, options_table
from lilmaps_cli.cli import app
from lilmaps_cli.config import MappingConfig

COMMANDS = cli_commands()


@pytest.fixture(scope="module")
def helps() -> dict[str, str]:
    runner = CliRunner()
    out = {}
    for name in COMMANDS:
        r = runner.invoke(app, [name, "--help"], env={"COLUMNS": "80", "NO_COLOR": "1"})
        assert r.exit_code == 0, r.output
        out[name] = r.output
    return out


def test_every_command_has_its_table_in_the_docs() -> None:
    assert set(blocks(COMMANDS_MD.read_text())) == set(COMMANDS)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_docs_table_is_the_help(name: str) -> None:
    """Every option, its metavar, its default and its text, both ways; after a change of a
    command's options, ``python tests/help_docs.py`` writes the tables anew."""
    assert blocks(COMMANDS_MD.read_text())[name] == options_table(COMMANDS[name])


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_reads_at_80_columns(name: str, helps: dict[str, str]) -> None:
    text = helps[name]
    assert max(len(line) for line in text.splitlines()) <= 80
    typer_metavar = r"<(bool|int|float|str|path|list\[[^>]*\]|[a-z]+ range)>"
    assert not re.search(typer_metavar, text), text  # typer's own <bool>, <int range>
    assert "[default" not in text and "[x>" not in text, text


def test_top_level_help_reads_too() -> None:
    r = CliRunner().invoke(app, ["--help"], env={"COLUMNS": "80", "NO_COLOR": "1"})
    assert r.exit_code == 0 and "<bool>" not in r.output, r.output
    for name in COMMANDS:  # each command's line of the list, its first paragraph reflowed
        assert f"│ {name} " in r.output, r.output


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_each_default_once_flags_without_value(name: str) -> None:
    for p in help_params(COMMANDS[name]):
        assert (p.help or "").count("(default") <= 1, (name, p.name, p.help)
        if getattr(p, "is_bool_flag", False):
            assert p.metavar == "", (name, p.name)
        else:
            assert p.metavar and p.metavar == p.metavar.upper() or "|" in p.metavar, \
                (name, p.name, p.metavar)


def test_defaults_in_help_are_the_real_defaults() -> None:
    """An option with a default states that value, e.g. `info --pixel-stride`'s 2."""
    for name, command in COMMANDS.items():
        for p in help_params(command):
            if p.default in (None, False, ()) or callable(p.default) or p.is_bool_flag:
                continue
            shown = ",".join(map(str, p.default)) if isinstance(p.default, (list, tuple)) \
                else str(p.default)
            assert f"(default {shown})" in (p.help or ""), (name, p.name, p.help)


def test_every_command_writing_a_file_takes_o_out() -> None:
    for name, command in COMMANDS.items():
        for p in help_params(command):
            # (an argument such as report's OUTDIR names the folder it reads, not an output)
            if p.name in ("output", "out", "outdir", "out_dir") and p.param_type_name == "option":
                assert "-o" in p.opts and "--out" in p.opts, (name, p.opts)


MAP_OWN_OPTIONS = {"output", "config", "resume", "record_track", "decoder_track"}


def _field_helps(cls: type) -> list[str]:
    out = []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(f.type) or f.name in ("octree", "decoder", "inputs"):
            continue
        out.append(f.metadata["help"])
    return out


def test_map_options_are_documented_once_in_mapping_config() -> None:
    """Each MappingConfig field carries its description; map's help is made from it, so the
    option and the config file say the same, with the same default."""
    cfg = MappingConfig()
    helps = (_field_helps(MappingConfig) + _field_helps(type(cfg.octree))
             + _field_helps(type(cfg.decoder)) + _field_helps(type(cfg.inputs)))
    for p in help_params(COMMANDS["map"]):
        if p.name in MAP_OWN_OPTIONS or p.name == "dataset":
            continue
        assert any(h in (p.help or "") for h in helps), (p.name, p.help)
    tau = next(p for p in help_params(COMMANDS["map"]) if p.name == "tau")
    assert f"(default {cfg.tau})" in tau.help


def _documented_calls() -> list[tuple[str, str, list[str]]]:
    """``(page, command, options)`` of every ``lilmaps CMD ...`` line in a code block of the
    README and docs/ (continuation lines joined)."""
    pages = [COMMANDS_MD.parents[1] / "README.md", *sorted(COMMANDS_MD.parent.glob("*.md"))]
    calls = []
    for page in pages:
        blocks_ = re.findall(r"^```[a-z]*\n(.*?)^```", page.read_text(), re.S | re.M)
        for block in blocks_:
            for line in block.replace("\\\n", " ").splitlines():
                m = re.match(r"\s*(?:\.venv/bin/)?lilmaps\s+([a-z]+)(.*)", line)
                if m:
                    code = m.group(2).split("#")[0]
                    calls.append((page.name, m.group(1), re.findall(r"(?<![\w-])--?[a-z][\w-]*",
                                                                   code)))
    return calls


def test_the_docs_examples_use_options_the_commands_have() -> None:
    """README and docs/ call each command only with options its --help lists."""
    calls = _documented_calls()
    assert any(c == "map" for _, c, _ in calls)
    wrong = []
    for page, name, options in calls:
        if name not in COMMANDS:  # a command another part adds (its own tests check it)
            continue
        known = {o for p in COMMANDS[name].params for o in (*p.opts, *p.secondary_opts)}
        known |= {"--help", "--debug"}
        wrong += [f"{page}: lilmaps {name} {o}" for o in options if o not in known]
    assert not wrong, wrong
