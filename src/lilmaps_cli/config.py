"""Typed configuration with the paper's Table 1 defaults, and TOML/JSON round-trips.

The mapping configuration is stored in every map file (as JSON) so that a map can be
decoded, evaluated and resumed with exactly the settings that built it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import tomllib

InputVariant = Literal["gt", "sem", "encoder"]
UpdateRule = Literal["ema", "ema-printed", "mean", "none"]
#: storage precisions of map files (``--storage``), and the bytes per stored value
STORAGE_BYTES = {"fp32": 4, "fp16": 2}


def documented(default: Any, help: str) -> Any:
    """A config field with its one description: ``lilmaps map --help`` and the docs read it
    (:func:`config_help`), so a default or a meaning is written in one place."""
    return field(default=default, metadata={"help": help})


@dataclass
class OctreeConfig:
    """Sparse multi-level octree (Section 3.1). Levels are counted so that ``levels[-1]`` is
    the finest, with voxel edge ``leaf_size``; each coarser level doubles the edge."""

    levels: tuple[int, ...] = documented((8, 9, 10), "Octree levels, finest last")
    leaf_size: float = documented(0.05, "Finest voxel edge in metres")
    feature_size: int = documented(16, "Corner feature size m")

    def voxel_sizes(self) -> list[float]:
        finest = max(self.levels)
        return [self.leaf_size * 2.0 ** (finest - lvl) for lvl in self.levels]


@dataclass
class DecoderConfig:
    kind: str = documented("full", "The language decoder (mapping/decoders)")
    f_size: int = documented(512, "F vector size L")
    hidden_size: int = documented(64, "Width of FC1 (full) or of the hidden layers (simple)")
    simple_feature_size: int = documented(96, "with the simple decoder (paper Table 2)")


@dataclass
class InputConfig:
    """How a frame becomes a language point cloud (``lilmaps map --input``)."""

    variant: InputVariant = documented("gt", "Input features: gt (the label of the nearest GT "
                                       "point), sem (the semantic image) or encoder (a "
                                       "per-pixel encoder)")
    pixel_stride: int = documented(2, "Back-project every n-th pixel in both directions")
    gt_cutoff: float = documented(0.05, "--input gt: a nearest GT point farther than this "
                                  "(metres) gives no feature")
    encoder: str = documented("simulated", "Per-pixel encoder of --input encoder")
    max_depth: float = documented(10.0, "Farther pixels (metres) are ignored")


@dataclass
class MappingConfig:
    """Every Table 1 parameter and the run options of ``lilmaps map``."""

    octree: OctreeConfig = field(default_factory=OctreeConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    inputs: InputConfig = field(default_factory=InputConfig)
    tau: float = documented(0.02, "Cosine-distance threshold of Algorithm 1's Unique and "
                            "Unknown")
    decoder_iters: int = documented(100, "N_opt, Algorithm 1's iterations per step")
    map_iters: int = documented(100, "Eq. (1) iterations per frame")
    batch_size: int = documented(384, "Points per eq. (1) iteration")
    lr_features: float = documented(3e-2, "Adam learning rate of the corner features (and F "
                                    "vectors) in eq. (1)")
    lr_decoder: float = documented(1e-3, "Adam learning rate of Algorithm 1 (decoder, new "
                                   "encodings, new F vectors)")
    lr_fvectors: float | None = documented(None, "F vectors' learning rate in eq. (1); unset: "
                                           "lr_features")
    encoding_std: float = documented(1.0, "Scale of Algorithm 1's random encodings of new "
                                     "features")
    corner_init: str = documented("replay", "replay | zero: new corners start at the replay "
                                  "encoding of the nearest known feature (mapping/warmstart.py), "
                                  "or at 0")
    update: UpdateRule = documented("ema", "Measurement update: ema | ema-printed | mean | none")
    decoder_init: str = documented("adaptive", "adaptive | pretrained | MAP.h5 (a frozen "
                                   "decoder from another map)")
    unique_samples: int = documented(4096, "Features per frame that Unique considers "
                                     "(sampled)")
    device: str = documented("auto", "auto | cpu | cuda")
    seed: int = documented(0, "Random seed")
    max_frames: int | None = documented(None, "Map at most this many frames (unset: all)")
    frame_step: int = documented(1, "Use every n-th frame")
    checkpoint_every: int = documented(0, "Checkpoint every N frames into MAP.h5.partial; 0: "
                                       "none")
    threads: int = documented(0, "Torch CPU threads while mapping; 0: torch's default (all "
                              "cores); 1 per job when jobs share the CPUs")
    precision: str = documented("auto", "auto | fp32 | bf16: the decoder's arithmetic while "
                                "mapping; auto is bf16 on CPUs with AMX/AVX512-BF16 and on "
                                "bf16 GPUs, else fp32 (an Algorithm 1 step of fewer than 64 "
                                "features stays fp32)")
    storage: str = documented("fp32", "fp32 | fp16: precision of the stored corner features, "
                              "F vectors and decoder weights (the map is decoded from what "
                              "is stored; Algorithm 1's replay memory stays fp32)")


def _default_text(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value)
    return str(value)


def config_help(*paths: str, cls: type = MappingConfig) -> str:
    """The description and default of a config field by dotted path (``"octree.levels"``),
    as option help: ``"Octree levels, finest last (default 8,9,10)."``. Further paths add
    ``"; <their help>: <their default>"`` (one option setting one of several fields)."""
    parts = []
    for i, path in enumerate(paths):
        obj: Any = cls()
        *parents, name = path.split(".")
        for parent in parents:
            obj = getattr(obj, parent)
        meta = {f.name: f for f in dataclasses.fields(obj)}[name].metadata
        default = _default_text(getattr(obj, name))
        if default is None:
            parts.append(meta["help"])
        elif i == 0:
            parts.append(f"{meta['help']} (default {default})")
        else:
            parts.append(f"{meta['help']}: {default}")
    return "; ".join(parts) + "."


@dataclass
class BaselineConfig:
    """Explicit baselines (VLMaps 2D grid, 3D voxel fusion)."""

    cell_size: float = 0.05
    inputs: InputConfig = field(default_factory=InputConfig)
    # VLMaps keeps points below the ceiling: drop points higher than this above the floor
    max_height: float | None = None
    max_frames: int | None = None
    frame_step: int = 1
    storage: str = "fp32"  # precision of the stored cell features: "fp32" | "fp16"


T = TypeVar("T")


def to_dict(cfg: Any) -> dict[str, Any]:
    """Dataclass -> plain JSON-compatible dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def differing_settings(a: dict[str, Any], b: dict[str, Any]
                       ) -> list[tuple[str, Any, Any]]:
    """``(dotted key, value in a, value in b)`` of every setting that differs between two
    :func:`to_dict` configs (nested dicts flattened; a missing key is None), sorted."""
    fa, fb = _flatten(a), _flatten(b)
    return [(k, fa.get(k), fb.get(k)) for k in sorted(set(fa) | set(fb))
            if fa.get(k) != fb.get(k)]


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Plain dict -> dataclass, recursing into nested dataclass fields; unknown keys are an
    error so that a typo in a TOML file does not pass silently."""
    import typing

    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name not in data:
            continue
        value = data[f.name]
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = from_dict(hint, value)  # type: ignore[arg-type]
        elif f.name == "levels":
            value = tuple(int(v) for v in value)
        kwargs[f.name] = value
    return cls(**kwargs)


def to_json(cfg: Any) -> str:
    return json.dumps(to_dict(cfg), sort_keys=True)


def load_toml(cls: type[T], path: str | Path) -> T:
    with open(path, "rb") as fh:
        return from_dict(cls, tomllib.load(fh))


@dataclass
class PrepareOptions:
    """Options of ``lilmaps prepare`` shared by every source."""

    seed: int = 0
    frames: int | None = None  # None: the source's own count (synthetic default 300)
    width: int = 640
    height: int = 480
    hfov_deg: float = 90.0
    text_encoder: str = "minilm"
    prompt: str = "{}"
    density: float = 2500.0  # GT points per m^2 (one per 2 cm x 2 cm)
    sem_noise: float = 0.1  # synthetic only: fraction of edge/discontinuity pixels mislabelled
    # synthetic only: base probability that a visible segment carries a wrong label in a
    # view (grows with distance, at the image border and for small segments; semnoise.py)
    sem_segment_noise: float = 0.3
    render: bool = False  # scannet without frames: render a trajectory from the mesh
    with_rgb: bool = True
    # "all": GT from the whole mesh; "observed": only GT points some frame sees (scanned
    # datasets hold only observed surfaces; also crops a multi-floor house to the visited floor)
    gt_region: str = "all"
    # metres: with "observed", how closely a point's depth must agree with the surface a
    # frame's depth shows at it (datasets/observed.py; 0.01 for rendered depth, 0.03-0.05
    # for sensor depth)
    gt_tol: float = 0.01
    # None: the source's own categories; else a built-in label set (matterport21, scannet20,
    # mpcat40, nyu40) or a TSV file that maps them (datasets/label_sets.py)
    label_set: str | None = None
    # the vocabulary of a recording without GT (``--labels a,b,c``); None: the label set's
    # classes, or matterport21's (datasets/label_sets.recording_vocabulary)
    labels: tuple[str, ...] | None = None
    # fx, fy, cx, cy of the frames (``--intrinsics``); None: square pixels at ``hfov_deg``
    intrinsics: tuple[float, float, float, float] | None = None
    # metres added to every pose and GT point (``--world-offset``): a scene whose floor or
    # walls lie on voxel faces (a CAD floor at z = 0) moved off the grid (source.moved_world)
    world_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # the source's own typed options (datasets/source_options.py, e.g. VlmapsOptions);
    # None: that source's defaults
    source: Any = None

    def source_options(self, cls: type[T]) -> T:
        """``self.source`` as the options dataclass ``cls`` of the reader asking (its
        defaults when unset)."""
        if self.source is None:
            return cls()
        if not isinstance(self.source, cls):
            raise TypeError(f"source options are {type(self.source).__name__}, this source "
                            f"takes {cls.__name__}")
        return self.source
