"""The README's relative links resolve (docs/ itself is checked by ``mkdocs build --strict``
in ``nox -s docs``), and the README stays short."""

from __future__ import annotations

from pathlib import Path

from check_readme_links import ROOT, broken_links, slug


def test_slug_is_mkdocs_anchor() -> None:
    assert slug("lilmaps eval --ablation") == "lilmaps-eval-ablation"
    assert slug("Where the results differ from the paper") == \
        "where-the-results-differ-from-the-paper"
    assert slug("`lilmaps map`") == "lilmaps-map"


def test_planted_broken_links_are_found(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# A page\n\n## Its part\n")
    readme = tmp_path / "README.md"
    readme.write_text("[ok](docs/a.md) [ok](docs/a.md#its-part) [web](https://x.org/y)\n"
                      "[gone](docs/b.md) [bad anchor](docs/a.md#nope) ![img](docs/i.png)\n"
                      "```\n[in code](not/checked.md)\n```\n")
    assert broken_links(readme, tmp_path) == [
        "docs/b.md: no such file", "docs/a.md#nope: no heading with the anchor #nope",
        "docs/i.png: no such file"]


def test_readme_links_resolve() -> None:
    assert broken_links(ROOT / "README.md") == []


def test_readme_is_short() -> None:
    assert len((ROOT / "README.md").read_text().splitlines()) <= 300


def test_ci_runs_the_readme_test_command() -> None:
    command = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert command.startswith("bash setup.sh && .venv/bin/nox -s ")
    assert f"```bash\n{command}\n```" in (ROOT / "README.md").read_text()
