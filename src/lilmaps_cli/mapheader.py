"""The header every map file carries (LiLMaps and every baseline): a leaf module, so that
the map implementations and :mod:`lilmaps_cli.maps` can all import it without a cycle.

Every map file is HDF5 with ``attrs["format"] == "lilmaps-map"`` and ``attrs["kind"]``
naming the implementation; each file also carries the dataset's label names and embeddings
and its text-encoder spec (so a map can be queried on its own).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .fileio import create_array, open_h5

MAP_FORMAT = "lilmaps-map"
LILMAPS_KIND = "lilmaps"  # the kind of a LiLMaps map; baselines use their registry names


@dataclass
class MapHeader:
    """What every map file says about where it came from."""

    kind: str  # "lilmaps" | "fusion3d" | "vlmaps2d"
    dataset_source: str
    dataset_path: str
    text_encoder: str
    prompt: str
    label_names: list[str]
    label_embeddings: np.ndarray  # (K, D) float32
    config: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)  # frames, seconds, ...
    dataset_digest: str = ""  # Dataset.content_digest() of the dataset ("": not recorded)


#: the text attributes :data:`HEADER_DIGEST` covers (arrays carry their own checksums)
DIGESTED = ("kind", "dataset_source", "dataset_path", "dataset_digest", "text_encoder",
            "prompt", "config", "stats")
HEADER_DIGEST = "header_sha256"


def header_digest(values: dict[str, str]) -> str:
    """SHA-256 of the header's text attributes (``DIGESTED``), as stored."""
    import hashlib

    return hashlib.sha256(json.dumps([values.get(k, "") for k in DIGESTED]).encode()
                          ).hexdigest()


def write_map_header(f: h5py.File, header: MapHeader) -> None:
    values = {"kind": header.kind, "dataset_source": header.dataset_source,
              "dataset_path": header.dataset_path, "text_encoder": header.text_encoder,
              **({"dataset_digest": header.dataset_digest} if header.dataset_digest else {}),
              "prompt": header.prompt, "config": json.dumps(header.config, sort_keys=True),
              "stats": json.dumps(header.stats, sort_keys=True)}
    f.attrs["format"] = MAP_FORMAT
    for k, v in values.items():
        f.attrs[k] = v
    f.attrs[HEADER_DIGEST] = header_digest(values)
    if "labels" in f:
        del f["labels"]
    create_array(f, "labels/names",
                 data=np.array(header.label_names, dtype=h5py.string_dtype()))
    create_array(f, "labels/embeddings", data=np.asarray(header.label_embeddings, np.float32))


def read_map_header(f: h5py.File, path: str | Path = "", *, validate: bool = True
                    ) -> MapHeader:
    """The header of an open map file. With ``validate`` (the default) the whole file is
    checked first (:func:`lilmaps_cli.validate.validate_map`: header, the kind's arrays and
    every value), so nothing reads a malformed or non-finite map."""
    from .validate import MAP_HEADER, Checked, validate_map

    chk = validate_map(f, path) if validate else Checked(f, path, MAP_HEADER)
    return MapHeader(
        kind=chk.value("kind"),
        dataset_source=chk.value("dataset_source", default=""),
        dataset_path=chk.value("dataset_path", default=""),
        dataset_digest=chk.value("dataset_digest", default=""),
        text_encoder=chk.value("text_encoder", default=""),
        prompt=chk.value("prompt", default="{}"),
        label_names=[str(n) for n in chk.read("labels/names")],
        label_embeddings=chk.read("labels/embeddings").astype(np.float32),
        config=chk.value("config"),
        stats=chk.value("stats", default={}),
    )


def map_kind(path: str | Path) -> str:
    """The ``kind`` of a map file (a known one; its header and layout checked, not its
    values)."""
    from .validate import validate_map

    with open_h5(path, "map") as f:
        return str(validate_map(f, path, values=False).value("kind"))
