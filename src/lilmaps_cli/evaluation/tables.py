"""The ablation's tables: pandas DataFrames built from the grid's rows joined with the cell
results (:func:`.results.grid_frame`), rendered as markdown, CSV, LaTeX (booktabs) and rich
tables.

A :class:`Table` holds a DataFrame of typed values and a format per column, so every
renderer shows the same numbers: percentages with one decimal, byte counts human-readable
(markdown, LaTeX, terminal) or exact (CSV). CSV cells hold the raw numbers: percentages
rounded to two decimals, byte counts as integers, other floats rounded to three decimals,
missing values empty. Missing values (a cell that failed or has not run) show as ``-``
(``--`` in LaTeX). CSV goes through ``DataFrame.to_csv``; markdown and LaTeX through the
frame's ``Styler`` (``to_string`` / ``to_latex``, jinja2), which adds the markdown pipes and
the booktabs rules between column groups and row groups.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from .grid import RowRef
from .results import COMMON_KEYS, QUALITY_KEYS, grid_frame
from .runs import CellResult

Value = str | int | float | None

#: F1 ranges of the decoders table: (low, high, header); classes are named in a range
#: whose upper edge is at most NAME_BELOW
F1_BINS: tuple[tuple[float, float, str], ...] = (
    (0.9, 1.0, "100-90"), (0.8, 0.9, "90-80"), (0.7, 0.8, "80-70"), (0.5, 0.7, "70-50"),
    (0.0, 0.5, "50-0"))
NAME_BELOW = 0.8
QUALITY_METRICS = tuple(zip(QUALITY_KEYS, ("A", "mR", "mP", "mIoU", "Cov"), strict=True))
#: the common-support columns (shown when some row has them)
COMMON_METRICS = tuple(zip(COMMON_KEYS, ("A (common)", "mIoU (common)", "Cov (common)"),
                           strict=True))


@dataclass
class Table:
    """``frame``: one column per leaf column, typed values (None: missing); its columns are
    a (group, leaf) MultiIndex when a group label spans several leaf columns (LaTeX
    ``\\multicolumn``; markdown/CSV/rich prefix the leaf header with the group label).
    ``formats[j]`` is one of ``str pct int f1 f2 f3 bytes ratio``. ``latex_columns``
    replace whole columns in LaTeX (labels with sub/superscripts). ``breaks`` are row
    indices before which LaTeX draws a ``\\midrule``."""

    name: str  # file stem and LaTeX label
    title: str
    frame: pd.DataFrame
    formats: list[str]
    latex_columns: dict[int, list[str]] = field(default_factory=dict)
    breaks: list[int] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if len(self.formats) != self.frame.shape[1]:
            raise ValueError(f"{self.name}: {len(self.formats)} formats for "
                             f"{self.frame.shape[1]} columns")
        self.frame = self.frame.astype(object).where(self.frame.notna(), None)

    @property
    def n_rows(self) -> int:
        return len(self.frame)

    @property
    def grouped(self) -> bool:
        return isinstance(self.frame.columns, pd.MultiIndex)

    def groups(self) -> list[tuple[str, int]]:
        """Consecutive (group label, number of leaf columns); one group per leaf if flat."""
        if not self.grouped:
            return [("", 1)] * self.frame.shape[1]
        out: list[tuple[str, int]] = []
        for label in self.frame.columns.get_level_values(0):
            if out and out[-1][0] == label:
                out[-1] = (label, out[-1][1] + 1)
            else:
                out.append((label, 1))
        return out

    def leaves(self) -> list[str]:
        cols = self.frame.columns
        return [str(c) for c in (cols.get_level_values(-1) if self.grouped else cols)]

    def header(self) -> list[str]:
        """Flat leaf headers, prefixed by their group label where there is one."""
        if not self.grouped:
            return self.leaves()
        return [f"{g} {leaf}" if g else leaf for g, leaf in self.frame.columns]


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

def _cells(table: Table, render: Callable[[Value, str], str]) -> pd.DataFrame:
    """The table's values as text, column by column, with integer column labels."""
    return pd.DataFrame({j: [render(v, fmt) for v in table.frame.iloc[:, j]]
                         for j, fmt in enumerate(table.formats)}, index=range(table.n_rows),
                        columns=range(len(table.formats)), dtype=object)


