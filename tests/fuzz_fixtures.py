"""Tiny inputs for the fuzz suite: a 3-frame 16x12 dataset, maps of every kind built from
it in well under a second, HDF5 surgery helpers, and the assertions every case makes."""

from __future__ import annotations

import hashlib
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.geometry import intrinsics_from_hfov, look_at
from lilmaps_cli.vectors import normalize_rows

W, H, D = 16, 12, 8
NAMES = ["floor", "wall", "table"]
N_FRAMES = 3

#: fast settings for `lilmaps map` on the tiny dataset
MAP_ARGS = ["--map-iters", "3", "--decoder-iters", "3", "--batch-size", "32", "--levels",
            "9,10", "--f-size", "8", "--feature-size", "4", "--device", "cpu",
            "--threads", "1"]


def make_dataset(path: Path, *, source: str = "synthetic:fuzz", names: list[str] | None = None,
                 seed: int = 0) -> Path:
    """A room floor seen from above by three cameras: depth 2 m, labels by column."""
    names = names or NAMES
    rng = np.random.default_rng(seed)
    k = intrinsics_from_hfov(W, H, 90.0)
    frames = []
    for i in range(N_FRAMES):
        pose = look_at(np.array([0.1 * i, 0.0, 2.0]), np.array([0.1 * i, 0.0, 0.0]))
        sem = np.zeros((H, W), np.int32)
        sem[:, W // 3:] = 1
        sem[:, 2 * W // 3:] = 2
        rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        frames.append(Frame(i, pose, np.full((H, W), 2.0, np.float32), semantic=sem, rgb=rgb))
    xs, ys = np.meshgrid(np.linspace(-2, 2, 40), np.linspace(-1.5, 1.5, 30))
    pts = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)]).astype(np.float32)
    labels = np.clip(((pts[:, 0] + 2) / 4 * 3).astype(np.int32), 0, 2)
    emb = normalize_rows(rng.normal(size=(len(names), D)))
    header = DatasetHeader(source=source, label_names=names, label_embeddings=emb,
                           gt_points=pts, gt_labels=labels, intrinsics=k, width=W, height=H,
                           text_encoder="table:/nonexistent/table.npz", extra={"fuzz": True})
    write_dataset(path, header, frames)
    return path


def make_lilmaps_map(dataset: Path, out: Path) -> Path:
    from lilmaps_cli.commands.mapcmd import build_config
    from lilmaps_cli.mapping.mapper import run_mapping

    opts = dict(zip([a.lstrip("-").replace("-", "_") for a in MAP_ARGS[::2]], MAP_ARGS[1::2],
                    strict=True))
    typed: dict[str, Any] = {k: (v if k in ("levels", "device") else int(v))
                             for k, v in opts.items()}
    typed["input"] = "sem"
    run_mapping(dataset, out, build_config(typed))
    return out


def make_baseline_map(dataset: Path, out: Path, kind: str) -> Path:
    from lilmaps_cli.baselines.build import build_baseline
    from lilmaps_cli.config import BaselineConfig, InputConfig

    build_baseline(kind, dataset, out, BaselineConfig(inputs=InputConfig("sem", pixel_stride=1)))
    return out


# -- surgery -----------------------------------------------------------------------------------
def edit_h5(src: Path, dst: Path, fn: Callable[[h5py.File], None]) -> Path:
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        fn(f)
    return dst


def replace(key: str, data: Any) -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        attrs = dict(f[key].attrs)
        del f[key]
        ds = f.create_dataset(key, data=data)
        for k, v in attrs.items():
            ds.attrs[k] = v

    return fn


def set_values(key: str, index: Any, value: Any) -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        a = f[key][()]
        a[index] = value
        replace(key, a)(f)

    return fn


def delete(key: str) -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        del f[key]

    return fn


def set_attr(name: str, value: Any, on: str = "") -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        (f[on] if on else f).attrs[name] = value

    return fn


def del_attr(name: str, on: str = "") -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        del (f[on] if on else f).attrs[name]

    return fn


def truncate(src: Path, dst: Path, fraction: float) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def corrupt_bytes(src: Path, dst: Path, start_fraction: float, n: int = 4096) -> Path:
    data = bytearray(src.read_bytes())
    s = int(len(data) * start_fraction)
    rng = np.random.default_rng(7)
    data[s:s + n] = rng.integers(0, 256, min(n, len(data) - s), dtype=np.uint8).tobytes()
    dst.write_bytes(bytes(data))
    return dst


# -- what every case asserts --------------------------------------------------------------------
def snapshot(folder: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``folder``."""
    out = {}
    for root, _, files in os.walk(folder):
        for name in files:
            p = Path(root) / name
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out
