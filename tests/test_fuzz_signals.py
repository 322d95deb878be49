"""Fuzz suite, signals: SIGTERM and SIGINT in the middle of ``lilmaps map`` (a
subprocess) leave every existing file byte-identical and no temporary file; SIGTERM exits
143 and SIGINT 130, and the run's last checkpoint (MAP.h5.partial) resumes to the same map
as an uninterrupted run. A signal whose exception a finaliser swallows still stops the run
before it writes anything (the flake CI once hit: SIGTERM landed in a weakref callback)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from fuzz_fixtures import MAP_ARGS, make_dataset, make_lilmaps_map, snapshot

SLOW = [a if a != "3" or MAP_ARGS[i - 1] != "--map-iters" else "400"
        for i, a in enumerate(MAP_ARGS)]  # seconds per frame, so a signal lands mid-run


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("signals")
    make_lilmaps_map(make_dataset(d / "ds.h5"), d / "old.h5")
    return d


def _default_sigint() -> None:
    """The child's SIGINT as an interactive user's: a suite started in the background
    (``cmd &``) inherits SIGINT ignored, and Python then never raises KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupt(d: Path, sig: int) -> tuple[int, str]:
    """Start `lilmaps map` over the existing old.h5 and send ``sig`` once frame 1 is done."""
    env = {**os.environ, "LILMAPS_PROGRESS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "lilmaps_cli", "map", str(d / "ds.h5"), "-o", str(d / "old.h5"),
         *SLOW, "--checkpoint-every", "1"],
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env,
        preexec_fn=_default_sigint)
    assert proc.stderr is not None
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if line.startswith("mapping: 1/3"):
            proc.send_signal(sig)
            break
    rest = proc.stderr.read()
    proc.wait(timeout=120)
    return proc.returncode, "".join(lines) + rest


@pytest.mark.parametrize(("sig", "code", "word"), [(signal.SIGTERM, 143, "terminated"),
                                                   (signal.SIGINT, 130, "interrupted")])
def test_signal_mid_run_loses_nothing(files: Path, tmp_path: Path, sig: int, code: int,
                                      word: str) -> None:
    d = tmp_path / "case"
    d.mkdir()
    for name in ("ds.h5", "old.h5"):
        shutil.copyfile(files / name, d / name)
    before = snapshot(d)
    rc, err = _interrupt(d, sig)
    assert rc == code, err
    assert word in err and "Traceback" not in err, err
    after = snapshot(d)
    # the existing map and the dataset are untouched; the only new file is the checkpoint
    assert {k: v for k, v in after.items() if k in before} == before
    assert set(after) - set(before) <= {"old.h5.partial"}, sorted(after)
    assert not [p for p in d.iterdir() if p.name.startswith(".")], sorted(os.listdir(d))


