"""Algorithm 1's decoder track: what one run's Algorithm 1 did, frame by frame, so that runs
differing only in the measurement update share one Algorithm 1 instead of each repeating it.

Algorithm 1 (:mod:`.adaptive`) reads the frame's candidate features, the replay memory and
the decoder, and draws from the run's torch generator. None of that comes from the map
(eq. (1)'s corner features and F vectors), and no other stage draws from the torch
generator before Algorithm 1 has run on a frame. The candidates are drawn with the run's
numpy generator, which otherwise draws only each frame's sample permutation, whose length
is the frame's point count. So LiLMaps*, LiLMaps and LiLMaps^mean of one input (runs whose
settings differ only in ``update``) run the same Algorithm 1, to the bit; for the ENC input
it is most of a frame's time.

A *recording* run (:class:`TrackRecorder`) writes, for every frame with points, the
candidates' digest, the number of new features, the torch generator's state after the step
and, where a step ran, the decoder's weights; at the end, its replay memory (which Algorithm
1 only ever appends to, so the memory after any frame is a prefix of it). A *replaying* run
(:class:`TrackReplay`) draws its own candidates (so its numpy generator stays where an
independent run's is), checks that they are the recorded ones, and takes the decoder, the
memory prefix and the generator state from the track: its map, decoder, memory and
generator states equal those of the same run with Algorithm 1 computed (bit for bit with
the same thread count; ``tests/test_decoder_track.py``).

File (HDF5, written under a temporary name and renamed when the recording run ends)::

    attrs: format "lilmaps-decoder-track", version 1, config (JSON: the recording run's
           MappingConfig less the fields a replaying run may change, TRACK_FREE_FIELDS),
           precision ("fp32" | "bf16", as resolved), dataset_source, embedding_dim
    calls/pos        (C,) int64   frame position in the schedule (one row per frame with points)
    calls/points     (C,) int64   the frame's points
    calls/digest     (C, 32) uint8 SHA-256 of the candidate features (float32 bytes)
    calls/new        (C,) int64   features added (0: no decoder step)
    calls/known      (C,) int64   memory size after the frame
    calls/fcount     (C,) int64   stored F vectors after the frame
    calls/step       (C,) int64   row of decoder/* holding the weights after the step, -1: none
    calls/seconds    (C,) float64 the recording run's Algorithm 1 time
    calls/torch_gen  (C, S) uint8 torch generator state after the step
    decoder/<name>   (n_steps, ...) float32, one per decoder state_dict entry
    memory/features (K, D), memory/encodings (K, m), memory/fvectors (J, L), memory/f_index (K,)
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import torch

from ..config import MappingConfig, to_dict
from ..errors import InputFormatError, LilmapsError
from ..fileio import H5Output, atomic_path, create_array
from ..validate.core import read_array
from .adaptive import AdaptiveMemory
from .mapfile import MapState
from .resume import RUN_FIELDS

TRACK_FORMAT = "lilmaps-decoder-track"
TRACK_VERSION = 1
#: MappingConfig fields a replaying run may set differently from the recording run: the
#: measurement update (Algorithm 1 never reads the map) and how the run is carried out
TRACK_FREE_FIELDS = ("update", *RUN_FIELDS)

#: Algorithm 1 on one frame: ``(state, candidate features, the frame's point count, bf16)
#: -> features added to the memory``
DecoderStage = Callable[[MapState, np.ndarray, int, bool], int]


def track_path(map_path: str | Path) -> Path:
    """Where a cell's map at ``map_path`` keeps its decoder track: ``NAME.track.h5``."""
    p = Path(map_path)
    return p.with_name(f"{p.stem}.track.h5")


def track_config(cfg: MappingConfig) -> dict[str, Any]:
    """The settings a track is valid for: ``cfg`` less :data:`TRACK_FREE_FIELDS`."""
    d = to_dict(cfg)
    for k in TRACK_FREE_FIELDS:
        d.pop(k, None)
    return d


