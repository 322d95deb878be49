"""Label sets: a source's categories mapped onto a benchmark's classes (``prepare --label-set``).

A source names its categories in its own vocabulary: mpcat40 names (VLMaps/Habitat,
Matterport3D meshes, the synthetic scenes), nyu40 names (ScanNet) or the names of a
``--label-names`` file (``mesh:``). A label set maps each of them onto one of its classes, or
onto nothing (the points and pixels become unlabelled, -1), before the label embeddings are
looked up, so that e.g. a Matterport3D scene gets the 21 classes of OpenScene's benchmark and
with them the built-in CLIP table ``clip:matterport21-vitb32``.

``load_label_set(text)`` understands

- ``matterport21``: OpenScene's 21 Matterport3D classes, nyu40 and mpcat40 categories mapped
  as in ``lilmaps_cli/data/label_sets/matterport21.tsv`` (which cites its sources);
- ``scannet20``: the 20 classes of the ScanNet benchmark (``scannet20.tsv``);
- ``mpcat40``, ``nyu40``: the vocabulary itself (identity; a name outside it is an error);
- a path to a TSV file of ``source_name<TAB>target_name`` lines, the same format as the
  built-in files: an empty target means unlabelled, ``#`` lines are comments, an optional
  first line ``source_name<TAB>target_name`` is a header.

Names are matched by :func:`label_key` (case, ``_``/``-`` and spaces ignored). A category of
the source that the label set does not list is an error naming all such categories (a
category is never dropped silently). The prepared dataset's labels are the classes that
some category maps to, in the label set's order (the order of first appearance in its file).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import InputFormatError, LilmapsError
from ..labels import MPCAT40, MPCAT40_UNLABELLED, natural_name
from ..resources import package_file
from .nyu40 import NYU40_NAMES
from .source import SceneSource

#: the built-in label sets; those with a file in ``lilmaps_cli/data/label_sets`` map, the
#: others are the identity on a vocabulary
BUILTIN_LABEL_SETS: dict[str, str] = {
    "matterport21": "OpenScene's 21 Matterport3D classes (from nyu40 and mpcat40 names)",
    "scannet20": "the ScanNet benchmark's 20 classes (from nyu40 and mpcat40 names)",
    "mpcat40": "Matterport3D's 40 mpcat40 classes (identity)",
    "nyu40": "the 40 NYU-Depth v2 classes of ScanNet (identity)",
}
_FILES = {"matterport21": "matterport21.tsv", "scannet20": "scannet20.tsv"}
#: targets that mean "unlabelled" (as in the names files of ``mesh:``)
UNLABELLED_TARGETS = frozenset({"", "void", "unlabeled", "unlabelled", "unknown", "none"})
HEADERS = {("source_name", "target_name"), ("source", "target")}


def label_key(name: str) -> str:
    """The matching key of a category name: lower case, no ``_``, ``-`` or spaces."""
    return "".join(natural_name(name).lower().split())


@dataclass(frozen=True)
class LabelSet:
    """A mapping from category names onto ``classes`` (``None`` = unlabelled)."""

    name: str  # "matterport21", ..., or the TSV file's path
    classes: tuple[str, ...]
    mapping: dict[str, str | None] = field(repr=False)  # label_key(source) -> class or None
    path: Path | None = None  # the file it was read from (built-in or the user's)

    def target(self, category: str) -> str | None:
        """The class of ``category`` (None = unlabelled); KeyError if it is not listed."""
        return self.mapping[label_key(category)]

    def map_names(self, categories: list[str]) -> tuple[list[str], np.ndarray]:
        """``(classes that occur, lut)``: ``lut[i]`` is the index of category ``i``'s class in
        those classes, -1 for unlabelled. Unlisted categories are an error naming them all."""
        unknown = [c for c in categories if label_key(c) not in self.mapping]
        if unknown:
            raise LilmapsError(
                f"label set {self.name!r} does not list the source's categories {unknown}; "
                "give a TSV label set (source_name<TAB>target_name) that maps them",
                path=self.path, field="label_set")
        targets = [self.target(c) for c in categories]
        used = {t for t in targets if t is not None}
        classes = [c for c in self.classes if c in used]
        lut = np.array([classes.index(t) if t is not None else -1 for t in targets], np.int32)
        return classes, lut


def read_label_set_tsv(path: str | Path, name: str | None = None) -> LabelSet:
    """A ``source_name<TAB>target_name`` file (see the module docstring) as a :class:`LabelSet`."""
    path = Path(path)
    if not path.is_file():
        raise InputFormatError("no such label set file (a built-in name is one of "
                               f"{', '.join(BUILTIN_LABEL_SETS)})", path=path, field="label_set")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as e:
        raise InputFormatError(f"not a UTF-8 text file ({e.reason})", path=path,
                               field="label_set") from None
    mapping: dict[str, str | None] = {}
    shown: dict[str, str] = {}  # key -> the source name as first written
    classes: list[str] = []
    first = True
    for lineno, raw in enumerate(lines, start=1):
        line = raw.rstrip("\r\n")
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = line.split("\t")
        if first and tuple(c.strip().lower() for c in cells) in HEADERS:
            first = False
            continue
        first = False
        if len(cells) != 2:
            raise InputFormatError(f"line {lineno}: expected source_name<TAB>target_name "
                                   f"(one tab), got {line.strip()!r}", path=path,
                                   field="label_set")
        source, target = cells[0].strip(), natural_name(cells[1].strip())
        key = label_key(source)
        if not key:
            raise InputFormatError(f"line {lineno}: empty source name", path=path,
                                   field="label_set")
        cls = None if target.lower() in UNLABELLED_TARGETS else target
        if key in mapping and mapping[key] != cls:
            raise InputFormatError(
                f"line {lineno}: {source!r} is mapped twice ({shown[key]!r} -> "
                f"{mapping[key] or 'unlabelled'}, now -> {cls or 'unlabelled'})", path=path,
                field="label_set")
        shown.setdefault(key, source)
        mapping[key] = cls
        if cls is not None and cls not in classes:
            classes.append(cls)
    if not classes:
        raise InputFormatError("the label set maps nothing onto a class (no line with a "
                               "target)", path=path, field="label_set")
    return LabelSet(name or str(path), tuple(classes), mapping, path)


def _identity(name: str, names: list[str]) -> LabelSet:
    return LabelSet(name, tuple(names), {label_key(n): n for n in names})


def load_label_set(text: str) -> LabelSet:
    """A built-in label set by name, else the TSV file at path ``text``."""
    text = text.strip()
    if not text:
        raise LilmapsError("--label-set needs a name or a file", field="label_set")
    if text in _FILES:
        return read_label_set_tsv(package_file("data", "label_sets", _FILES[text]), name=text)
    if text == "mpcat40":
        return _identity(text, [natural_name(n) for i, n in enumerate(MPCAT40)
                                if i not in MPCAT40_UNLABELLED])
    if text == "nyu40":
        return _identity(text, [NYU40_NAMES[i] for i in sorted(NYU40_NAMES)])
    path = Path(text).expanduser()
    if not path.is_file() and not any(s in text for s in "/\\."):
        raise LilmapsError(f"unknown label set {text!r} (built-in: "
                           f"{', '.join(BUILTIN_LABEL_SETS)}; or a TSV file)",
                           field="label_set")
    return read_label_set_tsv(path.resolve())


def apply_label_set(src: SceneSource, label_set: LabelSet) -> SceneSource:
    """``src`` with its categories mapped onto ``label_set``'s classes: GT labels and every
    frame's semantic image remapped (lazily, as frames stream), categories mapping to
    nothing -> -1. The categories and their classes go into ``extra["label_set_mapping"]``."""
    classes, lut = label_set.map_names(list(src.label_names))
    if not classes:
        raise InputFormatError(f"no category of the source ({', '.join(src.label_names)}) "
                               f"maps to a class of label set {label_set.name!r}",
                               path=src.spec, field="label_set")
    # index K (= the source's -1) stays -1
    table = np.concatenate([lut, np.array([-1], np.int32)])
    k = len(src.label_names)

    def remap(labels: np.ndarray, what: str, frame: int | None = None) -> np.ndarray:
        labels = np.asarray(labels)
        if labels.size and int(labels.max()) >= k:
            raise InputFormatError(f"{what} holds label {int(labels.max())}, out of range for "
                                   f"{k} labels", path=src.spec, frame=frame, field=what)
        return table[np.where(labels < 0, k, labels)]

    frames = src.frames

    def mapped_frames() -> Iterator:
        for i, frame in enumerate(frames()):
            if frame.semantic is not None:
                frame = replace(frame, semantic=remap(frame.semantic, "semantic", i))
            yield frame

    extra = dict(src.extra)
    extra["label_set_mapping"] = {n: (classes[i] if i >= 0 else None)
                                  for n, i in zip(src.label_names, lut.tolist(), strict=True)}
    return replace(src, label_names=classes, gt_labels=remap(src.gt_labels, "gt/labels").astype(np.int32),
                   frames=mapped_frames, extra=extra)


#: the vocabulary of a recording without GT when neither ``--labels``, ``--label-set`` nor
#: a label table names one: OpenScene's 21 classes, which the built-in CLIP tables cover
DEFAULT_RECORDING_VOCABULARY = "matterport21"


def recording_vocabulary(labels: tuple[str, ...] | None, label_set: LabelSet | None,
                         table_labels: list[str] | None = None) -> tuple[list[str], str]:
    """``(label names, label set name)`` of a recording without GT, the first that is
    given of: ``labels`` (``--labels``), ``label_set``'s classes, the labels of the text
    encoder's table (``table:PATH`` / ``clip:NAME``), :data:`DEFAULT_RECORDING_VOCABULARY`'s
    classes. The name is a label set's whose classes the names are, else ""."""
    if labels is not None:
        if label_set is not None:
            raise LilmapsError("--labels and --label-set both name the vocabulary; give one",
                               field="labels")
        names = [natural_name(n.strip()) for n in labels if n.strip()]
        if not names:
            raise LilmapsError("--labels names no label", field="labels")
        keys = [label_key(n) for n in names]
        twice = [n for i, n in enumerate(names) if keys[i] in keys[:i]]
        if twice:  # case, spaces and _ - are ignored, as in queries
            raise LilmapsError(f"--labels names {', '.join(twice)} twice", field="labels")
        return names, ""
    if label_set is not None:
        return list(label_set.classes), label_set.name
    if table_labels:
        names = [natural_name(str(n)) for n in table_labels]
        named = [n for n in ("matterport21", "scannet20")
                 if list(load_label_set(n).classes) == names]
        return names, (named[0] if named else "")
    chosen = load_label_set(DEFAULT_RECORDING_VOCABULARY)
    return list(chosen.classes), chosen.name
