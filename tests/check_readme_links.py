"""Check the README's relative links: every target file exists in the repository, and every
``#anchor`` into a Markdown file names one of its headings. (mkdocs checks docs/ itself;
the README is not part of the site.) ``python tests/check_readme_links.py`` exits 1 and
names each broken link."""

from __future__ import annotations

import re
import sys
import unicodedata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"(?<!\!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.M)
FENCE = re.compile(r"^```.*?^```", re.M | re.S)


def slug(heading: str) -> str:
    """The anchor mkdocs (Python-Markdown's toc) gives a heading."""
    text = re.sub(r"[`*_]", "", heading)
    text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def anchors(markdown: str) -> set[str]:
    return {slug(h) for h in HEADING.findall(FENCE.sub("", markdown))}


def broken_links(readme: Path, root: Path = ROOT) -> list[str]:
    """Each relative link of ``readme`` that points nowhere, as ``"target: why"``."""
    text = FENCE.sub("", readme.read_text(encoding="utf-8"))
    out = []
    for m in LINK.finditer(text):
        target = m.group(1) or m.group(2)
        if re.match(r"^[a-z]+:", target):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        file = readme if not path else (readme.parent / path)
        if not file.resolve().is_relative_to(root.resolve()):
            out.append(f"{target}: outside the repository")
        elif not file.exists():
            out.append(f"{target}: no such file")
        elif anchor and file.suffix == ".md" and anchor not in anchors(file.read_text()):
            out.append(f"{target}: no heading with the anchor #{anchor}")
    return out


if __name__ == "__main__":
    bad = broken_links(ROOT / "README.md")
    for line in bad:
        print(f"README.md: broken link {line}", file=sys.stderr)
    sys.exit(1 if bad else 0)
