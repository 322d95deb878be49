"""The ablation's tables: built from table rows and cell results, rendered as markdown, CSV,
LaTeX (booktabs) and rich tables.

A :class:`Table` holds typed values and a format per column, so every renderer shows the
same numbers: percentages with one decimal, byte counts human-readable (markdown, LaTeX,
terminal) or exact (CSV). CSV cells hold the raw numbers: percentages rounded to two
decimals, byte counts as integers, other floats rounded to three decimals, missing values
empty. Missing values (a cell that failed or has not run) show as ``-`` (``--`` in LaTeX).
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from .ablation import RowRef
from .runs import CellResult

Value = str | int | float | None

#: F1 ranges of the decoders table: (low, high, header); classes are named in a range
#: whose upper edge is at most NAME_BELOW
F1_BINS: tuple[tuple[float, float, str], ...] = (
    (0.9, 1.0, "100-90"), (0.8, 0.9, "90-80"), (0.7, 0.8, "80-70"), (0.5, 0.7, "70-50"),
    (0.0, 0.5, "50-0"))
NAME_BELOW = 0.8
QUALITY_METRICS = (("accuracy", "A"), ("mean_recall", "mR"), ("mean_precision", "mP"),
                   ("miou", "mIoU"), ("coverage", "Cov"))


@dataclass
class Table:
    """Rows of typed values; ``formats[j]`` is one of ``str pct int f1 f2 f3 bytes ratio``.

    ``groups`` (optional) spans header labels over leaf columns: ``[(label, n_columns)]``
    summing to the number of columns (LaTeX ``\\multicolumn``; markdown/CSV/rich prefix the
    leaf header with the group label). ``latex_first`` replaces the first column in LaTeX
    (labels with sub/superscripts). ``breaks`` are row indices before which LaTeX draws a
    ``\\midrule``."""

    name: str  # file stem and LaTeX label
    title: str
    columns: list[str]
    formats: list[str]
    rows: list[list[Value]] = field(default_factory=list)
    groups: list[tuple[str, int]] | None = None
    latex_columns: dict[int, list[str]] = field(default_factory=dict)
    breaks: list[int] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def header(self) -> list[str]:
        """Flat leaf headers, prefixed by their group label where there is one."""
        if not self.groups:
            return list(self.columns)
        out, j = [], 0
        for label, span in self.groups:
            for col in self.columns[j:j + span]:
                out.append(f"{label} {col}" if label else col)
            j += span
        return out


# -- value formatting ---------------------------------------------------------------------

def human_bytes(n: float) -> str:
    """1023 -> '1023 B', 1536 -> '1.5 KiB', 3*2**20 -> '3.0 MiB'."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{int(n)} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def display(value: Value, fmt: str) -> str:
    if value is None:
        return "-"
    if fmt == "pct":
        return f"{100 * float(value):.1f}"
    if fmt == "int":
        return str(int(value))
    if fmt in ("f1", "f2", "f3"):
        return f"{float(value):.{fmt[1]}f}"
    if fmt == "bytes":
        return human_bytes(float(value))
    if fmt == "ratio":
        return f"{float(value):.1f}x"
    return str(value)


def raw(value: Value, fmt: str) -> str:
    if value is None:
        return ""
    if fmt == "pct":
        return f"{100 * float(value):.2f}"
    if fmt in ("int", "bytes"):
        return str(int(value))
    if fmt in ("f1", "f2", "f3", "ratio"):
        return f"{float(value):.3f}"
    return str(value)


# -- renderers ----------------------------------------------------------------------------

def _md_escape(text: str) -> str:
    for ch in ("\\", "*", "_", "|"):
        text = text.replace(ch, "\\" + ch)
    return text


def to_markdown(table: Table) -> str:
    head = [_md_escape(h) for h in table.header()]
    align = ["---" if f == "str" else "---:" for f in table.formats]
    lines = [f"### {table.title}", "", "| " + " | ".join(head) + " |",
             "|" + "|".join(align) + "|"]
    for row in table.rows:
        cells = [_md_escape(display(v, f)) for v, f in zip(row, table.formats, strict=True)]
        lines.append("| " + " | ".join(cells) + " |")
    for note in table.notes:
        lines += ["", _md_escape(note)]
    return "\n".join(lines) + "\n"


def to_csv(table: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(table.header())
    for row in table.rows:
        w.writerow([raw(v, f) for v, f in zip(row, table.formats, strict=True)])
    return buf.getvalue()


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
                  "_": r"\_", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}",
                  "^": r"\textasciicircum{}"}


def latex_escape(text: str) -> str:
    """Escape LaTeX specials; a hyphen between digits (a range, "100-90") becomes "--"."""
    out = "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text)
    return re.sub(r"(?<=\d)-(?=\d)", "--", out)


def _latex_value(value: Value, fmt: str) -> str:
    if value is None:
        return "--"
    text = display(value, fmt)
    if fmt == "ratio":
        return text[:-1] + r"$\times$"
    return latex_escape(text)