def candidates_digest(cands: np.ndarray) -> np.ndarray:
    """SHA-256 of the candidate features (float32, C order) and their shape, (32,) uint8."""
    a = np.ascontiguousarray(cands, np.float32)
    h = hashlib.sha256(repr(a.shape).encode())
    h.update(a.tobytes())
    return np.frombuffer(h.digest(), np.uint8).copy()


def check_track_options(cfg: MappingConfig, record: object, replay: object,
                        resume: bool) -> None:
    """Refuse decoder-track options that cannot work (:class:`LilmapsError`): recording and
    replaying at once, a track without Algorithm 1 online, recording on a resumed run. The
    ``map`` command calls it before any work, :func:`.mapper.run_mapping` again."""
    if record is None and replay is None:
        return
    if record is not None and replay is not None:
        raise LilmapsError("--record-track and --decoder-track exclude each other: a run "
                           "records Algorithm 1 or replays it, not both")
    if cfg.decoder_init != "adaptive":
        raise LilmapsError("a decoder track needs an adaptive decoder: --record-track / "
                           "--decoder-track need Algorithm 1 online (--decoder-init "
                           f"adaptive), not {cfg.decoder_init!r}")
    if record is not None and resume:
        raise LilmapsError("--record-track records from the first frame: record it in a run "
                           "without --resume")


class TrackRecorder:
    """Runs Algorithm 1 through ``algorithm1`` and records each frame's outcome to
    ``path`` (a context manager: the file appears under its name only when the block ends
    without an error)."""

    def __init__(self, path: str | Path, state: MapState, precision: str,
                 dataset_source: str, algorithm1: DecoderStage) -> None:
        cfg = state.cfg
        self.path = Path(path)
        self._algorithm1 = algorithm1
        self._attrs = {"format": TRACK_FORMAT, "version": TRACK_VERSION,
                       "config": json.dumps(track_config(cfg), sort_keys=True),
                       "precision": precision, "dataset_source": dataset_source,
                       "embedding_dim": int(state.embedding_dim)}
        self._rows: dict[str, list[Any]] = {k: [] for k in (
            "pos", "points", "digest", "new", "known", "fcount", "step", "seconds",
            "torch_gen")}
        self._steps = 0
        self._stack = contextlib.ExitStack()
        self._h5: Any = None
        self._state = state  # its memory is written at the end

    def __enter__(self) -> TrackRecorder:
        tmp = self._stack.enter_context(atomic_path(self.path))
        self._h5 = self._stack.enter_context(H5Output(tmp, self.path))
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> bool | None:
        if exc_type is None and self._h5 is not None:
            self._finish()
        return self._stack.__exit__(exc_type, exc, tb)

    def __call__(self, state: MapState, cands: np.ndarray, points: int, bf16: bool) -> int:
        t0 = time.perf_counter()
        new = self._algorithm1(state, cands, points, bf16)
        seconds = time.perf_counter() - t0
        step = -1
        if new:
            step = self._steps
            self._append_decoder(state.decoder)
        mem = state.memory
        row = self._rows
        row["pos"].append(state.frames_done)
        row["points"].append(int(points))
        row["digest"].append(candidates_digest(cands))
        row["new"].append(int(new))
        row["known"].append(len(mem))
        row["fcount"].append(int(mem.fvectors.shape[0]))
        row["step"].append(step)
        row["seconds"].append(seconds)
        row["torch_gen"].append(state.torch_gen.get_state().numpy().copy())
        return new

    def _append_decoder(self, decoder: torch.nn.Module) -> None:
        for name, t in decoder.state_dict().items():
            a = t.detach().float().cpu().numpy()
            key = f"decoder/{name}"
            if key not in self._h5:
                create_array(self._h5, key, shape=(0, *a.shape), maxshape=(None, *a.shape),
                             dtype=np.float32, chunks=(1, *a.shape))
            ds = self._h5[key]
            ds.resize(self._steps + 1, axis=0)
            ds[self._steps] = a
        self._steps += 1

    def _finish(self) -> None:
        f = self._h5
        for k, v in self._attrs.items():
            f.attrs[k] = v
        rows = self._rows
        gen_size = len(rows["torch_gen"][0]) if rows["torch_gen"] else 0
        arrays = {
            "pos": np.asarray(rows["pos"], np.int64),
            "points": np.asarray(rows["points"], np.int64),
            "digest": np.asarray(rows["digest"], np.uint8).reshape(-1, 32),
            "new": np.asarray(rows["new"], np.int64),
            "known": np.asarray(rows["known"], np.int64),
            "fcount": np.asarray(rows["fcount"], np.int64),
            "step": np.asarray(rows["step"], np.int64),
            "seconds": np.asarray(rows["seconds"], np.float64),
            "torch_gen": np.asarray(rows["torch_gen"], np.uint8).reshape(-1, gen_size),
        }
        for k, v in arrays.items():
            create_array(f, f"calls/{k}", data=v)
        for k in ("features", "encodings", "fvectors", "f_index"):
            create_array(f, f"memory/{k}",
                         data=getattr(self._state.memory, k).detach().cpu().numpy())


