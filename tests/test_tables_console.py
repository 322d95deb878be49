"""The ablation's tables in a terminal of 80 columns: every row named in full, no line
longer than the console, brackets printed as data, wide tables split."""

import io

import pandas as pd
from rich.console import Console

from lilmaps_cli.evaluation.tables import Table, to_rich

LONG = ["LiLMaps^simple_Pretrained[scannet20]", "LiLMaps^simple_Pretrained[nuscenes16]",
        "LiLMaps*_GT", "[bold]VLMaps2D_ENC[/bold]"]


def render(table: Table, width: int = 80) -> str:
    console = Console(width=width, record=True, file=io.StringIO())
    console.print(to_rich(table))
    return console.export_text()


def check_readable(text: str, names: list[str], width: int = 80) -> None:
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= width
    for name in names:
        assert any(name in line for line in lines), f"{name!r} not printed in full"


def quality(scenes: tuple[str, ...]) -> Table:
    metrics = ("A", "mR", "mP", "mIoU", "Cov", "A (common)", "mIoU (common)", "Cov (common)")
    cols = pd.MultiIndex.from_tuples([("", "Method")] + [(s, m) for s in scenes
                                                         for m in metrics])
    frame = pd.DataFrame([[n] + [0.5] * (len(cols) - 1) for n in LONG], columns=cols)
    return Table(name="map_quality", title="Map quality", frame=frame,
                 formats=["str"] + ["pct"] * (len(cols) - 1), breaks=[2],
                 notes=["a note with [scannet20] in it, long enough to need a second line "
                        "at eighty columns of the terminal"])


def test_wide_grouped_table_splits_by_scene_and_repeats_the_names():
    text = render(quality(("apartment", "studio")))
    check_readable(text, LONG)
    assert "a note with [scannet20] in it" in text
    titles = [line for line in text.splitlines() if line.startswith("Map quality")]
    assert len(titles) >= 2
    assert any("apartment" in t for t in titles) and any("studio" in t for t in titles)
    assert not any("apartment" in t and "studio" in t for t in titles)
    for name in LONG:  # every split table repeats the row names
        assert sum(name in line for line in text.splitlines()) == len(titles)


def test_one_scene_drops_the_scene_prefix_from_the_headers():
    text = render(quality(("apartment",)))
    check_readable(text, LONG)
    assert "apartment A" not in text and "apartment mIoU" not in text
    assert "Map quality, apartment" in text
    assert "50.0" in text


def test_a_scene_column_with_one_value_goes_to_the_title_and_text_wraps():
    ranges = ["1 (picture, chair, sofa, other furniture, shower curtain)", "3", "0", "2", "1"]
    frame = pd.DataFrame([["apartment", n, *ranges] for n in LONG],
                         columns=["Scene", "Decoder", "100-90", "90-80", "80-70", "70-50",
                                  "50-0"])
    t = Table(name="decoders", title="Decoders", frame=frame, formats=["str"] * 7)
    text = render(t)
    check_readable(text, LONG)
    assert "Decoders, apartment" in text
    assert "│ apartment" not in text
    assert "picture," in text and "curtain)" in text


def test_many_numeric_columns_never_cut_a_value():
    cols = ["Scene", "Variant", "Frames", "Seconds", "Frames/s", "Peak RSS (MB)", "Map bytes",
            "Fusion3D / map"]
    frame = pd.DataFrame([["apartment", n, 123456, 1234.5, 12.25, 4321, 3 * 2 ** 20, 12.5]
                          for n in LONG] + [["studio", "x", 1, 1.0, 1.0, 1, 1, 1.0]],
                         columns=cols)
    t = Table(name="cost", title="Cost per variant", frame=frame,
              formats=["str", "str", "int", "f1", "f2", "int", "bytes", "ratio"])
    for width in (80, 120):
        text = render(t, width)
        check_readable(text, LONG, width)
        for value in ("123456", "1234.5", "12.25", "4321", "3.0 MiB", "12.5x"):
            assert value in text
        assert "studio" in text  # two scenes: the column stays
