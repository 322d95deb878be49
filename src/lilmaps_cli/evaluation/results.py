"""The ablation's results as pandas DataFrames: every table row joined with its cell's
result, the long ``results.csv`` and :func:`load_results` for a notebook.

- :func:`grid_frame`: one line per table row of the grid (``RowRef``), left-joined with the
  finished cells' numbers (NaN where a cell failed or has not run). The tables are built
  from it (:mod:`.tables`).
- :func:`results_frame`: the long format, one line per finished cell (its first row's
  label; ``tables`` lists every table it fills), typed columns :data:`RESULT_COLUMNS`.
  A cell runs once per seed, so each seed has its own line (``seed``); a cell whose result
  does not depend on the seed (a baseline on GT or SEM input) runs once, with the first.
  Metrics are fractions in [0, 1] as in ``eval --json``; ``accuracy_mapped`` is the accuracy
  over the GT points inside the mapped region; ``accuracy_common``, ``miou_common`` and
  ``common_coverage`` are on the common support of the scene's and input's compared maps
  (:mod:`.common_support`; empty where not computed).
- :func:`load_results`: that frame back from ``OUTDIR/results.csv``, or from
  ``OUTDIR/cells/*.json`` when the report has not been written yet.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..baselines import BASELINES
from ..errors import InputFormatError
from .grid import RowRef
from .runs import CellResult

QUALITY_KEYS = ("accuracy", "mean_recall", "mean_precision", "miou", "coverage")
#: on the common support of the scene's and input's compared maps (.common_support); NaN
#: where not computed
COMMON_KEYS = ("accuracy_common", "miou_common", "common_coverage")
#: the protocol's other means (docs/protocol.md), kept in results.csv beside Table 1's
PROTOCOL_KEYS = ("mean_f1", "fmiou")

RESULT_COLUMNS = ("scene", "seed", "method", "input", "update", "accuracy", "mean_recall",
                  "mean_precision", "miou", "coverage", "seconds", "map_bytes", "label",
                  "accuracy_mapped",
                  "tables", "decoder", "decoder_init", "tau", "known_features", "frames",
                  "fps", "peak_rss_mb", "eval_seconds", "cell_id", *COMMON_KEYS,
                  *PROTOCOL_KEYS)

#: column -> pandas dtype of :func:`results_frame` / :func:`load_results`
RESULT_DTYPES: dict[str, str] = {
    **{c: "string" for c in ("scene", "method", "input", "update", "label", "tables",
                             "decoder", "decoder_init", "cell_id")},
    **{c: "float64" for c in (*QUALITY_KEYS, *COMMON_KEYS, *PROTOCOL_KEYS, "seconds",
                              "accuracy_mapped",
                              "tau", "fps",
                              "peak_rss_mb", "eval_seconds")},
    "map_bytes": "int64", "frames": "int64", "known_features": "Int64", "seed": "int64",
}

#: how results.csv writes each numeric column (missing values: empty)
_CSV_FORMATS: dict[str, str] = {
    **{c: "{:.6f}" for c in (*QUALITY_KEYS, *COMMON_KEYS, *PROTOCOL_KEYS, "accuracy_mapped")},
    "seconds": "{:.3f}", "fps": "{:.3f}", "eval_seconds": "{:.3f}", "peak_rss_mb": "{:.1f}",
    "tau": "{:g}", "seed": "{:d}", "map_bytes": "{:d}", "frames": "{:d}",
    "known_features": "{:d}",
}

_CELL_COLUMNS = ("cell_id", *QUALITY_KEYS, *COMMON_KEYS, *PROTOCOL_KEYS, "accuracy_mapped",
                 "per_class", "seconds",
                 "map_bytes", "known_features", "frames", "fps", "peak_rss_mb", "eval_seconds")


def _mapped_accuracy(m: Mapping[str, Any]) -> float:
    """Accuracy over the mapped GT points: unmapped points are always wrong, so it is
    ``accuracy * n / (n - n_unmapped)`` (NaN when the counts are not there)."""
    n, unmapped = m.get("n_points"), m.get("n_unmapped")
    if "accuracy" not in m or not n or unmapped is None or n - unmapped <= 0:
        return float("nan")
    return float(m["accuracy"]) * n / (n - unmapped)


def cells_frame(results: Mapping[str, CellResult]) -> pd.DataFrame:
    """One line per finished cell: its metrics (NaN for a cell without evaluation), the
    per-class dict (object column) and its cost."""
    lines = []
    for cid, res in results.items():
        m = res.metrics or {}
        lines.append({
            "cell_id": cid,
            **{k: float(m[k]) if k in m else np.nan
               for k in (*QUALITY_KEYS, *COMMON_KEYS, *PROTOCOL_KEYS)},
            "accuracy_mapped": _mapped_accuracy(m),
            "per_class": m.get("per_class") if res.metrics else None,
            "seconds": float(res.seconds), "map_bytes": int(res.map_bytes),
            "known_features": res.known_features, "frames": int(res.frames),
            "fps": float(res.fps), "peak_rss_mb": float(res.peak_rss_mb),
            "eval_seconds": float(res.eval_seconds)})
    frame = pd.DataFrame(lines, columns=list(_CELL_COLUMNS))
    return frame.astype({"known_features": "Int64", "map_bytes": "int64", "frames": "int64"})


def rows_frame(rows: Sequence[RowRef]) -> pd.DataFrame:
    """One line per table row of the grid (the ``RowRef`` fields; ``tau`` NaN if none)."""
    frame = pd.DataFrame([asdict(r) for r in rows],
                         columns=[f for f in RowRef.__dataclass_fields__])
    return frame.astype({"tau": "float64"})


def grid_frame(rows: Sequence[RowRef], results: Mapping[str, CellResult]) -> pd.DataFrame:
    """Every table row with its cell's numbers (left join on ``cell_id``; a row whose cell
    has not finished has NaN numbers and ``done`` False), in the grid's row order."""
    cells = cells_frame(results)
    cells["done"] = True
    out = rows_frame(rows).merge(cells, on="cell_id", how="left", sort=False)
    out["done"] = out["done"].astype("boolean").fillna(False).astype(bool)
    return out


