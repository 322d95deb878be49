"""Map files' rules: the header every map has, then the arrays of its ``kind``.

Every map (:mod:`lilmaps_cli.maps`): ``format`` "lilmaps-map", a known ``kind``, text
attributes, ``config`` and ``stats`` JSON objects, ``labels/names`` (K,) and
``labels/embeddings`` (K, D) finite and non-zero. Per kind (:func:`kind_rules`, one function
each): the config parses as that kind's config, every array is present, shaped as the
config and the other arrays say, and finite; the decoder's attributes match the config.
:func:`validate_map` reads every array once (in chunks), so ``eval`` and ``query`` never
run on a map holding a NaN.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..baselines import BASELINES
from ..mapping.decoders import DECODERS, encoding_size
from ..mapping.decoders import f_size as decoder_f_size
from ..registry import load_ref
from . import rules as r
from .core import Array, Attr, Checked, Spec, shown

MAP_HEADER = Spec(
    what="map",
    format="lilmaps-map",
    attrs=(
        Attr("kind", "str"),
        Attr("dataset_source", "str", optional=True),
        Attr("dataset_path", "str", optional=True),
        Attr("dataset_digest", "str", optional=True),
        Attr("text_encoder", "str", optional=True),
        Attr("prompt", "str", optional=True),
        Attr("config", "json"),
        Attr("stats", "json", optional=True),
    ),
    arrays=(
        Array("labels/names", ("K",), "str", rules=(r.names(),)),
        Array("labels/embeddings", ("K", "D"), "float",
              rules=(r.finite("label embedding"), r.nonzero_rows("label embedding"))),
    ),
)


def _config(chk: Checked, cls: type) -> Any:
    from ..config import from_dict

    try:
        return from_dict(cls, chk.value("config"))
    except (ValueError, TypeError, KeyError) as e:
        chk.fail(f"the stored config is not a {cls.__name__} ({e})", field="attrs[config]")


def _lilmaps(chk: Checked) -> None:
    """A LiLMaps map (:mod:`lilmaps_cli.mapping.mapfile`)."""
    from ..config import MappingConfig

    cfg = _config(chk, MappingConfig)
    levels = tuple(cfg.octree.levels)
    if not levels:
        chk.fail("the stored config has no octree levels", field="attrs[config]")
    if cfg.decoder.kind not in DECODERS:
        chk.fail(f"unknown decoder {cfg.decoder.kind!r} ({DECODERS.choices()})",
                 field="attrs[config]")
    m = encoding_size(cfg.decoder, cfg.octree.feature_size)  # as the registry says
    f_size = decoder_f_size(cfg.decoder)
    fine = max(range(len(levels)), key=lambda i: levels[i])
    coarse = min(range(len(levels)), key=lambda i: levels[i])
    chk.dims.update({"m": m, "L": f_size})
    for name, origin in (("m", "the config's feature size"), ("L", "the config's f_size")):
        chk._origin[name] = origin
    finite = r.finite("value")
    attrs = [
        Attr("embedding_dim", "int", on="lilmaps", dim="D"),
        Attr("feature_size", "int", on="lilmaps", dim="m"),
        Attr("f_size", "int", on="lilmaps", dim="L"),
        Attr("numpy_rng", "json", on="lilmaps"),
        Attr("extra", "json", on="lilmaps", optional=True),
        Attr("decoder_frozen", "bool", on="lilmaps"),
        Attr("kind", "str", on="decoder", rules=(r.equals(cfg.decoder.kind, "decoder kind"),)),
        Attr("feature_size", "int", on="decoder", dim="m"),
        Attr("hidden_size", "int", on="decoder",
             rules=(r.equals(cfg.decoder.hidden_size, "hidden size"),)),
        Attr("f_size", "int", on="decoder", dim="L"),
        Attr("out_dim", "int", on="decoder", dim="D"),
    ]
    attrs += [Attr(k, "int", on="lilmaps", rules=(r.at_least(0),))
              for k in ("frames_done", "next_frame", "decoder_steps", "map_iterations")]
    attrs += [Attr(k, "float", on="lilmaps") for k in ("elapsed_seconds", "decoder_seconds",
                                                      "map_seconds", "opt_seconds",
                                                      "last_loss")]
    arrays = [Array("lilmaps/rng_torch", ("S",), "uint8")]
    for i, lv in enumerate(levels):
        g = f"octree/level_{i}"
        attrs.append(Attr("level", "int", on=g, rules=(r.equals(int(lv), "octree level"),)))
        attrs.append(Attr("voxel_size", "float", on=g, rules=(r.positive_finite(),)))
        arrays += [Array(f"{g}/voxel_keys", (f"V{i}",), "int"),
                   Array(f"{g}/corner_keys", (f"C{i}",), "int"),
                   Array(f"{g}/corner_features", (f"C{i}", "m"), "float",
                         rules=(r.finite("corner feature"),))]
    arrays.append(Array("octree/fine_counts", (f"V{fine}",), "int",
                        rules=(r.non_negative("observation count"),)))
    if f_size:
        arrays.append(Array("octree/fvectors", (f"V{coarse}", "L"), "float",
                            rules=(r.finite("F vector value"),)))
    dec = chk.f.get("decoder")
    if dec is not None and hasattr(dec, "keys"):
        arrays += [Array(f"decoder/{k}", tuple(f"w{k}.{a}" for a in range(dec[k].ndim)),
                         "float", rules=(r.finite("decoder weight"),)) for k in dec.keys()]
    arrays += [Array("memory/features", ("Km", "D"), "float", rules=(finite,)),
               Array("memory/encodings", ("Km", "m"), "float", rules=(finite,)),
               Array("memory/fvectors", ("J", "L"), "float", rules=(finite,)),
               Array("memory/f_index", ("Km",), "int")]
    # groups must exist before their attributes are read
    for group in ("lilmaps", "decoder", "octree", "memory"):
        if chk.f.get(group) is None:
            chk.fail(f"missing {chk.what} group", field=group)
    for i in range(len(levels)):
        if chk.f.get(f"octree/level_{i}") is None:
            chk.fail(f"missing octree level (the config has {len(levels)})",
                     field=f"octree/level_{i}")
    chk.require(attrs, arrays)
    if f_size and chk.dims["J"]:
        chk.arrays["memory/f_index"] = Array("memory/f_index", ("Km",), "int",
                                             rules=(r.index_range("J", "F index"),))


def _grid(ndim: int) -> Callable[[Checked], None]:
    def check(chk: Checked) -> None:
        """An explicit baseline's grid map (:mod:`lilmaps_cli.baselines.common`)."""
        from ..config import BaselineConfig

        _config(chk, BaselineConfig)
        if chk.f.get("grid") is None:
            chk.fail(f"missing {chk.what} group", field="grid")
        chk.require(
            (Attr("cell_size", "float", on="grid", rules=(r.positive_finite(),)),
             Attr("ndim", "int", on="grid", optional=True,
                  rules=(r.equals(ndim, "grid dimension"),))),
            (Array("grid/keys", ("M",), "int", rules=(r.strictly_increasing("cell keys"),)),
             Array("grid/counts", ("M",), "int", rules=(r.non_negative("cell count"),)),
             Array("grid/features", ("M", "D"), "float", rules=(r.finite("cell feature"),)),
             Array("grid/heights", ("M",), "float", optional=True,
                   rules=(r.finite("cell height"),))))

    return check


