"""``lilmaps map --resume`` tells the truth: the dataset (source and content digest, or the
file for a map that stored no digest) and every setting that changes the map are compared
with what the map or its checkpoint stored; a disagreement is one ``error:`` line naming it
with both values, exit 2, even when nothing is left to resume. Run-only options may
differ."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

from fuzz_fixtures import MAP_ARGS, make_dataset, make_lilmaps_map
from lilmaps_cli.cli import app
from lilmaps_cli.mapping.resume import RUN_FIELDS


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("resume")
    make_lilmaps_map(make_dataset(d / "ds.h5"), d / "m.h5")
    make_dataset(d / "other.h5", source="synthetic:other")
    make_dataset(d / "reshot.h5", seed=1)  # same source, other content
    return d


def _digests(d: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in d.iterdir()}


def _resume(base: Path, tmp_path: Path, *args: str, dataset: str = "ds.h5",
            edit_map: bool = False) -> tuple[int, str, Path]:
    d = tmp_path / "case"
    shutil.copytree(base, d)
    if edit_map:  # a map written before maps stored their dataset's digest, from ds.h5 here
        with h5py.File(d / "m.h5", "a") as f:  # (and before the header's own digest)
            del f.attrs["dataset_digest"]
            del f.attrs["header_sha256"]
            f.attrs["dataset_path"] = str((d / "ds.h5").resolve())
    before = _digests(d)
    res = CliRunner().invoke(app, ["map", str(d / dataset), "-o", str(d / "m.h5"), "--resume",
                                   *args], env={"LILMAPS_PROGRESS": "0"})
    assert "Traceback" not in res.output, res.output
    assert _digests(d) == before  # nothing written, nothing left behind
    return res.exit_code, " ".join(res.output.split()), d


def _error(text: str) -> str:
    assert text.count("error:") == 1, text
    return text[text.index("error:"):]


def test_same_dataset_and_settings_have_nothing_to_resume(base: Path, tmp_path: Path) -> None:
    code, text, _ = _resume(base, tmp_path, *MAP_ARGS, "--input", "sem",
                            "--threads", "2", "--checkpoint-every", "1")
    assert code == 0 and "nothing to resume" in text and "error" not in text
    assert set(RUN_FIELDS) == {"max_frames", "checkpoint_every", "device", "threads"}


@pytest.mark.parametrize(("args", "named"), [
    (["--tau", "0.05"], "tau (0.02 in the map, 0.05 now)"),
    (["--levels", "8,9,10"], "octree.levels ([9, 10] in the map, [8, 9, 10] now)"),
    (["--input", "gt"], "inputs.variant (sem in the map, gt now)"),
    (["--update", "mean", "--seed", "4"], "seed (0 in the map, 4 now); update (ema in the "
                                          "map, mean now)"),
], ids=["tau", "levels", "input", "two"])
def test_a_different_setting_is_named_even_with_nothing_left(base: Path, tmp_path: Path,
                                                             args: list[str],
                                                             named: str) -> None:
    code, text, d = _resume(base, tmp_path, *args)
    assert code == 2
    line = _error(text)
    assert f"{d / 'm.h5'}: cannot resume with different settings: {named}" in line


def test_another_dataset_is_named(base: Path, tmp_path: Path) -> None:
    code, text, _ = _resume(base, tmp_path, dataset="other.h5")
    assert code == 2
    assert ("dataset source ('synthetic:fuzz' in the map, 'synthetic:other' now)"
            in _error(text))
    code, text, _ = _resume(base, tmp_path / "b", dataset="reshot.h5")
    assert code == 2 and "dataset content (digest " in _error(text)


def test_a_map_without_a_digest_is_compared_by_its_dataset_file(base: Path,
                                                                tmp_path: Path) -> None:
    code, text, _ = _resume(base, tmp_path, edit_map=True)
    assert code == 0 and "nothing to resume" in text
    code, text, d = _resume(base, tmp_path / "b", dataset="reshot.h5", edit_map=True)
    assert code == 2
    assert (f"dataset file ({(d / 'ds.h5').resolve()} in the map, "
            f"{(d / 'reshot.h5').resolve()} now)") in _error(text)


def test_the_checkpoint_is_what_a_resume_is_compared_with(base: Path, tmp_path: Path) -> None:
    d = tmp_path / "src"
    shutil.copytree(base, d)
    shutil.copyfile(d / "m.h5", d / "m.h5.partial")  # an interrupted run's checkpoint
    code, text, case = _resume(d, tmp_path, "--tau", "0.1")
    assert code == 2
    assert f"{case / 'm.h5.partial'}: cannot resume with different settings: tau" in _error(text)
