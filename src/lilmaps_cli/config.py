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


@dataclass
class OctreeConfig:
    """Sparse multi-level octree (Section 3.1). Levels are counted so that ``levels[-1]`` is
    the finest, with voxel edge ``leaf_size``; each coarser level doubles the edge."""

    levels: tuple[int, ...] = (8, 9, 10)
    leaf_size: float = 0.05  # metres, finest level
    feature_size: int = 16  # m, corner feature dimension

    def voxel_sizes(self) -> list[float]:
        finest = max(self.levels)
        return [self.leaf_size * 2.0 ** (finest - lvl) for lvl in self.levels]


@dataclass
class DecoderConfig:
    kind: str = "full"  # a name in lilmaps_cli.mapping.decoders.DECODERS
    f_size: int = 512  # L
    hidden_size: int = 64  # width of FC1 (full) / hidden layers (simple)
    simple_feature_size: int = 96  # m for the simple decoder (paper Table 2)


@dataclass
class InputConfig:
    """How a frame becomes a language point cloud (``lilmaps map --input``)."""

    variant: InputVariant = "gt"
    pixel_stride: int = 2  # back-project every n-th pixel in both directions
    gt_cutoff: float = 0.05  # metres: nearest GT point farther than this -> no feature
    encoder: str = "simulated"  # per-pixel encoder spec for variant "encoder"
    max_depth: float = 10.0  # metres, farther pixels are ignored


@dataclass
class MappingConfig:
    """Every Table 1 parameter and the run options of ``lilmaps map``."""

    octree: OctreeConfig = field(default_factory=OctreeConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    inputs: InputConfig = field(default_factory=InputConfig)
    tau: float = 0.02  # cosine DISTANCE threshold of Algorithm 1
    decoder_iters: int = 100  # N_opt
    map_iters: int = 100  # iterations of eq. (1) per frame
    batch_size: int = 384  # points per mapping iteration (>= 1 frame/s on 2 CPU cores)
    lr_features: float = 3e-2  # corner features (and F vectors) in eq. (1); README "Convergence"
    lr_decoder: float = 1e-3  # decoder, new encodings and new F (Algorithm 1)
    lr_fvectors: float | None = None  # F vectors in eq. (1); None: lr_features
    encoding_std: float = 1.0  # scale of Algorithm 1's random encodings of new features
    corner_init: str = "replay"  # new corners: "replay" (mapping/warmstart.py) | "zero"
    update: UpdateRule = "ema"
    decoder_init: str = "adaptive"  # "adaptive" | "pretrained" | path to a MAP.h5
    unique_samples: int = 4096  # features per frame considered by Unique (sampled)
    device: str = "auto"
    seed: int = 0
    max_frames: int | None = None
    frame_step: int = 1
    checkpoint_every: int = 0  # frames; 0 = only at the end
    threads: int = 0  # torch CPU threads while mapping; 0 = torch's default (all cores)
    # decoder arithmetic while mapping: "auto" (bf16 where the CPU has AMX/AVX512-BF16 or the
    # GPU supports it, else fp32) | "fp32" | "bf16" (autocast); device.resolve_precision
    precision: str = "auto"
    # precision of the stored corner features, F vectors and decoder weights: "fp32" | "fp16"
    # (the map is decoded from what is stored; Algorithm 1's replay memory stays fp32)
    storage: str = "fp32"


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