def to_latex(table: Table) -> str:
    spec = "".join("l" if f == "str" else "r" for f in table.formats)
    lines = [f"% {table.title}", r"\begin{table}[t]", r"\centering",
             f"\\caption{{{latex_escape(table.title)}}}", f"\\label{{tab:{table.name}}}",
             f"\\begin{{tabular}}{{{spec}}}", r"\toprule"]
    if table.groups:
        cells, rules, j = [], [], 1
        for label, span in table.groups:
            if label and span > 1:
                cells.append(f"\\multicolumn{{{span}}}{{c}}{{{latex_escape(label)}}}")
                rules.append(f"\\cmidrule(lr){{{j}-{j + span - 1}}}")
            else:
                cells += [latex_escape(label)] + [""] * (span - 1)
            j += span
        lines.append(" & ".join(cells) + r" \\")
        lines += rules
    header = [_latex_value(c, "str") for c in table.columns]
    lines += [" & ".join(header) + r" \\", r"\midrule"]
    for i, row in enumerate(table.rows):
        if i in table.breaks and i > 0:
            lines.append(r"\midrule")
        cells = [_latex_value(v, f) for v, f in zip(row, table.formats, strict=True)]
        for j, col in table.latex_columns.items():
            cells[j] = col[i]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def to_rich(table: Table) -> Any:
    from rich.table import Table as RichTable

    t = RichTable(title=table.title, title_justify="left", header_style="bold")
    for j, (h, f) in enumerate(zip(table.header(), table.formats, strict=True)):
        width = max([len(h)] + [len(display(row[j], f)) for row in table.rows])
        t.add_column(h, justify="left" if f == "str" else "right", no_wrap=f != "str",
                     min_width=min(width, 24) if f == "str" else None)
    for i, row in enumerate(table.rows):
        t.add_row(*[display(v, f) for v, f in zip(row, table.formats, strict=True)],
                  end_section=(i + 1) in table.breaks)
    if table.notes:
        t.caption = "  ".join(table.notes)
        t.caption_justify = "left"
    return t


# -- the ablation's tables --------------------------------------------------------------

def _scenes(rows: Sequence[RowRef]) -> list[str]:
    return list(dict.fromkeys(r.scene for r in rows))


def quality_table(rows: Sequence[RowRef], results: Mapping[str, CellResult]) -> Table:
    """Table 1: one line per method/input, A / mR / mP / mIoU in % per scene, and the
    coverage (Cov: GT points inside the mapped region; the others count as wrong in A)."""
    rows = [r for r in rows if r.table == "quality"]
    scenes = _scenes(rows)
    labels: dict[str, str] = {}
    inputs: dict[str, str] = {}
    for r in rows:
        labels.setdefault(r.label, r.latex)
        inputs.setdefault(r.label, r.input)
    by_key = {(r.scene, r.label): r.cell_id for r in rows}
    cols = [m[1] for _ in scenes for m in QUALITY_METRICS]
    table = Table(name="map_quality", title="Map quality (A / mR / mP / mIoU / coverage in %)",
                  columns=["Method", *cols], formats=["str"] + ["pct"] * len(cols),
                  groups=[("", 1)] + [(s, len(QUALITY_METRICS)) for s in scenes],
                  latex_columns={0: []})
    last_input = None
    for label, latex in labels.items():
        line: list[Value] = [label]
        for s in scenes:
            res = results.get(by_key.get((s, label), ""))
            m = res.metrics if res is not None and res.metrics else None
            line += [None if m is None else float(m[k]) for k, _ in QUALITY_METRICS]
        if inputs[label] != last_input:
            table.breaks.append(len(table.rows))
            last_input = inputs[label]
        table.rows.append(line)
        table.latex_columns[0].append(latex)
    return table


def f1_ranges(per_class: Mapping[str, Mapping[str, float]]) -> list[str]:
    """Cells of a decoders-table line: the number of present classes per F1 range, with
    the class names in the ranges at or below 80 %, e.g. ``"1 (picture)"``."""
    from .metrics import f1_histogram

    hist = f1_histogram(per_class, bins=[(lo, hi) for lo, hi, _ in F1_BINS])
    out = []
    for b in hist:
        n = int(b["count"])
        if n and b["high"] <= NAME_BELOW + 1e-9:
            out.append(f"{n} ({', '.join(b['classes'])})")
        else:
            out.append(str(n))
    return out


def decoders_table(rows: Sequence[RowRef], results: Mapping[str, CellResult]) -> Table:
    """Table 2: classes per F1 range for the simple decoder's variants."""
    rows = [r for r in rows if r.table == "decoders"]
    table = Table(name="decoders", title="Decoders: number of classes per F1 range (%)",
                  columns=["Scene", "Decoder", *(h for _, _, h in F1_BINS)],
                  formats=["str"] * (2 + len(F1_BINS)), latex_columns={1: []})
    for r in rows:
        res = results.get(r.cell_id)
        if res is None or not res.metrics:
            cells: list[Value] = [None] * len(F1_BINS)
        else:
            cells = list(f1_ranges(res.metrics["per_class"]))
        table.rows.append([r.scene, r.label, *cells])
        table.latex_columns[1].append(r.latex)
    table.notes.append("Simple decoder (corner features only), GT input. Pretrained[X]: "
                       "decoder pretrained on vocabulary X and frozen during mapping.")
    return table


