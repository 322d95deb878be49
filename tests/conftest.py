"""Shared fixtures: the CLIP label-embedding tables shipped in ``lilmaps_cli/data/clip``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="session")
def clip_dir() -> Path:
    """The package's folder of built-in CLIP tables (``clip:NAME`` text encoders)."""
    from lilmaps_cli.encoders.text import builtin_table_path

    return builtin_table_path("matterport21-vitb32").parent


@pytest.fixture(scope="session")
def matterport_clip(clip_dir: Path) -> tuple[list[str], np.ndarray]:
    """(labels, (21, 512) float32 L2-normalised ViT-B/32 embeddings)."""
    with np.load(clip_dir / "matterport21_vitb32.npz", allow_pickle=False) as d:
        return [str(x) for x in d["labels"]], d["embeddings"].astype(np.float32)