#: mapheader.LILMAPS_KIND, spelled here: mapheader imports this package to validate on read
LILMAPS_KIND = "lilmaps"


def kind_rules(kind: str) -> Callable[[Checked], None] | None:
    """The rules of map kind ``kind`` (called after the header is checked): LiLMaps', or a
    registered baseline's (its spec's ``validate``, else the grid rules of its ``ndim``);
    None for an unknown kind."""
    if kind == LILMAPS_KIND:
        return _lilmaps
    if kind in BASELINES:
        spec = BASELINES.get(kind)
        return load_ref(spec.validate) if spec.validate is not None else _grid(spec.ndim)
    return None


def map_kinds() -> tuple[str, ...]:
    return (LILMAPS_KIND, *BASELINES.names())


def kind_name(kind: str) -> str:
    """How messages name a map kind: "LiLMaps", a baseline's label ("Fusion3D")."""
    if kind == LILMAPS_KIND:
        return "LiLMaps"
    return BASELINES.get(kind).label if kind in BASELINES else kind


def validate_map(f: Any, path: str | Path, *, values: bool = True, kind: str | None = None
                 ) -> Checked:
    """Check an open map file: the header, then its kind's arrays; with ``values`` every
    array's values too (each read once, in chunks). ``kind``: the kind the caller needs
    (another is an error saying what the file is)."""
    chk = Checked(f, path, MAP_HEADER)
    have = chk.value("kind")
    rules = kind_rules(have)
    if rules is None:
        chk.fail(f"unknown map kind {shown(have)} (known: {', '.join(map_kinds())})",
                 field="attrs[kind]")
    if kind is not None and have != kind:
        chk.fail(f"is a {kind_name(have)} map, not a {kind_name(kind)} map",
                 field="attrs[kind]")
    kind = have
    if chk.dims["K"] == 0:
        chk.fail("the map has no labels", field="labels/names")
    assert rules is not None
    rules(chk)
    _check_header_digest(chk)
    if values:
        chk.check_values()
    return chk


def _check_header_digest(chk: Checked) -> None:
    """The header's text attributes against the digest written with them (a file written
    before the digest has none: not checked)."""
    from ..mapheader import DIGESTED, HEADER_DIGEST, header_digest

    stored = chk.f.attrs.get(HEADER_DIGEST)
    if stored is None:
        return
    stored = stored.decode("utf-8", "replace") if isinstance(stored, bytes) else str(stored)
    values = {}
    for k in DIGESTED:
        v = chk.f.attrs.get(k, "")
        values[k] = v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)
    if header_digest(values) != stored:
        chk.fail("the header's attributes do not match their digest: one of "
                 f"{', '.join(DIGESTED)} was changed or corrupted",
                 field=f"attrs[{HEADER_DIGEST}]")
