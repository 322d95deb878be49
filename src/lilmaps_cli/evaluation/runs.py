"""One ablation job = one cell: build a map for a cell spec, evaluate it, measure its cost.

A :class:`CellSpec` is a plain, JSON-able description of one map to build (which dataset,
which method, the full config). Its :func:`cell_id` is a stable hash of the spec (including
the dataset's size and modification time), so a rerun recognises finished cells and a
changed dataset or config gives a new id. :func:`run_cell` is the job function the executors
run: it writes ``WORKDIR/cells/<id>.h5`` and returns a :class:`CellResult` (JSON-able).

Peak memory: Linux keeps a per-process high-water mark of the resident set (``VmHWM``) that
can be reset by writing ``5`` to ``/proc/self/clear_refs``. :func:`run_cell` resets it at the
start of the job and reads it at the end, so the number is the job's own peak even in a
worker process that ran other jobs before (process pools and Ray reuse workers). Where the
reset is not available the result falls back to ``resource.getrusage`` (the peak of the
whole worker process so far: an upper bound) and says so in ``rss_method``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
import resource
import sys
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..baselines import BASELINES
from ..errors import InputFormatError, LilmapsError
from ..progress import ProgressCallback
from ..vectors import normalize_rows


def methods() -> tuple[str, ...]:
    """What a cell may build: a LiLMaps map, any registered baseline, a vocabulary decoder,
    a scene's encoder features; or score another method's prediction (``external``)."""
    return ("lilmaps", *BASELINES.names(), "vocab-decoder", "encode", "external")


@dataclass(frozen=True)
class CellSpec:
    """What to build for one cell of the ablation grid.

    ``config`` is ``to_dict(MappingConfig)`` for ``lilmaps`` and ``vocab-decoder`` cells and
    ``to_dict(BaselineConfig)`` for the baselines. ``requires`` maps a role to the id of a
    cell whose map file this cell needs (``{"decoder_init": <vocab-decoder cell id>}``); it
    is resolved to a path inside the work directory when the cell runs, so ids do not depend
    on where the output directory lives. ``{"decoder_track": <cell id>}`` takes Algorithm 1
    from that cell's decoder track (it has ``record_track``; the same settings but for the
    update): the same map as computing it, in a third of an ENC cell's time. ``vocab`` describes the other label vocabulary of a
    ``vocab-decoder`` cell: ``{"name", "labels"}`` (embedded with the scene's text encoder)
    or ``{"name", "path", "sha256"}`` (an ``.npz`` table or a prepared dataset).
    """

    scene: str  # absolute path of the prepared dataset (h5)
    scene_size: int
    scene_mtime_ns: int
    method: str
    config: dict[str, Any]
    requires: dict[str, str] = field(default_factory=dict)
    vocab: dict[str, Any] | None = None
    seed: int = 0  # seeds the input variant of the baselines (LiLMaps: config["seed"])
    evaluate: bool = True  # False: build only (tau-sweep cells that only count features)
    # also write Algorithm 1's decoder track (mapping/track.py) for the cells that require
    # it as "decoder_track": the same input's other measurement updates
    record_track: bool = False
    # the protocol's options of the evaluation ({"exclude": [...], "ignore_label": name});
    # None (the default protocol) leaves it out of the id, so earlier cells keep theirs
    evaluation: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = json.loads(json.dumps(dataclasses.asdict(self), sort_keys=True))
        if d.get("evaluation") is None:
            d.pop("evaluation", None)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CellSpec:
        return cls(scene=str(data["scene"]), scene_size=int(data["scene_size"]),
                   scene_mtime_ns=int(data["scene_mtime_ns"]), method=str(data["method"]),
                   config=dict(data["config"]), requires=dict(data.get("requires") or {}),
                   vocab=data.get("vocab"), seed=int(data.get("seed", 0)),
                   evaluate=bool(data.get("evaluate", True)),
                   record_track=bool(data.get("record_track", False)),
                   evaluation=data.get("evaluation"))


def scene_fingerprint(path: str | Path) -> tuple[str, int, int]:
    """(absolute path, size, mtime_ns) of a dataset file: part of every cell id."""
    p = Path(path).resolve()
    if not p.is_file():
        raise InputFormatError("no such dataset file", path=p)
    st = p.stat()
    return str(p), int(st.st_size), int(st.st_mtime_ns)


def _slug(spec: CellSpec) -> str:
    cfg = spec.config
    variant = cfg.get("inputs", {}).get("variant", "x")
    if spec.method == "lilmaps":
        dec = cfg.get("decoder", {}).get("kind", "full")
        init = str(cfg.get("decoder_init", "adaptive"))
        init = "vocab" if "decoder_init" in spec.requires else (
            init if init in ("adaptive", "pretrained") else "file")
        return f"lilmaps-{variant}-{cfg.get('update')}-{dec}-{init}-tau{cfg.get('tau'):g}"
    if spec.method == "vocab-decoder":
        name = "".join(c if c.isalnum() else "_" for c in str((spec.vocab or {}).get("name")))
        return f"vocab-{name}"
    if spec.method == "encode":
        scheme = str(cfg.get("encoder", "")).partition(":")[0]
        return f"encode-{''.join(c if c.isalnum() else '_' for c in scheme)}"
    if spec.method == "external":
        return f"external-{''.join(c if c.isalnum() else '_' for c in str(cfg.get('name')))}"
    return f"{spec.method}-{variant}"


def cell_id(spec: CellSpec) -> str:
    """Stable id: a readable slug plus 12 hex digits of the SHA-256 of the canonical spec."""
    digest = hashlib.sha256(json.dumps(spec.to_dict(), sort_keys=True).encode()).hexdigest()
    return f"{_slug(spec)}-{digest[:12]}"


@dataclass
class CellResult:
    """What one finished cell reports (plain JSON via :meth:`to_dict`)."""

    cell_id: str
    spec: dict[str, Any]
    map_file: str  # relative to the work directory ("" for an external cell: no map)
    metrics: dict[str, Any] | None  # EvalResult.to_dict(); None for vocab-decoder cells
    summary: dict[str, Any]  # MappingSummary / BaselineSummary fields
    seconds: float  # wall time of building the map
    eval_seconds: float
    frames: int
    fps: float
    peak_rss_mb: float
    rss_method: str  # "vmhwm-reset" | "ru_maxrss-process"
    map_bytes: int  # SemanticMap.nbytes(): the stored representation
    file_bytes: int  # size of the map file on disk
    known_features: int | None
    host: str = ""
    threads: int = 0
    finished_at: str = ""

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), sort_keys=True))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CellResult:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


# -- memory -------------------------------------------------------------------------------

def _reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb(reset_ok: bool) -> tuple[float, str]:
    if reset_ok:
        try:
            with open("/proc/self/status") as fh:
                for line in fh:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1]) / 1024.0, "vmhwm-reset"
        except OSError:
            pass
    ru = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    scale = 1.0 / (1024.0 * 1024.0) if sys.platform == "darwin" else 1.0 / 1024.0
    return ru * scale, "ru_maxrss-process"


# -- jobs ---------------------------------------------------------------------------------

def map_path(workdir: str | Path, cid: str) -> Path:
    return Path(workdir) / "cells" / f"{cid}.h5"


def _summary_dict(summary: Any) -> dict[str, Any]:
    if dataclasses.is_dataclass(summary):
        data = dataclasses.asdict(summary)
    elif isinstance(summary, Mapping):
        data = dict(summary)
    else:
        data = {}
    return json.loads(json.dumps(data, default=str))


def load_vocab(spec: CellSpec) -> tuple[list[str], np.ndarray]:
    """The other vocabulary of a vocab-decoder cell: names and L2-normalised embeddings in
    the scene's text-encoder space."""
    vocab = spec.vocab or {}
    if "path" in vocab:
        path = Path(vocab["path"])
        if path.suffix == ".npz":
            from ..validate.table import read_label_table

            names, emb = read_label_table(path)
        else:
            from ..datasets.store import open_dataset

            with open_dataset(path) as ds:
                names, emb = list(ds.label_names), ds.label_embeddings
    else:
        from ..datasets.store import open_dataset
        from ..encoders.text import make_text_encoder

        with open_dataset(spec.scene) as ds:
            spec_str, prompt = ds.text_encoder, ds.prompt
        names = [str(x) for x in vocab["labels"]]
        emb = make_text_encoder(spec_str, prompt=prompt).encode(names)
    return names, normalize_rows(emb)


def build_vocab_decoder(spec: CellSpec, out_path: Path,
                        on_progress: ProgressCallback | None = None) -> Any:
    """A decoder pretrained (Algorithm 1, all features at once) on another vocabulary: the
    analogue of the paper's OpenScene heads trained on other datasets. It is made by mapping
    a one-frame stand-in dataset whose label set is the other vocabulary and whose frame has
    no valid depth, with ``decoder_init="pretrained"``; the resulting map file carries the
    decoder, and ``decoder_init=<that file>`` loads it (frozen) into a scene's mapping."""
    from ..config import MappingConfig, from_dict
    from ..datasets.store import DatasetHeader, Frame, open_dataset, write_dataset
    from ..mapping.mapper import run_mapping

    names, emb = load_vocab(spec)
    with open_dataset(spec.scene) as ds:
        if emb.shape[1] != ds.embedding_dim:
            raise InputFormatError(
                f"other vocabulary {spec.vocab.get('name')!r} has dimension {emb.shape[1]}, "
                f"the scene's text encoder {ds.embedding_dim}", path=spec.scene,
                field="labels/embeddings")
        header = DatasetHeader(
            source=f"vocabulary:{(spec.vocab or {}).get('name')}", label_names=names,
            label_embeddings=emb, gt_points=np.zeros((0, 3), np.float32),
            gt_labels=np.zeros((0,), np.int32), intrinsics=ds.intrinsics, width=ds.width,
            height=ds.height, text_encoder=ds.text_encoder, prompt=ds.prompt)
        frame = Frame(index=0, pose=np.eye(4), depth=np.zeros((ds.height, ds.width), np.float32),
                      semantic=np.full((ds.height, ds.width), -1, np.int32))
    cfg = from_dict(MappingConfig, spec.config)
    cfg.decoder_init = "pretrained"
    cfg.inputs.variant = "sem"
    cfg.max_frames = 1
    with tempfile.TemporaryDirectory(prefix=".vocab-", dir=out_path.parent) as tmpdir:
        stand_in = Path(tmpdir) / "vocabulary.h5"
        write_dataset(stand_in, header, [frame])
        return run_mapping(stand_in, out_path, cfg, on_progress=on_progress, allow_empty=True)


def encode_cell(spec: CellSpec, out_path: Path,
                on_progress: ProgressCallback | None = None) -> Any:
    """A scene's per-pixel encoder features, computed once for every ENC cell of the grid
    (``config``: ``encoder``, ``frame_step``, ``max_frames``, ``dtype``, ``device``): the
    frames those cells map, in a features file they read with ``features:PATH``."""
    from ..datasets.schedule import frame_schedule
    from ..datasets.store import open_dataset
    from ..encoders.encode import encode_dataset

    cfg = spec.config
    with open_dataset(spec.scene) as ds:
        n_frames = ds.n_frames
    frames = frame_schedule(n_frames, frame_step=int(cfg.get("frame_step", 1)),
                            max_frames=cfg.get("max_frames"))
    return encode_dataset(spec.scene, str(cfg["encoder"]), out_path, seed=spec.seed,
                          device=str(cfg.get("device", "auto")), frames=frames,
                          dtype=str(cfg.get("dtype", "float32")), on_progress=on_progress)


def _features_spec(cell: CellSpec, workdir: str | Path, encoder: str) -> str:
    """``features:PATH`` of the encode cell an ENC cell requires, else ``encoder``."""
    rid = cell.requires.get("features")
    if rid is None:
        return encoder
    dep = map_path(workdir, rid)
    if not dep.exists():
        raise LilmapsError("features file of a required encode cell is missing", path=dep)
    return f"features:{dep}"


def _track_options(cell: CellSpec, workdir: str | Path, out: Path) -> dict[str, Path]:
    """``run_mapping``'s decoder-track options of a LiLMaps cell: record it next to the map,
    or replay the required cell's. A required track that is gone (deleted since its cell
    ran) is computed again instead: Algorithm 1 gives the same decoder either way."""
    from ..mapping.track import track_path

    if cell.record_track:
        return {"record_track": track_path(out)}
    rid = cell.requires.get("decoder_track")
    recorded = None if rid is None else track_path(map_path(workdir, rid))
    return {"replay_track": recorded} if recorded is not None and recorded.is_file() else {}


def _known_features(summary: Any) -> int | None:
    value = getattr(summary, "known_features", None)
    return None if value is None else int(value)


def run_cell(cell: CellSpec, workdir: str | Path, *, on_progress: ProgressCallback | None = None,
             threads: int | None = None) -> CellResult:
    """Build the cell's map under ``workdir/cells/``, evaluate it on its dataset, and measure
    wall time, frames/s, peak RSS and map bytes. ``threads`` sets torch's CPU threads for
    the cell; the caller's setting is restored afterwards (the local executor runs cells in
    the caller's process)."""
    if cell.method not in methods():
        raise LilmapsError(f"unknown cell method {cell.method!r} ({', '.join(methods())})")
    if not threads:
        return _run_cell(cell, workdir, on_progress)
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        return _run_cell(cell, workdir, on_progress)
    finally:
        torch.set_num_threads(before)


def _evaluation_options(cell: CellSpec) -> dict[str, Any]:
    ev = cell.evaluation or {}
    return {"excluded": tuple(ev.get("exclude") or ()), "ignore_label": ev.get("ignore_label")}


def external_cell(cell: CellSpec, workdir: str | Path) -> CellResult:
    """Score another method's prediction (``config``: ``name``, ``prediction``, ``points``,
    ``label_names``, ``max_distance``, ``frame``) like a map cell: its metrics, per-point
    results for the common support, its evaluation time; no map is built."""
    import torch

    from .common_support import points_path, save_points
    from .external import evaluate_external

    cid = cell_id(cell)
    cfg = cell.config
    t0 = time.perf_counter()
    evaluated = evaluate_external(
        cfg["prediction"], cell.scene, points=cfg.get("points"),
        label_names=cfg.get("label_names"), max_distance=float(cfg["max_distance"]),
        frame=str(cfg.get("frame", "source")), keep_points=True, **_evaluation_options(cell))
    if evaluated.points is not None:
        save_points(points_path(workdir, cid), evaluated.points)
    seconds = time.perf_counter() - t0
    size = int(Path(cfg["prediction"]).stat().st_size)
    return CellResult(
        cell_id=cid, spec=cell.to_dict(), map_file="", metrics=evaluated.to_dict(),
        summary={"prediction": cfg["prediction"]}, seconds=0.0, eval_seconds=seconds,
        frames=0, fps=0.0, peak_rss_mb=0.0, rss_method="", map_bytes=size, file_bytes=size,
        known_features=None, host=platform.node(), threads=int(torch.get_num_threads()),
        finished_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"))


def _run_cell(cell: CellSpec, workdir: str | Path, on_progress: ProgressCallback | None
              ) -> CellResult:
    from ..config import BaselineConfig, MappingConfig, from_dict

    if cell.method == "external":
        Path(workdir, "cells").mkdir(parents=True, exist_ok=True)
        return external_cell(cell, workdir)
    cid = cell_id(cell)
    out = map_path(workdir, cid)
    out.parent.mkdir(parents=True, exist_ok=True)
    reset_ok = _reset_peak_rss()
    t0 = time.perf_counter()
    if cell.method == "lilmaps":
        from ..mapping.mapper import run_mapping

        cfg = from_dict(MappingConfig, cell.config)
        if "decoder_init" in cell.requires:
            dep = map_path(workdir, cell.requires["decoder_init"])
            if not dep.exists():
                raise LilmapsError("decoder map of a required cell is missing", path=dep)
            cfg.decoder_init = str(dep)
        cfg.inputs.encoder = _features_spec(cell, workdir, cfg.inputs.encoder)
        summary = run_mapping(cell.scene, out, cfg, on_progress=on_progress,
                              **_track_options(cell, workdir, out))
    elif cell.method == "vocab-decoder":
        summary = build_vocab_decoder(cell, out, on_progress=on_progress)
    elif cell.method == "encode":
        summary = encode_cell(cell, out, on_progress=on_progress)
    else:
        from ..baselines.build import build_baseline

        bcfg = from_dict(BaselineConfig, cell.config)
        bcfg.inputs.encoder = _features_spec(cell, workdir, bcfg.inputs.encoder)
        summary = build_baseline(cell.method, cell.scene, out, bcfg,
                                 on_progress=on_progress, seed=cell.seed)
    seconds = time.perf_counter() - t0
    metrics: dict[str, Any] | None = None
    t1 = time.perf_counter()
    if cell.method == "encode":
        map_bytes = int(out.stat().st_size)  # the features file
    else:
        from ..maps import load_map

        semantic_map = load_map(out)
        map_bytes = int(semantic_map.nbytes())
        if cell.method != "vocab-decoder" and cell.evaluate:
            from .metrics import evaluate_map

            evaluated = evaluate_map(semantic_map, cell.scene, keep_points=True,
                                     **_evaluation_options(cell))
            metrics = evaluated.to_dict()
            if metrics.get("protocol") is not None:  # the seed this map was built with
                metrics["protocol"]["seeds"] = [int(cell.config.get("seed", cell.seed))]
            if evaluated.points is not None:
                from .common_support import points_path, save_points

                save_points(points_path(workdir, cid), evaluated.points)
        del semantic_map
    eval_seconds = time.perf_counter() - t1
    peak, how = _peak_rss_mb(reset_ok)
    frames = int(getattr(summary, "frames", 0) or 0)
    import torch

    return CellResult(
        cell_id=cid, spec=cell.to_dict(), map_file=str(out.relative_to(workdir)),
        metrics=metrics, summary=_summary_dict(summary), seconds=seconds,
        eval_seconds=eval_seconds, frames=frames,
        fps=frames / seconds if seconds > 0 else 0.0, peak_rss_mb=peak, rss_method=how,
        map_bytes=map_bytes, file_bytes=int(out.stat().st_size),
        known_features=_known_features(summary), host=platform.node(),
        threads=int(torch.get_num_threads()),
        finished_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"))


def run_cell_job(payload: Mapping[str, Any], on_progress: ProgressCallback | None = None
                 ) -> dict[str, Any]:
    """The executors' job function: ``payload = {"cell": spec dict, "workdir": str,
    "threads": int | None}`` -> ``CellResult.to_dict()``. Plain data in and out, so it
    travels through process pools and Ray unchanged."""
    cell = CellSpec.from_dict(payload["cell"])
    result = run_cell(cell, payload["workdir"], on_progress=on_progress,
                      threads=payload.get("threads"))
    return result.to_dict()
