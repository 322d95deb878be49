"""The plain-line progress of logs (``commands.common.PlainProgress``): each line names the
task it counts, also when tasks start and end while others run (the ablation's cells)."""

from __future__ import annotations

import io

from rich.console import Console

from lilmaps_cli.commands import common
from lilmaps_cli.commands.common import PlainProgress


def _lines(buf: io.StringIO) -> list[str]:
    return [ln for ln in buf.getvalue().splitlines() if ln.strip()]


def test_a_task_started_after_one_ended_does_not_take_a_running_tasks_lines(monkeypatch):
    buf = io.StringIO()
    monkeypatch.setattr(common, "console", Console(file=buf, width=200, color_system=None))
    progress = PlainProgress("frames", interval=1e9)
    overall = progress.add_task("ablation", total=3)
    first = progress.add_task("cell A", total=10)
    second = progress.add_task("cell B", total=10)
    progress.update(first, completed=10)
    progress.remove_task(first)  # A ends while B runs ...
    third = progress.add_task("cell C", total=10)  # ... and C starts
    assert len({overall, second, third}) == 3
    progress.update(second, completed=5, stats={"known": 27})
    progress.update(third, completed=2, stats={"known": 1826})
    lines = _lines(buf)
    b_line = next(ln for ln in lines if ln.startswith("cell B: 5/10"))
    c_line = next(ln for ln in lines if ln.startswith("cell C: 2/10"))
    assert "known 27" in b_line and "known 1826" in c_line
    assert not any(ln.startswith("cell C: 5/10") for ln in lines)  # B's count under C's name


def test_the_rate_counts_the_work_of_this_run_only(monkeypatch):
    """A resumed run's first count includes frames mapped before it started; the printed
    rate is over what this run did (the mapper's own ``fps`` stat counts the same)."""
    buf = io.StringIO()
    monkeypatch.setattr(common, "console", Console(file=buf, width=200, color_system=None))
    now = [0.0]
    monkeypatch.setattr(common.time, "monotonic", lambda: now[0])
    progress = PlainProgress("frames", interval=1e9)
    task = progress.add_task("mapping", total=300)
    now[0] = 5.0
    progress.update(task, completed=150)  # resumed at frame 150: its first report
    now[0] = 15.0
    progress.update(task, completed=180)  # 30 frames in the next 10 s
    lines = _lines(buf)
    assert lines[0].startswith("mapping: 150/300 frames (50%)") and "frames/s" not in lines[0]
    assert lines[1].startswith("mapping: 180/300 frames (60%)  3.00 frames/s"), lines[1]


class _RecordingProgress(PlainProgress):
    entered = 0

    def __enter__(self) -> PlainProgress:
        type(self).entered += 1
        return super().__enter__()


def test_a_lazy_task_shows_no_bar_until_it_has_work(monkeypatch):
    """The ablation's SEM views per voxel: with ``views.json`` at hand the step reads no
    frame, and a terminal must not show an empty bar for it."""
    monkeypatch.setattr(common, "make_progress", lambda unit="frames": _RecordingProgress(unit))
    _RecordingProgress.entered = 0
    with common.progress_task("views", lazy=True):
        pass
    assert _RecordingProgress.entered == 0
    with common.progress_task("views", lazy=True) as on_progress:
        on_progress(1, 4, {})
        on_progress(2, 4, {})
    assert _RecordingProgress.entered == 1
    with common.progress_task("mapping"):  # the default: the bar from the start
        pass
    assert _RecordingProgress.entered == 2


def test_a_bracketed_cell_name_prints_as_it_is(capsys):
    import io

    from rich.console import Console
    from rich.markup import escape

    buf = io.StringIO()
    progress = PlainProgress("frames", interval=1e9)
    progress.console = Console(file=buf, width=200)
    task = progress.add_task(escape("LiLMaps^simple_Pretrained[nuscenes16]"), total=2)
    progress.update(task, completed=2)
    assert "LiLMaps^simple_Pretrained[nuscenes16]: 2/2 frames" in buf.getvalue()
    assert "\\[" not in buf.getvalue()