class TrackReplay:
    """Algorithm 1 taken from a recorded track (see the module docstring); opened and
    checked against the replaying run (:func:`lilmaps_cli.validate.track.validate_track`)."""

    def __init__(self, path: str | Path, state: MapState, precision: str,
                 dataset_source: str) -> None:
        from ..fileio import open_h5
        from ..validate.track import validate_track

        cfg = state.cfg
        self.path = Path(path)
        self._f = open_h5(self.path, "decoder track")
        try:
            self._calls, self._memory = validate_track(
                self._f, self.path, config=track_config(cfg), precision=precision,
                dataset_source=dataset_source, decoder=state.decoder.state_dict(),
                memory=state.memory, generator_size=int(state.torch_gen.get_state().numel()))
        except BaseException:
            self._f.close()
            raise
        dev = state.device
        self._memory = {k: torch.from_numpy(v).to(dev) for k, v in self._memory.items()}
        self._row = {int(p): i for i, p in enumerate(self._calls["pos"])}
        self.recorded_seconds = 0.0  # the recording run's Algorithm 1 time of the frames replayed

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> TrackReplay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __call__(self, state: MapState, cands: np.ndarray, points: int, bf16: bool) -> int:
        pos = state.frames_done
        row = self._row.get(pos)
        calls = self._calls
        if row is None:
            raise InputFormatError(f"the decoder track has no entry for frame position {pos}: "
                                   "it was recorded on other frames", path=self.path,
                                   field="calls/pos")
        if (int(calls["points"][row]) != points
                or not np.array_equal(calls["digest"][row], candidates_digest(cands))):
            raise InputFormatError(
                f"frame position {pos}: this run's Algorithm 1 input ({points} points) is not "
                f"the recorded one ({int(calls['points'][row])} points): the track was made "
                "from another input or seed", path=self.path, field="calls/digest")
        step = int(calls["step"][row])
        if step >= 0:
            with torch.no_grad():
                for name, t in state.decoder.state_dict().items():
                    stored = read_array(self._f[f"decoder/{name}"], self.path, step)
                    t.copy_(torch.from_numpy(stored))
        k, j = int(calls["known"][row]), int(calls["fcount"][row])
        m = self._memory
        state.memory = AdaptiveMemory(m["features"][:k], m["encodings"][:k], m["fvectors"][:j],
                                      m["f_index"][:k])
        state.torch_gen.set_state(torch.from_numpy(calls["torch_gen"][row].copy()))
        self.recorded_seconds += float(calls["seconds"][row])
        return int(calls["new"][row])
