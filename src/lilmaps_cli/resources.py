"""Files shipped inside the package (``lilmaps_cli/data``), found with importlib.resources.

The package data is declared in ``pyproject.toml`` (``[tool.setuptools.package-data]``) so
that wheels and editable installs carry it; nothing is read from outside the package.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from .errors import DependencyError


def package_file(*parts: str) -> Path:
    """The path of ``lilmaps_cli/data/...`` file ``parts`` (e.g. ``"data", "clip", "x.npz"``).

    Raises :class:`DependencyError` when the file is missing (an install without its package
    data) or the package is not on the file system (e.g. imported from a zip).
    """
    res = files("lilmaps_cli").joinpath(*parts)
    if not isinstance(res, Path):
        raise DependencyError(f"package data {'/'.join(parts)} is not on the file system "
                              f"({res!r}); install lilmaps-cli as a regular package")
    if not res.is_file():
        raise DependencyError(f"package data {'/'.join(parts)} is missing from {res.parent} "
                              "(reinstall lilmaps-cli; the wheel ships it)")
    return res
