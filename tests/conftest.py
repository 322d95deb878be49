"""Shared fixtures: the real CLIP label-embedding tables in ``../shared/data/clip``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
CLIP_DIR = Path(os.environ.get("LILMAPS_CLIP_DIR", REPO.parent / "shared" / "data" / "clip"))


@pytest.fixture(scope="session")
def clip_dir() -> Path:
    if not (CLIP_DIR / "matterport21_vitb32.npz").exists():
        pytest.fail(f"CLIP label tables not found in {CLIP_DIR} (set LILMAPS_CLIP_DIR)")
    return CLIP_DIR


@pytest.fixture(scope="session")
def matterport_clip(clip_dir: Path) -> tuple[list[str], np.ndarray]:
    """(labels, (21, 512) float32 L2-normalised ViT-B/32 embeddings)."""
    with np.load(clip_dir / "matterport21_vitb32.npz", allow_pickle=False) as d:
        return [str(x) for x in d["labels"]], d["embeddings"].astype(np.float32)
