"""Typer command functions, one module per command; registered in ``lilmaps_cli.cli``.

Each module keeps heavy imports (torch, trimesh, ...) inside the command function so that
``lilmaps --help`` stays fast.
"""