def _md_escape(text: str) -> str:
    for ch in ("\\", "*", "_", "|"):
        text = text.replace(ch, "\\" + ch)
    return text


def to_markdown(table: Table) -> str:
    """A GitHub pipe table under a ``###`` title: the Styler's text rendering with
    ``|`` delimiters, framed, and the alignment row after the header."""
    cells = _cells(table, lambda v, f: _md_escape(display(v, f)))
    styler = cells.style.hide(axis="index").relabel_index(
        [_md_escape(h) for h in table.header()], axis="columns")
    body = [f"| {line} |" for line in styler.to_string(delimiter=" | ").splitlines()]
    align = "|" + "|".join("---" if f == "str" else "---:" for f in table.formats) + "|"
    lines = [f"### {table.title}", "", body[0], align, *body[1:]]
    for note in table.notes:
        lines += ["", _md_escape(note)]
    return "\n".join(lines) + "\n"


def to_csv(table: Table) -> str:
    text = _cells(table, raw)
    text.columns = table.header()
    return text.to_csv(index=False, lineterminator="\n")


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
    """A booktabs table (``Styler.to_latex``, jinja2) with a ``\\cmidrule`` under each
    group label and a ``\\midrule`` before each row group (``table.breaks``)."""
    cells = _cells(table, _latex_value)
    for j, col in table.latex_columns.items():
        cells[j] = list(col)
    if table.grouped:
        cells.columns = pd.MultiIndex.from_tuples(
            [(latex_escape(g), _latex_value(leaf, "str")) for g, leaf in table.frame.columns])
    else:
        cells.columns = [_latex_value(leaf, "str") for leaf in table.leaves()]
    spec = "".join("l" if f == "str" else "r" for f in table.formats)
    tex = cells.style.hide(axis="index").to_latex(
        hrules=True, column_format=spec, multicol_align="c", position="t",
        position_float="centering", caption=latex_escape(table.title),
        label=f"tab:{table.name}")
    lines = tex.splitlines()
    top = lines.index(r"\toprule")
    if table.grouped:
        rules, j = [], 1
        for label, span in table.groups():
            if label and span > 1:
                rules.append(f"\\cmidrule(lr){{{j}-{j + span - 1}}}")
            j += span
        lines[top + 2:top + 2] = rules
    body = lines.index(r"\midrule") + 1
    for i in sorted((b for b in table.breaks if 0 < b < table.n_rows), reverse=True):
        lines.insert(body + i, r"\midrule")
    return "\n".join([f"% {table.title}", *lines]) + "\n"


#: the key columns a split table repeats: leading columns with these headers, and the first
#: column after them (the row's name)
KEY_HEADERS = ("Scene", "tau")
#: a wrapped text value column is never narrower than this
MIN_TEXT_WIDTH = 12


def _text_min(text: str) -> int:
    """The narrowest a header can wrap to: its longest word."""
    return max((len(w) for w in text.split()), default=0)


