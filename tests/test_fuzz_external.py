"""Bad external prediction files through the real ``lilmaps eval``: each exits 3 with one
``error:`` line naming the file and the field, and writes nothing (a pickle that is not
weights-only-safe is refused, never executed)."""

from __future__ import annotations

import pickle
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fuzz_fixtures import D, snapshot
from fuzz_fixtures import make_dataset as make_fuzz_dataset
from lilmaps_cli.cli import app
from lilmaps_cli.plyio import write_ply

N = 1200  # the fuzz dataset's GT points
PTS = np.zeros((N, 3))


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("fuzz-external")
    make_fuzz_dataset(d / "ds.h5")
    return d


class Opener:
    """Unpickling this would create a file: a weights-only load must refuse it."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


@dataclass
class Case:
    id: str
    make: Callable[[Path], None]
    names: tuple[str, ...]
    args: tuple[str, ...] = ("eval", "{d}/bad.ply")


CASES: list[Case] = []


def case(id: str, make: Callable[[Path], None], *names: str,
         args: tuple[str, ...] = ("eval", "{d}/bad.ply")) -> None:
    CASES.append(Case(id, make, names, args))


def _ply(**props: np.ndarray) -> Callable[[Path], None]:
    def make(d: Path) -> None:
        pts = props.pop("_points", PTS)
        write_ply(d / "bad.ply", pts, None, vertex_properties=props)

    return make


def _npz(**arrays: object) -> Callable[[Path], None]:
    return lambda d: np.savez(d / "bad.npz", **arrays)  # type: ignore[arg-type]


NPZ = ("eval", "{d}/bad.npz")
PT = ("eval", "{d}/bad.pt", "--points", "{d}/bad.pth")
nan_pts = PTS.copy()
nan_pts[5, 1] = np.nan
feats = np.ones((N, D), np.float32)

# PLY
case("ply-no-z", lambda d: (d / "bad.ply").write_text(
    "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
    "property int label\nend_header\n0 0 1\n"), "bad.ply", "vertex.z")
case("ply-float-labels", _ply(label=np.zeros(N, np.float32)), "bad.ply", "vertex.label",
     "integer")
case("ply-label-out-of-range", _ply(label=np.full(N, 3, np.int32)), "bad.ply", "vertex.label",
     "out of range -1..2")
case("ply-nan-point", _ply(_points=nan_pts, label=np.zeros(N, np.int32)), "bad.ply",
     "vertex.x", "first row 5")
case("ply-features-wrong-dim", _ply(**{f"f_{i}": np.ones(N, np.float32) for i in range(4)}),
     "bad.ply", "vertex.f_0", "4-D")
case("ply-feature-gap", _ply(f_0=np.ones(N, np.float32), f_2=np.ones(N, np.float32)),
     "bad.ply", "vertex.f_1")
case("ply-int-features", _ply(**{f"f_{i}": np.ones(N, np.int32) for i in range(D)}),
     "bad.ply", "vertex.f_0", "float")
case("ply-nan-feature", _ply(**{f"f_{i}": np.where(np.arange(N) == 7, np.nan, 1.0)
                                .astype(np.float32) for i in range(D)}),
     "bad.ply", "vertex.f_0", "first row 7")
case("ply-neither", _ply(score=np.ones(N, np.float32)), "bad.ply", "vertex.label")
case("ply-both", _ply(label=np.zeros(N, np.int32), f_0=np.ones(N, np.float32)), "bad.ply",
     "vertex.label", "both")
case("ply-garbage", lambda d: (d / "bad.ply").write_bytes(b"\x89PNG\r\n" * 20), "bad.ply",
     "header")
case("ply-missing", lambda d: None, "none.ply", "no such", args=("eval", "{d}/none.ply"))
# NPZ
case("npz-points-2d", _npz(points=np.zeros((N, 2)), labels=np.zeros(N, np.int64)), "bad.npz",
     "'points'", "(N, 3)", args=NPZ)
case("npz-text-points", _npz(points=np.full((N, 3), "a"), labels=np.zeros(N, np.int64)),
     "bad.npz", "'points'", "real numbers", args=NPZ)
case("npz-labels-length", _npz(points=PTS, labels=np.zeros(N - 1, np.int64)), "bad.npz",
     "'labels'", f"({N},)", args=NPZ)
case("npz-labels-below", _npz(points=PTS, labels=np.full(N, -2, np.int64)), "bad.npz",
     "'labels'", "out of range", args=NPZ)
case("npz-nan-features", _npz(points=PTS, features=np.where(
    np.arange(N)[:, None] == 3, np.inf, feats)), "bad.npz", "'features'", "first row 3",
     args=NPZ)
case("npz-int-features", _npz(points=PTS, features=np.ones((N, D), np.int64)), "bad.npz",
     "'features'", args=NPZ)
case("npz-feature-rows", _npz(points=PTS, features=feats[:10]), "bad.npz", "'features'",
     args=NPZ)
case("npz-no-points", _npz(labels=np.zeros(N, np.int64)), "bad.npz", "'points'", args=NPZ)
case("npz-pickled", _npz(points=PTS, labels=np.array([{"a": 1}] * N, dtype=object)),
     "bad.npz", "not a readable", args=NPZ)
case("npz-garbage", lambda d: (d / "bad.npz").write_bytes(b"PK\x03\x04\xff" * 50), "bad.npz",
     "not a readable", args=NPZ)


# OpenScene
def _openscene(feat: object = None, mask: object = None, scene: object = None,
               points_nan: bool = False) -> Callable[[Path], None]:
    def make(d: Path) -> None:
        coords = PTS.astype(np.float32).copy()
        if points_nan:
            coords[2, 0] = np.nan
        torch.save(scene if scene is not None else (coords, np.zeros_like(coords),
                                                    np.zeros(N, np.int64)), d / "bad.pth")
        m = torch.ones(N, dtype=torch.bool) if mask is None else mask
        f = torch.ones(N, D).half() if feat is None else feat
        torch.save({"feat": f, "mask_full": m}, d / "bad.pt")

    return make


case("pt-mask-length", _openscene(mask=torch.ones(N - 5, dtype=torch.bool),
                                  feat=torch.ones(N - 5, D).half()), "bad.pt", "mask_full",
     f"{N - 5} entries", args=PT)
case("pt-feat-rows", _openscene(feat=torch.ones(N - 1, D).half()), "bad.pt", "'feat'",
     args=PT)
case("pt-int-mask", _openscene(mask=torch.ones(N, dtype=torch.int64)), "bad.pt", "mask_full",
     "bool", args=PT)
case("pt-float64-feat", _openscene(feat=torch.ones(N, D, dtype=torch.float64)), "bad.pt",
     "'feat'", "float16 or float32", args=PT)
case("pt-nan-feat", _openscene(feat=torch.full((N, D), float("nan")).half()), "bad.pt",
     "'feat'", "non-finite", args=PT)
case("pt-feat-dim", _openscene(feat=torch.ones(N, D + 1).half()), "bad.pt", "'feat'", "9-D",
     args=PT)
case("pth-nan-coords", _openscene(points_nan=True), "bad.pth", "coords", args=PT)
case("pth-not-a-tuple", _openscene(scene={"coords": 1}), "bad.pth", "coords", args=PT)
case("pt-not-a-dict", lambda d: (_openscene()(d), torch.save(torch.ones(3), d / "bad.pt")),
     "bad.pt", "'feat'", args=PT)
case("pt-no-feat", lambda d: (_openscene()(d), torch.save({"mask_full": torch.ones(N)},
                                                          d / "bad.pt")),
     "bad.pt", "'feat'", args=PT)
case("pt-without-points", _openscene(), "bad.pt", "--points", "mask_full",
     args=("eval", "{d}/bad.pt"))
case("pt-unsafe-torch-pickle", lambda d: (_openscene()(d), torch.save(
    {"feat": Opener(d / "pwned"), "mask_full": torch.ones(N, dtype=torch.bool)},
    d / "bad.pt")), "bad.pt", "refused", "open", args=PT)
case("pt-unsafe-plain-pickle", lambda d: (_openscene()(d), (d / "bad.pt").write_bytes(
    pickle.dumps({"feat": Opener(d / "pwned")}))), "bad.pt", "refused", args=PT)
case("pth-unsafe-pickle", lambda d: (_openscene()(d), torch.save(
    (Opener(d / "pwned"),), d / "bad.pth")), "bad.pth", "refused", args=PT)
case("pt-truncated", lambda d: (_openscene()(d), (d / "bad.pt").write_bytes(
    (d / "bad.pt").read_bytes()[:300])), "bad.pt", "not a readable torch file", args=PT)
# the prediction's label names
case("label-names-not-utf8", lambda d: (_ply(label=np.zeros(N, np.int32))(d),
                                        (d / "names.txt").write_bytes(b"\xff\xfefloor\n")),
     "names.txt", "UTF-8", args=("eval", "{d}/bad.ply", "--label-names", "{d}/names.txt"))
case("label-names-out-of-range", lambda d: (_ply(label=np.full(N, 2, np.int32))(d),
                                            (d / "names.txt").write_text("floor\nwall\n")),
     "bad.ply", "vertex.label", "out of range -1..1",
     args=("eval", "{d}/bad.ply", "--label-names", "{d}/names.txt"))


@pytest.mark.parametrize("c", CASES, ids=[c.id for c in CASES])
def test_bad_external_file(c: Case, base: Path, tmp_path: Path) -> None:
    d = tmp_path / "case"
    d.mkdir()
    shutil.copyfile(base / "ds.h5", d / "ds.h5")
    c.make(d)
    args = [a.format(d=d) for a in c.args] + ["--dataset", str(d / "ds.h5"), "--json",
                                              str(d / "out.json")]
    before = snapshot(d)
    res = CliRunner().invoke(app, args, env={"LILMAPS_PROGRESS": "0"})
    out = res.output
    assert "Traceback" not in out, out
    assert res.exit_code == 3, f"exit {res.exit_code}:\n{out}"
    errors = [ln for ln in out.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, out
    for name in c.names:
        assert name in errors[0], f"{name!r} not in {errors[0]!r}"
    assert errors[0].isprintable(), repr(errors[0])
    assert snapshot(d) == before  # nothing written (and no pickle executed)
    assert not (d / "pwned").exists()


def test_enough_cases() -> None:
    assert len(CASES) >= 35 and len({c.id for c in CASES}) == len(CASES)
