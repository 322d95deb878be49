"""``lilmaps info [FILE]``: what a prepared dataset or a map file holds; without FILE, the
built-in text encoders (CLIP tables) and label sets."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from ..errors import InputFormatError
from ..validate import shown
from ..validate.core import checksum_integrity
from .common import guarded, out


def file_format(path: Path) -> str:
    """``"lilmaps-dataset"`` or ``"lilmaps-map"``; an :class:`InputFormatError` otherwise."""
    import h5py

    if not path.exists():
        raise InputFormatError("no such file", path=path)
    if path.is_dir():
        raise InputFormatError("is a folder, not a dataset or map file", path=path)
    try:
        with h5py.File(path, "r") as f:
            fmt = f.attrs.get("format")
    except OSError:
        raise InputFormatError("not a lilmaps dataset or map (not an HDF5 file)",
                               path=path) from None
    if fmt not in ("lilmaps-dataset", "lilmaps-map"):
        raise InputFormatError(f"not a lilmaps dataset or map (format attribute is "
                               f"{shown(fmt) if fmt is not None else 'missing'})", path=path,
                               field="format")
    return str(fmt)


def _bounds(points: Any) -> list[list[float]] | None:
    if not len(points):
        return None
    return [[float(v) for v in points.min(axis=0)], [float(v) for v in points.max(axis=0)]]


def describe_dataset(path: Path) -> dict[str, Any]:
    """Source, frames, resolution, labels with GT point counts, encoder, ... of a dataset."""
    import numpy as np

    from ..config import OctreeConfig
    from ..datasets.store import Dataset
    from ..geometry import share_on_voxel_faces
    from ..validate.dataset import face_share_caution

    with Dataset(path) as ds:
        has_gt = ds.has_gt
        points = ds.gt_points if has_gt else np.zeros((0, 3), np.float32)
        labels = ds.gt_labels if has_gt else np.zeros(0, np.int32)
        faces = share_on_voxel_faces(points, OctreeConfig().leaf_size) if has_gt else None
        counts = np.bincount(labels[labels >= 0], minlength=len(ds.label_names))
        k = ds.intrinsics
        return {
            "file": str(path), "type": "dataset", "source": ds.source,
            "frames": ds.n_frames, "width": ds.width, "height": ds.height,
            "hfov_deg": float(np.degrees(2 * np.arctan(ds.width / (2 * k[0, 0])))),
            "has_gt": has_gt,
            "gt_points": int(labels.shape[0]), "gt_unlabelled": int((labels < 0).sum()),
            # reading the points checks them too (finite), as map and eval would
            "gt_bounds": _bounds(points),
            "gt_on_voxel_faces": faces,
            "cautions": [c for c in (face_share_caution(faces, path),) if c] if has_gt else [],
            "labels": {n: int(c) for n, c in zip(ds.label_names, counts, strict=True)},
            "label_set": ds.label_set,
            "text_encoder": ds.text_encoder, "prompt": ds.prompt,
            "embedding_dim": ds.embedding_dim, "has_semantic": ds.has_semantic,
            "has_rgb": ds.has_rgb, "extra": ds.extra, "file_bytes": path.stat().st_size,
            "integrity": checksum_integrity(ds._f, path),
        }


def describe_map(path: Path) -> dict[str, Any]:
    """Kind, config, stats, labels, text encoder and size of a map file."""
    import h5py

    from ..mapheader import read_map_header

    with h5py.File(path, "r") as f:
        h = read_map_header(f, path)
        integrity = checksum_integrity(f, path)
    d: dict[str, Any] = {
        "file": str(path), "type": "map", "kind": h.kind, "dataset_source": h.dataset_source,
        "dataset_path": h.dataset_path, "text_encoder": h.text_encoder, "prompt": h.prompt,
        "labels": len(h.label_names), "label_names": h.label_names,
        "embedding_dim": int(h.label_embeddings.shape[1]) if h.label_embeddings.ndim == 2
        else 0, "config": h.config, "stats": h.stats, "file_bytes": path.stat().st_size,
        "integrity": integrity,
    }
    if "map_bytes" in h.stats:
        d["map_bytes"] = int(h.stats["map_bytes"])
    else:  # ask the map itself (needs its implementation, e.g. torch for LiLMaps)
        from ..errors import LilmapsError
        from ..maps import load_map

        try:
            d["map_bytes"] = int(load_map(path).nbytes())
        except (LilmapsError, ImportError):
            pass
    return d


def _row(t: Any, key: str, value: str) -> None:
    """A key/value row; file-derived text is escaped so rich shows it verbatim."""
    from rich.markup import escape

    t.add_row(key, escape(value))


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


def _print_dataset(d: dict[str, Any]) -> None:
    from rich.markup import escape
    from rich.table import Table

    t = Table(show_header=False, title=escape(f"dataset {d['file']}"), title_justify="left")
    t.add_column(style="bold")
    t.add_column()
    _row(t, "source", d["source"])
    _row(t, "frames", f"{d['frames']} at {d['width']} x {d['height']} "
              f"(hfov {d['hfov_deg']:.1f} deg)")
    if not d["has_gt"]:
        _row(t, "ground truth", "none (an unlabelled recording)")
    else:
        _row(t, "GT points", f"{d['gt_points']} ({d['gt_unlabelled']} unlabelled)")
    if d["gt_bounds"] is not None:
        lo, hi = d["gt_bounds"]
        _row(t, "GT extent", " x ".join(f"{b - a:.2f}" for a, b in zip(lo, hi, strict=True))
             + " m")
    if d["gt_on_voxel_faces"] is not None:
        _row(t, "GT on voxel faces", ", ".join(
            f"{ax} {100 * v:.1f} %" for ax, v in zip("xyz", d["gt_on_voxel_faces"],
                                                      strict=True)))
    _row(t, "labels" if d["has_gt"] else "vocabulary", str(len(d["labels"])))
    _row(t, "label set", d["label_set"] or "none (the source's own categories)")
    _row(t, "text encoder", f"{d['text_encoder']} (dim {d['embedding_dim']}, "
              f"prompt {d['prompt']!r})")
    _row(t, "images", "depth" + (" + semantic" if d["has_semantic"] else "")
              + (" + rgb" if d["has_rgb"] else ""))
    if d["extra"]:
        _row(t, "extra", json.dumps(d["extra"], sort_keys=True))
    if "sem_views" in d:
        from ..evaluation.views import ViewStats, describe

        _row(t, "SEM views", describe(ViewStats(**d["sem_views"]), coverage=True))
    _row(t, "file size", _mb(d["file_bytes"]))
    _row(t, "integrity", d["integrity"])
    out.print(t)
    lt = Table(title="labels" if d["has_gt"] else "vocabulary (no GT)", title_justify="left")
    lt.add_column("#", justify="right")
    lt.add_column("label")
    if d["has_gt"]:
        lt.add_column("GT points", justify="right")
        lt.add_column("%", justify="right")
    total = max(1, sum(d["labels"].values()))
    for i, (name, n) in enumerate(d["labels"].items()):
        lt.add_row(str(i), escape(name), *((str(n), f"{100 * n / total:.1f}") if d["has_gt"]
                                           else ()))
    out.print(lt)
    for caution in d["cautions"]:
        out.print(f"[yellow]caution:[/] {escape(caution)}", highlight=False)


def _print_map(d: dict[str, Any]) -> None:
    from rich.markup import escape
    from rich.table import Table

    t = Table(show_header=False, title=escape(f"map {d['file']}"), title_justify="left")
    t.add_column(style="bold")
    t.add_column()
    _row(t, "kind", d["kind"])
    _row(t, "dataset", f"{d['dataset_source']} ({d['dataset_path']})")
    _row(t, "labels", f"{d['labels']}: " + ", ".join(d["label_names"][:12])
              + (", ..." if d["labels"] > 12 else ""))
    _row(t, "text encoder", f"{d['text_encoder']} (dim {d['embedding_dim']}, "
              f"prompt {d['prompt']!r})")
    if "map_bytes" in d:
        _row(t, "map size", _mb(d["map_bytes"]))
    _row(t, "file size", _mb(d["file_bytes"]))
    _row(t, "integrity", d["integrity"])
    for k, v in sorted(d["stats"].items()):
        _row(t, f"stats.{k}", f"{v:.4g}" if isinstance(v, float) else str(v))
    _row(t, "config", json.dumps(d["config"], sort_keys=True))
    out.print(t)


def describe_builtins() -> dict[str, Any]:
    """The built-in CLIP tables (``--text-encoder clip:NAME``) and label sets."""
    from ..datasets.label_sets import BUILTIN_LABEL_SETS
    from ..encoders.text import BUILTIN_TABLES

    return {
        "text_encoders": {t.spec: {"labels": t.label_set, "model": t.model, "dim": t.dim}
                          for t in BUILTIN_TABLES.values()},
        "label_sets": dict(BUILTIN_LABEL_SETS),
    }


def _print_builtins(d: dict[str, Any]) -> None:
    from rich.table import Table

    t = Table(title="built-in text encoders (prepare --text-encoder)", title_justify="left")
    t.add_column("name", no_wrap=True)
    for col in ("labels", "model", "dim"):
        t.add_column(col)
    t.add_row("minilm", "any", "all-MiniLM-L6-v2 (default)", "384")
    for spec, v in d["text_encoders"].items():
        t.add_row(spec, v["labels"], v["model"], str(v["dim"]))
    out.print(t)
    ls = Table(title="built-in label sets (prepare --label-set; or a TSV FILE)",
               title_justify="left")
    ls.add_column("name")
    ls.add_column("classes")
    for name, what in d["label_sets"].items():
        ls.add_row(name, what)
    out.print(ls)


@guarded
def info_command(
    path: Path | None = typer.Argument(None, help="A prepared dataset or a map file (.h5); "
                                       "without it, the built-in CLIP tables and label sets."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
    views: bool = typer.Option(
        False, "--views", help="A dataset with semantic images: also measure its views per "
        "5 cm voxel and what a vote over them gains over the last view (the headroom of a "
        "measurement update; reads every frame)."),
    pixel_stride: int = typer.Option(2, "--pixel-stride", min=1,
                                     help="[--views] Every n-th pixel, as `map` reads them."),
) -> None:
    """Summarise a prepared dataset (source, frames, resolution, labels with GT point
    counts, label set, text encoder) or a map (kind, config, stats, labels, size); without
    FILE, list the built-in text encoders (CLIP tables) and label sets."""
    if path is None:
        b = describe_builtins()
        if as_json:
            typer.echo(json.dumps(b, indent=2))
        else:
            _print_builtins(b)
        return
    fmt = file_format(path)
    d = describe_dataset(path) if fmt == "lilmaps-dataset" else describe_map(path)
    if views:
        if fmt != "lilmaps-dataset" or not d["has_semantic"]:
            raise InputFormatError("--views needs a dataset with semantic images", path=path)
        from ..evaluation.views import semantic_view_stats
        from .common import progress_task

        with progress_task("SEM views per voxel", unit="frames") as on_progress:
            stats = semantic_view_stats(path, pixel_stride=pixel_stride,
                                        on_progress=on_progress)
        d["sem_views"] = stats.to_dict()
    if as_json:
        typer.echo(json.dumps(d, indent=2, default=str))
    elif fmt == "lilmaps-dataset":
        _print_dataset(d)
    else:
        _print_map(d)
