"""Label embedding tables (``.npz`` with ``labels`` (K,) text and ``embeddings`` (K, D)
floats): the ``table:`` text encoder, built-in CLIP tables, ``--other-labels``.

:func:`read_label_table` opens one without unpickling and checks it: a readable ``.npz``
archive, both arrays present, ``labels`` one-dimensional text, ``embeddings`` (K, D) with
K = the number of labels, every row finite and non-zero. Any failure is an
:class:`~lilmaps_cli.errors.InputFormatError` naming the file and the array.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import InputFormatError

#: what reading a damaged or non-npz file (or one holding pickled objects) can raise
NPZ_READ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError,
                   AttributeError, TypeError)


def error_reason(e: BaseException) -> str:
    """The exception's type and first line, shortened and printable, for an error line."""
    from .core import shown

    lines = str(e).strip().splitlines()
    return f"{type(e).__name__}: {shown(lines[0], 100)[1:-1]}" if lines else type(e).__name__


def read_label_table(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``(labels, embeddings (K, D) float32)`` of a checked label table (not normalised)."""
    p = Path(path)
    if not p.is_file():
        raise InputFormatError("no such embedding table" if not p.exists()
                               else "the embedding table is not a file", path=p)
    try:
        with np.load(p, allow_pickle=False) as d:
            if not isinstance(d, np.lib.npyio.NpzFile):
                raise InputFormatError("not an .npz archive of arrays 'labels' and "
                                       "'embeddings'", path=p)
            missing = [k for k in ("labels", "embeddings") if k not in d.files]
            if missing:
                raise InputFormatError(f"the table lacks the array(s) {', '.join(missing)}",
                                       path=p, field=missing[0])
            labels_raw = d["labels"]
            emb_raw = d["embeddings"]
    except InputFormatError:
        raise
    except NPZ_READ_ERRORS as e:  # not an npz, object arrays (pickle), corrupt
        raise InputFormatError(f"not a readable .npz embedding table ({error_reason(e)})",
                               path=p) from None
    if labels_raw.ndim != 1 or labels_raw.dtype.kind not in "US":
        raise InputFormatError(f"expected a 1-D array of label texts, got {labels_raw.dtype} "
                               f"of shape {labels_raw.shape}", path=p, field="labels")
    labels = [x.decode("utf-8", "replace") if isinstance(x, bytes) else str(x)
              for x in labels_raw.tolist()]
    if emb_raw.dtype.kind not in "fiu":
        raise InputFormatError(f"expected numbers, got {emb_raw.dtype}", path=p,
                               field="embeddings")
    if emb_raw.ndim != 2 or emb_raw.shape[0] != len(labels):
        raise InputFormatError(f"embeddings ({emb_raw.dtype}, shape {emb_raw.shape}) do not "
                               f"match the {len(labels)} labels: expected ({len(labels)}, D) "
                               "numbers", path=p, field="embeddings")
    emb = np.asarray(emb_raw, dtype=np.float32)
    bad = ~np.isfinite(emb).all(axis=1) | ~np.any(emb != 0, axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputFormatError(f"{int(bad.sum())} zero or non-finite rows, first row {i} "
                               f"({labels[i]!r})", path=p, field="embeddings")
    if emb.shape[1] == 0 or not labels:
        raise InputFormatError("the table is empty", path=p, field="embeddings")
    return labels, emb
