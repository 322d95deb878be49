"""Predictions made by another method (``eval PRED``): read without unpickling, then checked.

Kinds (by extension): ``.ply`` (vertex ``x y z`` plus an int ``label`` or float
``f_0 .. f_{D-1}``), ``.npz`` (``points`` (N, 3) with ``labels`` (N,) or ``features``
(N, D)), and OpenScene's pair ``SCENE.pt`` (a dict: ``feat`` (M, D) float16/32, ``mask_full``
(N,) bool, ``feat`` holding the rows of the True entries in point order) with ``SCENE.pth``
(the tuple ``(coords, colors, labels)`` of OpenScene's preprocessing).

Rules, the same as for the project's own files: the arrays each kind needs, their shapes
and dtypes, finite coordinates and features, labels in ``-1 .. K-1`` (-1: no prediction),
features of the dataset's embedding dimension, ``mask_full`` as long as the points and with
as many True entries as ``feat`` has rows. Torch files load with
``torch.load(weights_only=True)`` and only numpy's plain array types allowed besides
tensors: a file that needs any other object is refused, never executed. Every failure is an
:class:`~lilmaps_cli.errors.InputFormatError` (exit 3) naming the file and the field.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputFormatError
from .core import shown
from .table import NPZ_READ_ERRORS, error_reason

#: file extensions of each kind of external prediction
KINDS = {".ply": "ply", ".npz": "npz", ".pt": "openscene"}


@dataclass
class PredictionArrays:
    """A checked external prediction: ``points`` (N, 3) float64 and either ``labels`` (N,)
    int64 (-1: no prediction) or ``features`` (N, D) float32."""

    path: Path
    kind: str  # "ply" | "npz" | "openscene"
    points: np.ndarray
    labels: np.ndarray | None = None
    features: np.ndarray | None = None


def prediction_kind(path: str | Path) -> str | None:
    """``ply`` / ``npz`` / ``openscene`` by the file's extension; None for anything else
    (a lilmaps or baseline map)."""
    return KINDS.get(Path(path).suffix.lower())


# -- the checks ---------------------------------------------------------------------------

def _fail(message: str, path: Path, field: str) -> InputFormatError:
    return InputFormatError(message, path=path, field=field)


def _count(bad: np.ndarray, noun: str) -> str:
    n = int(bad.sum())
    return f"{n} {noun}{'s' if n != 1 else ''}"


def check_points(data: Any, path: Path, field: str) -> np.ndarray:
    """(N, 3) finite real numbers, N >= 1 -> float64."""
    a = np.asarray(data)
    if a.dtype.kind not in "fiu":
        raise _fail(f"expected real numbers, got {a.dtype}", path, field)
    if a.ndim != 2 or a.shape[1] != 3:
        raise _fail(f"expected an (N, 3) array, got shape {a.shape}", path, field)
    if a.shape[0] == 0:
        raise _fail("no points", path, field)
    pts = a.astype(np.float64)
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise _fail(f"non-finite coordinate (NaN or inf): {_count(bad, 'point')}, first "
                    f"row {int(np.flatnonzero(bad)[0])}", path, field)
    return pts


def check_labels(data: Any, n: int, n_labels: int, path: Path, field: str) -> np.ndarray:
    """(n,) integers in -1 .. n_labels-1 -> int64."""
    a = np.asarray(data)
    if a.dtype.kind not in "iu":
        raise _fail(f"expected integer label ids, got {a.dtype}", path, field)
    if a.ndim != 1 or a.shape[0] != n:
        raise _fail(f"expected ({n},) label ids (one per point), got shape {a.shape}",
                    path, field)
    lab = a.astype(np.int64)
    bad = (lab < -1) | (lab >= n_labels)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise _fail(f"label {int(lab[i])} out of range -1..{n_labels - 1}: "
                    f"{_count(bad, 'point')}, first row {i}", path, field)
    return lab


def check_features(data: Any, n: int, dim: int | None, path: Path, field: str) -> np.ndarray:
    """(n, D) finite floats, D the dataset's embedding dimension -> float32."""
    a = np.asarray(data)
    if a.dtype.kind != "f":
        raise _fail(f"expected float16/32/64 features, got {a.dtype}", path, field)
    if a.ndim != 2 or a.shape[0] != n:
        raise _fail(f"expected ({n}, D) features (one row per point), got shape {a.shape}",
                    path, field)
    if dim is not None and a.shape[1] != dim:
        raise _fail(f"features are {a.shape[1]}-D, the dataset's label embeddings "
                    f"{dim}-D (encode with the dataset's text encoder's image tower)",
                    path, field)
    feats = a.astype(np.float32)
    bad = ~np.isfinite(feats).all(axis=1)
    if bad.any():
        raise _fail(f"non-finite feature (NaN or inf): {_count(bad, 'row')}, first row "
                    f"{int(np.flatnonzero(bad)[0])}", path, field)
    return feats


