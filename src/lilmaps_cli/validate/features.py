"""The features file's rules (layout: :mod:`lilmaps_cli.encoders.features`).

On open (:func:`validate_features`): the ``format``, ``version`` and ``encoder``
attributes; ``features`` a (T, h, w, D) float16 or float32 array and ``valid`` (optional) a
(T, h, w) boolean one; T the dataset's frame count and D its label embeddings' dimension
where the caller gives them. With ``check_values`` every frame is then read once, one at a
time (memory stays at one frame), and its features must be finite wherever ``valid`` does
not mask them out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import rules as r
from .core import Array, Attr, Checked, Spec, read_array

VERSION = 1
STORED_DTYPES = (np.dtype(np.float16), np.dtype(np.float32))

FEATURES = Spec(
    what="features file",
    format="lilmaps-features",
    attrs=(
        Attr("version", "int", rules=(r.version_at_most(VERSION),)),
        Attr("encoder", "str"),
    ),
    arrays=(
        Array("features", ("T", "h", "w", "D"), "float", frames=True),
        Array("valid", ("T", "h", "w"), "bool", optional=True, frames=True),
    ),
)


def validate_features(f: Any, path: str | Path, *, frames: int | None = None,
                      dim: int | None = None, check_values: bool = True) -> Checked:
    """Check an open features file (see the module docstring); ``frames`` and ``dim`` are
    the dataset's frame count and embedding dimension (None: not checked)."""
    chk = Checked(f, path, FEATURES)
    feats = f["features"]
    if feats.dtype not in STORED_DTYPES:
        chk.fail(f"expected float16 or float32 values, got {feats.dtype}", field="features")
    t, h, w, d = (chk.dims[k] for k in ("T", "h", "w", "D"))
    if min(h, w, d) < 1:
        chk.fail(f"shape {feats.shape}: h, w and D must be >= 1", field="features")
    if frames is not None and t != frames:
        chk.fail(f"{t} frames, the dataset has {frames} (one feature map per dataset frame, "
                 "in frame order)", field="features")
    if dim is not None and d != dim:
        chk.fail(f"features are {d}-D, the dataset's label embeddings are {dim}-D (encode "
                 "with the matching text encoder's image tower)", field="features")
    if check_values:
        valid = f["valid"] if chk.has("valid") else None
        for i in range(t):
            bad = ~np.isfinite(read_array(feats, path, i, frame=i))
            if valid is not None:
                bad &= read_array(valid, path, i, frame=i).astype(bool)[..., None]
            if bad.any():
                chk.fail(f"non-finite feature (NaN or inf) in a cell not masked invalid: "
                         f"{chk.locate(bad)}", field="features", frame=i)
    return chk
