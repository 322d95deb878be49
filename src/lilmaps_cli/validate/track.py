"""Decoder track files' rules (layout: :mod:`lilmaps_cli.mapping.track`).

On open (:func:`validate_track`): the ``format`` and ``version`` attributes; the recording
run's settings, precision and dataset equal to the replaying run's (settings less
``update`` and the run-only fields); every ``calls/*`` array one row per recorded frame; the
memory sized as the replaying run's decoder needs (encoding and F sizes, the embedding
dimension), finite, and the counts per frame consistent with it (non-decreasing, ending at
the memory's size, one decoder row per frame with new features); the decoder arrays named
and shaped as the replaying run's decoder's state and finite.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import differing_settings
from . import rules as r
from .core import Array, Attr, Checked, Spec

VERSION = 1
_CALL_INTS = ("pos", "points", "new", "known", "fcount", "step")

TRACK = Spec(
    what="decoder track",
    format="lilmaps-decoder-track",
    attrs=(
        Attr("version", "int", rules=(r.version_at_most(VERSION),)),
        Attr("config", "json"),
        Attr("precision", "str", rules=(r.one_of(("fp32", "bf16"), "precision"),)),
        Attr("dataset_source", "str"),
        Attr("embedding_dim", "int", dim="D"),
    ),
    arrays=(
        *(Array(f"calls/{k}", ("C",), "int") for k in _CALL_INTS),
        Array("calls/digest", ("C", 32), "uint8"),
        Array("calls/seconds", ("C",), "float", rules=(r.finite("time"),)),
        Array("calls/torch_gen", ("C", "S"), "uint8"),
        Array("memory/features", ("K", "D"), "float", rules=(r.finite("memory feature"),)),
        Array("memory/encodings", ("K", "m"), "float", rules=(r.finite("memory encoding"),)),
        Array("memory/fvectors", ("J", "L"), "float", rules=(r.finite("memory F vector"),)),
        Array("memory/f_index", ("K",), "int", rules=(r.index_range("J", "F index", -1),)),
    ),
)


def validate_track(f: Any, path: str | Path, *, config: Mapping[str, Any], precision: str,
                   dataset_source: str, decoder: Mapping[str, torch.Tensor],
                   memory: Any, generator_size: int
                   ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Check an open track file against the replaying run (see the module docstring):
    ``config`` its :func:`~lilmaps_cli.mapping.track.track_config`, ``precision`` as
    resolved, ``decoder`` its decoder's state dict, ``memory`` its (empty) replay memory,
    ``generator_size`` its torch generator's state size. Returns the ``calls/*`` arrays and
    the ``memory/*`` arrays (read once, rules applied)."""
    chk = Checked(f, path, TRACK)
    diff = differing_settings(chk.value("config"), dict(config))
    if diff:
        chk.fail("recorded with other settings: " + ", ".join(
            f"{k} ({a} in the track, {b} now)" for k, a, b in diff[:3]), field="attrs[config]")
    if chk.value("precision") != precision:
        chk.fail(f"recorded in {chk.value('precision')}, this run computes in {precision} "
                 "(set --precision to match)", field="attrs[precision]")
    if chk.value("dataset_source") != dataset_source:
        chk.fail(f"recorded on dataset {chk.value('dataset_source')!r}, this run maps "
                 f"{dataset_source!r}", field="attrs[dataset_source]")
    m, fsize = int(memory.encodings.shape[1]), int(memory.fvectors.shape[1])
    for key, want in (("m", m), ("L", fsize)):
        if chk.dims[key] != want:
            name = "memory/encodings" if key == "m" else "memory/fvectors"
            chk.fail(f"axis 1 has size {chk.dims[key]}, this run's decoder needs {want}",
                     field=name)
    if chk.dims["S"] != generator_size:
        chk.fail(f"generator states of {chk.dims['S']} bytes, this run's have "
                 f"{generator_size}", field="calls/torch_gen")
    calls = {k: chk.read(f"calls/{k}").astype(np.int64) for k in _CALL_INTS}
    calls["digest"] = chk.read("calls/digest")
    calls["seconds"] = chk.read("calls/seconds")
    calls["torch_gen"] = chk.read("calls/torch_gen")
    mem = {k: chk.read(f"memory/{k}") for k in ("features", "encodings", "fvectors")}
    mem = {k: np.asarray(v, np.float32) for k, v in mem.items()}
    mem["f_index"] = chk.read("memory/f_index").astype(np.int64)
    _check_counts(chk, calls)
    n_steps = int((calls["step"] >= 0).sum())
    arrays = [Array(f"decoder/{name}", (n_steps, *t.shape), "float",
                    rules=(r.finite("decoder weight"),)) for name, t in decoder.items()]
    chk.require(arrays=arrays)
    chk.check_values([a.key for a in arrays])
    return calls, mem


def _check_counts(chk: Checked, calls: Mapping[str, np.ndarray]) -> None:
    """The per-frame counts agree with each other and with the memory's size."""
    pos, known, fcount = calls["pos"], calls["known"], calls["fcount"]
    if len(pos) and (pos[0] < 0 or np.any(np.diff(pos) <= 0)):
        chk.fail("frame positions are not increasing from 0", field="calls/pos")
    if np.any(calls["points"] < 1):
        chk.fail("a recorded frame without points", field="calls/points")
    prev = np.concatenate([[0], known[:-1]])
    if np.any(calls["new"] != known - prev):
        chk.fail("new-feature counts do not match the memory sizes", field="calls/new")
    if np.any(np.diff(np.concatenate([[0], fcount])) < 0):
        chk.fail("F vector counts decrease", field="calls/fcount")
    k_total, j_total = chk.dims["K"], chk.dims["J"]
    if (known[-1] if len(known) else 0) != k_total:
        chk.fail(f"the last frame's memory size {int(known[-1]) if len(known) else 0} is not "
                 f"the stored memory's {k_total}", field="calls/known")
    if (fcount[-1] if len(fcount) else 0) != j_total:
        chk.fail(f"the last frame's F count is not the stored memory's {j_total}",
                 field="calls/fcount")
    step = calls["step"]
    stepped = calls["new"] > 0
    if (np.any(step[~stepped] != -1)
            or not np.array_equal(step[stepped], np.arange(int(stepped.sum())))):
        chk.fail("decoder rows do not follow the frames with new features",
                 field="calls/step")
