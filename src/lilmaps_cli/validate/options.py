"""Option checks, run before any work: each failure is one :class:`LilmapsError` line
(exit 2) naming the option, the allowed range and the value given.

- :func:`number` / :func:`integer`: finite, within a range (open or closed ends);
- :func:`check_types`: every field of a config dataclass (from the command line or a TOML
  file) has its annotated type (an int where an int belongs, a finite float, ...);
- :func:`check_input_config`, :func:`check_baseline_config`,
  :func:`check_prepare_options`: the ranges of those configs' fields.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any

from ..errors import LilmapsError


def _range_text(low: float | None, high: float | None, low_open: bool, high_open: bool
                ) -> str:
    if low is not None and high is not None:
        return f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if low is not None:
        return f"{'>' if low_open else '>='} {low:g}"
    if high is not None:
        return f"{'<' if high_open else '<='} {high:g}"
    return "a finite number"


def number(name: str, value: Any, *, low: float | None = None, high: float | None = None,
           low_open: bool = False, high_open: bool = False) -> None:
    """``value`` (None: not given, fine) is a finite number in the range."""
    if value is None:
        return
    want = _range_text(low, high, low_open, high_open)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise LilmapsError(f"{name} must be a number {want}, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise LilmapsError(f"{name} must be a finite number {want}, got {value}")
    if ((low is not None and (v < low or (low_open and v == low)))
            or (high is not None and (v > high or (high_open and v == high)))):
        raise LilmapsError(f"{name} must be {want}, got {value:g}")


def integer(name: str, value: Any, *, low: int | None = None, high: int | None = None
            ) -> None:
    """``value`` (None: not given) is an integer in ``[low, high]``."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise LilmapsError(f"{name} must be an integer, got {value!r}")
    number(name, value, low=low, high=high)


def choice(name: str, value: Any, choices: typing.Iterable[str]) -> None:
    choices = tuple(choices)
    if value is not None and value not in choices:
        raise LilmapsError(f"{name} must be one of {', '.join(choices)}, got {value!r}")


#: the largest seed every generator accepts (numpy: any, torch: < 2**64)
MAX_SEED = 2**63 - 1


def seed(name: str, value: Any) -> None:
    integer(name, value, low=0)
    if value is not None and value > MAX_SEED:
        raise LilmapsError(f"{name} must be below 2**63, got {value}")


# -- types of config dataclasses ----------------------------------------------------------------
def _type_ok(value: Any, hint: Any) -> bool:
    origin = typing.get_origin(hint)
    if hint is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if origin is typing.Literal:
        return value in typing.get_args(hint)
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:  # finiteness and range: number(), which names the option
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, tuple | list):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_type_ok(v, args[0]) for v in value)
        return len(args) == len(value) and all(_type_ok(v, a) for v, a in zip(value, args,
                                                                                strict=True))
    if origin in (dict, list):
        return isinstance(value, origin)
    if dataclasses.is_dataclass(hint):
        return isinstance(value, hint)
    return True  # anything else is the field's own business


def _hint_text(hint: Any) -> str:
    if typing.get_origin(hint) is typing.Literal:
        return "one of " + ", ".join(map(str, typing.get_args(hint)))
    names = {int: "an integer", float: "a number", str: "text", bool: "true or false"}
    if hint in names:
        return names[hint]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1:
        return _hint_text(args[0]) + " (or unset)"
    return str(hint).replace("typing.", "")


def check_types(cfg: Any, prefix: str = "") -> None:
    """Every field of the dataclass ``cfg`` (recursively) has its annotated type."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint) and dataclasses.is_dataclass(value):
            check_types(value, f"{prefix}{f.name}.")
            continue
        if not _type_ok(value, hint):
            raise LilmapsError(f"setting {prefix}{f.name} must be {_hint_text(hint)}, got "
                               f"{value!r}")


# -- the configs' ranges ----------------------------------------------------------------------
def check_input_config(cfg: Any) -> None:
    """:class:`~lilmaps_cli.config.InputConfig` (``--input``, ``--pixel-stride``, ...)."""
    choice("--input", cfg.variant, ("gt", "sem", "encoder"))
    integer("--pixel-stride", cfg.pixel_stride, low=1)
    number("inputs.gt_cutoff", cfg.gt_cutoff, low=0, low_open=True)
    number("inputs.max_depth", cfg.max_depth, low=0)
    if not str(cfg.encoder).strip():
        raise LilmapsError("--encoder must name a per-pixel encoder, got an empty spec")


def check_baseline_config(cfg: Any) -> None:
    """:class:`~lilmaps_cli.config.BaselineConfig` of the explicit baselines."""
    check_types(cfg)
    number("cell size", cfg.cell_size, low=0, low_open=True)
    number("max height", cfg.max_height, low=0, low_open=True)
    integer("--max-frames", cfg.max_frames, low=1)
    integer("--frame-step", cfg.frame_step, low=1)
    choice("--storage", cfg.storage, ("fp32", "fp16"))
    check_input_config(cfg.inputs)


#: metres: the largest --world-offset component (a move off the grid needs millimetres)
WORLD_OFFSET_MAX = 1000.0


def check_prepare_options(opts: Any) -> None:
    """:class:`~lilmaps_cli.config.PrepareOptions` of ``lilmaps prepare``."""
    check_types(opts)
    seed("--seed", opts.seed)
    integer("--frames", opts.frames, low=1)
    integer("width", opts.width, low=1, high=8192)
    integer("height", opts.height, low=1, high=8192)
    number("--hfov", opts.hfov_deg, low=0, high=180, low_open=True, high_open=True)
    number("--density", opts.density, low=0, low_open=True)
    number("--sem-noise", opts.sem_noise, low=0, high=1)
    number("--sem-segment-noise", opts.sem_segment_noise, low=0, high=1)
    choice("--gt-region", opts.gt_region, ("all", "observed"))
    number("--gt-tol", opts.gt_tol, low=0, low_open=True)
    for v in opts.world_offset:
        number("--world-offset", v, low=-WORLD_OFFSET_MAX, high=WORLD_OFFSET_MAX)
