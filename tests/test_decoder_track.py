"""Algorithm 1's decoder track (mapping/track.py): runs that replay it give, bit for bit,
the maps the same runs give computing Algorithm 1; a track that does not fit the run is
refused with one line naming the file and the field; the ablation's updates share one."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from lilmaps_cli.config import MappingConfig
from lilmaps_cli.datasets.store import DatasetHeader, Frame, write_dataset
from lilmaps_cli.errors import InputFormatError, LilmapsError
from lilmaps_cli.evaluation import runs
from lilmaps_cli.evaluation.ablation import run_grid
from lilmaps_cli.evaluation.executors import SequentialExecutor
from lilmaps_cli.evaluation.grid import GridOptions, build_grid
from lilmaps_cli.evaluation.tables import cost_table
from lilmaps_cli.mapping.mapper import run_mapping
from lilmaps_cli.mapping.track import track_path

NAMES = ["wall", "floor", "bed", "sofa"]


def _scene(path: Path, frames: int = 5, source: str = "test:stripes") -> Path:
    """A wall 2 m ahead in four label stripes, the camera sliding along it, so that the
    simulated encoder's edge mixtures bring new features in several frames."""
    w, h = 48, 32
    k = np.array([[24.0, 0, 24.0], [0, 24.0, 16.0], [0, 0, 1]])
    xs, ys = np.meshgrid(np.arange(-3.0, 3.5, 0.03), np.arange(-1.4, 1.4, 0.03))
    pts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 2.0)], 1).astype(np.float32)
    labs = (np.floor((pts[:, 0] + 3.0) / 0.8).astype(np.int32) % len(NAMES)).astype(np.int32)
    emb = np.random.default_rng(1).normal(size=(len(NAMES), 16)).astype(np.float32)
    hdr = DatasetHeader(source=source, label_names=NAMES, label_embeddings=emb,
                        gt_points=pts, gt_labels=labs, intrinsics=k, width=w, height=h)
    frs = []
    for i in range(frames):
        pose = np.eye(4)
        pose[0, 3] = 0.5 * i
        frs.append(Frame(i, pose, np.full((h, w), 2.0, np.float32), None))
    write_dataset(path, hdr, frs)
    return path


def _cfg(update: str, **kw) -> MappingConfig:
    cfg = MappingConfig(**{"map_iters": 5, "decoder_iters": 4, "batch_size": 64,
                           "threads": 1, "update": update, **kw})
    cfg.inputs.variant = "encoder"
    return cfg


def _map_file(path: Path) -> dict[str, object]:
    """Every array of a map file, and its numpy generator's state."""
    out: dict[str, object] = {}
    with h5py.File(path) as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset)
                     else None)
        out["numpy_rng"] = f["lilmaps"].attrs["numpy_rng"]
    return out


