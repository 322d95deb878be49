"""Fuzz suite, faults (issue 31): a full disk and flipped bytes, across the commands.

Disk full: every command that writes runs with its output on a small tmpfs that is already
full (where this machine lets the test mount one; prepare and map also in a subprocess, as
their segfaults were at interpreter exit), and again with a fault-injecting writer that
always runs (the raw writes of HDF5 files and the text writes refuse with ENOSPC after a
budget). Flipped bytes: one chunk of one array of each file kind (dataset, map, features
file, decoder track). Meshes: a NaN vertex and a face index out of range.

Every case asserts its exit code (6 the storage, 3 the input), exactly one ``error:`` line,
no traceback, no core dump, every file that existed byte-identical, and no file added (no
temporary file, no partial output; a map's last good checkpoint where one is named).
"""

from __future__ import annotations

import errno
import os
import pathlib
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from fuzz_fixtures import MAP_ARGS, make_dataset, make_lilmaps_map, snapshot
from lilmaps_cli.cli import app

runner = CliRunner()
ENC = ["--encoder", "simulated:noise=0.05", "--seed", "1"]


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """ds.h5, map.h5, feats.h5 (encode) and track.h5 (map --record-track), all tiny."""
    d = tmp_path_factory.mktemp("faults-base")
    ds = make_dataset(d / "ds.h5")
    make_lilmaps_map(ds, d / "map.h5")
    r = runner.invoke(app, ["encode", str(ds), "-o", str(d / "feats.h5"), *ENC])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["map", str(ds), "-o", str(d / "tracked.h5"), *MAP_ARGS,
                            "--record-track", str(d / "track.h5")])
    assert r.exit_code == 0, r.output
    return d


def _one_error(output: str, code: int, rc: int, *names: str) -> str:
    lines = [ln for ln in output.splitlines() if ln.startswith("error:")]
    assert rc == code, output
    assert len(lines) == 1, output
    assert "Traceback" not in output, output
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


