"""The paper's ablation as a grid of independent cells (:func:`build_grid`).

Per scene the grid holds (``build_grid``):

- **map quality** (Table 1): LiLMaps with update ``none`` (LiLMaps*), ``ema`` (LiLMaps) and
  ``mean`` (LiLMaps^mean) on the GT, SEM and ENC inputs, and the explicit baselines
  Fusion3D and VLMaps2D on the same three inputs (VLMaps' own setting is ENC, its LSeg
  features; GT and SEM are kept because they cost little and separate what the 2D
  projection loses from what the input loses).
- **decoders** (Table 2): the simple decoder (corner features only) on GT input, trained
  adaptively, pretrained on the scene's labels, and pretrained on each other vocabulary
  (the analogue of OpenScene's heads trained on other datasets; a ``vocab-decoder`` cell
  builds that decoder first and the mapping cell loads it frozen).
- **tau sweep** (the feature-count figure): LiLMaps (ema) on GT and ENC for every tau.
- **one Algorithm 1 per input**: the map-quality cells of one input differ only in the
  measurement update, which Algorithm 1 never reads (:mod:`lilmaps_cli.mapping.track`):
  the first update's cell records its decoder track, the others require it
  (``decoder_track``) and replay it, giving the maps they would compute.
- **encoder features**: one ``encode`` cell per scene runs the per-pixel encoder once over
  the frames the ENC cells map and stores its features (float32, so every ENC cell gives
  exactly the map it gave when it ran the encoder itself); every ENC cell (LiLMaps,
  baselines, tau sweep) reads them (``features:PATH``) instead of encoding again.
- **cost**: every cell's wall time, frames/s, peak memory and map bytes.
- **external predictions** (``externals``, ``eval --ablation --external``): another
  method's prediction of a scene, scored as an ``external`` cell (input ``EXT``) and shown
  as a row of the quality table (:mod:`.external`).
- **seeds**: all of the above once per seed of ``GridOptions.seeds`` (``RowRef.seed``); the
  seed is in each cell's spec, so seed 0's ids are those of a one-seed grid. The explicit
  baselines on GT and SEM input draw nothing at random: one cell (the first seed's) fills
  every seed's row.

Cells that coincide (LiLMaps_GT is also the tau sweep's GT cell at the default tau) have the
same id and run once. Results live in ``OUTDIR/cells/<id>.json`` next to the map file; a
rerun skips every cell whose JSON is there, so an interrupted ablation resumes.
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..baselines import BASELINES
from ..config import BaselineConfig, MappingConfig, to_dict
from ..encoders.per_pixel import encoder_revision, features_file
from ..encoders.text import is_table_spec
from ..errors import InputFormatError, LilmapsError
from ..validate.dataset import voxel_face_caution
from .method_labels import (
    INPUT_NAMES,
    UPDATE_MARKS,
    baseline_label,
    decoder_label,
    lilmaps_label,
)
from .protocol import DEFAULT_MAX_DISTANCE
from .runs import CellSpec, cell_id, scene_fingerprint

#: built-in label vocabularies for the "decoder pretrained on another vocabulary" rows,
#: embedded with the scene's own text encoder (the datasets OpenScene's heads were trained on)
BUILTIN_VOCABULARIES: dict[str, tuple[str, ...]] = {
    "scannet20": ("wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door",
                  "window", "bookshelf", "picture", "counter", "desk", "curtain",
                  "refrigerator", "shower curtain", "toilet", "sink", "bathtub",
                  "other furniture"),
    "nuscenes16": ("barrier", "bicycle", "bus", "car", "construction vehicle", "motorcycle",
                   "pedestrian", "traffic cone", "trailer", "truck", "driveable surface",
                   "other flat", "sidewalk", "terrain", "manmade", "vegetation"),
    "matterport21": ("wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door",
                     "window", "bookshelf", "picture", "counter", "desk", "curtain",
                     "refrigerator", "shower curtain", "toilet", "sink", "bathtub", "other",
                     "ceiling"),
}

DEFAULT_TAUS = (0.005, 0.01, 0.02, 0.05, 0.1)

#: cells whose output other cells read: a vocabulary decoder, a scene's encoder features
PREREQUISITES = ("vocab-decoder", "encode")


def run_rank(spec: CellSpec) -> int:
    """Where a cell goes in the hand-out order, by what it costs (as the demo's
    cells cost): 0 a prerequisite (seconds; other cells wait for it); 1 a LiLMaps
    cell on encoder features that runs Algorithm 1 (it replays hundreds of known features
    every step: about twice any other cell); 2 any other LiLMaps cell that optimises the
    map (also an ENC cell that replays another's decoder track); 3 the rest (the explicit
    baselines and the tau sweep's counting cells: seconds)."""
    if spec.method in PREREQUISITES:
        return 0
    cfg = spec.config
    if spec.method != "lilmaps" or not cfg.get("map_iters", 1):
        return 3
    variant = (cfg.get("inputs") or {}).get("variant")
    replays = "decoder_track" in spec.requires
    return 1 if variant == "encoder" and cfg.get("decoder_iters", 1) and not replays else 2


@dataclass
class GridOptions:
    """What the ablation runs. ``None`` iteration/frame counts keep ``base``'s values."""

    taus: tuple[float, ...] = DEFAULT_TAUS
    max_frames: int | None = None
    map_iters: int | None = None
    decoder_iters: int | None = None
    device: str = "auto"
    # every cell runs once per seed (its cell id holds the seed; seed 0's ids are those of
    # a one-seed run); cells whose result cannot depend on it run once, with the first
    seeds: tuple[int, ...] = (0,)
    encoder: str | None = None  # per-pixel encoder spec of the ENC input (None: base's)
    inputs: tuple[str, ...] = ("gt", "sem", "encoder")
    updates: tuple[str, ...] = ("none", "ema", "mean")
    baselines: tuple[str, ...] = field(default_factory=BASELINES.names)  # every registered
    sweep_inputs: tuple[str, ...] = ("gt", "encoder")
    # Tau-sweep cells off the default tau only count the stored features: no mapping or
    # decoder iterations and no evaluation. The count is exactly the same as with full
    # iterations: Algorithm 1's Unique and Unknown compare input features with the stored
    # ones, never with decoder outputs, and the random draws that pick the candidates do
    # not depend on the iteration counts.
    sweep_counts_only: bool = False
    # what counts as LiLMaps' inside in the common-support columns: "support" (its coarse
    # voxels) or "fine" (its observed finest voxels); the report's choice, cell ids keep
    region: str = "support"
    storage: str | None = None  # "fp32" | "fp16" for every map (None: the bases' own)
    decoders: bool = True
    other_vocabularies: tuple[str, ...] = ("scannet20", "nuscenes16")  # names or file paths
    # other methods' predictions: {"scene" (file stem), "name", "prediction", "points"}
    externals: tuple[dict[str, Any], ...] = ()
    external_max_distance: float = DEFAULT_MAX_DISTANCE  # metres
    external_frame: str = "source"  # the externals' points: "source" | "dataset" frame
    exclude: tuple[str, ...] = ()  # classes out of the class means (protocol.py)
    ignore_label: str | None = None  # a label (name or index) whose GT points are dropped
    base: MappingConfig = field(default_factory=MappingConfig)
    baseline_base: BaselineConfig = field(default_factory=BaselineConfig)

    @classmethod
    def quick(cls, **overrides: Any) -> GridOptions:
        """A smoke run: few frames, few iterations, three taus."""
        opts = cls(taus=(0.01, 0.02, 0.05), max_frames=20, map_iters=20, decoder_iters=30,
                   sweep_counts_only=True)
        return replace(opts, **overrides)

    def mapping_config(self, variant: str, update: str, tau: float | None = None, *,
                       decoder: str = "full", decoder_init: str = "adaptive",
                       sweep: bool = False, seed: int | None = None) -> MappingConfig:
        cfg = copy.deepcopy(self.base)
        cfg.inputs.variant = variant  # type: ignore[assignment]
        if self.encoder is not None:
            cfg.inputs.encoder = self.encoder
        cfg.update = update  # type: ignore[assignment]
        cfg.tau = float(cfg.tau if tau is None else tau)
        cfg.decoder.kind = decoder  # type: ignore[assignment]
        cfg.decoder_init = decoder_init
        cfg.device = self.device
        cfg.seed = int(self.seeds[0] if seed is None else seed)
        if self.max_frames is not None:
            cfg.max_frames = int(self.max_frames)
        if self.map_iters is not None:
            cfg.map_iters = int(self.map_iters)
        if self.decoder_iters is not None:
            cfg.decoder_iters = int(self.decoder_iters)
        if self.storage is not None:
            cfg.storage = self.storage
        if sweep and self.sweep_counts_only:
            cfg.map_iters = 0
            cfg.decoder_iters = 0
        return cfg

    def baseline_config(self, variant: str) -> BaselineConfig:
        cfg = copy.deepcopy(self.baseline_base)
        cfg.inputs = copy.deepcopy(self.base.inputs)
        cfg.inputs.variant = variant  # type: ignore[assignment]
        if self.encoder is not None:
            cfg.inputs.encoder = self.encoder
        if self.max_frames is not None:
            cfg.max_frames = int(self.max_frames)
        cfg.frame_step = self.base.frame_step
        if self.storage is not None:
            cfg.storage = self.storage
        return cfg

    @property
    def seed(self) -> int:
        """The first seed: the one of the cells that do not depend on it."""
        return int(self.seeds[0])

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k not in ("base", "baseline_base")}
        d = json.loads(json.dumps(d))
        d["base"] = to_dict(self.base)
        d["baseline_base"] = to_dict(self.baseline_base)
        return d