def _same(a: dict[str, object], b: dict[str, object]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    d = tmp_path_factory.mktemp("track")
    scene = _scene(d / "scene.h5")
    summary = run_mapping(scene, d / "none.h5", _cfg("none"), record_track=d / "t.h5")
    assert summary.decoder_track == "recorded"
    return scene, d / "t.h5", d / "none.h5"


def test_replaying_gives_the_map_computing_gives(recorded, tmp_path: Path) -> None:
    scene, track, none_map = recorded
    with h5py.File(track) as f:
        new = f["calls/new"][()]
        assert (new > 0).sum() >= 2  # several decoder steps to replay
        assert f["decoder/fc3.weight"].shape[0] == (new > 0).sum()
    computed_none = run_mapping(scene, tmp_path / "none.h5", _cfg("none"))
    assert _same(_map_file(none_map), _map_file(tmp_path / "none.h5"))  # recording is exact
    maps = {}
    for update in ("ema", "mean"):
        replay = run_mapping(scene, tmp_path / f"r_{update}.h5", _cfg(update),
                             replay_track=track)
        computed = run_mapping(scene, tmp_path / f"c_{update}.h5", _cfg(update))
        assert replay.decoder_track == "replayed" and replay.track_decoder_seconds > 0
        assert replay.decoder_steps == computed.decoder_steps == computed_none.decoder_steps
        maps[update] = _map_file(tmp_path / f"r_{update}.h5")
        assert _same(maps[update], _map_file(tmp_path / f"c_{update}.h5")), update
    # the updates did change the maps (only Algorithm 1 is shared)
    key = "octree/level_2/corner_features"
    assert key in maps["ema"]
    assert not np.array_equal(maps["ema"][key], _map_file(none_map)[key])
    assert not np.array_equal(maps["ema"][key], maps["mean"][key])


@pytest.mark.parametrize("change,field", [
    ({"tau": 0.05}, "attrs[config]"),
    ({"seed": 3}, "attrs[config]"),
    ({"decoder_iters": 5}, "attrs[config]"),
])
def test_a_track_of_other_settings_is_refused(recorded, tmp_path: Path, change, field) -> None:
    scene, track, _ = recorded
    with pytest.raises(InputFormatError) as e:
        run_mapping(scene, tmp_path / "m.h5", _cfg("ema", **change), replay_track=track)
    assert e.value.field == field and str(track) in str(e.value)
    assert next(iter(change)) in e.value.message
    assert not (tmp_path / "m.h5").exists()


def test_a_track_of_other_input_or_a_damaged_one_is_refused(recorded, tmp_path: Path) -> None:
    scene, track, _ = recorded
    other = _scene(tmp_path / "other.h5", source="test:other")
    with pytest.raises(InputFormatError, match="recorded on dataset"):
        run_mapping(other, tmp_path / "m.h5", _cfg("ema"), replay_track=track)
    # the same source name but other frames: caught by the candidates' digest
    moved = _scene(tmp_path / "moved.h5", frames=6)
    with h5py.File(moved, "a") as f:
        f["frames/pose"][0, 0, 3] = 0.2
    with pytest.raises(InputFormatError, match="not the recorded one") as e:
        run_mapping(moved, tmp_path / "m.h5", _cfg("ema"), replay_track=track)
    assert e.value.frame == 0 and e.value.field == "calls/digest"
    bad = tmp_path / "bad.h5"
    bad.write_bytes(track.read_bytes())
    with h5py.File(bad, "a") as f:
        f["decoder/fc3.weight"][0, 0, 0] = np.nan
    with pytest.raises(InputFormatError, match="non-finite decoder weight") as e:
        run_mapping(scene, tmp_path / "m.h5", _cfg("ema"), replay_track=bad)
    assert e.value.field == "decoder/fc3.weight"
    with h5py.File(bad, "a") as f:
        f["decoder/fc3.weight"][0, 0, 0] = 0.0
        f["calls/known"][0] += 1
    with pytest.raises(InputFormatError, match="new-feature counts"):
        run_mapping(scene, tmp_path / "m.h5", _cfg("ema"), replay_track=bad)
    with pytest.raises(InputFormatError, match="no such decoder track file"):
        run_mapping(scene, tmp_path / "m.h5", _cfg("ema"), replay_track=tmp_path / "no.h5")
    assert not (tmp_path / "m.h5").exists()


def test_recording_needs_algorithm1_from_the_first_frame(recorded, tmp_path: Path) -> None:
    scene, track, _ = recorded
    with pytest.raises(LilmapsError, match="decoder track needs an adaptive decoder"):
        run_mapping(scene, tmp_path / "m.h5", _cfg("ema", decoder_init="pretrained"),
                    record_track=tmp_path / "t.h5")
    with pytest.raises(LilmapsError, match="without --resume"):
        run_mapping(scene, tmp_path / "m.h5", _cfg("ema"), record_track=tmp_path / "t.h5",
                    resume=True)
    with pytest.raises(LilmapsError, match="not both"):
        run_mapping(scene, tmp_path / "m.h5", _cfg("ema"), record_track=tmp_path / "t.h5",
                    replay_track=track)
    assert not (tmp_path / "t.h5").exists() and not (tmp_path / "m.h5").exists()


def test_a_failed_recording_publishes_no_track(tmp_path: Path) -> None:
    """A run that stops with an error leaves no track under the final name."""
    scene = _scene(tmp_path / "scene.h5")
    with h5py.File(scene, "a") as f:
        f["frames/depth"][...] = 0.0  # no frame gives a point: the run fails at the end
    with pytest.raises(InputFormatError, match="nothing to map"):
        run_mapping(scene, tmp_path / "m.h5", _cfg("none"), record_track=tmp_path / "t.h5")
    assert list(tmp_path.glob("*t.h5*")) == []


def test_the_ablations_updates_share_one_algorithm1(tmp_path: Path) -> None:
    """Real cells: LiLMaps* records the track, LiLMaps and LiLMaps^mean replay it, and their
    metrics equal those of the same cells computing Algorithm 1 (also when the track was
    deleted before they ran)."""
    scene = _scene(tmp_path / "scene.h5", frames=3)
    opts = GridOptions(inputs=("encoder",), baselines=(), sweep_inputs=(), decoders=False,
                       map_iters=3, decoder_iters=3)
    grid = build_grid([scene], opts)
    out = run_grid(grid, tmp_path / "out", SequentialExecutor(), threads=1)
    assert out.failed == {}
    roles = {}
    for cid, cell in grid.cells.items():
        if cell.method != "lilmaps":
            continue
        res = out.results[cid]
        roles[cell.config["update"]] = res.summary["decoder_track"]
        alone = runs.run_cell(_alone(cell), tmp_path / "alone", threads=1)
        assert alone.summary["decoder_track"] == ""
        a, b = dict(res.metrics), dict(alone.metrics)
        # what may differ: the encoder spec in the map's config (features of the encode
        # cell, or the encoder itself), the wall time
        assert a.pop("map_config")["inputs"]["encoder"].startswith("features:")
        assert b.pop("map_config")["inputs"]["encoder"] == "simulated"
        sa, sb = a.pop("map_stats", {}), b.pop("map_stats", {})
        for timing in ("seconds", "fps"):
            sa.pop(timing, None), sb.pop(timing, None)
        assert a == b and sa == sb
    assert roles == {"none": "recorded", "ema": "replayed", "mean": "replayed"}
    (note,) = [n for n in cost_table(grid.rows, out.results).notes if "replayed" in n]
    assert "LiLMaps_ENC (" in note and "LiLMaps^mean_ENC (" in note
    assert "LiLMaps*_ENC" not in note
    leader = next(c for c in grid.cells if grid.cells[c].record_track)
    track = track_path(runs.map_path(tmp_path / "out", leader))
    assert track.is_file()
    # a follower whose track is gone computes Algorithm 1 itself: the same map
    follower = next(c for c in grid.cells if "decoder_track" in grid.cells[c].requires)
    track.unlink()
    again = runs.run_cell(grid.cells[follower], tmp_path / "out", threads=1)
    assert again.summary["decoder_track"] == ""
    assert again.metrics["accuracy"] == out.results[follower].metrics["accuracy"]


def _alone(cell: runs.CellSpec) -> runs.CellSpec:
    """The cell computing everything itself: its encoder features and Algorithm 1."""
    return runs.CellSpec.from_dict({**cell.to_dict(), "requires": {}, "record_track": False})


def test_map_command_records_and_replays(recorded, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from lilmaps_cli.cli import app

    scene, _, _ = recorded
    runner = CliRunner()
    base = ["map", str(scene), "--input", "encoder", "--map-iters", "5", "--decoder-iters",
            "4", "--batch-size", "64", "--threads", "1"]
    track = tmp_path / "t.h5"
    res = runner.invoke(app, [*base, "-o", str(tmp_path / "a.h5"), "--update", "none",
                              "--record-track", str(track)])
    assert res.exit_code == 0, res.output
    assert "decoder track recorded" in res.output and track.is_file()
    res = runner.invoke(app, [*base, "-o", str(tmp_path / "b.h5"), "--decoder-track",
                              str(track)])
    assert res.exit_code == 0, res.output
    assert "from the decoder track" in res.output
    computed = run_mapping(scene, tmp_path / "c.h5", _cfg("ema"))
    assert computed.decoder_track == ""
    assert _same(_map_file(tmp_path / "b.h5"), _map_file(tmp_path / "c.h5"))
    # a track of other settings: one line, exit 3, nothing written
    res = runner.invoke(app, [*base, "-o", str(tmp_path / "d.h5"), "--tau", "0.05",
                              "--decoder-track", str(track)])
    assert res.exit_code == 3 and "recorded with other settings: tau" in res.output
    assert "Traceback" not in res.output and not (tmp_path / "d.h5").exists()
    # the track is an input: no output may replace it
    res = runner.invoke(app, [*base, "-o", str(track), "--decoder-track", str(track)])
    assert res.exit_code == 2 and "same file as --decoder-track" in res.output


@pytest.mark.parametrize("extra,message", [
    (["--record-track", "t1.h5", "--decoder-track", "t2.h5"], "exclude each other"),
    (["--record-track", "t1.h5", "--decoder-init", "pretrained"], "need Algorithm 1 online"),
    (["--decoder-track", "t2.h5", "--decoder-init", "pretrained"], "need Algorithm 1 online"),
])
def test_map_command_refuses_track_options_that_cannot_work(recorded, tmp_path: Path, extra,
                                                             message) -> None:
    from typer.testing import CliRunner

    from lilmaps_cli.cli import app

    scene, _, _ = recorded
    args = [str(tmp_path / a) if a.endswith(".h5") else a for a in extra]
    res = CliRunner().invoke(app, ["map", str(scene), "-o", str(tmp_path / "m.h5"), *args])
    assert res.exit_code == 2 and message in res.output, res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == []
