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

A number over several seeds is a :class:`~.stats.Spread`: ``mean ± std (n)`` in every
rendering (the value alone where each scene has one run); markdown adds its 95 % interval ``[lo, hi]``, and
CSV gives the mean with three more columns ``<column>_std``, ``<column>_ci_low`` and
``<column>_ci_high``. A row of a cell that does not depend on the seed counts it once.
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
from .stats import RESAMPLES, Spread, spread

Value = str | int | float | Spread | None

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


def _spread_part(x: float, fmt: str) -> str:
    return f"{100 * x:.1f}" if fmt == "pct" else f"{x:.1f}"


def display(value: Value, fmt: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, Spread):
        if value.n <= value.scenes:  # one run per scene: no seed-to-seed spread measured
            return display(value.mean, fmt)
        return (f"{_spread_part(value.mean, fmt)} ± {_spread_part(value.std, fmt)} "
                f"({value.n})")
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


def with_interval(value: Value, fmt: str) -> str:
    """:func:`display`, and a spread's 95 % interval ``[lo, hi]`` where n > 1."""
    text = display(value, fmt)
    if isinstance(value, Spread) and value.n > value.scenes:
        text += f" [{_spread_part(value.ci_low, fmt)}, {_spread_part(value.ci_high, fmt)}]"
    return text


def raw(value: Value, fmt: str) -> str:
    if value is None:
        return ""
    if isinstance(value, Spread):
        return f"{round(value.mean, 3):g}" if fmt == "int" else raw(value.mean, fmt)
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
    cells = _cells(table, lambda v, f: _md_escape(with_interval(v, f)))
    styler = cells.style.hide(axis="index").relabel_index(
        [_md_escape(h) for h in table.header()], axis="columns")
    body = [f"| {line} |" for line in styler.to_string(delimiter=" | ").splitlines()]
    align = "|" + "|".join("---" if f == "str" else "---:" for f in table.formats) + "|"
    lines = [f"### {table.title}", "", body[0], align, *body[1:]]
    for note in table.notes:
        lines += ["", _md_escape(note)]
    return "\n".join(lines) + "\n"


#: the CSV columns after a column of spreads, and what each holds
_SPREAD_COLUMNS = ("std", "ci_low", "ci_high")


def to_csv(table: Table) -> str:
    """The raw values; after each column holding spreads, its std and 95 % interval."""
    text = _cells(table, raw)
    text.columns = table.header()
    out: dict[str, list[str]] = {}
    for j, head in enumerate(table.header()):
        out[head] = list(text.iloc[:, j])
        values = list(table.frame.iloc[:, j])
        if not any(isinstance(v, Spread) for v in values):
            continue
        fmt = "f3" if table.formats[j] == "int" else table.formats[j]
        for attr in _SPREAD_COLUMNS:
            out[f"{head}_{attr}"] = [raw(getattr(v, attr), fmt) if isinstance(v, Spread)
                                       else "" for v in values]
    return pd.DataFrame(out).to_csv(index=False, lineterminator="\n")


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
    if isinstance(value, Spread):
        return latex_escape(text).replace("±", r"$\pm$")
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


MEAN_GROUP = "mean over scenes"


def protocol_note(seeds: Sequence[int], region: str = "support") -> str:
    """The line every table's notes start with: region, seeds and how intervals are made."""
    listed = ",".join(str(s) for s in seeds)
    return (f"region: {region} · seeds: {listed} (n = {len(seeds)}) · 95 % CI: stratified "
            f"bootstrap over seeds within scenes, {RESAMPLES} resamples")


def _seeds(frame: pd.DataFrame) -> list[int]:
    return sorted({int(s) for s in frame["seed"]}) if len(frame) else [0]


def _spread_or_none(values_by_scene: Mapping[str, Sequence[float]]) -> Spread | None:
    return spread(values_by_scene) if any(len(v) for v in values_by_scene.values()) else None


def _runs(frame: pd.DataFrame) -> pd.DataFrame:
    """The rows with each cell once per (scene, label): a cell that does not depend on the
    seed fills every seed's row but is one run."""
    return frame.drop_duplicates(["scene", "label", "cell_id"])


def _once_note(frame: pd.DataFrame, seeds: Sequence[int]) -> list[str]:
    """Which rows hold one run for every seed (cells that do not depend on the seed)."""
    if len(seeds) < 2:
        return []
    runs = frame.groupby(["scene", "label"], sort=False)["cell_id"].nunique()
    once = _first_seen(label for (_, label), n in runs.items() if n == 1)
    if not once:
        return []
    return [f"{', '.join(once)}: nothing in them depends on the seed (no random draw on GT "
            "or SEM input), so they ran once and show one value."]


def quality_table(rows: Sequence[RowRef], results: Mapping[str, CellResult], *,
                  region: str = "support") -> Table:
    """Table 1: one line per method/input, A / mR / mP / mIoU in % per scene, and the
    coverage (Cov: GT points inside the mapped region; the others count as wrong in A);
    where computed, A and mIoU on the common support of the input's maps and its share of
    the GT points (:mod:`.common_support`). Each number is a :class:`~.stats.Spread` over
    the seeds; with several scenes a last column group holds the mean over scenes (of the
    per-scene means, with the stratified interval)."""
    g = grid_frame(rows, results)
    q = g[g["table"] == "quality"]
    scenes, labels = _first_seen(q["scene"]), _first_seen(q["label"])
    metrics = QUALITY_METRICS + (COMMON_METRICS if q["accuracy_common"].notna().any()
                                 else ())
    if q.empty:
        return Table(name="map_quality", title="Map quality", formats=["str"],
                     frame=pd.DataFrame(columns=pd.MultiIndex.from_tuples([("", "Method")])))
    runs = _runs(q)
    groups = [*scenes, *([MEAN_GROUP] if len(scenes) > 1 else [])]
    columns = [("", "Method")] + [(grp, name) for grp in groups for _, name in metrics]
    lines = []
    for label in labels:
        mine = runs[runs["label"] == label]
        line: list[Value] = [label]
        per_key = {key: {sc: [float(v) for v in mine.loc[mine["scene"] == sc, key].dropna()]
                         for sc in scenes} for key, _ in metrics}
        for grp in groups:
            for key, _ in metrics:
                values = per_key[key]
                if grp != MEAN_GROUP:
                    line.append(_spread_or_none({grp: values[grp]}))
                else:  # only where every scene has the number
                    line.append(spread(values) if all(values.values()) else None)
        lines.append(line)
    frame = pd.DataFrame(lines, columns=pd.MultiIndex.from_tuples(columns))
    first = q.drop_duplicates("label").set_index("label")
    inputs = list(first.loc[labels, "input"])
    breaks = [i for i, inp in enumerate(inputs) if i == 0 or inp != inputs[i - 1]]
    seeds = _seeds(q)
    notes = [protocol_note(seeds, region)]
    notes += protocol_notes(results[c] for c in dict.fromkeys(q["cell_id"]) if c in results)
    if len(seeds) > 1:
        notes.append("Each cell: mean ± std (n) over the seeds (std with ddof = 1); the "
                     "markdown adds the 95 % interval after it, the CSV its _std, _ci_low "
                     "and _ci_high columns.")
    if len(scenes) > 1:
        notes.append(f"{MEAN_GROUP}: the mean of the per-scene means (each scene weighs "
                     "the same); ± is the seed-to-seed std pooled over the scenes, n counts "
                     "scenes x seeds, and its interval resamples seeds within each scene.")
    notes += _once_note(q, seeds)
    if len(metrics) > 5:
        notes.append("(common): on the GT points every map of the same input answers for; "
                     "the plain A also counts each map's coverage.")
    return Table(name="map_quality", title="Map quality (A / mR / mP / mIoU / coverage in %)",
                 notes=notes, frame=frame, formats=["str"] + ["pct"] * (frame.shape[1] - 1),
                 latex_columns={0: list(first.loc[labels, "latex"])}, breaks=breaks)


def protocol_notes(results: Any) -> list[str]:
    """One "Protocol: ..." line per distinct protocol among the cells' metrics (maps are
    decoded at the GT points, external predictions associated by distance); the seeds are
    in :func:`protocol_note`'s line."""
    from dataclasses import replace

    from .protocol import Protocol

    protocols: dict[Protocol, None] = {}
    for res in results:
        p = (res.metrics or {}).get("protocol")
        if p:
            protocols[replace(Protocol.from_dict(p), seeds=())] = None
    return [f"Protocol: {p.describe()}." for p in protocols]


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


def mean_f1(per_class: Sequence[Mapping[str, Mapping[str, float]]]
             ) -> dict[str, dict[str, float]]:
    """Per class, the mean F1 over the seeds' runs (support and the rest: the first's)."""
    out: dict[str, dict[str, float]] = {}
    for name in dict.fromkeys(n for p in per_class for n in p):
        runs = [p[name] for p in per_class if name in p]
        out[name] = {**runs[0], "f1": float(sum(float(r["f1"]) for r in runs) / len(runs))}
    return out


def decoders_table(rows: Sequence[RowRef], results: Mapping[str, CellResult], *,
                   region: str = "support") -> Table:
    """Table 2: classes per F1 range for the simple decoder's variants (per class, the
    mean F1 over the seeds)."""
    g = grid_frame(rows, results)
    d = _runs(g[g["table"] == "decoders"])
    keys = _first_seen(zip(d["scene"], d["label"], strict=True))
    bins = [h for _, _, h in F1_BINS]
    lines, latex = [], []
    for scene, label in keys:
        mine = d[(d["scene"] == scene) & (d["label"] == label)]
        per = [p for p in mine["per_class"] if isinstance(p, Mapping)]
        lines.append([scene, label, *(f1_ranges(mean_f1(per)) if per else [None] * len(bins))])
        latex.append(mine["latex"].iloc[0])
    frame = pd.DataFrame(lines, columns=["Scene", "Decoder", *bins])
    seeds = _seeds(d)
    notes = [protocol_note(seeds, region),
             *protocol_notes(results[c] for c in dict.fromkeys(d["cell_id"]) if c in results),
             "Simple decoder (corner features only), GT input. Pretrained[X]: decoder "
             "pretrained on vocabulary X and frozen during mapping."]
    if len(seeds) > 1:
        notes.append("Each class counts in the range of its mean F1 over the seeds.")
    return Table(name="decoders", title="Decoders: number of classes per F1 range (%)",
                 frame=frame, formats=["str"] * frame.shape[1], latex_columns={1: latex},
                 notes=notes)