@dataclass(frozen=True)
class RowRef:
    """One row of one table, pointing at the cell that fills it."""

    table: str  # "quality" | "decoders" | "tau" | "pretrain" (a vocabulary decoder)
    scene: str  # scene name (file stem, made unique)
    label: str  # plain text, e.g. "LiLMaps*_GT"
    latex: str  # the same in LaTeX, e.g. "LiLMaps*$_\\textrm{GT}$"
    cell_id: str
    method: str  # "LiLMaps" | "Fusion3D" | "VLMaps2D"
    input: str  # "GT" | "SEM" | "ENC"
    update: str = ""
    tau: float | None = None
    decoder: str = ""  # "full" | "simple"
    decoder_init: str = ""  # "adaptive" | "pretrained" | vocabulary name
    seed: int = 0  # the run's seed (a cell that does not depend on it fills every seed's row)


@dataclass
class Grid:
    scenes: dict[str, str]  # name -> absolute dataset path
    cells: dict[str, CellSpec]  # id -> spec (prerequisites first)
    rows: list[RowRef]
    notes: list[str] = field(default_factory=list)
    n_classes: dict[str, int] = field(default_factory=dict)  # scene -> GT classes present
    seeds: tuple[int, ...] = (0,)

    def schedule(self) -> list[str]:
        """Cell ids in the order to hand them out (:func:`run_rank`, the grid's order within
        a rank): the prerequisites first, since other cells wait for them, then the longest
        cells, so that the short ones fill the workers' gaps at the end."""
        return sorted(self.cells, key=lambda cid: run_rank(self.cells[cid]))

    def rows_of(self, table: str) -> list[RowRef]:
        return [r for r in self.rows if r.table == table]


def _scene_names(paths: Sequence[str]) -> list[str]:
    names: list[str] = []
    for p in paths:
        stem = Path(p).stem
        name, k = stem, 2
        while name in names:
            name, k = f"{stem}_{k}", k + 1
        names.append(name)
    return names


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _vocab_specs(entries: Sequence[str], text_encoder: str, notes: list[str], scene: str
                 ) -> list[dict[str, Any]]:
    """The other vocabularies usable with a scene's text encoder (notes say what is not)."""
    out: list[dict[str, Any]] = []
    for entry in entries:
        if entry in BUILTIN_VOCABULARIES:
            if is_table_spec(text_encoder):
                notes.append(
                    f"{scene}: decoder pretrained on {entry} skipped: the scene's text encoder "
                    f"is a label table ({text_encoder}); give the other vocabulary's table "
                    "with --other-labels PATH.npz (or a prepared SCENE.h5)")
                continue
            out.append({"name": entry, "labels": list(BUILTIN_VOCABULARIES[entry])})
            continue
        path = Path(entry).expanduser().resolve()
        if not path.is_file():
            raise InputFormatError(
                f"--other-labels: neither a built-in vocabulary "
                f"({', '.join(BUILTIN_VOCABULARIES)}) nor an existing .npz / .h5 file",
                path=entry)
        if path.suffix not in (".npz", ".h5", ".hdf5"):
            raise InputFormatError("--other-labels takes a label table (.npz with 'labels' "
                                   "and 'embeddings') or a prepared dataset (.h5)", path=path)
        if path.suffix == ".npz":  # checked now, before any cell runs
            from ..validate.table import read_label_table

            read_label_table(path)
        else:
            from ..datasets.store import open_dataset

            open_dataset(path).close()
        out.append({"name": path.stem, "path": str(path), "sha256": _file_sha256(path)})
    return out


def _latex_text(text: str) -> str:
    return "".join("\\" + c if c in "&%$#_{}" else c for c in text)


def _external_cells(opts: GridOptions, scene: str, scene_path: str, names: list[str],
                    dim: int) -> list[tuple[str, dict[str, Any]]]:
    """(name, config) of each external prediction of ``scene``, its files checked now (a
    bad file fails before any cell runs)."""
    from ..validate.external import read_prediction

    out = []
    for e in opts.externals:
        if e.get("scene") != scene:
            continue
        pred = Path(e["prediction"])
        points = e.get("points")
        read_prediction(pred, points=points, n_labels=len(names), dim=dim)
        cfg = {"name": str(e["name"]), "prediction": str(pred), "points": points,
               "label_names": None, "max_distance": float(opts.external_max_distance),
               "frame": str(opts.external_frame)}
        for key, path in (("prediction", pred), ("points", points)):
            if path is not None:  # a changed file gives a new cell id, as a scene does
                _, size, mtime = scene_fingerprint(path)
                cfg[f"{key}_size"], cfg[f"{key}_mtime_ns"] = size, mtime
        out.append((str(e["name"]), cfg))
    return out


def _evaluation(opts: GridOptions, names: list[str], path: str) -> dict[str, Any] | None:
    """The cells' protocol options on a scene (None: the default protocol)."""
    from .metrics import check_excluded
    from .protocol import resolve_label

    if not opts.exclude and opts.ignore_label is None:
        return None
    ev: dict[str, Any] = {"exclude": check_excluded(names, opts.exclude, Path(path))}
    if opts.ignore_label is not None:
        ev["ignore_label"] = resolve_label(names, str(opts.ignore_label), "--ignore-label")
    return ev


def build_grid(scenes: Sequence[str | Path], opts: GridOptions) -> Grid:
    """Every cell and table row of the ablation on ``scenes`` (prepared dataset files)."""
    import numpy as np

    from ..datasets.store import open_dataset

    if not scenes:
        raise LilmapsError("the ablation needs at least one prepared scene (SCENE.h5)")
    for v in (*opts.inputs, *opts.sweep_inputs):
        if v not in INPUT_NAMES:
            raise LilmapsError(f"unknown input variant {v!r} (gt, sem, encoder)")
    for u in opts.updates:
        if u not in UPDATE_MARKS:
            raise LilmapsError(f"unknown update rule {u!r} ({', '.join(UPDATE_MARKS)})")
    fingerprints = [scene_fingerprint(p) for p in scenes]
    names = _scene_names([f[0] for f in fingerprints])
    if not opts.seeds or len(set(opts.seeds)) != len(opts.seeds) or min(opts.seeds) < 0:
        raise LilmapsError(f"seeds must be distinct non-negative integers, got {opts.seeds}")
    grid = Grid(scenes={}, cells={}, rows=[], seeds=tuple(int(s) for s in opts.seeds))

    def add(spec: CellSpec) -> str:
        cid = cell_id(spec)
        grid.cells.setdefault(cid, spec)
        return cid

    for name, (path, size, mtime) in zip(names, fingerprints, strict=True):
        grid.scenes[name] = path
        with open_dataset(path) as ds:
            ds.require_gt("eval --ablation")
            has_sem = ds.has_semantic
            text_encoder = ds.text_encoder
            grid.n_classes[name] = int(np.unique(ds.gt_labels[ds.gt_labels >= 0]).size)
            caution = voxel_face_caution(ds.gt_points, path)
            label_names, dim = list(ds.label_names), ds.embedding_dim
        if caution is not None:
            grid.notes.append(caution)
        evaluation = _evaluation(opts, label_names, path)
        externals = _external_cells(opts, name, path, label_names, dim)  # files checked once
        for seed in grid.seeds:
            _add_scene_seed(grid, opts, add, name, (path, size, mtime), seed, has_sem=has_sem,
                            text_encoder=text_encoder, evaluation=evaluation,
                            externals=externals)
    unknown = sorted({str(e.get("scene")) for e in opts.externals} - set(grid.scenes))
    if unknown:
        raise LilmapsError(f"external predictions for no given scene: {', '.join(unknown)} "
                           f"(scenes: {', '.join(grid.scenes)})")
    # prerequisites first
    order = sorted(grid.cells, key=lambda c: grid.cells[c].method not in PREREQUISITES)
    grid.cells = {c: grid.cells[c] for c in order}
    return grid


