"""A planted room for the viewer tests: a fusion3d map of cells (floor, two walls, a table)
in which some floor cells hold the wall's feature (known errors), some GT cells lie
outside the map (known uncovered points), and a dataset with the same cells as its GT and
a few cameras around the room; and ``lilmaps view`` run as a subprocess."""

from __future__ import annotations

import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from lilmaps_cli.baselines.common import SparseGridMap
from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.geometry import intrinsics_from_hfov, look_at
from lilmaps_cli.keys import pack_keys
from lilmaps_cli.mapheader import MapHeader

CELL = 0.1
NAMES = ["floor", "wall", "table"]
D = 8
N_CAMERAS = 5
W, H = 16, 12


def embeddings() -> np.ndarray:
    """Three orthogonal label embeddings: cosines between classes are 0, so a query for a
    label name scores its own points 1 and every other 0."""
    return np.eye(len(NAMES), D, dtype=np.float32)


def room_cells() -> tuple[np.ndarray, np.ndarray]:
    """``(coords (M, 3) int, labels (M,))``: a 30 x 20 floor, walls along its far sides
    x index 29 and y index 19 (8 cells high), a 6 x 4 table top at height 5."""
    floor = [(i, j, 0) for i in range(30) for j in range(20)]
    wall = ([(29, j, k) for j in range(20) for k in range(1, 9)]
            + [(i, 19, k) for i in range(29) for k in range(1, 9)])
    table = [(i, j, 5) for i in range(12, 18) for j in range(8, 12)]
    coords = np.array(floor + wall + table, dtype=np.int64)
    labels = np.r_[np.zeros(len(floor)), np.ones(len(wall)), np.full(len(table), 2)]
    return coords, labels.astype(np.int64)


def wrong_floor(coords: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(M,) bool: the floor cells the map holds as wall (a 5 x 5 patch: planted errors)."""
    return (labels == 0) & (coords[:, 0] >= 20) & (coords[:, 0] < 25) & (coords[:, 1] >= 12) \
        & (coords[:, 1] < 17)


def unmapped(coords: np.ndarray) -> np.ndarray:
    """(M,) bool: the GT cells missing from the map (the floor's last row, y index 19)."""
    return (coords[:, 2] == 0) & (coords[:, 1] == 19)


def make_map(path: Path) -> Path:
    coords, labels = room_cells()
    held = labels.copy()
    held[wrong_floor(coords, labels)] = 1
    keep = ~unmapped(coords)
    keys = pack_keys(coords[keep])
    order = np.argsort(keys)
    feats = embeddings()[held[keep]][order]
    header = MapHeader(kind="fusion3d", dataset_source="test:room", dataset_path="",
                       text_encoder="table:/nonexistent/labels.npz", prompt="{}",
                       label_names=list(NAMES), label_embeddings=embeddings())
    SparseGridMap(header, CELL, 3, keys[order], np.ones(len(order), np.int64),
                  feats.astype(np.float32)).save(path)
    return path


def camera_poses() -> np.ndarray:
    """(N_CAMERAS, 4, 4) cameras on an arc above the room, looking at the table."""
    target = np.array([1.5, 1.0, 0.3])
    poses = []
    for a in np.linspace(-0.6, 0.6, N_CAMERAS):
        eye = target + np.array([1.8 * np.sin(a), -1.8 * np.cos(a), 1.2])
        poses.append(look_at(eye, target))
    return np.stack(poses)


def make_dataset(path: Path) -> Path:
    coords, labels = room_cells()
    pts = ((coords + 0.5) * CELL).astype(np.float32)
    header = DatasetHeader(source="test:room", label_names=list(NAMES),
                           label_embeddings=embeddings(), gt_points=pts,
                           gt_labels=labels.astype(np.int32),
                           intrinsics=intrinsics_from_hfov(W, H, 90.0), width=W, height=H,
                           text_encoder="table:/nonexistent/labels.npz")
    frames = [Frame(i, p, np.full((H, W), 2.0, np.float32)) for i, p in enumerate(camera_poses())]
    write_dataset(path, header, frames)
    return path


class ViewerProcess:
    """``lilmaps view`` in a subprocess; its stderr lines in a queue. Its Ctrl-C is
    restored to the default (a test run in a background job would pass it on ignored)."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "lilmaps_cli", "view", *args], stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.put(line)

    def url(self, timeout: float = 90.0) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=0.5)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            self.seen.append(line)
            m = re.search(r" at (http://127\.0\.0\.1:\d+) \(Ctrl-C to stop\)", line)
            if m:
                return m.group(1)
        raise AssertionError(f"lilmaps view printed no URL: {''.join(self.seen)!r}")

    def interrupt(self) -> tuple[int, str]:
        self.proc.send_signal(signal.SIGINT)
        try:
            rc = self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError("lilmaps view did not stop on Ctrl-C") from None
        time.sleep(0.2)
        while not self.lines.empty():
            self.seen.append(self.lines.get())
        return rc, "".join(self.seen)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
