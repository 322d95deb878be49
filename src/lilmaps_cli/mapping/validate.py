"""Checks of a :class:`~lilmaps_cli.config.MappingConfig` before any work starts."""

from __future__ import annotations

from ..config import STORAGE_BYTES, MappingConfig
from ..device import PRECISIONS
from ..errors import LilmapsError
from ..validate.options import check_input_config, check_types, choice, integer, number, seed
from .decoders import DECODERS
from .update import RULES


def validate_config(cfg: MappingConfig) -> None:
    """Raise a one-line :class:`LilmapsError` (exit 2) for an impossible configuration:
    every field of its type and finite, and in its range (options named as on the
    command line)."""
    check_types(cfg)
    number("--tau", cfg.tau, low=0, high=2, low_open=True)
    integer("--decoder-iters", cfg.decoder_iters, low=0)
    integer("--map-iters", cfg.map_iters, low=0)
    integer("--batch-size", cfg.batch_size, low=1)
    number("--lr-features", cfg.lr_features, low=0, low_open=True)
    number("--lr-decoder", cfg.lr_decoder, low=0, low_open=True)
    number("lr_fvectors", cfg.lr_fvectors, low=0, low_open=True)
    number("encoding_std", cfg.encoding_std, low=0, low_open=True)
    choice("--corner-init", cfg.corner_init, ("replay", "zero"))
    choice("--update", cfg.update, RULES)
    choice("--decoder", cfg.decoder.kind, DECODERS.names())
    choice("--precision", cfg.precision, PRECISIONS)
    choice("--storage", cfg.storage, tuple(STORAGE_BYTES))
    integer("--feature-size", cfg.octree.feature_size, low=1)
    integer("--feature-size (simple decoder)", cfg.decoder.simple_feature_size, low=1)
    integer("--f-size", cfg.decoder.f_size, low=1)
    integer("decoder.hidden_size", cfg.decoder.hidden_size, low=1)
    levels = tuple(cfg.octree.levels)
    if not levels:
        raise LilmapsError("--levels needs at least one level")
    for lv in levels:
        integer("--levels", lv, low=0, high=30)
    if any(b <= a for a, b in zip(levels, levels[1:], strict=False)):
        raise LilmapsError("--levels must be strictly increasing (finest last), got "
                           + ",".join(str(v) for v in levels))
    number("--leaf-size", cfg.octree.leaf_size, low=0, low_open=True)
    integer("--frame-step", cfg.frame_step, low=1)
    integer("--max-frames", cfg.max_frames, low=1)
    integer("--checkpoint-every", cfg.checkpoint_every, low=0)
    integer("unique_samples", cfg.unique_samples, low=1)
    integer("--threads", cfg.threads, low=0)
    seed("--seed", cfg.seed)
    if not str(cfg.decoder_init).strip():
        raise LilmapsError("--decoder-init must be adaptive, pretrained or a map file")
    check_input_config(cfg.inputs)