def tau_table(rows: Sequence[RowRef], results: Mapping[str, CellResult],
              n_classes: Mapping[str, int]) -> Table:
    """The tau sweep: known features at the end of mapping per tau and input."""
    rows = [r for r in rows if r.table == "tau"]
    inputs = list(dict.fromkeys(r.input for r in rows))
    cells: dict[tuple[str, float], dict[str, Value]] = {}
    for r in rows:
        res = results.get(r.cell_id)
        value = None if res is None else res.known_features
        cells.setdefault((r.scene, float(r.tau or 0.0)), {})[r.input] = value
    table = Table(name="tau_sweep", title="Stored features at the end of mapping per tau",
                  columns=["Scene", "tau", *(f"{i} features" for i in inputs), "GT classes"],
                  formats=["str", "f3", *(["int"] * len(inputs)), "int"])
    for (scene, tau), by_input in cells.items():
        table.rows.append([scene, tau, *(by_input.get(i) for i in inputs),
                           n_classes.get(scene)])
    return table


def _cost_label(r: RowRef) -> str:
    return r.label if r.table != "tau" else f"LiLMaps_{r.input} (tau={r.tau:g})"


def cost_table(rows: Sequence[RowRef], results: Mapping[str, CellResult]) -> Table:
    """Per variant: wall time, frames/s, peak memory, map bytes, and how many times smaller
    the map is than Fusion3D's on the same scene and input."""
    table = Table(name="cost", title="Cost per variant",
                  columns=["Scene", "Variant", "Frames", "Seconds", "Frames/s",
                           "Peak RSS (MB)", "Map bytes", "Fusion3D / map"],
                  formats=["str", "str", "int", "f1", "f2", "int", "bytes", "ratio"])
    fusion: dict[tuple[str, str], int] = {}
    for r in rows:
        res = results.get(r.cell_id)
        if r.method == "Fusion3D" and res is not None:
            fusion[(r.scene, r.input)] = res.map_bytes
    seen: set[str] = set()
    for r in rows:
        if r.cell_id in seen:
            continue
        seen.add(r.cell_id)
        res = results.get(r.cell_id)
        if res is None:
            table.rows.append([r.scene, _cost_label(r), None, None, None, None, None, None])
            continue
        ref = fusion.get((r.scene, r.input))
        ratio = ref / res.map_bytes if ref and res.map_bytes else None
        table.rows.append([r.scene, _cost_label(r), res.frames, res.seconds, res.fps,
                           round(res.peak_rss_mb), res.map_bytes, ratio])
    table.notes.append("Peak RSS: the job's own peak resident memory (Linux VmHWM reset "
                       "at the job's start). Map bytes: the map's stored representation.")
    return table


def _mapped_accuracy(m: Mapping[str, Any]) -> str:
    """Accuracy over the mapped GT points: unmapped points are always wrong, so it is
    ``accuracy * n / (n - n_unmapped)``."""
    n, unmapped = m.get("n_points"), m.get("n_unmapped")
    if "accuracy" not in m or not n or unmapped is None or n - unmapped <= 0:
        return ""
    return f"{float(m['accuracy']) * n / (n - unmapped):.6f}"


RESULT_COLUMNS = ("scene", "method", "input", "update", "accuracy", "mean_recall",
                  "mean_precision", "miou", "coverage", "seconds", "map_bytes", "label",
                  "accuracy_mapped",
                  "tables", "decoder", "decoder_init", "tau", "known_features", "frames",
                  "fps", "peak_rss_mb", "eval_seconds", "cell_id")


def results_csv(rows: Sequence[RowRef], results: Mapping[str, CellResult]) -> str:
    """Long format, one line per finished cell (first row label; ``tables`` lists every
    table it fills). Metrics are fractions in [0, 1] as in ``eval --json``;
    ``accuracy_mapped`` is the accuracy over the GT points inside the mapped region."""
    tables: dict[str, list[str]] = {}
    first: dict[str, RowRef] = {}
    for r in rows:
        first.setdefault(r.cell_id, r)
        if r.table not in tables.setdefault(r.cell_id, []):
            tables[r.cell_id].append(r.table)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(RESULT_COLUMNS)
    for cid, r in first.items():
        res = results.get(cid)
        if res is None:
            continue
        m = res.metrics or {}

        def metric(key: str, _m: Mapping[str, Any] = m) -> str:
            return "" if key not in _m else f"{float(_m[key]):.6f}"

        w.writerow([r.scene, r.method, r.input, r.update, metric("accuracy"),
                    metric("mean_recall"), metric("mean_precision"), metric("miou"),
                    metric("coverage"), f"{res.seconds:.3f}", res.map_bytes, r.label,
                    _mapped_accuracy(m),
                    ";".join(tables[cid]), r.decoder, r.decoder_init,
                    "" if r.tau is None else f"{r.tau:g}",
                    "" if res.known_features is None else res.known_features, res.frames,
                    f"{res.fps:.3f}", f"{res.peak_rss_mb:.1f}", f"{res.eval_seconds:.3f}",
                    cid])
    return buf.getvalue()
