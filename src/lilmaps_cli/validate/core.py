"""The machinery of the file validators: declarative specs and a checked HDF5 reader.

A file kind is a :class:`Spec`: the ``format`` attribute it must carry, its attributes
(:class:`Attr`) and its arrays (:class:`Array`). :meth:`Checked.require` checks the cheap
part (presence, dtypes, shapes, attribute types) from metadata alone; shape entries that
are names (``"T"``, ``"K"``, ...) bind sizes across arrays and attributes, so counts that
must agree are checked by writing the same name. Value rules (finite, in range, rigid, ...)
run on the data when it is read through :meth:`Checked.read` (once, by the reader that
needs it; a frame's rules run on that frame) or all at once with
:meth:`Checked.check_values`.

Every failure is an :class:`~lilmaps_cli.errors.InputFormatError` (exit 3) naming the file,
the path inside it and the frame index where there is one. Values taken from the file are
shown through :func:`shown`, so no raw bytes reach the terminal.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from ..errors import InputFormatError

#: a value rule: ``(data, checked) -> None`` when fine, else a one-line problem
ValueRule = Callable[[np.ndarray, "Checked"], "str | None"]
#: an attribute rule: ``(parsed value, checked) -> None | problem``
AttrRule = Callable[[Any, "Checked"], "str | None"]

#: what a size name counts, for messages
DIM_NOUNS = {"T": "frames", "H": "rows", "W": "columns", "K": "labels", "N": "points",
             "D": "feature dimensions", "M": "entries", "h": "cell rows",
             "w": "cell columns"}

DTYPES = ("float", "int", "uint8", "str", "bool")


@dataclass(frozen=True)
class Array:
    """One HDF5 dataset of a file kind.

    ``shape``: ints are fixed sizes, names bind a size shared with other arrays/attributes.
    ``dtype``: ``float`` (any float width), ``int`` (any integer), ``uint8``, ``str``,
    ``bool``. ``frames``: the first axis indexes frames (problems name the frame).
    """

    key: str
    shape: tuple[str | int, ...]
    dtype: str
    optional: bool = False
    rules: tuple[ValueRule, ...] = ()
    frames: bool = False


@dataclass(frozen=True)
class Attr:
    """One HDF5 attribute: ``kind`` is ``str``, ``int``, ``float``, ``bool`` or ``json``
    (a JSON object in a string). ``on``: the array or group holding it ("" = the file).
    ``dim``: the (integer) value binds this size name."""

    name: str
    kind: str
    on: str = ""
    optional: bool = False
    dim: str | None = None
    rules: tuple[AttrRule, ...] = ()

    @property
    def where(self) -> str:
        return f"{self.on}.attrs[{self.name}]" if self.on else f"attrs[{self.name}]"


@dataclass(frozen=True)
class Spec:
    """A file kind: what ``attrs["format"]`` must say, and its attributes and arrays."""

    what: str  # "dataset", "map", ... (messages)
    format: str | None
    attrs: tuple[Attr, ...] = ()
    arrays: tuple[Array, ...] = ()


def shown(value: Any, limit: int = 40) -> str:
    """A value from a file as safe one-line text: bytes are summarised, control and
    non-printable characters escaped, long text cut."""
    if isinstance(value, bytes | bytearray | np.bytes_):
        return f"<{len(value)} bytes>"
    text = value if isinstance(value, str) else str(value)
    return repr(text[:limit] + "..." if len(text) > limit else text)  # repr escapes \x1b etc.


def _dtype_ok(dtype: np.dtype, want: str) -> bool:
    import h5py

    if want == "float":
        return dtype.kind == "f"
    if want == "int":
        return dtype.kind in "iu"
    if want == "uint8":
        return dtype == np.uint8
    if want == "bool":
        return dtype.kind in "biu"
    if want == "str":
        return h5py.check_string_dtype(dtype) is not None or dtype.kind in "SU"
    raise ValueError(f"unknown dtype class {want!r}")


def _dtype_text(dtype: np.dtype) -> str:
    import h5py

    return "strings" if h5py.check_string_dtype(dtype) is not None else str(dtype)


class Checked:
    """An open HDF5 file (or group) checked against one or more specs.

    ``dims`` holds the bound sizes, ``values`` the parsed attributes (key ``attr.where``).
    Use :meth:`read` to get an array's data with its value rules applied.
    """

    def __init__(self, f: Any, path: str | Path, spec: Spec) -> None:
        self.f = f
        self.path = Path(path)
        self.what = spec.what
        self.dims: dict[str, int] = {}
        self._origin: dict[str, str] = {}
        self.values: dict[str, Any] = {}
        self.arrays: dict[str, Array] = {}
        if spec.format is not None:
            fmt = f.attrs.get("format")
            if isinstance(fmt, bytes):
                fmt = fmt.decode("utf-8", "replace")
            if fmt != spec.format:
                self.fail(f"not a lilmaps {spec.what} (format attribute is "
                          f"{shown(fmt) if fmt is not None else 'missing'}, expected "
                          f"{spec.format!r})", field="format")
        self.require(spec.attrs, spec.arrays)

    # -- failing ---------------------------------------------------------------------------
    def fail(self, message: str, *, field: str | None = None, frame: int | None = None
             ) -> NoReturn:
        raise InputFormatError(message, path=self.path, frame=frame, field=field)

    # -- structure -------------------------------------------------------------------------
    def require(self, attrs: Iterable[Attr] = (), arrays: Iterable[Array] = ()) -> None:
        """Check presence, types and shapes (metadata only); bind the named sizes."""
        import h5py

        arrays = tuple(arrays)
        for arr in arrays:
            node = self._node(arr.key)
            if node is None:
                if not arr.optional:
                    self.fail(f"missing {self.what} array", field=arr.key)
                continue
            if not isinstance(node, h5py.Dataset):
                self.fail(f"expected an array, found a {type(node).__name__.lower()}",
                          field=arr.key)
        for attr in attrs:
            self._check_attr(attr)
        for arr in arrays:
            node = self._node(arr.key)
            if node is None:
                continue
            if not _dtype_ok(node.dtype, arr.dtype):
                self.fail(f"expected {arr.dtype} values, got {_dtype_text(node.dtype)}",
                          field=arr.key)
            shape = tuple(int(s) for s in node.shape)
            if len(shape) != len(arr.shape):
                want = ", ".join(str(s) for s in arr.shape)
                self.fail(f"expected a ({want}{',' if len(arr.shape) == 1 else ''}) array, "
                          f"got shape {shape}", field=arr.key)
            for axis, (want_size, size) in enumerate(zip(arr.shape, shape, strict=True)):
                if isinstance(want_size, int):
                    if size != want_size:
                        self.fail(f"axis {axis} has size {size}, expected {want_size} "
                                  f"(shape {shape})", field=arr.key)
                else:
                    self._bind(want_size, size, arr.key, f"shape {shape}")
            self.arrays[arr.key] = arr

    def _node(self, key: str) -> Any:
        try:
            return self.f.get(key)
        except (KeyError, OSError, RuntimeError, ValueError) as e:
            self.fail(f"cannot read ({type(e).__name__}: {e})", field=key)

    def _bind(self, name: str, size: int, where: str, detail: str) -> None:
        if name not in self.dims:
            self.dims[name] = size
            self._origin[name] = where
            return
        if self.dims[name] != size:
            noun = DIM_NOUNS.get(name, f"{name} entries")
            self.fail(f"{size} {noun} ({detail}), but {self._origin[name]} has "
                      f"{self.dims[name]}", field=where)

    def _check_attr(self, attr: Attr) -> None:
        owner = self.f if not attr.on else self._node(attr.on)
        raw = None if owner is None else _get_attr(self, owner, attr)
        if raw is None:
            if not attr.optional:
                self.fail(f"missing attribute {attr.name!r}", field=attr.on or attr.name)
            return
        value = _parse_attr(self, attr, raw)
        for rule in attr.rules:
            problem = rule(value, self)
            if problem:
                self.fail(problem, field=attr.where)
        self.values[attr.where] = value
        if attr.dim is not None:
            self._bind(attr.dim, int(value), attr.where, f"{attr.where} = {value}")

    def value(self, name: str, on: str = "", default: Any = None) -> Any:
        """A parsed attribute (after :meth:`require`)."""
        return self.values.get(f"{on}.attrs[{name}]" if on else f"attrs[{name}]", default)

    # -- values ----------------------------------------------------------------------------
    def has(self, key: str) -> bool:
        return key in self.arrays

    def locate(self, bad: np.ndarray) -> str:
        """'N values, first at row r, column c' of a boolean mask with a True in it (rows
        counted in the whole array while :meth:`check_values` reads it in chunks)."""
        n = int(bad.sum())
        idx = [int(i) for i in np.argwhere(bad)[0]]
        if idx:
            idx[0] += self._offset
        if bad.ndim == 1:
            at = f"index {idx[0]}"
        elif bad.ndim == 2:
            at = f"row {idx[0]}, column {idx[1]}"
        else:
            at = f"index {tuple(idx)}"
        return f"{n} value{'s' if n != 1 else ''}, first at {at}"

    _offset = 0

    def read(self, key: str, index: int | slice | None = None) -> np.ndarray:
        """The array ``key`` (or its row/frame ``index``) with its value rules applied."""
        arr = self.arrays[key]
        node = self.f[key]
        frame = index if isinstance(index, int) and arr.frames else None
        try:
            if arr.dtype == "str":
                text = node.asstr()
                data = np.asarray(text[()] if index is None else text[index], dtype=object)
            else:
                data = read_array(node, self.path, index, frame=frame)
        except UnicodeDecodeError:
            self.fail("text is not UTF-8", field=key)
        except (OSError, RuntimeError, ValueError, TypeError) as e:
            raise read_error(e, self.path, key, frame, node=node) from None
        if isinstance(index, int):
            self._apply(arr, data, frame=frame, whole=False)
        else:
            self._apply(arr, data, start=index.start or 0 if isinstance(index, slice) else 0)
        return data

    def _apply(self, arr: Array, data: np.ndarray, *, frame: int | None = None,
               start: int = 0, whole: bool = True) -> None:
        for rule in arr.rules:
            self._offset = start if whole else 0
            try:
                problem = rule(data, self)
                if problem and arr.frames and whole:
                    self._offset = 0
                    for i in range(data.shape[0]):  # name the first frame breaking the rule
                        p = rule(data[i], self)
                        if p:
                            self.fail(p, field=arr.key, frame=start + i)
            finally:
                self._offset = 0
            if problem:
                self.fail(problem, field=arr.key, frame=frame)

    def check_values(self, keys: Iterable[str] | None = None,
                     chunk_bytes: int = 64 << 20) -> None:
        """Read ``keys`` (default: every array checked so far) in chunks of rows and apply
        their rules (rules look at rows independently)."""
        for key in list(self.arrays if keys is None else keys):
            arr = self.arrays[key]
            if not arr.rules:
                continue
            node = self.f[key]
            row_bytes = max(1, int(np.prod(node.shape[1:], dtype=np.int64))
                            * max(int(node.dtype.itemsize), 1))
            n = int(node.shape[0]) if node.ndim else 0
            step = max(1, chunk_bytes // row_bytes)
            if arr.dtype == "str" or node.ndim == 0 or n <= step:
                self.read(key)
                continue
            for s in range(0, n, step):
                self.read(key, slice(s, s + step))


def read_array(node: Any, path: str | Path, index: Any = None, *, frame: int | None = None
               ) -> np.ndarray:
    """``node[()]`` (or ``node[index]``) of an HDF5 array; a chunk whose checksum fails, a
    corrupt or truncated file is an :class:`InputFormatError` naming the file and the array
    (exit 3), a failing device (EIO) a :class:`~lilmaps_cli.errors.StorageError` (exit 6)."""
    try:
        return np.asarray(node[()] if index is None else node[index])
    except (OSError, RuntimeError, ValueError, TypeError) as e:
        raise read_error(e, path, node.name.lstrip("/"), frame, node=node) from None


def checksum_integrity(f: Any, path: str | Path, chunk_bytes: int = 64 << 20) -> str:
    """Read every array that carries a checksum once, in slices (a mismatch raises, see
    :func:`read_array`), and say what that covers: ``"verified: fletcher32"`` when every
    array that can carry one does, ``"unverified"`` for a file written without checksums
    (before they were added), ``"partly verified: ..."`` in between."""
    import h5py

    from ..fileio import checksummable

    nodes: list[Any] = []
    f.visititems(lambda _, node: nodes.append(node) if isinstance(node, h5py.Dataset)
                 else None)
    can = [n for n in nodes if checksummable(n.shape, n.dtype)]
    summed = [n for n in can if n.fletcher32]
    for node in summed:
        row = max(1, int(np.prod(node.shape[1:], dtype=np.int64)) * node.dtype.itemsize)
        step = max(1, chunk_bytes // row)
        for s in range(0, int(node.shape[0]), step):
            read_array(node, path, slice(s, s + step))
    if not summed:
        return "unverified"
    if len(summed) == len(can):
        return "verified: fletcher32"
    return f"partly verified: fletcher32 on {len(summed)} of {len(can)} arrays"


def is_checksum_error(e: BaseException, node: Any = None) -> bool:
    """The read failed on a chunk whose checksum does not match (HDF5 names the filter only
    in its error stack: on an array with the checksum, a filter failure is that)."""
    text = str(e).lower()
    if "fletcher32" in text or "data error detected" in text:
        return True
    return "filter returned failure" in text and bool(getattr(node, "fletcher32", False))


def read_error(e: BaseException, path: str | Path, key: str, frame: int | None = None, *,
               node: Any = None) -> Exception:
    """The one-line error for a failed read of array ``key`` (see :func:`read_array`)."""
    from ..fileio import storage_errno, storage_error

    if is_checksum_error(e, node):
        return InputFormatError("checksum mismatch: the array's data is corrupt (flipped "
                                "bytes on the disk or in transfer); restore the file or make "
                                "it again", path=path, field=key, frame=frame)
    if storage_errno(e) is not None:
        return storage_error(e, path, writing=False)
    return InputFormatError(f"cannot read the data, the file is corrupt or truncated "
                            f"({type(e).__name__}: {_first_line(e)})", path=path, field=key,
                            frame=frame)


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return shown(text[0], 120)[1:-1] if text else ""


def _get_attr(chk: Checked, owner: Any, attr: Attr) -> Any:
    try:
        return owner.attrs.get(attr.name)
    except (OSError, RuntimeError, ValueError, TypeError) as e:
        chk.fail(f"cannot read attribute {attr.name!r} ({type(e).__name__})",
                 field=attr.on or attr.name)


def _parse_attr(chk: Checked, attr: Attr, raw: Any) -> Any:
    field = attr.where
    if isinstance(raw, np.ndarray) and raw.shape == ():
        raw = raw[()]
    if attr.kind in ("str", "json"):
        if isinstance(raw, bytes | np.bytes_):
            try:
                raw = bytes(raw).decode("utf-8")
            except UnicodeDecodeError:
                chk.fail("attribute is not UTF-8 text", field=field)
        if not isinstance(raw, str):
            chk.fail(f"expected text, got {type(raw).__name__}", field=field)
        if attr.kind == "str":
            return raw
        try:
            value = json.loads(raw)
        except ValueError as e:
            chk.fail(f"attribute is not valid JSON ({e})", field=field)
        if not isinstance(value, dict):
            chk.fail(f"expected a JSON object, got a JSON {type(value).__name__}", field=field)
        return value
    if attr.kind == "int":
        if isinstance(raw, bool | np.bool_) or not isinstance(raw, int | np.integer):
            chk.fail(f"expected an integer, got {shown(raw)}", field=field)
        return int(raw)
    if attr.kind == "bool":
        if not isinstance(raw, bool | np.bool_ | int | np.integer) or int(raw) not in (0, 1):
            chk.fail(f"expected a boolean, got {shown(raw)}", field=field)
        return bool(raw)
    if attr.kind == "float":
        if isinstance(raw, bool | np.bool_) or not isinstance(raw, int | float | np.integer
                                                               | np.floating):
            chk.fail(f"expected a number, got {shown(raw)}", field=field)
        return float(raw)
    raise ValueError(f"unknown attribute kind {attr.kind!r}")
