"""The repository stands alone: nothing in it (src/ and tests/ above all) reads a folder
beside it, and every package-data file is declared for wheels."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the shared folder beside a checkout, as a path string or a pathlib join
# (spelled in pieces so that this file does not match itself)
FORBIDDEN = re.compile("|".join([
    re.escape("../" + "shared"), re.escape("..\\" + "shared"),
    "shared" + r"[/\\]data", r"parents?(\[\d\])?\s*/\s*['\"]" + "shared" + "['\"]",
]))
TEXT_SUFFIXES = {".py", ".md", ".txt", ".toml", ".cfg", ".ini", ".json", ".yaml", ".yml",
                 ".tsv", ".csv", ".sh", ""}


def offending_lines(text: str) -> list[str]:
    return [line.strip() for line in text.splitlines() if FORBIDDEN.search(line)]


def test_no_file_of_the_repository_names_the_shared_folder() -> None:
    """src/ and tests/ (the issue's check) and every other shipped text: docs, examples,
    benchmarks, CI."""
    offenders = []
    paths = [REPO / f for f in ("README.md", "noxfile.py", "pyproject.toml", "setup.sh")]
    for top in ("src", "tests", "benchmarks", "data_prep", "docs", ".ci"):
        paths += sorted((REPO / top).rglob("*"))
    for path in paths:
        parts = path.relative_to(REPO).parts
        if not path.is_file() or {"__pycache__", "out"} & set(parts) \
                or any(p.endswith(".egg-info") for p in parts):  # pip's build metadata
            continue
        if path.suffix.lower() not in TEXT_SUFFIXES:
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        offenders += [f"{path.relative_to(REPO)}: {line}" for line in offending_lines(text)]
    assert not offenders, "files that name a folder outside the repository:\n" + \
        "\n".join(offenders)


def test_the_guard_flags_each_spelling() -> None:
    s = "shared"
    for line in (f'path = "../{s}/data/clip"', f"CLIP = REPO.parent / '{s}' / 'data'",
                 f'p = Path(__file__).parents[2] / "{s}"', f"see {s}/data/clip/README.md",
                 f"..\\{s}\\x"):
        assert offending_lines(line) == [line], line
    for line in ("shared fixtures", "a shared file system", "the shared loop", "shared_f"):
        assert offending_lines(line) == [], line


def test_every_package_data_file_is_declared_for_wheels() -> None:
    """A file under lilmaps_cli/data that no package-data glob names would be missing from
    a wheel (the tests here run from the source tree, which has it)."""
    import fnmatch

    import tomllib

    with open(REPO / "pyproject.toml", "rb") as fh:
        globs = tomllib.load(fh)["tool"]["setuptools"]["package-data"]["lilmaps_cli"]
    pkg = REPO / "src" / "lilmaps_cli"
    files = [p.relative_to(pkg).as_posix() for p in (pkg / "data").rglob("*")
             if p.is_file() and "__pycache__" not in p.parts]
    assert len(files) >= 7  # four CLIP tables, their NOTICE, two label sets
    undeclared = [f for f in files if not any(fnmatch.fnmatchcase(f, g) for g in globs)]
    assert not undeclared, f"add to [tool.setuptools.package-data]: {undeclared}"
