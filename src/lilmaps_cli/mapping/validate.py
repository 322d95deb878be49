"""Checks of a :class:`~lilmaps_cli.config.MappingConfig` before any work starts."""

from __future__ import annotations

from ..config import MappingConfig
from ..errors import LilmapsError
from .decoders import DECODERS
from .update import RULES


def validate_config(cfg: MappingConfig) -> None:
    """Raise a one-line :class:`LilmapsError` for an impossible configuration."""
    checks = [
        (cfg.tau >= 0, f"tau must be >= 0, got {cfg.tau}"),
        (cfg.decoder_iters >= 0, f"decoder iterations must be >= 0, got {cfg.decoder_iters}"),
        (cfg.map_iters >= 0, f"map iterations must be >= 0, got {cfg.map_iters}"),
        (cfg.batch_size >= 1, f"batch size must be >= 1, got {cfg.batch_size}"),
        (cfg.lr_features > 0 and cfg.lr_decoder > 0
         and (cfg.lr_fvectors is None or cfg.lr_fvectors > 0), "learning rates must be > 0"),
        (cfg.encoding_std > 0, f"encoding_std must be > 0, got {cfg.encoding_std}"),
        (cfg.corner_init in ("zero", "replay"),
         f"corner_init must be zero or replay, got {cfg.corner_init!r}"),
        (cfg.update in RULES, f"unknown update rule {cfg.update!r} ({', '.join(RULES)})"),
        (cfg.decoder.kind in DECODERS,
         f"unknown decoder {cfg.decoder.kind!r} ({DECODERS.choices()})"),
        (cfg.octree.feature_size >= 1 and cfg.decoder.simple_feature_size >= 1,
         "feature sizes must be >= 1"),
        (cfg.decoder.f_size >= 1 and cfg.decoder.hidden_size >= 1,
         "F size and hidden size must be >= 1"),
        (len(cfg.octree.levels) >= 1 and len(set(cfg.octree.levels)) == len(cfg.octree.levels),
         f"octree levels must be distinct, got {cfg.octree.levels}"),
        (cfg.octree.leaf_size > 0, f"leaf size must be > 0, got {cfg.octree.leaf_size}"),
        (cfg.frame_step >= 1, f"frame step must be >= 1, got {cfg.frame_step}"),
        (cfg.max_frames is None or cfg.max_frames >= 0, "max frames must be >= 0"),
        (cfg.checkpoint_every >= 0, "checkpoint-every must be >= 0"),
        (cfg.unique_samples >= 1, "unique_samples must be >= 1"),
        (cfg.threads >= 0, f"threads must be >= 0, got {cfg.threads}"),
        (cfg.precision in ("fp32", "bf16"), f"precision must be fp32 or bf16, got "
                                             f"{cfg.precision!r}"),
    ]
    for ok, msg in checks:
        if not ok:
            raise LilmapsError(msg)