def tau_table(rows: Sequence[RowRef], results: Mapping[str, CellResult],
              n_classes: Mapping[str, int], *, region: str = "support") -> Table:
    """The tau sweep: known features at the end of mapping per tau and input (a spread
    over the seeds)."""
    g = grid_frame(rows, results)
    t = _runs(g[g["table"] == "tau"].assign(tau=lambda f: f["tau"].fillna(0.0)))
    inputs = _first_seen(t["input"])
    keys = _first_seen(zip(t["scene"], t["tau"], strict=True))
    lines = []
    for scene, tau in keys:
        here = t[(t["scene"] == scene) & (t["tau"] == tau)]
        counts = [_spread_or_none({scene: [float(v) for v in here.loc[
            here["input"] == inp, "known_features"].dropna()]}) for inp in inputs]
        lines.append([scene, tau, *counts, n_classes.get(scene)])
    frame = pd.DataFrame(lines, columns=["Scene", "tau", *(f"{i} features" for i in inputs),
                                         "GT classes"])
    seeds = _seeds(t)
    notes = [protocol_note(seeds, region)]
    if len(seeds) > 1:
        notes.append("Features: mean ± std (n) over the seeds.")
    return Table(name="tau_sweep", title="Stored features at the end of mapping per tau",
                 frame=frame, formats=["str", "f3", *(["int"] * len(inputs)), "int"],
                 notes=notes)


def cost_table(rows: Sequence[RowRef], results: Mapping[str, CellResult], *,
               region: str = "support") -> Table:
    """Per variant: wall time, frames/s, peak memory, map bytes (means over the seeds'
    runs), and how many times smaller the map is than Fusion3D's on the same scene and
    input."""
    g = grid_frame(rows, results)
    c = g.drop_duplicates("cell_id").copy()
    c["variant"] = c["label"].where(c["table"] != "tau",
                                    "LiLMaps_" + c["input"] + " (tau=" + c["tau"].map(
                                        lambda t: f"{t:g}") + ")")
    numbers = ["frames", "seconds", "fps", "peak_rss_mb", "map_bytes"]
    per = (c.groupby(["scene", "variant"], sort=False)
           .agg(**{k: (k, "mean") for k in numbers}, input=("input", "first"),
                method=("method", "first"), done=("done", "any")).reset_index())
    fusion = (per[(per["method"] == "Fusion3D") & per["done"]]
              .groupby(["scene", "input"], sort=False)["map_bytes"].last().rename("ref"))
    per = per.merge(fusion, on=["scene", "input"], how="left", sort=False)
    ok = (per["ref"] > 0) & (per["map_bytes"] > 0)
    frame = pd.DataFrame({
        "Scene": per["scene"], "Variant": per["variant"],
        "Frames": [None if pd.isna(v) else round(v) for v in per["frames"]],
        "Seconds": per["seconds"], "Frames/s": per["fps"],
        "Peak RSS (MB)": [None if pd.isna(v) else round(v) for v in per["peak_rss_mb"]],
        "Map bytes": [None if pd.isna(v) else round(v) for v in per["map_bytes"]],
        "Fusion3D / map": (per["ref"] / per["map_bytes"]).where(ok)})
    seeds = _seeds(c)
    notes = [protocol_note(seeds, region),
             "Peak RSS: the job's own peak resident memory (Linux VmHWM reset at the job's "
             "start). Map bytes: the map's stored representation."]
    if len(seeds) > 1:
        notes.append("Every number: the mean over the variant's runs (one per seed; one "
                     "for a variant that does not depend on the seed).")
    replayed = []
    for text, cid in zip(per["variant"], c.drop_duplicates(["scene", "variant"])["cell_id"],
                         strict=True):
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
    """The expected results: one line per check (``name``, ``verdict``: pass, miss or
    unresolved (n = N), ``detail``: the mean differences and their intervals)."""
    frame = pd.DataFrame({"Verdict": [c.verdict for c in checks],
                          "Check": [c.name for c in checks],
                          "Numbers": [c.detail for c in checks]},
                         columns=["Verdict", "Check", "Numbers"])
    return Table(name="expected_results", title="Expected results: the paper's claims, "
                 "judged on paired (scene, seed) differences", frame=frame,
                 formats=["str"] * 3,
                 notes=["Numbers: the rows' means, their mean difference and its 95 % "
                        "interval [lo, hi] (stratified bootstrap). pass / miss: the interval "
                        "lies wholly on the claimed / the other side of the threshold; "
                        "unresolved: it straddles it."])
