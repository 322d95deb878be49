"""Validators: one per file kind, used by every command that opens such a file.

API (what readers call; each raises :class:`~lilmaps_cli.errors.InputFormatError`, exit 3,
with one line naming the file, the path inside it and the frame)::

    chk = validate_dataset(h5file, path)   # prepared dataset: cheap checks on open
    frame_depth = chk.read("frames/depth", i)   # frame i, its rules applied as it is read
    chk = validate_map(h5file, path)       # any map file: header, kind's arrays, values
    chk = validate_features(h5file, path, frames=T, dim=D)  # a features file, every frame
    pred = read_prediction(path, n_labels=K, dim=D)  # another method's PLY / NPZ / .pt

How to add a rule or a file kind (nothing else changes):

- a new check on an existing array: append a rule (``rules.py``: ``(data, checked) ->
  None | "problem"``) to that :class:`Array` in the kind's spec (``dataset.py``,
  ``mapfile.py``);
- a new array or attribute: one :class:`Array` / :class:`Attr` line in the spec; a size
  that must agree with another array's is the same name in both shapes (``"T"``, ``"K"``);
- a new map kind: a baseline's rules come from its registry entry
  (:class:`lilmaps_cli.baselines.BaselineSpec`: the grid rules of its ``ndim``, or its own
  ``validate``), see :func:`mapfile.kind_rules`;
- a new file kind: a module here with its :class:`Spec` and a ``validate_<kind>(f, path)``
  that returns ``Checked(f, path, SPEC)`` (plus any cross-checks), re-exported below.

Options (``options.py``) are checked the same way before any work: ``LilmapsError``, exit 2.
"""

from __future__ import annotations

from .core import Array, Attr, Checked, Spec, shown
from .dataset import DATASET, validate_dataset
from .external import read_prediction
from .features import FEATURES, validate_features
from .mapfile import MAP_HEADER, kind_rules, validate_map

__all__ = ["DATASET", "FEATURES", "MAP_HEADER", "kind_rules", "Array", "Attr", "Checked", "Spec",
           "read_prediction", "shown", "validate_dataset", "validate_features",
           "validate_map"]
