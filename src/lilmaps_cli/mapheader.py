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

from .errors import InputFormatError
from .fileio import open_h5

MAP_FORMAT = "lilmaps-map"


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


def write_map_header(f: h5py.File, header: MapHeader) -> None:
    f.attrs["format"] = MAP_FORMAT
    f.attrs["kind"] = header.kind
    f.attrs["dataset_source"] = header.dataset_source
    f.attrs["dataset_path"] = header.dataset_path
    f.attrs["text_encoder"] = header.text_encoder
    f.attrs["prompt"] = header.prompt
    f.attrs["config"] = json.dumps(header.config, sort_keys=True)
    f.attrs["stats"] = json.dumps(header.stats, sort_keys=True)
    if "labels" in f:
        del f["labels"]
    f.create_dataset("labels/names",
                     data=np.array(header.label_names, dtype=h5py.string_dtype()))
    f.create_dataset("labels/embeddings", data=np.asarray(header.label_embeddings, np.float32))


def read_map_header(f: h5py.File, path: str | Path = "") -> MapHeader:
    if f.attrs.get("format") != MAP_FORMAT:
        raise InputFormatError(
            f"not a lilmaps map (format attribute is {f.attrs.get('format')!r})",
            path=path, field="format")
    try:
        return MapHeader(
            kind=str(f.attrs["kind"]),
            dataset_source=str(f.attrs.get("dataset_source", "")),
            dataset_path=str(f.attrs.get("dataset_path", "")),
            text_encoder=str(f.attrs.get("text_encoder", "")),
            prompt=str(f.attrs.get("prompt", "{}")),
            label_names=[n.decode() if isinstance(n, bytes) else str(n)
                         for n in f["labels/names"][()]],
            label_embeddings=f["labels/embeddings"][()].astype(np.float32),
            config=json.loads(f.attrs.get("config", "{}")),
            stats=json.loads(f.attrs.get("stats", "{}")),
        )
    except KeyError as e:
        raise InputFormatError(f"map file lacks {e}", path=path) from e


def map_kind(path: str | Path) -> str:
    with open_h5(path, "map") as f:
        return read_map_header(f, path).kind