class RichTables:
    """A :class:`Table` for the terminal, laid out when printed, at the console's width (or
    ``width``): a column with one value for every row (one scene) is moved into the title
    and the group label all columns share is dropped; the key columns (scene, the row's
    name) never shrink; value columns that do not fit beside them go to further tables
    that repeat the key columns. Every string is a :class:`rich.text.Text`, so data is
    never read as markup (``[scannet20]`` prints as is)."""

    def __init__(self, table: Table, width: int | None = None) -> None:
        self.table = table
        self.width = width

    def _layout(self) -> tuple[str, list[str], list[str], list[str], pd.DataFrame, int]:
        """(title, group labels, leaf headers, formats, text cells, number of key columns)
        of the columns kept."""
        t = self.table
        cells = _cells(t, display)
        leaves, title = t.leaves(), t.title
        groups = ([str(g) for g in t.frame.columns.get_level_values(0)] if t.grouped
                  else [""] * len(leaves))
        if len(set(groups) - {""}) == 1:  # one scene: its name goes to the title
            title = f"{title}, {next(g for g in groups if g)}"
            groups = [""] * len(leaves)
        keep = []
        for j, h in enumerate(leaves):
            values = set(cells[j])
            if h in KEY_HEADERS and t.formats[j] == "str" and len(values) == 1 and t.n_rows:
                title = f"{title}, {next(iter(values))}"
                continue
            keep.append(j)
        n_key = 0
        while n_key < len(keep) - 1 and leaves[keep[n_key]] in KEY_HEADERS:
            n_key += 1
        cells = cells[keep]
        cells.columns = range(len(keep))
        return (title, [groups[j] for j in keep], [leaves[j] for j in keep],
                [t.formats[j] for j in keep], cells, min(n_key + 1, len(keep)))

    def tables(self, width: int) -> list[Any]:
        """Each table's title (a line that wraps at the console's width) and the rich
        table, at ``width`` columns."""
        from rich.table import Table as RichTable
        from rich.text import Text

        title, groups, headers, formats, cells, n_key = self._layout()

        def natural(j: int) -> int:
            return max([len(headers[j])] + [len(c) for c in cells[j]])

        def least(j: int) -> int:  # what a column needs at the least
            if j < n_key or formats[j] != "str":
                return max([_text_min(headers[j])] + [len(c) for c in cells[j]])
            return min(natural(j), max(MIN_TEXT_WIDTH, _text_min(headers[j])))

        key_width = sum(natural(j) + 3 for j in range(n_key)) - 1  # no outer border
        parts: list[tuple[str, list[int]]] = []  # (group label, columns)
        used = key_width
        for j in range(n_key, len(headers)):
            need = least(j) + 3
            if parts and parts[-1][0] == groups[j] and used + need <= width:
                parts[-1][1].append(j)
                used += need
            else:
                parts.append((groups[j], [j]))
                used = key_width + need
        parts = self._balanced(parts, lambda cols: key_width + sum(least(j) + 3 for j in cols)
                               <= width) or [("", [])]
        out = []
        for k, (group, part) in enumerate(parts):
            head = f"{title}, {group}" if group else title
            if len(parts) > 1:
                head += f" ({k + 1}/{len(parts)})"
            rt = RichTable(header_style="bold", show_edge=False)
            widths = {j: natural(j) for j in range(n_key)}
            spare = max(0, width - key_width - sum(least(j) + 3 for j in part))
            want = {j: natural(j) - least(j) for j in part}
            share = min(1.0, spare / max(1, sum(want.values())))
            for j in part:  # each value column its least, and the room left by its want
                widths[j] = least(j) + int(want[j] * share)
            for j in [*range(n_key), *part]:
                rt.add_column(Text(headers[j]), justify="left" if formats[j] == "str" else
                              "right", width=widths[j], overflow="fold")
            wrap = [formats[j] == "str" and j >= n_key for j in range(len(headers))]
            for i in range(len(cells)):
                rt.add_row(*(Text(cells.iat[i, j], no_wrap=not wrap[j])
                             for j in [*range(n_key), *part]),
                           end_section=(i + 1) in self.table.breaks)
            out += [Text(""), Text(head, style="bold"), rt]
        return out

    @staticmethod
    def _balanced(parts: list[tuple[str, list[int]]], fits: Callable[[list[int]], bool]
                  ) -> list[tuple[str, list[int]]]:
        """The same number of parts per group, with their columns spread evenly (not a
        full table and one column left over) where the even parts fit."""
        out: list[tuple[str, list[int]]] = []
        for group in dict.fromkeys(g for g, _ in parts):
            mine = [cols for g, cols in parts if g == group]
            flat = [j for cols in mine for j in cols]
            size = -(-len(flat) // len(mine))
            even = [flat[i:i + size] for i in range(0, len(flat), size)]
            chosen = even if len(even) == len(mine) and all(map(fits, even)) else mine
            out += [(group, cols) for cols in chosen]
        return out

    def __rich_console__(self, console: Any, options: Any) -> Any:
        from rich.text import Text

        width = min(self.width or options.max_width, options.max_width)
        yield from self.tables(width)
        for note in self.table.notes:
            yield Text(note)


def to_rich(table: Table, width: int | None = None) -> RichTables:
    """The table for ``Console.print``, laid out at ``width`` (default: the console's)."""
    return RichTables(table, width)


# -- the ablation's tables --------------------------------------------------------------

def _first_seen(values: Any) -> list[Any]:
    return list(dict.fromkeys(values))


def quality_table(rows: Sequence[RowRef], results: Mapping[str, CellResult]) -> Table:
    """Table 1: one line per method/input, A / mR / mP / mIoU in % per scene, and the
    coverage (Cov: GT points inside the mapped region; the others count as wrong in A);
    where computed, A and mIoU on the common support of the input's maps and its share of
    the GT points (:mod:`.common_support`)."""
    g = grid_frame(rows, results)
    q = g[g["table"] == "quality"]
    scenes, labels = _first_seen(q["scene"]), _first_seen(q["label"])
    metrics = QUALITY_METRICS + (COMMON_METRICS if q["accuracy_common"].notna().any()
                                 else ())
    keys = [k for k, _ in metrics]
    if q.empty:
        return Table(name="map_quality", title="Map quality", formats=["str"],
                     frame=pd.DataFrame(columns=pd.MultiIndex.from_tuples([("", "Method")])))
    wide = (q.pivot(index="label", columns="scene", values=keys).swaplevel(axis=1)
            .reindex(index=labels, columns=pd.MultiIndex.from_product([scenes, keys])))
    wide.columns = pd.MultiIndex.from_tuples([(s, dict(metrics)[k])
                                              for s, k in wide.columns])
    wide.insert(0, ("", "Method"), labels)
    first = q.drop_duplicates("label").set_index("label")
    inputs = list(first.loc[labels, "input"])
    breaks = [i for i, inp in enumerate(inputs) if i == 0 or inp != inputs[i - 1]]
    notes = (["(common): on the GT points every map of the same input answers for; the "
              "plain A also counts each map's coverage."] if len(metrics) > 5 else [])
    notes += protocol_notes(results[c] for c in dict.fromkeys(q["cell_id"]) if c in results)
    return Table(name="map_quality", title="Map quality (A / mR / mP / mIoU / coverage in %)",
                 notes=notes,
                 frame=wide.reset_index(drop=True),
                 formats=["str"] + ["pct"] * (wide.shape[1] - 1),
                 latex_columns={0: list(first.loc[labels, "latex"])}, breaks=breaks)


def protocol_notes(results: Any) -> list[str]:
    """One "Protocol: ..." line per distinct protocol among the cells' metrics (maps are
    decoded at the GT points, external predictions associated by distance), the seeds of
    the cells sharing it gathered into one list."""
    from dataclasses import replace

    from .protocol import Protocol

    seeds: dict[Protocol, set[int]] = {}
    for res in results:
        p = (res.metrics or {}).get("protocol")
        if p:
            proto = Protocol.from_dict(p)
            seeds.setdefault(replace(proto, seeds=()), set()).update(proto.seeds)
    return [f"Protocol: {replace(p, seeds=tuple(sorted(s))).describe()}."
            for p, s in seeds.items()]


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
    g = grid_frame(rows, results)
    d = g[g["table"] == "decoders"].reset_index(drop=True)
    bins = [h for _, _, h in F1_BINS]
    ranges = pd.DataFrame([f1_ranges(p) if isinstance(p, Mapping) else [None] * len(bins)
                           for p in d["per_class"]], columns=bins, index=d.index)
    frame = pd.concat([d[["scene", "label"]].set_axis(["Scene", "Decoder"], axis=1), ranges],
                      axis=1)
    return Table(name="decoders", title="Decoders: number of classes per F1 range (%)",
                 frame=frame, formats=["str"] * frame.shape[1],
                 latex_columns={1: list(d["latex"])},
                 notes=["Simple decoder (corner features only), GT input. Pretrained[X]: "
                        "decoder pretrained on vocabulary X and frozen during mapping.",
                        *protocol_notes(results[c] for c in dict.fromkeys(d["cell_id"])
                                        if c in results)])


def tau_table(rows: Sequence[RowRef], results: Mapping[str, CellResult],
              n_classes: Mapping[str, int]) -> Table:
    """The tau sweep: known features at the end of mapping per tau and input."""
    g = grid_frame(rows, results)
    t = g[g["table"] == "tau"].assign(tau=lambda f: f["tau"].fillna(0.0))
    inputs = _first_seen(t["input"])
    keys = _first_seen(zip(t["scene"], t["tau"], strict=True))
    wide = (t.pivot(index=["scene", "tau"], columns="input", values="known_features")
            .reindex(index=pd.MultiIndex.from_tuples(keys, names=["scene", "tau"]),
                     columns=inputs))
    wide.columns = [f"{i} features" for i in inputs]
    frame = wide.reset_index().rename(columns={"scene": "Scene"})
    frame["GT classes"] = [n_classes.get(s) for s in frame["Scene"]]
    return Table(name="tau_sweep", title="Stored features at the end of mapping per tau",
                 frame=frame, formats=["str", "f3", *(["int"] * len(inputs)), "int"])


def cost_table(rows: Sequence[RowRef], results: Mapping[str, CellResult]) -> Table:
    """Per variant: wall time, frames/s, peak memory, map bytes, and how many times smaller
    the map is than Fusion3D's on the same scene and input."""
    g = grid_frame(rows, results)
    fusion = (g[(g["method"] == "Fusion3D") & g["done"]]
              .groupby(["scene", "input"], sort=False)["map_bytes"].last().rename("ref"))
    c = g.drop_duplicates("cell_id").merge(fusion, on=["scene", "input"], how="left",
                                           sort=False)
    label = c["label"].where(c["table"] != "tau",
                             "LiLMaps_" + c["input"] + " (tau=" + c["tau"].map(
                                 lambda t: f"{t:g}") + ")")
    ok = (c["ref"] > 0) & (c["map_bytes"] > 0)
    frame = pd.DataFrame({
        "Scene": c["scene"], "Variant": label, "Frames": c["frames"],
        "Seconds": c["seconds"], "Frames/s": c["fps"],
        "Peak RSS (MB)": [None if pd.isna(v) else round(v) for v in c["peak_rss_mb"]],
        "Map bytes": c["map_bytes"],
        "Fusion3D / map": (c["ref"] / c["map_bytes"]).where(ok)})
    notes = ["Peak RSS: the job's own peak resident memory (Linux VmHWM reset at the job's "
             "start). Map bytes: the map's stored representation."]
    replayed = []
    for text, cid in zip(label, c["cell_id"], strict=True):
        summary = results[cid].summary if cid in results else {}
        if summary.get("decoder_track") == "replayed":
            replayed.append(f"{text} ({float(summary.get('track_decoder_seconds', 0)):.1f} s)")
    if replayed:
        notes.append("Algorithm 1 replayed from the decoder track of the same input's first "
                     "update (the same decoder, mapping/track.py), so its time is in that "
                     "cell's seconds, not in these: " + ", ".join(replayed) + ".")
    return Table(name="cost", title="Cost per variant", frame=frame,
                 formats=["str", "str", "int", "f1", "f2", "int", "bytes", "ratio"],
                 notes=notes)


def checks_table(checks: Sequence[Any]) -> Table:
    """The expected results: one line per check (``name``, ``passed``, ``detail``)."""
    frame = pd.DataFrame({"Result": ["pass" if c.passed else "FAIL" for c in checks],
                          "Check": [c.name for c in checks],
                          "Numbers": [c.detail for c in checks]},
                         columns=["Result", "Check", "Numbers"])
    return Table(name="expected_results", title="Expected results: the paper's claims",
                 frame=frame, formats=["str"] * 3)