def _add_scene_seed(grid: Grid, opts: GridOptions, add: Callable[[CellSpec], str], name: str,
                    fingerprint: tuple[str, int, int], seed: int, *, has_sem: bool,
                    text_encoder: str, evaluation: dict[str, Any] | None,
                    externals: Sequence[tuple[str, dict[str, Any]]]) -> None:
    """Every cell and row of one scene at one seed (``add`` registers a cell, returns its
    id; a cell already there, the same spec, is shared). ``evaluation``: the protocol's
    options of every evaluated cell; ``externals``: (name, config) of the scene's external
    predictions."""
    path, size, mtime = fingerprint

    def spec(method: str, cfg: Any, requires: dict[str, str] | None = None,
             vocab: dict[str, Any] | None = None, *, evaluate: bool = True,
             record_track: bool = False, cell_seed: int = seed) -> CellSpec:
        return CellSpec(scene=path, scene_size=size, scene_mtime_ns=mtime, method=method,
                        config=cfg if isinstance(cfg, dict) else to_dict(cfg),
                        requires=dict(requires or {}), vocab=vocab,
                        seed=int(cell_seed), evaluate=evaluate,
                        record_track=record_track,
                        evaluation=evaluation if evaluate and method != "vocab-decoder"
                        and method != "encode" else None)

    def usable(variant: str) -> bool:
        if variant == "sem" and not has_sem:
            note = f"{name}: SEM rows skipped: the dataset has no semantic images"
            if note not in grid.notes:
                grid.notes.append(note)
            return False
        return True

    enc_requires: dict[str, str] | None = None

    def needs(variant: str) -> dict[str, str]:
        """What a cell of this input requires: ENC cells read the scene's encoder
        features, computed once by an ``encode`` cell (none with ``features:PATH``)."""
        nonlocal enc_requires
        if variant != "encoder":
            return {}
        if enc_requires is None:
            enc = opts.encoder if opts.encoder is not None else opts.base.inputs.encoder
            enc_requires = {}
            if features_file(enc) is None:  # the encoder computes its features
                ecfg = {"encoder": enc.strip(), "frame_step": int(opts.base.frame_step),
                        "max_frames": opts.max_frames if opts.max_frames is not None
                        else opts.base.max_frames, "dtype": "float32",
                        "device": opts.device}
                revision = encoder_revision(enc)
                if revision > 1:  # revision 1 leaves the ids of earlier runs as they were
                    ecfg["encoder_revision"] = revision
                eid = add(spec("encode", ecfg, evaluate=False))
                enc_requires = {"features": eid}
                label = f"encoder features [{enc.strip().partition(':')[0]}]"
                grid.rows.append(RowRef("encoder", name, label, label, eid, "encoder", "",
                                        seed=seed))
        return dict(enc_requires)

    # Table 1: map quality. The updates of one input share one Algorithm 1 (it never
    # reads the map, mapping/track.py): the first records its decoder track, the
    # others replay it
    quality: dict[tuple[str, str], str] = {}
    for variant in opts.inputs:
        if not usable(variant):
            continue
        leader: str | None = None
        for update in opts.updates:
            requires = needs(variant)
            if leader is not None:
                requires["decoder_track"] = leader
            cfg = opts.mapping_config(variant, update, seed=seed)
            cid = add(spec("lilmaps", cfg, requires,
                           record_track=leader is None and len(opts.updates) > 1))
            leader = leader or cid
            quality[variant, update] = cid
            text, latex = lilmaps_label(update, variant)
            grid.rows.append(RowRef("quality", name, text, latex, cid, "LiLMaps",
                                    INPUT_NAMES[variant], update=update,
                                    tau=opts.base.tau, decoder="full",
                                    decoder_init="adaptive", seed=seed))
        for kind in opts.baselines:
            # on GT and SEM input a baseline draws nothing at random: one run serves
            # every seed (ENC: the seeded encoder features)
            cell_seed = seed if variant == "encoder" else grid.seeds[0]
            cid = add(spec(kind, opts.baseline_config(variant), needs(variant),
                           cell_seed=cell_seed))
            text, latex = baseline_label(kind, variant)
            grid.rows.append(RowRef("quality", name, text, latex, cid,
                                    text.split("_")[0], INPUT_NAMES[variant], seed=seed))

    # other methods' predictions: rows of Table 1, scored where their points are; a fixed
    # file draws nothing at random, so one cell fills every seed's row
    for ename, ecfg in externals:
        cid = add(spec("external", ecfg, cell_seed=0))
        grid.rows.append(RowRef("quality", name, ename, _latex_text(ename), cid,
                                "external", "EXT", seed=seed))

    # Table 2: decoders (simple decoder, GT input, ema update)
    if opts.decoders:
        inits: list[tuple[str, dict[str, str]]] = [("adaptive", {}), ("pretrained", {})]
        for vocab in _vocab_specs(opts.other_vocabularies, text_encoder, grid.notes, name):
            vcfg = opts.mapping_config("gt", "ema", decoder="simple",
                                       decoder_init="pretrained", seed=seed)
            vid = add(spec("vocab-decoder", vcfg, vocab=vocab))
            inits.append((vocab["name"], {"decoder_init": vid}))
            grid.rows.append(RowRef(
                "pretrain", name, f"decoder pretraining [{vocab['name']}]",
                f"decoder pretraining [{vocab['name']}]", vid, "LiLMaps", "GT",
                decoder="simple", decoder_init=vocab["name"], seed=seed))
        for init, requires in inits:
            cfg = opts.mapping_config("gt", "ema", decoder="simple",
                                      decoder_init="adaptive" if requires else init,
                                      seed=seed)
            cid = add(spec("lilmaps", cfg, requires))
            text, latex = decoder_label(init)
            grid.rows.append(RowRef("decoders", name, text, latex, cid, "LiLMaps", "GT",
                                    update="ema", tau=cfg.tau, decoder="simple",
                                    decoder_init=init, seed=seed))

    # the tau sweep
    for variant in opts.sweep_inputs:
        if not usable(variant):
            continue
        for tau in opts.taus:
            sweep = abs(float(tau) - opts.base.tau) > 1e-12
            cfg = opts.mapping_config(variant, "ema", tau, sweep=sweep, seed=seed)
            cid = None if sweep else quality.get((variant, "ema"))  # the same cell
            if cid is None:
                cid = add(spec("lilmaps", cfg, needs(variant),
                               evaluate=not (sweep and opts.sweep_counts_only)))
            grid.rows.append(RowRef("tau", name, f"tau={tau:g}_{INPUT_NAMES[variant]}",
                                    f"$\\tau={tau:g}$, {INPUT_NAMES[variant]}", cid,
                                    "LiLMaps", INPUT_NAMES[variant], update="ema",
                                    tau=float(tau), decoder="full",
                                    decoder_init="adaptive", seed=seed))