def _one_of(labels: Any, features: Any, path: Path, fields: tuple[str, str]) -> None:
    if labels is None and features is None:
        raise _fail(f"neither {fields[0]} nor {fields[1]}: give one of them", path, fields[0])
    if labels is not None and features is not None:
        raise _fail(f"both {fields[0]} and {fields[1]}: give one of them", path, fields[0])


def _arrays(path: Path, kind: str, points: Any, labels: Any, features: Any, *,
            n_labels: int, dim: int | None, fields: tuple[str, str, str]) -> PredictionArrays:
    _one_of(labels, features, path, fields[1:])
    pts = check_points(points, path, fields[0])
    if labels is not None:
        return PredictionArrays(path, kind, pts,
                                labels=check_labels(labels, len(pts), n_labels, path, fields[1]))
    return PredictionArrays(path, kind, pts,
                            features=check_features(features, len(pts), dim, path, fields[2]))


# -- the readers --------------------------------------------------------------------------

def _is_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise InputFormatError(f"no such {what}" if not path.exists()
                               else f"the {what} is not a file", path=path)


_F_PROPERTY = re.compile(r"f_(\d+)$")


def read_ply_prediction(path: Path, *, n_labels: int, dim: int | None) -> PredictionArrays:
    from ..plyio import read_vertices

    _is_file(path, "prediction file")
    v = read_vertices(path)
    names = list(v.dtype.names or ())
    for k in ("x", "y", "z"):
        if k not in names:
            raise _fail(f"vertex element has no property '{k}'", path, f"vertex.{k}")
    points = np.stack([v[k] for k in ("x", "y", "z")], axis=1)
    labels = v["label"] if "label" in names else None
    numbered = sorted((int(m.group(1)), n) for n in names if (m := _F_PROPERTY.match(n)))
    features = None
    if numbered:
        if [i for i, _ in numbered] != list(range(len(numbered))):
            missing = next(i for i in range(len(numbered) + 1)
                           if i >= len(numbered) or numbered[i][0] != i)
            raise _fail(f"feature properties must be f_0 .. f_(D-1) without gaps; f_{missing} "
                        "is missing", path, f"vertex.f_{missing}")
        columns = [v[n] for _, n in numbered]
        kinds = {c.dtype.kind for c in columns}
        if kinds != {"f"}:
            raise _fail(f"expected float feature properties, got "
                        f"{', '.join(sorted(str(c.dtype) for c in columns))[:60]}", path,
                        "vertex.f_0")
        features = np.stack(columns, axis=1)
    return _arrays(path, "ply", points, labels, features, n_labels=n_labels, dim=dim,
                   fields=("vertex.x", "vertex.label", "vertex.f_0"))


def read_npz_prediction(path: Path, *, n_labels: int, dim: int | None) -> PredictionArrays:
    _is_file(path, "prediction file")
    try:
        with np.load(path, allow_pickle=False) as d:
            if not isinstance(d, np.lib.npyio.NpzFile):
                raise InputFormatError("not an .npz archive (points with labels or features)",
                                       path=path)
            if "points" not in d.files:
                raise _fail("the archive has no array 'points'", path, "points")
            points = d["points"]
            labels = d["labels"] if "labels" in d.files else None
            features = d["features"] if "features" in d.files else None
    except InputFormatError:
        raise
    except NPZ_READ_ERRORS as e:  # not an npz, object arrays (pickle), corrupt
        raise InputFormatError(f"not a readable .npz of arrays ({error_reason(e)})",
                               path=path) from None
    return _arrays(path, "npz", points, labels, features, n_labels=n_labels, dim=dim,
                   fields=("points", "labels", "features"))


def _numpy_safe_globals() -> list[Any]:
    """numpy's plain array types, the only globals a torch file may need besides tensors
    (OpenScene saves its point tuples as numpy arrays): no object arrays. numpy 1 wrote
    its array constructor as ``numpy.core.multiarray._reconstruct``, numpy 2 as
    ``numpy._core...``: both names are allowed, for the same function."""
    core = getattr(np, "_core", None) or np.core
    kinds = (np.bool_, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32,
             np.uint64, np.float16, np.float32, np.float64)
    reconstruct = core.multiarray._reconstruct
    return [reconstruct, (reconstruct, "numpy.core.multiarray._reconstruct"), np.ndarray,
            np.dtype, *(type(np.dtype(k)) for k in kinds)]


