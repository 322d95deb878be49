"""The LiLMaps map: its in-memory state (:class:`MapState`), its HDF5 file, and the
:class:`LiLMap` view that ``eval`` and ``query`` use (a :class:`~lilmaps_cli.maps.SemanticMap`).

The file holds everything needed to decode, evaluate, query and *resume* mapping; nothing is
pickled (arrays, JSON strings and attributes only)::

    attrs (mapheader.write_map_header): format "lilmaps-map", kind "lilmaps", dataset_source,
          dataset_path, text_encoder, prompt, config (MappingConfig JSON), stats (JSON)
    labels/names, labels/embeddings          the dataset's label set (for query)
    lilmaps      attrs: version, embedding_dim, feature_size, f_size, frames_done,
                 next_frame, decoder_steps, decoder_frozen, elapsed_seconds, decoder_seconds,
                 map_seconds, opt_seconds, map_iterations, last_loss, numpy_rng (JSON
                 bit-generator state), extra (JSON)
    lilmaps/rng_torch                         (S,) uint8 torch.Generator state
    octree/level_<i>  attrs level, voxel_size; voxel_keys (Nv,) int64, corner_keys (Nc,)
                      int64, corner_features (Nc, m) float32     (all in insertion order)
    octree/fine_counts (Nv_fine,) int64       observations of each finest-level voxel
    octree/fvectors   (Nv_coarse, L) float32  one F per coarse voxel (full decoder)
    decoder/<name>    the decoder's state_dict tensors; attrs kind, feature_size,
                      hidden_size, f_size, out_dim
    memory/features (K, D), memory/encodings (K, m), memory/fvectors (J, L),
    memory/f_index (K,) int64                 Algorithm 1's replay memory
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from ..config import STORAGE_BYTES, DecoderConfig, MappingConfig, OctreeConfig, from_dict, to_dict
from ..device import resolve_device
from ..errors import InputFormatError, LilmapsError
from ..fileio import H5Output, atomic_path, create_array, open_h5
from ..keys import pack_keys, unpack_keys
from ..mapheader import LILMAPS_KIND, MapHeader, read_map_header, write_map_header
from ..validate.core import read_array
from .adaptive import AdaptiveMemory
from .decoders import encoding_size, f_size
from .decoders.common import (
    Decoder,
    decoder_arrays,
    load_decoder_arrays,
    make_decoder,
    set_trainable,
)
from .octree import CORNER_OFFSETS, GrowArray, KeyIndex, SparseOctree
from .scratch import Scratch

VERSION = 1
#: rows per decoder call when decoding: the (rows, L) intermediates of 2048 rows stay in
#: the CPU's cache (faster than one call over every row)
DECODE_BLOCK = 2048


@dataclass
class MapState:
    """Everything a LiLMaps run carries from frame to frame."""

    cfg: MappingConfig
    embedding_dim: int
    octree: SparseOctree
    decoder: Decoder
    memory: AdaptiveMemory
    counts: GrowArray  # observations per finest-level voxel
    rng: np.random.Generator
    torch_gen: torch.Generator  # CPU generator for every torch random draw
    decoder_frozen: bool = False
    frames_done: int = 0  # position in the frame schedule
    next_frame: int = 0  # dataset index of the next frame (informational)
    decoder_steps: int = 0
    elapsed_seconds: float = 0.0
    decoder_seconds: float = 0.0
    map_seconds: float = 0.0
    opt_seconds: float = 0.0
    map_iterations: int = 0
    last_loss: float = float("nan")
    extra: dict[str, Any] = field(default_factory=dict)
    # work arrays reused from frame to frame (never saved)
    scratch: Scratch = field(default_factory=Scratch, repr=False, compare=False)

    @property
    def device(self) -> torch.device:
        return self.octree.device

    @classmethod
    def new(cls, cfg: MappingConfig, embedding_dim: int, device: torch.device | str
            ) -> MapState:
        """A fresh, empty map with a freshly initialised decoder (seeded by ``cfg.seed``)."""
        gen = torch.Generator().manual_seed(int(cfg.seed))
        m = encoding_size(cfg.decoder, cfg.octree.feature_size)
        fsz = f_size(cfg.decoder)
        decoder = make_decoder(cfg.decoder, m, embedding_dim, gen).to(device)
        set_trainable(decoder, False)
        return cls(cfg=cfg, embedding_dim=embedding_dim,
                   octree=SparseOctree(cfg.octree, m, fsz, device), decoder=decoder,
                   memory=AdaptiveMemory.empty(embedding_dim, m, fsz, device),
                   counts=GrowArray(), rng=np.random.default_rng(int(cfg.seed)),
                   torch_gen=gen)

    # -- decoding --------------------------------------------------------------------------
    def decode_tensor(self, points: np.ndarray,
                      features: tuple[torch.Tensor, np.ndarray] | None = None
                      ) -> tuple[torch.Tensor, np.ndarray]:
        """Decoded features (N, D) (L2-normalised, zero outside) and the inside mask;
        ``features``: the octree's :meth:`~.octree.SparseOctree.features_cat`, when the
        caller decodes chunk after chunk."""
        tree = self.octree
        vidx = tree.lookup(points)
        inside = vidx[:, tree.coarse] >= 0  # the map's support: see SparseOctree.in_support
        out = torch.zeros((len(points), self.embedding_dim), device=self.device)
        if inside.any():
            pts, vin = points[inside], vidx[inside]
            e = tree.encode(pts, vin, features)
            f = tree.fvectors.data[torch.from_numpy(vin[:, tree.coarse]).to(self.device)] \
                if tree.f_size else None
            dec = torch.empty_like(out[:len(e)])
            for s in range(0, len(e), DECODE_BLOCK):  # the decoder block by block: see below
                sl = slice(s, s + DECODE_BLOCK)
                dec[sl] = self.decoder(e[sl], None if f is None else f[sl])
            dec = torch.nn.functional.normalize(dec, dim=-1, eps=1e-12)
            out[torch.from_numpy(np.flatnonzero(inside)).to(self.device)] = dec
        return out, inside

    def decode(self, points: np.ndarray, batch_size: int = 65536) -> np.ndarray:
        points = _as_points(points)
        step = max(1, min(int(batch_size), 16384))
        out = np.zeros((len(points), self.embedding_dim), np.float32)
        with torch.no_grad():
            table = self.octree.features_cat() if len(points) > step else None
            for s in range(0, len(points), step):
                feats, _ = self.decode_tensor(points[s: s + step], table)
                out[s: s + step] = feats.cpu().numpy()
        return out

    def nbytes(self) -> int:
        """Corner features + F vectors + keys + decoder weights, at the storage precision
        (``cfg.storage``)."""
        value_bytes = STORAGE_BYTES.get(self.cfg.storage, 4)
        n_weights = sum(p.numel() for p in self.decoder.parameters())
        return self.octree.nbytes(value_bytes) + n_weights * value_bytes

    # -- file ------------------------------------------------------------------------------
    def save(self, path: str | Path, header: MapHeader) -> None:
        """Write the whole state to ``path`` atomically (a kill never leaves a half file)."""
        with atomic_path(path) as tmp, H5Output(tmp, path) as f:
            header.config = to_dict(self.cfg)
            write_map_header(f, header)
            g = f.create_group("lilmaps")
            attrs = {
                "version": VERSION, "embedding_dim": self.embedding_dim,
                "feature_size": self.octree.feature_size, "f_size": self.octree.f_size,
                "frames_done": self.frames_done, "next_frame": self.next_frame,
                "decoder_steps": self.decoder_steps, "decoder_frozen": self.decoder_frozen,
                "elapsed_seconds": self.elapsed_seconds,
                "decoder_seconds": self.decoder_seconds, "map_seconds": self.map_seconds,
                "opt_seconds": self.opt_seconds,
                "map_iterations": self.map_iterations, "last_loss": self.last_loss,
                "numpy_rng": json.dumps(self.rng.bit_generator.state),
                "extra": json.dumps(self.extra),
            }
            for k, v in attrs.items():
                g.attrs[k] = v
            create_array(g, "rng_torch", data=self.torch_gen.get_state().numpy())
            tree = self.octree
            stored = np.float16 if self.cfg.storage == "fp16" else np.float32
            og = f.create_group("octree")
            for i, lv in enumerate(tree.levels):
                lg = og.create_group(f"level_{i}")
                lg.attrs["level"] = lv.level
                lg.attrs["voxel_size"] = lv.voxel_size
                create_array(lg, "voxel_keys", data=lv.voxels.keys)
                create_array(lg, "corner_keys", data=lv.corners.keys)
                create_array(lg, "corner_features",
                             data=lv.features.data.cpu().numpy().astype(stored))
            create_array(og, "fine_counts", data=self.counts.data)
            if tree.f_size:
                create_array(og, "fvectors",
                             data=tree.fvectors.data.cpu().numpy().astype(stored))
            dg = f.create_group("decoder")
            dcfg = self.cfg.decoder
            dg.attrs.update({"kind": dcfg.kind, "feature_size": tree.feature_size,
                             "hidden_size": dcfg.hidden_size, "f_size": tree.f_size,
                             "out_dim": self.embedding_dim})
            for k, v in decoder_arrays(self.decoder).items():
                create_array(dg, k, data=v.astype(stored))
            _write_memory(f.create_group("memory"), self.memory)

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str = "cpu"
             ) -> tuple[MapState, MapHeader]:
        path = Path(path)
        f, header = _open_map(path)
        with f:
            try:
                cfg = from_dict(MappingConfig, header.config)
                g = f["lilmaps"]
                dim = int(g.attrs["embedding_dim"])
                state = cls.new(cfg, dim, device)
                _read_octree(f["octree"], state.octree, path)
                state.counts.append(read_array(f["octree/fine_counts"], path).astype(np.int64))
                load_decoder_arrays(state.decoder, _read_decoder(f["decoder"], path))
                state.memory = _read_memory(f["memory"], device, path)
                state.rng.bit_generator.state = json.loads(g.attrs["numpy_rng"])
                state.torch_gen.set_state(torch.from_numpy(
                    read_array(g["rng_torch"], path).astype(np.uint8)))
                state.decoder_frozen = bool(g.attrs["decoder_frozen"])
                for k in ("frames_done", "next_frame", "decoder_steps", "map_iterations"):
                    setattr(state, k, int(g.attrs[k]))
                for k in ("elapsed_seconds", "decoder_seconds", "map_seconds", "opt_seconds",
                          "last_loss"):
                    setattr(state, k, float(g.attrs[k]))
                state.extra = json.loads(g.attrs.get("extra", "{}"))
            except (KeyError, ValueError, TypeError) as e:
                raise InputFormatError(f"corrupt or incompatible LiLMaps map ({e})",
                                       path=path) from e
        if len(state.counts) != len(state.octree.levels[state.octree.fine].voxels):
            raise InputFormatError("fine_counts does not match the finest level", path=path,
                                   field="octree/fine_counts")
        return state, header


def _as_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise LilmapsError(f"points must be (N, 3), got shape {pts.shape}")
    return pts


def _open_map(path: Path) -> tuple[h5py.File, MapHeader]:
    """The open map file and its header, after checking that it is a LiLMaps map and
    validating all of it (:func:`lilmaps_cli.validate.validate_map`)."""
    from ..validate import validate_map

    f = open_h5(path, "map")
    try:
        validate_map(f, path, kind=LILMAPS_KIND)
        header = read_map_header(f, path, validate=False)
    except BaseException:
        f.close()
        raise
    return f, header


def _write_memory(g: h5py.Group, mem: AdaptiveMemory) -> None:
    create_array(g, "features", data=mem.features.cpu().numpy())
    create_array(g, "encodings", data=mem.encodings.cpu().numpy())
    create_array(g, "fvectors", data=mem.fvectors.cpu().numpy())
    create_array(g, "f_index", data=mem.f_index.cpu().numpy())


def _read_memory(g: h5py.Group, device: torch.device | str, path: Path) -> AdaptiveMemory:
    def t(name: str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        data = np.ascontiguousarray(read_array(g[name], path))
        return torch.from_numpy(data).to(device=device, dtype=dtype)

    return AdaptiveMemory(t("features"), t("encodings"), t("fvectors"), t("f_index", torch.int64))


def _read_decoder(g: h5py.Group, path: Path) -> dict[str, np.ndarray]:
    return {k: read_array(g[k], path) for k in g}


def _read_octree(g: h5py.Group, tree: SparseOctree, path: Path) -> None:
    for i, lv in enumerate(tree.levels):
        lg = g[f"level_{i}"]
        if int(lg.attrs["level"]) != lv.level:
            raise InputFormatError("octree levels do not match the config", path=path,
                                   field=f"octree/level_{i}")
        lv.voxels = KeyIndex.from_keys(read_array(lg["voxel_keys"], path))
        lv.corners = KeyIndex.from_keys(read_array(lg["corner_keys"], path))
        feats = read_array(lg["corner_features"], path).astype(np.float32)
        if feats.shape != (len(lv.corners), lv.features.width):
            raise InputFormatError("corner features do not match the corner keys", path=path,
                                   field=f"octree/level_{i}/corner_features")
        lv.features.append(torch.from_numpy(feats))
        vcoords = unpack_keys(lv.voxels.keys)
        crow = lv.corners.lookup(pack_keys(
            (vcoords[:, None, :] + CORNER_OFFSETS[None]).reshape(-1, 3)))
        if np.any(crow < 0):
            raise InputFormatError("a voxel lacks a corner", path=path, field=f"octree/level_{i}")
        lv.voxel_corners.append(crow.reshape(-1, 8))
    if tree.f_size:
        fv = read_array(g["fvectors"], path).astype(np.float32)
        if fv.shape != (len(tree.levels[tree.coarse].voxels), tree.f_size):
            raise InputFormatError("F vectors do not match the coarse voxels", path=path,
                                   field="octree/fvectors")
        tree.fvectors.append(torch.from_numpy(fv))


def load_decoder_from_map(path: str | Path, cfg: MappingConfig, embedding_dim: int,
                          device: torch.device | str) -> tuple[Decoder, AdaptiveMemory]:
    """Decoder and replay memory of another map (``--decoder-init MAP.h5``), checked for
    compatibility with ``cfg`` (decoder kind, D, L, m, hidden size)."""
    path = Path(path)
    f, _ = _open_map(path)
    with f:
        dg = f["decoder"]
        want = {"kind": cfg.decoder.kind,
                "feature_size": encoding_size(cfg.decoder, cfg.octree.feature_size),
                "hidden_size": cfg.decoder.hidden_size,
                "f_size": f_size(cfg.decoder),
                "out_dim": embedding_dim}
        for k, v in want.items():
            have = dg.attrs.get(k)
            have = have.decode() if isinstance(have, bytes) else have
            if (str(have) if k == "kind" else int(have)) != v:
                raise LilmapsError(f"decoder is incompatible: {k} is {have}, this run needs {v}",
                                   path=path, field=f"decoder/{k}")
        dcfg = DecoderConfig(kind=cfg.decoder.kind, f_size=cfg.decoder.f_size,
                             hidden_size=cfg.decoder.hidden_size,
                             simple_feature_size=cfg.decoder.simple_feature_size)
        dec = make_decoder(dcfg, want["feature_size"], embedding_dim,
                           torch.Generator().manual_seed(0))
        load_decoder_arrays(dec, _read_decoder(dg, path))
        memory = _read_memory(f["memory"], device, path)
    dec = dec.to(device)
    set_trainable(dec, False)
    return dec, memory


class LiLMap:
    """A loaded LiLMaps map behind the :class:`~lilmaps_cli.maps.SemanticMap` interface."""

    def __init__(self, state: MapState, header: MapHeader) -> None:
        self.state = state
        self.header = header

    @property
    def embedding_dim(self) -> int:
        return self.state.embedding_dim

    @property
    def octree_config(self) -> OctreeConfig:
        return self.state.cfg.octree

    def decode(self, points: np.ndarray, batch_size: int = 65536) -> np.ndarray:
        """L2-normalised language features (N, D) at ``points``; zero rows outside the
        mapped region. Processes at most ``min(batch_size, 16384)`` points at a time."""
        return self.state.decode(points, batch_size)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the point lies in the map's support, a coarse-level voxel (every
        observation allocates one voxel per level; the implicit map decodes the whole coarse
        voxel, its finer levels adding detail where they were observed)."""
        return self.state.octree.in_support(_as_points(points))

    def observed(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the point's finest-level voxel was observed (``eval --region fine``)."""
        return self.state.octree.inside(_as_points(points))

    def occupied_points(self) -> np.ndarray:
        """(M, 3) float32 centres of the observed finest-level voxels."""
        return self.state.octree.fine_voxel_centres()

    def nbytes(self) -> int:
        return self.state.nbytes()


def load_lilmaps_map(path: str | Path, device: str = "cpu") -> LiLMap:
    """Open a LiLMaps map file (no unpickling: arrays and JSON only)."""
    state, header = MapState.load(path, resolve_device(device))
    return LiLMap(state, header)