def results_frame(rows: Sequence[RowRef], results: Mapping[str, CellResult]) -> pd.DataFrame:
    """The long format: one line per finished cell with the columns and dtypes of
    :data:`RESULT_COLUMNS` / :data:`RESULT_DTYPES`."""
    full = grid_frame(rows, results)
    tables = full.groupby("cell_id", sort=False)["table"].agg(
        lambda t: ";".join(dict.fromkeys(t)))
    first = full.drop_duplicates("cell_id").set_index("cell_id", drop=False)
    first["tables"] = tables
    first = first[first["done"]].reset_index(drop=True)
    return _typed(first[list(RESULT_COLUMNS)])


def _typed(frame: pd.DataFrame) -> pd.DataFrame:
    frame = frame.copy()
    for col in ("update", "decoder", "decoder_init", "tables"):
        frame[col] = frame[col].fillna("")
    return frame.astype(RESULT_DTYPES)


def to_results_csv(frame: pd.DataFrame) -> str:
    """``results.csv`` text of a :func:`results_frame`: the columns of RESULT_COLUMNS,
    numbers at fixed precision, missing values empty."""
    text = frame[list(RESULT_COLUMNS)].astype(object)
    for col, fmt in _CSV_FORMATS.items():
        text[col] = [("" if pd.isna(v) else fmt.format(v)) for v in frame[col]]
    return text.to_csv(index=False, lineterminator="\n")


def results_csv(rows: Sequence[RowRef], results: Mapping[str, CellResult]) -> str:
    """``results.csv``: the long format (:func:`results_frame`) as CSV."""
    return to_results_csv(results_frame(rows, results))


# -- reading back --------------------------------------------------------------------------

