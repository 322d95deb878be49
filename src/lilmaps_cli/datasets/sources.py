"""The dataset sources of ``lilmaps prepare SOURCE`` and their registry :data:`SOURCES`.

A spec is ``NAME`` or ``NAME:ARG`` (``synthetic[:NAME]``, ``vlmaps:DIR``, ``scannet:DIR``,
``mesh:PATH``, ``tum:DIR``, ``replica:DIR``). Each :class:`SourceSpec` names its typed
options dataclass (:mod:`.source_options`) and its reader ``load(arg, opts) -> SceneSource``,
which finds its options in ``opts.source``. The CLI's SOURCE help, the spec parser and the reader flags'
checks derive from the registry. This module is light (readers are imported on use).

Adding a source: a reader module with ``load_x_source(arg, opts: PrepareOptions) ->
SceneSource`` (its options ``opts.source_options(XOptions)``), an options dataclass, and one
``SOURCES.register(SourceSpec(...))`` here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ..config import PrepareOptions
from ..errors import LilmapsError
from ..options import options_to_config, parse_options
from ..registry import Ref, Registry, load_ref
from .source_options import (
    MeshOptions,
    ReplicaOptions,
    ScannetOptions,
    SyntheticOptions,
    TumOptions,
    VlmapsOptions,
)

if TYPE_CHECKING:  # light: the CLI reads the registry
    from .source import SceneSource


@dataclass(frozen=True)
class SourceSpec:
    name: str  # the scheme before ':'
    arg: str  # what follows ':' in help texts: "DIR", "PATH", or "NAME" ...
    arg_required: bool  # False: ``NAME`` alone is a valid spec (``synthetic``)
    summary: str
    options: type  # the source's options dataclass (``PrepareOptions.source``)
    #: ``load(arg: str | None, opts: PrepareOptions) -> SceneSource``
    load: Ref

    @property
    def usage(self) -> str:
        return f"{self.name}:{self.arg}" if self.arg_required else f"{self.name}[:{self.arg}]"


SOURCES: Registry[SourceSpec] = Registry("source")
SOURCES.register(SourceSpec(
    "synthetic", "NAME", False, "built-in procedural apartments (apartment, studio, "
    "large-house, random, random-N)", SyntheticOptions,
    load="lilmaps_cli.datasets.synthetic:load_synthetic_source"))
SOURCES.register(SourceSpec(
    "vlmaps", "DIR", True, "a VLMaps / Habitat-rendered Matterport3D sequence",
    VlmapsOptions, load="lilmaps_cli.datasets.vlmaps:load_vlmaps_source"))
SOURCES.register(SourceSpec(
    "scannet", "DIR", True, "a ScanNet scene (exported frames, or rendered with --render)",
    ScannetOptions, load="lilmaps_cli.datasets.scannet:load_scannet_source"))
SOURCES.register(SourceSpec(
    "mesh", "PATH", True, "any labelled triangle mesh (PLY, OBJ, glTF), frames rendered",
    MeshOptions, load="lilmaps_cli.datasets.meshsource:load_mesh_source"))
SOURCES.register(SourceSpec(
    "tum", "DIR", True, "a TUM RGB-D recording (no GT; needs --intrinsics)", TumOptions,
    load="lilmaps_cli.datasets.tum:load_tum_source"))
SOURCES.register(SourceSpec(
    "replica", "DIR", True, "a Replica sequence in NICE-SLAM's layout (no GT)",
    ReplicaOptions, load="lilmaps_cli.datasets.replica:load_replica_source"))


def source_usages(last_sep: str = ", ") -> str:
    """``"synthetic[:NAME], vlmaps:DIR, scannet:DIR, mesh:PATH"`` (help texts, errors)."""
    usages = [s.usage for s in SOURCES]
    return ", ".join(usages[:-1]) + last_sep + usages[-1] if len(usages) > 1 else usages[0]


def parse_source_spec(spec: str) -> tuple[SourceSpec, str | None]:
    """``"vlmaps:/data/x"`` -> (the vlmaps spec, ``"/data/x"``); ``"synthetic"`` -> (..., None)."""
    spec = spec.strip()
    scheme, sep, arg = spec.partition(":")
    scheme = scheme.lower()
    if scheme not in SOURCES:
        raise LilmapsError(f"unknown source {spec!r} (expected {source_usages()})")
    entry = SOURCES.get(scheme)
    if not entry.arg_required:
        return entry, (arg or None)
    if not sep or not arg:
        raise LilmapsError(f"source {scheme!r} needs a path: {entry.usage}")
    return entry, arg


def source_options(entry: SourceSpec, flags: dict[str, Any] | None = None,
                   texts: list[str] | None = None) -> Any:
    """The options dataclass of ``entry`` from the reader flags that were given (field name
    -> value; None = not given) and ``--source-option KEY=VALUE`` texts. A flag or key the
    source does not take is a one-line error naming the source."""
    known = {f.name for f in dataclasses.fields(entry.options)}
    given = {k: v for k, v in (flags or {}).items() if v is not None}
    for key in given:
        if key not in known:
            raise LilmapsError(f"--{key.replace('_', '-')} does not apply to {entry.name} "
                               f"sources (their options: {', '.join(sorted(known)) or 'none'})")
    parsed = parse_options(",".join(texts or []), entry.name, what="source")
    opts = options_to_config(entry.options, parsed, entry.name, what="source")
    return dataclasses.replace(opts, **given)


def load_source(spec: str, opts: PrepareOptions) -> SceneSource:
    """The :class:`SceneSource` named by ``spec`` (its reader imported on demand)."""
    entry, arg = parse_source_spec(spec)
    if opts.source is not None and not isinstance(opts.source, entry.options):
        raise LilmapsError(f"{entry.name} sources take {entry.options.__name__}, got "
                           f"{type(opts.source).__name__}", field="source")
    return load_ref(entry.load)(arg, opts)