def load_torch_file(path: Path, what: str) -> Any:
    """``torch.load(weights_only=True)`` with numpy's plain arrays allowed; anything else
    a file would need unpickled is refused with the name of what it asked for."""
    from ..errors import DependencyError

    _is_file(path, what)
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        raise DependencyError("reading OpenScene's files needs torch") from None
    try:
        with torch.serialization.safe_globals(_numpy_safe_globals()), \
                warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's notes on pickle protocols: not ours
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch wraps every unpickling failure differently
        text = str(e)
        wanted = re.search(r"GLOBAL ([\w.]+)", text) or re.search(r"got <class '([\w.]+)'>",
                                                                  text)
        if wanted:
            raise InputFormatError(
                f"refused: the file needs {shown(wanted.group(1), 60)} unpickled, which "
                "weights-only loading does not allow (only tensors and numpy arrays)",
                path=path) from None
        refused = re.search(r"WeightsUnpickler error: *\n*\s*([^\n]+)", text)
        if refused:
            raise InputFormatError(
                f"refused: weights-only loading failed ({shown(refused.group(1), 80)[1:-1]}); "
                "save it with torch.save (tensors and numpy arrays only)", path=path) from None
        raise InputFormatError(f"not a readable torch file ({error_reason(e)})", path=path) from None


def _as_array(value: Any) -> Any:
    try:
        import torch

        if isinstance(value, torch.Tensor):
            return value.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    return value


def read_openscene_prediction(pt: Path, pth: Path | None, *, dim: int | None
                              ) -> PredictionArrays:
    """OpenScene's fused features ``SCENE.pt`` with its points ``SCENE.pth``."""
    if pth is None:
        raise InputFormatError("an OpenScene feature file needs its points: --points "
                               "SCENE.pth (the (coords, colors, labels) of its preprocessing)",
                               path=pt, field="mask_full")
    feats_file = load_torch_file(pt, "OpenScene feature file")
    if not isinstance(feats_file, dict):
        raise _fail(f"expected a dict with 'feat' and 'mask_full', got a "
                    f"{type(feats_file).__name__}", pt, "feat")
    for key in ("feat", "mask_full"):
        if key not in feats_file:
            raise _fail(f"the dict has no '{key}'", pt, key)
    mask = np.asarray(_as_array(feats_file["mask_full"]))
    if mask.dtype != np.bool_ or mask.ndim != 1:
        raise _fail(f"expected a 1-D bool mask, got {mask.dtype} of shape {mask.shape}",
                    pt, "mask_full")
    feat = np.asarray(_as_array(feats_file["feat"]))
    if feat.dtype not in (np.float16, np.float32):
        raise _fail(f"expected float16 or float32 features, got {feat.dtype}", pt, "feat")
    m = int(mask.sum())
    if feat.ndim != 2 or feat.shape[0] != m:
        raise _fail(f"expected ({m}, D) features, one per True entry of mask_full, got "
                    f"shape {feat.shape}", pt, "feat")
    features = check_features(feat, m, dim, pt, "feat")
    scene = load_torch_file(pth, "OpenScene point file")
    if not isinstance(scene, tuple | list) or len(scene) < 1:
        raise _fail(f"expected the tuple (coords, colors, labels), got a "
                    f"{type(scene).__name__}", pth, "coords")
    coords = check_points(_as_array(scene[0]), pth, "coords")
    if len(coords) != len(mask):
        raise _fail(f"mask_full has {len(mask)} entries, the points file {pth.name} "
                    f"{len(coords)} points", pt, "mask_full")
    return PredictionArrays(pt, "openscene", coords[mask], features=features)


def read_prediction(path: str | Path, *, points: str | Path | None = None, n_labels: int,
                    dim: int | None) -> PredictionArrays:
    """The checked prediction in ``path`` (kind by extension; ``points``: OpenScene's
    ``.pth``); ``n_labels``: how many label ids there are, ``dim``: the feature dimension."""
    p = Path(path)
    kind = prediction_kind(p)
    if kind is None:
        raise InputFormatError(f"not a prediction file ({', '.join(KINDS)})", path=p)
    if points is not None and kind != "openscene":
        from ..errors import LilmapsError

        raise LilmapsError("--points goes with an OpenScene SCENE.pt only", path=p)
    if kind == "ply":
        return read_ply_prediction(p, n_labels=n_labels, dim=dim)
    if kind == "npz":
        return read_npz_prediction(p, n_labels=n_labels, dim=dim)
    return read_openscene_prediction(p, None if points is None else Path(points), dim=dim)


def read_label_names(path: str | Path) -> list[str]:
    """A prediction's own label names: one per line, line i = id i (UTF-8, no empties)."""
    p = Path(path)
    _is_file(p, "label names file")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputFormatError("the label names are not UTF-8 text", path=p) from None
    names = [ln.strip() for ln in text.splitlines()]
    while names and not names[-1]:
        names.pop()
    if not names:
        raise InputFormatError("no label names", path=p)
    if "" in names:
        raise InputFormatError(f"line {names.index('') + 1} is empty (line i names id i - 1)",
                               path=p)
    return names