def load_results(outdir: str | Path) -> pd.DataFrame:
    """The ablation's results in ``OUTDIR`` as a DataFrame, one line per finished cell
    (columns :data:`RESULT_COLUMNS`, dtypes :data:`RESULT_DTYPES`).

    Reads ``OUTDIR/results.csv`` (written with the report). Without it (an interrupted or
    running ablation) the frame is built from ``OUTDIR/cells/*.json``: rows, labels and
    inputs come from each cell's spec, ``tables`` is empty, and ``scene`` is the dataset
    file's stem. Pivot it, e.g.
    ``df.pivot_table(index="label", columns="scene", values="miou")``.
    """
    out = Path(outdir)
    csv_path = out / "results.csv"
    if csv_path.is_file():
        try:
            frame = pd.read_csv(csv_path, keep_default_na=False, na_values={
                c: [""] for c, t in RESULT_DTYPES.items() if t != "string"},
                dtype={c: str for c, t in RESULT_DTYPES.items() if t == "string"})
        except (ValueError, pd.errors.ParserError) as e:
            raise InputFormatError(f"cannot read results.csv ({e})", path=csv_path) from e
        for c in PROTOCOL_KEYS:  # a results.csv written before these columns
            if c not in frame.columns:
                frame[c] = np.nan
        if "seed" not in frame.columns:  # written before the runs had seeds: all seed 0
            frame["seed"] = 0
        missing = [c for c in RESULT_COLUMNS if c not in frame.columns]
        if missing:
            raise InputFormatError(f"results.csv lacks columns {', '.join(missing)}",
                                   path=csv_path)
        try:
            return frame[list(RESULT_COLUMNS)].astype(RESULT_DTYPES)
        except (ValueError, TypeError) as e:
            raise InputFormatError(f"results.csv has a value of the wrong type ({e})",
                                   path=csv_path) from e
    cells_dir = out / "cells"
    files = sorted(cells_dir.glob("*.json")) if cells_dir.is_dir() else []
    if not files:
        raise InputFormatError("no ablation results here (neither results.csv nor "
                               "cells/*.json)", path=out)
    results: dict[str, CellResult] = {}
    for p in files:
        try:
            res = CellResult.from_dict(json.loads(p.read_text(encoding="utf-8")))
        except (OSError, ValueError, TypeError) as e:
            raise InputFormatError(f"cannot read cell result ({e})", path=p) from e
        results[res.cell_id] = res
    rows = [_row_of_cell(res, results) for res in results.values()]
    return results_frame([r for r in rows if r is not None], results)


def _row_of_cell(res: CellResult, results: Mapping[str, CellResult]) -> RowRef | None:
    """The table row a cell would fill, from its spec alone (no grid at hand)."""
    from .method_labels import INPUT_NAMES, baseline_label, decoder_label, lilmaps_label

    spec = res.spec or {}
    cfg = spec.get("config") or {}
    method = str(spec.get("method", ""))
    variant = str((cfg.get("inputs") or {}).get("variant", "gt"))
    scene = Path(str(spec.get("scene", "?"))).stem
    seed = int(spec.get("seed", 0))
    inp = INPUT_NAMES.get(variant, variant)
    if method in BASELINES:
        text, latex = baseline_label(method, variant)
        return RowRef("", scene, text, latex, res.cell_id, text.split("_")[0], inp, seed=seed)
    update = str(cfg.get("update", ""))
    decoder = str((cfg.get("decoder") or {}).get("kind", "full"))
    init = str(cfg.get("decoder_init", "adaptive"))
    tau = float(cfg["tau"]) if "tau" in cfg else None
    if method == "vocab-decoder":
        name = str((spec.get("vocab") or {}).get("name", "?"))
        label = f"decoder pretraining [{name}]"
        return RowRef("", scene, label, label, res.cell_id, "LiLMaps", inp, decoder=decoder,
                      decoder_init=name, seed=seed)
    if method == "external":
        name = str(cfg.get("name", "?"))
        return RowRef("", scene, name, name, res.cell_id, "external", "EXT", seed=seed)
    if method == "encode":
        label = f"encoder features [{str(cfg.get('encoder', '?')).partition(':')[0]}]"
        return RowRef("", scene, label, label, res.cell_id, "encoder", "", seed=seed)
    if method != "lilmaps":
        return None
    required = (spec.get("requires") or {}).get("decoder_init")
    if required is not None:
        vocab = (results[required].spec.get("vocab") or {}) if required in results else {}
        init = str(vocab.get("name", "?"))
    if decoder == "simple":
        text, latex = decoder_label(init)
    else:
        text, latex = lilmaps_label(update, variant) if variant in INPUT_NAMES else (
            f"LiLMaps_{variant}", f"LiLMaps_{variant}")
    return RowRef("", scene, text, latex, res.cell_id, "LiLMaps", inp, update=update,
                  tau=tau, decoder=decoder, decoder_init=init, seed=seed)
