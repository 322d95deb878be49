"""Extending lilmaps through its registries: a decoder and a baseline that exist only in this
test are registered, then used end to end through the same paths as the built-in ones (CLI
choices and validation, mapping, the map file, load_map, the validator, the ablation)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from torch import nn
from typer.testing import CliRunner

from lilmaps_cli.baselines import BASELINES, BaselineSpec
from lilmaps_cli.baselines.build import build_baseline
from lilmaps_cli.baselines.common import fuse_frames
from lilmaps_cli.cli import app
from lilmaps_cli.commands.mapcmd import build_config
from lilmaps_cli.config import BaselineConfig, InputConfig
from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.errors import InputFormatError, LilmapsError
from lilmaps_cli.evaluation.grid import GridOptions
from lilmaps_cli.evaluation.method_labels import baseline_label
from lilmaps_cli.evaluation.runs import methods
from lilmaps_cli.geometry import intrinsics_from_hfov, look_at
from lilmaps_cli.mapping.decoders import DECODERS, DecoderSpec
from lilmaps_cli.mapping.validate import validate_config
from lilmaps_cli.maps import load_map
from lilmaps_cli.vectors import normalize_rows

W, H, D = 8, 6, 12


@pytest.fixture()
def scene(tmp_path):
    """One frame looking straight down at the floor (z = 0.025) from 2 m: image columns 0-3
    (world y > 0) are floor, columns 4-7 (y < 0) table; rows span x in [-1.5, 1.5)."""
    pose = look_at(np.array([0.0, 0.0, 2.025]), np.array([0.0, 0.0, 0.025]))
    sem = np.zeros((H, W), np.int32)
    sem[:, 4:] = 1
    emb = normalize_rows(np.random.default_rng(0).normal(size=(2, D)))
    header = DatasetHeader(source="test:registry", label_names=["floor", "table"],
                           label_embeddings=emb, gt_points=np.zeros((2, 3), np.float32),
                           gt_labels=np.array([0, 1], np.int32),
                           intrinsics=intrinsics_from_hfov(W, H, 90.0), width=W, height=H)
    ds = tmp_path / "scene.h5"
    write_dataset(ds, header, [Frame(0, pose, np.full((H, W), 2.0, np.float32), semantic=sem)])
    return ds, emb


class LinearDecoder(nn.Module):
    """out = FC(e): the smallest decoder there is (no F)."""

    def __init__(self, feature_size: int, out_dim: int) -> None:
        super().__init__()
        self.fc = nn.Linear(feature_size, out_dim)

    def forward(self, e: torch.Tensor, f: torch.Tensor | None = None) -> torch.Tensor:
        assert f is None, "a decoder registered without F must not be handed F"
        return self.fc(e)


@pytest.fixture()
def linear_decoder():
    DECODERS.register(DecoderSpec("linear-test", "out = FC(e)", uses_f=False,
                                  build=lambda cfg, m, d: LinearDecoder(m, d)))
    yield
    DECODERS.unregister("linear-test")


def test_a_registered_decoder_is_a_cli_choice_and_maps_end_to_end(scene, linear_decoder,
                                                                   tmp_path):
    ds, emb = scene
    cfg = build_config({"decoder": "linear-test"})
    validate_config(cfg)
    assert cfg.decoder.kind == "linear-test"
    with pytest.raises(LilmapsError, match="full, simple, linear-test"):
        build_config({"decoder": "linear"})

    out = tmp_path / "map.h5"
    res = CliRunner().invoke(app, ["map", str(ds), "-o", str(out), "--input", "sem",
                                   "--decoder", "linear-test", "--pixel-stride", "1",
                                   "--map-iters", "30", "--decoder-iters", "30",
                                   "--batch-size", "48", "--threads", "1", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    with h5py.File(out, "r") as f:
        assert f["decoder"].attrs["kind"] == "linear-test"
        assert set(f["decoder"]) == {"fc.weight", "fc.bias"}
        assert f["decoder/fc.weight"].shape == (D, 16)  # m: the octree's corner features
        assert f["lilmaps"].attrs["f_size"] == 0 and "fvectors" not in f["octree"]
    m = load_map(out)  # validated on open, decoder rebuilt from the registry
    assert isinstance(m.state.decoder, LinearDecoder)
    # both labels were learned: each half of the view decodes closest to its own label
    pts = np.array([[0.25, 0.75, 0.025], [0.25, -0.75, 0.025]], np.float32)  # two pixels
    assert m.inside(pts).all()
    assert (m.decode(pts) @ emb.T).argmax(axis=1).tolist() == [0, 1]


def _low_points(dataset, cfg, *, seed=0, on_progress=None):
    """A test baseline: the 2D grid of the points lower than 0.5 m."""
    return fuse_frames(dataset, cfg, ndim=2, seed=seed, on_progress=on_progress,
                       point_filter=lambda lpc, frame: lpc.subset(lpc.points[:, 2] < 0.5))


@pytest.fixture()
def floor_grid():
    BASELINES.register(BaselineSpec("floorgrid-test", "FloorGrid", "low points on a 2D grid",
                                    ndim=2, fuse=_low_points))
    yield
    BASELINES.unregister("floorgrid-test")


def test_a_registered_baseline_builds_loads_validates_and_joins_the_ablation(scene, floor_grid,
                                                                            tmp_path):
    ds, emb = scene
    out = tmp_path / "grid.h5"
    cfg = BaselineConfig(cell_size=0.5, inputs=InputConfig("sem", pixel_stride=1))
    summary = build_baseline("floorgrid-test", ds, out, cfg)
    m = load_map(out)  # opened by kind through the registry, validated on open
    assert m.header.kind == "floorgrid-test" and summary.cells == len(m)
    # the view spans x in [-1.5, 1.5), y in [-2, 2): 6 x 8 cells of 0.5 m, one pixel each
    assert len(m) == 48
    floor, table = m.decode(np.array([[0.2, 1.0, 0.0], [0.2, -1.0, 3.0]], np.float32))
    np.testing.assert_allclose(floor, emb[0], atol=1e-6)  # a cell holds one pixel's label
    np.testing.assert_allclose(table, emb[1], atol=1e-6)  # 2D: the height is ignored

    assert "floorgrid-test" in GridOptions().baselines and "floorgrid-test" in methods()
    assert baseline_label("floorgrid-test", "sem") == ("FloorGrid_SEM",
                                                       "FloorGrid$_\\textrm{SEM}$")
    BASELINES.unregister("floorgrid-test")
    try:
        with pytest.raises(InputFormatError, match="unknown map kind 'floorgrid-test'"):
            load_map(out)
    finally:
        BASELINES.register(BaselineSpec("floorgrid-test", "FloorGrid", "", 2, _low_points))