# -- a full disk ------------------------------------------------------------------------------
@pytest.fixture()
def full_disk(tmp_path: Path) -> Iterator[Path]:
    """A 1 MB tmpfs, filled but for a few kB (skipped where mounting is not allowed)."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({res.stderr.strip() or res.returncode}); "
                    "the fault-injecting cases cover the same paths")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(folder: Path) -> None:
    """Fill the file system to its last byte."""
    with open(folder / "filler", "wb", buffering=0) as fh:
        for size in (1 << 16, 4096, 512, 1):
            try:
                while True:
                    fh.write(b"\0" * size)
            except OSError as e:
                assert e.errno == errno.ENOSPC, e


def _write_cases(base: Path, out: Path) -> dict[str, tuple[list[str], str]]:
    """command id -> (argv, the output file it writes under ``out``)."""
    ds, mp = str(base / "ds.h5"), str(base / "map.h5")
    return {
        "prepare": (["prepare", "synthetic:studio", "-o", str(out / "p.h5"), "--frames", "2",
                     "--resolution", "32x24", "--density", "100", "--text-encoder",
                     "clip:matterport21-vitb32", "--label-set", "matterport21", "--no-rgb"],
                    "p.h5"),
        "map": (["map", ds, "-o", str(out / "m.h5"), *MAP_ARGS], "m.h5"),
        "encode": (["encode", ds, "-o", str(out / "f.h5"), *ENC], "f.h5"),
        "eval-json": (["eval", mp, "--dataset", ds, "--json", str(out / "e.json")], "e.json"),
        "query": (["query", mp, "floor", "-o", str(out / "q.ply")], "q.ply"),
    }


def _old_outputs(out: Path, name: str) -> None:
    """An earlier output under the name the command writes (it must survive untouched)."""
    (out / name).write_bytes(b"an earlier output " * 8)


@pytest.mark.parametrize("cmd", ["prepare", "map", "encode", "eval-json", "query"])
def test_full_disk_is_one_line_exit_6(base: Path, full_disk: Path, cmd: str) -> None:
    argv, name = _write_cases(base, full_disk)[cmd]
    _old_outputs(full_disk, name)
    _fill(full_disk)
    before = snapshot(full_disk)
    r = runner.invoke(app, argv)
    line = _one_error(r.output, 6, r.exit_code, name, "the disk is full", "free in")
    assert snapshot(full_disk) == before, (line, sorted(os.listdir(full_disk)))


@pytest.mark.slow
@pytest.mark.parametrize("cmd", ["prepare", "map"])
def test_full_disk_subprocess_exits_6_without_a_core_dump(base: Path, full_disk: Path,
                                                          cmd: str) -> None:
    argv, name = _write_cases(base, full_disk)[cmd]
    _old_outputs(full_disk, name)
    _fill(full_disk)
    before = snapshot(full_disk)
    res = subprocess.run([sys.executable, "-m", "lilmaps_cli", *argv], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode not in (-11, -6, 134, 139), res.stderr  # SIGSEGV / SIGABRT
    _one_error(res.stderr, 6, res.returncode, name, "the disk is full")
    assert "Exception ignored" not in res.stderr, res.stderr
    assert snapshot(full_disk) == before


# -- a fault-injecting writer (always runs) -------------------------------------------------
class Refuser:
    """Writes to files under ``folder`` refuse with ENOSPC once ``budget`` bytes went in, or
    from the ``nth`` distinct file on (1-based): the raw writes of HDF5 files (os.pwrite,
    :class:`lilmaps_cli.fileio.H5Output`) and whole-file writes (Path.write_bytes)."""

    def __init__(self, folder: Path, *, budget: int | None = None, nth: int | None = None):
        self.folder = str(folder.resolve())
        self.budget, self.nth = budget, nth
        self.files: list[str] = []
        self.written = 0
        self.refused = 0

    def _check(self, path: str, n: int) -> None:
        if not path.startswith(self.folder + os.sep):
            return
        if path not in self.files:
            self.files.append(path)
        over = self.budget is not None and self.written + n > self.budget
        late = self.nth is not None and self.files.index(path) + 1 >= self.nth
        if over or late:
            self.refused += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        self.written += n

    def install(self, monkeypatch: pytest.MonkeyPatch) -> Refuser:
        real_pwrite, real_write_bytes = os.pwrite, pathlib.Path.write_bytes

        def pwrite(fd: int, data: object, offset: int) -> int:
            self._check(os.readlink(f"/proc/self/fd/{fd}"), len(memoryview(data)))
            return real_pwrite(fd, data, offset)

        def write_bytes(p: pathlib.Path, data: bytes) -> int:
            self._check(str(Path(p).resolve()), len(data))
            return real_write_bytes(p, data)

        monkeypatch.setattr(os, "pwrite", pwrite)
        monkeypatch.setattr(pathlib.Path, "write_bytes", write_bytes)
        return self


@pytest.mark.parametrize("cmd", ["prepare", "map", "encode", "eval-json"])
@pytest.mark.parametrize("budget", [0, 20000])
def test_refused_writes_are_one_line_exit_6(base: Path, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch, cmd: str,
                                            budget: int) -> None:
    out = tmp_path / "out"
    out.mkdir()
    argv, name = _write_cases(base, out)[cmd]
    _old_outputs(out, name)
    before = snapshot(out)
    refuser = Refuser(out, budget=budget).install(monkeypatch)
    r = runner.invoke(app, argv)
    if budget and not refuser.refused:  # the output fits the budget: nothing to refuse
        assert r.exit_code == 0, r.output
        return
    line = _one_error(r.output, 6, r.exit_code, name, "the disk is full", "needs")
    assert refuser.refused, line
    assert snapshot(out) == before, (line, sorted(os.listdir(out)))


def test_a_checkpoint_that_cannot_be_written_keeps_the_last_good_one(
        base: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from lilmaps_cli.mapping.mapfile import MapState

    out = tmp_path / "out"
    out.mkdir()
    _old_outputs(out, "m.h5")
    before = snapshot(out)
    # the lock file (m.h5.lock) and the first checkpoint go in, the second checkpoint not
    Refuser(out, nth=3).install(monkeypatch)
    r = runner.invoke(app, ["map", str(base / "ds.h5"), "-o", str(out / "m.h5"), *MAP_ARGS,
                            "--checkpoint-every", "1"])
    line = _one_error(r.output, 6, r.exit_code, "m.h5.partial", "the disk is full",
                      "last good checkpoint")
    after = snapshot(out)
    assert {k: v for k, v in after.items() if k in before} == before
    assert set(after) - set(before) == {"m.h5.partial"}, (line, sorted(after))  # lock gone
    monkeypatch.undo()
    state, _ = MapState.load(out / "m.h5.partial")
    assert state.frames_done == 1


def test_a_full_disk_under_an_ablation_is_one_line_exit_6(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from lilmaps_cli.evaluation import runs
    from test_ablation import fake_result, tiny_scene

    scene = tiny_scene(tmp_path / "tiny.h5")
    out = tmp_path / "abl"
    out.mkdir()
    monkeypatch.setattr(runs, "run_cell",
                        lambda cell, workdir, **kw: fake_result(cell, workdir))
    refuser = Refuser(out, budget=4000).install(monkeypatch)
    r = runner.invoke(app, ["eval", "--ablation", str(scene), "-o", str(out), "--quick",
                            "--taus", "0.02"])
    _one_error(r.output, 6, r.exit_code, str(out), "the disk is full")
    assert refuser.refused
    assert not [p for p in out.rglob(".*") if p.name.endswith(".tmp")], list(out.rglob("*"))


# -- flipped bytes ----------------------------------------------------------------------------
def _flip_chunk(path: Path, key: str) -> None:
    """Invert 64 bytes in the middle of the first data chunk of array ``key``."""
    with h5py.File(path, "r") as f:
        info = f[key].id.get_chunk_info(0)
        assert f[key].fletcher32
    data = bytearray(path.read_bytes())
    mid = info.byte_offset + info.size // 2
    lo = max(info.byte_offset, mid - 32)
    for i in range(lo, min(lo + 64, info.byte_offset + info.size)):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


FLIPS = [  # (file, array, the command that reads it: {d} the case folder)
    ("ds.h5", "frames/depth", ["map", "{d}/ds.h5", "-o", "{d}/new.h5", *MAP_ARGS]),
    ("ds.h5", "gt/points", ["eval", "{d}/map.h5", "--dataset", "{d}/ds.h5"]),
    ("map.h5", "octree/level_0/corner_features", ["query", "{d}/map.h5", "floor", "-o",
                                                  "{d}/q.ply"]),
    ("map.h5", "decoder/fc1.weight", ["eval", "{d}/map.h5", "--dataset", "{d}/ds.h5"]),
    ("feats.h5", "features", ["map", "{d}/ds.h5", "-o", "{d}/new.h5", *MAP_ARGS, "--input",
                              "encoder", "--encoder", "features:{d}/feats.h5"]),
    ("track.h5", "memory/features", ["map", "{d}/ds.h5", "-o", "{d}/new.h5", *MAP_ARGS,
                                     "--decoder-track", "{d}/track.h5"]),
]


@pytest.mark.parametrize(("name", "key", "argv"), FLIPS,
                         ids=[f"{n}:{k}" for n, k, _ in FLIPS])
def test_flipped_bytes_are_found_on_read(base: Path, tmp_path: Path, name: str, key: str,
                                         argv: list[str]) -> None:
    d = tmp_path / "case"
    d.mkdir()
    for f in ("ds.h5", "map.h5", "feats.h5", "track.h5"):
        shutil.copyfile(base / f, d / f)
    _flip_chunk(d / name, key)
    before = snapshot(d)
    r = runner.invoke(app, [a.replace("{d}", str(d)) for a in argv])
    _one_error(r.output, 3, r.exit_code, str(d / name), key, "checksum mismatch")
    assert snapshot(d) == before


def test_a_changed_header_attribute_fails_its_digest(base: Path, tmp_path: Path) -> None:
    d = tmp_path / "case"
    d.mkdir()
    for f in ("ds.h5", "map.h5"):
        shutil.copyfile(base / f, d / f)
    with h5py.File(d / "map.h5", "r+") as f:  # still valid JSON, one digit off
        f.attrs["config"] = f.attrs["config"].replace('"tau": 0.', '"tau": 1.', 1)
    before = snapshot(d)
    r = runner.invoke(app, ["eval", str(d / "map.h5"), "--dataset", str(d / "ds.h5")])
    _one_error(r.output, 3, r.exit_code, str(d / "map.h5"), "attrs[header_sha256]", "config")
    assert snapshot(d) == before


def _without_checksums(src: Path, dst: Path) -> Path:
    """``src`` rewritten as files were before checksums: the same arrays, no filter."""
    with h5py.File(src, "r") as a, h5py.File(dst, "w") as b:
        def copy(name: str, node: object) -> None:
            if isinstance(node, h5py.Group):
                b.require_group(name).attrs.update(node.attrs)
            elif isinstance(node, h5py.Dataset):
                b.create_dataset(name, data=node[()], compression=node.compression)
                b[name].attrs.update(node.attrs)
        b.attrs.update(a.attrs)
        a.visititems(copy)
    return dst


@pytest.mark.parametrize("name", ["ds.h5", "map.h5"])
def test_files_without_checksums_open_marked_unverified(base: Path, tmp_path: Path,
                                                        name: str) -> None:
    r = runner.invoke(app, ["info", str(base / name), "--json"])
    assert r.exit_code == 0, r.output
    assert '"integrity": "verified: fletcher32"' in r.output
    old = _without_checksums(base / name, tmp_path / name)
    r = runner.invoke(app, ["info", str(old), "--json"])
    assert r.exit_code == 0, r.output
    assert '"integrity": "unverified"' in r.output


def test_a_map_without_checksums_still_evaluates(base: Path, tmp_path: Path) -> None:
    old = _without_checksums(base / "map.h5", tmp_path / "map.h5")
    a = runner.invoke(app, ["eval", str(old), "--dataset", str(base / "ds.h5")])
    b = runner.invoke(app, ["eval", str(base / "map.h5"), "--dataset", str(base / "ds.h5")])
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    assert a.output == b.output  # the same metrics, to the last digit


# -- meshes -----------------------------------------------------------------------------------
def _mesh(tmp_path: Path, edit: str) -> tuple[Path, Path]:
    from fixtures_readers import box_rects, rects_to_mesh
    from lilmaps_cli.plyio import write_ply

    verts, faces, cats = rects_to_mesh(box_rects((0, 0, 0), (4, 3, 2.5), 1))
    cats[:8] = 2
    if edit == "nan-vertex":
        verts[3] = [np.nan, 0, 0]
    elif edit == "face-out-of-range":
        faces[5, 1] = len(verts) + 7
    elif edit == "degenerate-face":
        faces[6] = [faces[6, 0], faces[6, 0], faces[6, 1]]
    p = tmp_path / "room.ply"
    write_ply(p, verts, faces, face_properties={"label": cats.astype(np.int32)})
    names = tmp_path / "names.txt"
    names.write_text("unlabeled\nwall\nfloor\n")
    return p, names


def _prepare_mesh(tmp_path: Path, edit: str) -> tuple[object, Path]:
    p, names = _mesh(tmp_path, edit)
    out = tmp_path / "m.h5"
    r = runner.invoke(app, ["prepare", f"mesh:{p}", "--label-names", str(names), "-o",
                            str(out), "--frames", "2", "--resolution", "16x12", "--density",
                            "50", "--text-encoder", "clip:matterport21-vitb32", "--label-set",
                            "matterport21", "--no-rgb"])
    return r, out


@pytest.mark.parametrize(("edit", "names"), [("nan-vertex", ("vertex 3", "not finite")),
                                             ("face-out-of-range", ("face 5", "out of range"))])
def test_broken_mesh_is_one_line_exit_3(tmp_path: Path, edit: str, names: tuple[str, ...]
                                        ) -> None:
    r, out = _prepare_mesh(tmp_path, edit)
    _one_error(r.output, 3, r.exit_code, "room.ply", *names)
    assert not out.exists()


def test_degenerate_faces_are_dropped_with_a_caution(tmp_path: Path) -> None:
    r, out = _prepare_mesh(tmp_path, "degenerate-face")
    assert r.exit_code == 0, r.output
    assert "caution:" in r.output and "1 degenerate face" in r.output
    assert "first face 6" in " ".join(r.output.split())
    assert out.exists()


# -- the translation itself -------------------------------------------------------------------
@pytest.mark.parametrize(("exc", "code"), [
    (OSError(errno.ENOSPC, "No space left on device", "/x/a.h5"), errno.ENOSPC),
    (OSError(errno.EDQUOT, "Disk quota exceeded"), errno.EDQUOT),
    (OSError(errno.EIO, "Input/output error"), errno.EIO),
    (RuntimeError("Can't decrement id ref count (file write failed: time = ..., filename = "
                  "'/x/.a.h5.tmp', file descriptor = 3, errno = 28, error message = 'No "
                  "space left on device', buf = 0x5)"), errno.ENOSPC),
    (OSError("Can't close file (file write failed: ... error message = 'No space left on "
             "device')"), errno.ENOSPC),
    (OSError(errno.ENOENT, "No such file or directory"), None),
    (OSError("Unable to open file (file signature not found)"), None),
    (ValueError("errno = 28"), None),
])
def test_storage_errors_are_told_apart_from_other_errors(exc: BaseException, code: int | None
                                                         ) -> None:
    from lilmaps_cli.fileio import storage_errno

    assert storage_errno(exc) == code


def test_a_storage_oserror_no_writer_translated_is_one_line_exit_6() -> None:
    import typer

    from lilmaps_cli.commands.common import guarded

    small = typer.Typer()

    @small.command()
    @guarded
    def write() -> None:
        raise OSError(errno.EIO, "Input/output error", "/data/out/x.h5")

    r = runner.invoke(small, [])
    line = _one_error(r.output, 6, r.exit_code, "/data/out/x.h5", "I/O error (EIO)")
    assert "Traceback" not in r.output, line