def test_sigterm_checkpoint_resumes_to_the_uninterrupted_map(files: Path, tmp_path: Path
                                                             ) -> None:
    d = tmp_path / "case"
    d.mkdir()
    for name in ("ds.h5", "old.h5"):
        shutil.copyfile(files / name, d / name)
    rc, err = _interrupt(d, signal.SIGTERM)
    assert rc == 143 and (d / "old.h5.partial").exists(), err
    res = subprocess.run([sys.executable, "-m", "lilmaps_cli", "map", str(d / "ds.h5"), "-o",
                          str(d / "old.h5"), "--resume"], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert "resuming from" in res.stderr and "old.h5.partial" in res.stderr
    assert not (d / "old.h5.partial").exists()
    ref = tmp_path / "ref.h5"
    subprocess.run([sys.executable, "-m", "lilmaps_cli", "map", str(d / "ds.h5"), "-o",
                    str(ref), *SLOW], check=True, capture_output=True, timeout=300)
    from lilmaps_cli.maps import load_map

    a, b = load_map(d / "old.h5"), load_map(ref)
    pts = a.occupied_points()
    assert (pts == b.occupied_points()).all()
    assert (a.decode(pts) == b.decode(pts)).all()


class _SignalledInFinaliser:
    """An object whose finaliser receives the signal, as a weakref callback did in CI: the
    handler's exception is printed as "Exception ignored" and swallowed there."""

    def __init__(self, sig: int) -> None:
        self.sig = sig

    def __del__(self) -> None:
        from lilmaps_cli.signals import on_stop_signal

        on_stop_signal(self.sig, None)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_swallowed_by_a_finaliser_still_stops_the_run(tmp_path: Path, sig: int
                                                               ) -> None:
    from lilmaps_cli import signals
    from lilmaps_cli.fileio import write_text_atomic
    from lilmaps_cli.progress import report

    expected = signals.Terminated if sig == signal.SIGTERM else KeyboardInterrupt
    obj = _SignalledInFinaliser(sig)
    try:
        del obj  # the handler runs here and its exception is swallowed
        # the next progress report raises the request again ...
        with pytest.raises(expected) as caught:
            report(None, 1, 3)
        assert (caught.type is signals.Terminated) == (sig == signal.SIGTERM)
        # ... and so does every atomic rename: nothing is published, no temporary file
        out = tmp_path / "out.txt"
        out.write_text("before")
        with pytest.raises(expected):
            write_text_atomic(out, "after")
        assert out.read_text() == "before" and sorted(os.listdir(tmp_path)) == ["out.txt"]
    finally:
        signals.clear()
    report(None, 1, 3)  # once handled, the request is forgotten


def test_a_swallowed_stop_prints_no_traceback_and_other_errors_still_do(
        capsys: pytest.CaptureFixture[str]) -> None:
    """A stop request raised inside a finaliser is pending, so its "Exception ignored"
    report (a traceback on stderr) is left out; any other unraisable error is reported."""
    import sys

    from lilmaps_cli import signals

    class _Fails:
        def __del__(self) -> None:
            raise ValueError("a real finaliser bug")

    seen: list[type[BaseException]] = []
    before = sys.unraisablehook
    def record(u: object) -> None:
        seen.append(type(u.exc_value))  # type: ignore[attr-defined]

    sys.unraisablehook = record
    try:
        with signals.quiet_swallowed_stops():
            obj = _SignalledInFinaliser(signal.SIGTERM)
            del obj  # swallowed, pending: not reported
            bad = _Fails()
            del bad  # reported to the previous hook
            assert seen == [ValueError]
        assert sys.unraisablehook is record  # restored on exit
    finally:
        signals.clear()
        sys.unraisablehook = before


def _signal_after(argv: list[str], prefix: str, sig: int) -> tuple[int, str]:
    """Run ``lilmaps ARGV`` and send ``sig`` once a progress line starts with ``prefix``."""
    env = {**os.environ, "LILMAPS_PROGRESS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "lilmaps_cli", *argv], stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True, env=env,
                            preexec_fn=_default_sigint)
    assert proc.stderr is not None
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if line.startswith(prefix):
            proc.send_signal(sig)
            break
    rest = proc.stderr.read()
    proc.wait(timeout=120)
    return proc.returncode, "".join(lines) + rest


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_mid_encode_keeps_the_partial_file_to_continue(tmp_path: Path, sig: int,
                                                              code: int) -> None:
    from fuzz_fixtures import N_FRAMES
    from lilmaps_cli.datasets.store import open_dataset, write_dataset

    small = make_dataset(tmp_path / "small.h5")
    with open_dataset(small) as ds:  # the tiny frames many times over: a run of seconds
        header, frames = ds.header(), list(ds.frames())
    frames = [type(fr)(i, fr.pose, fr.depth, fr.semantic, fr.rgb)
              for i, fr in enumerate(frames * (600 // N_FRAMES))]
    write_dataset(tmp_path / "ds.h5", header, frames)
    small.unlink()
    (tmp_path / "f.h5").write_bytes(b"an earlier output")
    before = snapshot(tmp_path)
    argv = ["encode", str(tmp_path / "ds.h5"), "-o", str(tmp_path / "f.h5"), "--encoder",
            "simulated:noise=0.05", "--batch-size", "1"]
    rc, err = _signal_after(argv, "encoding: 60/600", sig)
    assert rc == code and "Traceback" not in err, err
    after = snapshot(tmp_path)
    assert {k: v for k, v in after.items() if k in before} == before
    assert set(after) - set(before) <= {"f.h5.partial"}, sorted(after)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    res = subprocess.run([sys.executable, "-m", "lilmaps_cli", *argv], capture_output=True,
                         text=True, timeout=300)  # the rerun continues from the partial file
    assert res.returncode == 0, res.stderr
    assert not (tmp_path / "f.h5.partial").exists()


@pytest.mark.slow
def test_sigterm_mid_ablation_loses_nothing(tmp_path: Path) -> None:
    from test_ablation import tiny_scene

    scene = tiny_scene(tmp_path / "tiny.h5")
    out = tmp_path / "abl"
    rc, err = _signal_after(["eval", "--ablation", str(scene), "-o", str(out), "--quick",
                             "--max-frames", "2", "--map-iters", "1", "--decoder-iters", "1",
                             "--device", "cpu", "--taus", "0.02"], "ablation: 3/", signal.SIGTERM)
    assert rc == 143 and "Traceback" not in err, err
    assert not [p for p in out.rglob(".*") if p.is_file()], sorted(map(str, out.rglob("*")))
