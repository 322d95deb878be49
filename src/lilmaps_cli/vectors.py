"""Row normalisation of feature matrices: the one place rows are scaled to unit length
(label embeddings, decoded features, text-encoder outputs, Algorithm 1's cosines)."""

from __future__ import annotations

import numpy as np

#: norms below this count as zero (the row stays ~zero instead of dividing by zero)
EPS = 1e-12


def normalize_rows(x: np.ndarray) -> np.ndarray:
    """``x`` as float32 with every row (last axis) scaled to unit length; zero rows stay
    zero."""
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), EPS)
