"""``lilmaps eval``: one map against its dataset, or ``--ablation`` over scenes."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import typer
from rich.markup import escape

from ..errors import CellsFailedError, LilmapsError
from ..fileio import check_outputs
from ..validate.options import choice, integer, number
from ..validate.options import seed as opt_seed
from .common import console, guarded, out

# ablation-only options: (parameter name, flag) — refused without --ablation
_ABLATION_ONLY = (("outdir", "-o/--out"), ("quick", "--quick"), ("jobs", "--jobs"),
                  ("executor", "--executor"), ("ray_address", "--ray-address"),
                  ("ray_num_cpus", "--ray-num-cpus"), ("ray_num_gpus", "--ray-num-gpus"),
                  ("taus", "--taus"), ("max_frames", "--max-frames"),
                  ("map_iters", "--map-iters"), ("decoder_iters", "--decoder-iters"),
                  ("device", "--device"), ("seeds", "--seeds"), ("seed", "--seeds"),
                  ("other_labels", "--other-labels"),
                  ("encoder", "--encoder"), ("sweep_counts_only", "--sweep-counts-only"),
                  ("storage", "--storage"), ("externals", "--external"))
# options of an external prediction (PLY, NPZ, OpenScene), refused with a map
_EXTERNAL_ONLY = (("points", "--points"), ("label_names", "--label-names"),
                  ("max_distance", "--max-distance"), ("frame", "--frame"))


@guarded
def eval_command(
    paths: list[Path] | None = typer.Argument(
        None, help="MAP.h5 to evaluate, or another method's prediction (PRED.ply, PRED.npz, "
        "OpenScene's SCENE.pt with --points); with --ablation: the prepared scenes "
        "SCENE.h5 ...", show_default=False),
    dataset: Path | None = typer.Option(None, "--dataset", "-d",
                                        help="Prepared dataset the map was built from."),
    json_out: Path | None = typer.Option(None, "--json", help="Write the metrics as JSON."),
    png: Path | None = typer.Option(
        None, "--png", help="Write a top-down picture: GT | prediction | errors (ceiling "
        "removed, a legend of the classes present)."),
    ply: Path | None = typer.Option(
        None, "--ply", help="Write the GT points coloured by the predicted class, with "
        "int label and gt_label properties (MeshLab, CloudCompare)."),
    labels: str | None = typer.Option(
        None, "--labels", help="Evaluate on these label names only (comma-separated)."),
    allow_other_dataset: bool = typer.Option(
        False, "--allow-other-dataset",
        help="Evaluate even though the map's stored dataset source or label names differ "
        "from the dataset's."),
    region: str = typer.Option(
        "support", "--region",
        help="What counts as inside a LiLMaps map: support (its coarse voxels, where it "
        "decodes) | fine (its observed finest voxels). With --ablation: in the "
        "common-support columns."),
    storage: str | None = typer.Option(
        None, "--storage", help="[--ablation] fp32 | fp16: storage precision of every map "
        "(LiLMaps and the baselines alike) (default fp32)."),
    common_with: list[Path] | None = typer.Option(
        None, "--common-with",
        help="Also report A / mIoU on the GT points inside the map AND this map "
        "(repeatable): the common support."),
    points: Path | None = typer.Option(
        None, "--points", help="OpenScene's SCENE.pth (its (coords, colors, labels)) for the "
        "points of a SCENE.pt prediction."),
    label_names: Path | None = typer.Option(
        None, "--label-names", help="The prediction's own label names, one per line (line i "
        "= label id i), matched to the dataset's labels by name."),
    max_distance: float | None = typer.Option(
        None, "--max-distance", help="A GT point takes the prediction of its nearest "
        "predicted point within this many metres, else it is uncovered [0.05]."),
    frame: str | None = typer.Option(
        None, "--frame", help="Frame of the prediction's points: source (the frame the "
        "dataset was prepared from; its recorded world offset is applied) | dataset "
        "[source]."),
    exclude: str | None = typer.Option(
        None, "--exclude", help="Classes left out of the class means (comma-separated, "
        "e.g. wall,floor,ceiling); their GT points still count in A."),
    ignore_label: str | None = typer.Option(
        None, "--ignore-label", help="A label (name or index) whose GT points are ignored "
        "entirely, like unlabelled points."),
    externals: list[str] | None = typer.Option(
        None, "--external", metavar="NAME=PRED",
        help="[--ablation] [SCENE/]NAME=PRED[:POINTS]: another method's prediction as row "
        "NAME of the quality table (repeatable; SCENE/ names the scene when there are "
        "several; --max-distance and --frame apply to it)."),
    ablation: bool = typer.Option(False, "--ablation",
                                  help="Run the paper's ablation grid on the given scenes."),
    outdir: Path | None = typer.Option(None, "-o", "--out",
                                       help="[--ablation] Output directory (resumable)."),
    quick: bool = typer.Option(False, "--quick",
                               help="[--ablation] Smoke run: few frames and iterations."),
    jobs: int | None = typer.Option(None, "--jobs", "-j",
                                    help="[--ablation] Local worker processes (default 1)."),
    executor: str | None = typer.Option(None, "--executor",
                                        help="[--ablation] local | ray (default local)."),
    ray_address: str | None = typer.Option(
        None, "--ray-address", help="[--ablation] Ray cluster address (e.g. auto, ray://...)."),
    ray_num_cpus: float | None = typer.Option(None, "--ray-num-cpus",
                                              help="[--ablation] CPUs per Ray task (default 1)."),
    ray_num_gpus: float | None = typer.Option(None, "--ray-num-gpus",
                                              help="[--ablation] GPUs per Ray task (default 0)."),
    taus: str | None = typer.Option(
        None, "--taus", help="[--ablation] Tau sweep, e.g. 0.005,0.01,0.02,0.05,0.1."),
    max_frames: int | None = typer.Option(None, "--max-frames",
                                          help="[--ablation] Frames per scene."),
    map_iters: int | None = typer.Option(None, "--map-iters",
                                         help="[--ablation] Mapping iterations per frame."),
    decoder_iters: int | None = typer.Option(None, "--decoder-iters",
                                             help="[--ablation] Decoder iterations (N_opt)."),
    device: str | None = typer.Option(None, "--device",
                                      help="[--ablation] auto | cpu | cuda[:N] (default auto)."),
    seeds: str | None = typer.Option(
        None, "--seeds", help="[--ablation] Seeds, comma-separated: every cell runs once "
        "per seed; tables show mean ± std (n) and 95 % intervals (default 0)."),
    seed: int | None = typer.Option(None, "--seed", hidden=True),  # one seed: --seeds N
    encoder: str | None = typer.Option(
        None, "--encoder", help="[--ablation] Per-pixel encoder spec of the ENC rows."),
    sweep_counts_only: bool | None = typer.Option(
        None, "--sweep-counts-only/--sweep-full-runs",
        help="[--ablation] Tau-sweep cells off the default tau only count the stored "
        "features (no iterations, no evaluation; the count is the same) (default "
        "--sweep-counts-only with --quick, else --sweep-full-runs)."),
    other_labels: list[str] | None = typer.Option(
        None, "--other-labels",
        help="[--ablation] Other vocabulary for the pretrained-decoder row: a built-in "
        "name (scannet20, nuscenes16, matterport21), a table PATH.npz or a SCENE.h5; "
        "repeatable (default scannet20, nuscenes16)."),
) -> None:
    """Evaluate MAP.h5, or another method's prediction (PRED.ply, PRED.npz, OpenScene's
    SCENE.pt), on a dataset (A, mR, mP, mIoU, mF1, fmIoU, coverage, per-class metrics;
    docs/protocol.md), or with --ablation run the paper's tables, the tau sweep and the
    cost table."""
    args = dict(locals())
    choice("--region", region, ("support", "fine"))
    paths = list(paths or [])
    if not ablation:
        given = [flag for name, flag in _ABLATION_ONLY if _given(args[name])]
        if given:
            raise LilmapsError(f"{', '.join(given)} only apply with --ablation")
        if len(paths) != 1:
            raise LilmapsError("give exactly one MAP.h5 or PRED (or use --ablation "
                               "SCENE.h5 ...)" if paths else "missing MAP.h5 (or PRED) argument")
        if dataset is None:
            raise LilmapsError("--dataset SCENE.h5 is required to evaluate a map")
        label_list = [s.strip() for s in labels.split(",") if s.strip()] if labels else None
        from ..evaluation.protocol import parse_class_list
        from ..validate.external import prediction_kind

        if prediction_kind(paths[0]) is not None:
            for name, flag in (("allow_other_dataset", "--allow-other-dataset"),
                               ("common_with", "--common-with")):
                if _given(args[name]):
                    raise LilmapsError(f"{flag} applies to maps, not to a prediction file")
            if region != "support":
                raise LilmapsError("--region applies to maps; a prediction answers where its "
                                   "points are (--max-distance)")
            if frame is not None:
                choice("--frame", frame, ("source", "dataset"))
            number("--max-distance", max_distance, low=0, low_open=True)
            check_outputs({"--json": json_out, "--png": png, "--ply": ply},
                          {"the prediction": paths[0],
                                                 "--dataset": dataset,
                                                 **({"--points": points} if points else {})})
            evaluate_prediction_one(
                paths[0], dataset, json_out=json_out, labels=label_list, points=points,
                label_names=label_names, max_distance=max_distance, frame=frame or "source",
                exclude=parse_class_list(exclude), ignore_label=ignore_label, png=png, ply=ply)
            return
        given = [flag for name, flag in _EXTERNAL_ONLY if _given(args[name])]
        if given:
            raise LilmapsError(f"{', '.join(given)} only apply to a prediction file (PLY, "
                               "NPZ, OpenScene .pt), not to a map")
        check_outputs({"--json": json_out, "--png": png, "--ply": ply},
                      {"the map": paths[0], "--dataset": dataset})
        evaluate_one(paths[0], dataset, json_out=json_out, labels=label_list,
                     allow_other_dataset=allow_other_dataset, region=region,
                     common_with=list(common_with or []), exclude=parse_class_list(exclude),
                     ignore_label=ignore_label, png=png, ply=ply)
        return
    if common_with:
        raise LilmapsError("--common-with does not apply with --ablation (the ablation "
                           "computes the common support of each input's maps itself)")
    for name, flag in (("dataset", "--dataset"), ("json_out", "--json"), ("png", "--png"),
                       ("ply", "--ply"),
                       ("labels", "--labels"), ("allow_other_dataset", "--allow-other-dataset"),
                       ("points", "--points"), ("label_names", "--label-names")):
        if _given(args[name]):
            raise LilmapsError(f"{flag} does not apply with --ablation (the scenes are the "
                               "positional arguments; results go to -o OUTDIR)")
    if not paths:
        raise LilmapsError("--ablation needs at least one prepared scene: "
                           "lilmaps eval --ablation SCENE.h5 [SCENE2.h5 ...] -o OUTDIR")
    if outdir is None:
        raise LilmapsError("--ablation needs an output directory: -o OUTDIR")
    if (executor or "local") not in ("local", "ray"):
        raise LilmapsError(f"unknown --executor {executor!r} (local, ray)")
    if executor == "ray" and jobs is not None:
        raise LilmapsError("--jobs is for the local executor; Ray runs as many tasks as the "
                           "cluster fits (--ray-num-cpus / --ray-num-gpus per task)")
    if executor != "ray" and any(v is not None for v in (ray_address, ray_num_cpus,
                                                          ray_num_gpus)):
        raise LilmapsError("--ray-address / --ray-num-cpus / --ray-num-gpus need --executor ray")
    integer("--jobs", jobs, low=1)
    integer("--max-frames", max_frames, low=1)
    integer("--map-iters", map_iters, low=1)
    integer("--decoder-iters", decoder_iters, low=1)
    if seed is not None and seeds is not None:
        raise LilmapsError("give the seeds once: --seeds 0,1,2")
    run_seeds = parse_seeds(seeds) if seeds is not None else None
    if seed is not None:
        opt_seed("--seeds", seed)
        run_seeds = (int(seed),)
    number("--ray-num-cpus", ray_num_cpus, low=0, low_open=True)
    number("--ray-num-gpus", ray_num_gpus, low=0)
    parsed_externals = parse_externals(externals, paths) if externals else ()
    inputs: dict[str, Path] = {f"scene {p}": p for p in paths}
    for e in parsed_externals:
        inputs[f"--external {e['name']}"] = Path(e["prediction"])
        if e["points"]:
            inputs[f"--external {e['name']} points"] = Path(e["points"])
    check_outputs({"-o": outdir}, inputs, folders=["-o"])
    from ..evaluation.grid import GridOptions

    opts = GridOptions.quick() if quick else GridOptions()
    overrides: dict[str, Any] = {}
    if taus is not None:
        overrides["taus"] = parse_taus(taus)
    for name, value in (("max_frames", max_frames), ("map_iters", map_iters),
                        ("decoder_iters", decoder_iters), ("device", device),
                        ("seeds", run_seeds),
                        ("encoder", encoder), ("sweep_counts_only", sweep_counts_only)):
        if value is not None:
            overrides[name] = value
    if other_labels:
        overrides["other_vocabularies"] = tuple(other_labels)
    if parsed_externals:
        overrides["externals"] = parsed_externals
    elif max_distance is not None or frame is not None:
        raise LilmapsError("--max-distance / --frame apply with --ablation to the --external "
                           "predictions only")
    if frame is not None:
        choice("--frame", frame, ("source", "dataset"))
        overrides["external_frame"] = frame
    if max_distance is not None:
        number("--max-distance", max_distance, low=0, low_open=True)
        overrides["external_max_distance"] = float(max_distance)
    from ..evaluation.protocol import parse_class_list

    if exclude:
        overrides["exclude"] = parse_class_list(exclude)
    if ignore_label is not None:
        overrides["ignore_label"] = ignore_label.strip()
    overrides["region"] = region
    if storage is not None:
        choice("--storage", storage, ("fp32", "fp16"))
        overrides["storage"] = storage
    opts = replace(opts, **overrides)
    from ..mapping.validate import validate_config

    validate_config(opts.mapping_config("gt", "ema"))  # e.g. a bad --encoder, before work
    run_ablation_cli(paths, outdir, opts, executor=executor or "local", jobs=jobs or 1,
                     ray_address=ray_address, ray_num_cpus=ray_num_cpus or 1.0,
                     ray_num_gpus=ray_num_gpus or 0.0)


def _given(value: Any) -> bool:
    return not (value is None or value is False or (isinstance(value, list | tuple)
                                                     and not value))


def parse_externals(entries: list[str], scenes: list[Path]) -> tuple[dict[str, Any], ...]:
    """``[SCENE/]NAME=PRED[:POINTS]`` entries -> the grid's external specs ``{"scene",
    "name", "prediction", "points"}`` (absolute paths; ``scene`` the scene file's stem).
    Without ``SCENE/`` an entry applies to the only scene; with several it must name one."""
    stems = [p.stem for p in scenes]
    out: list[dict[str, Any]] = []
    for entry in entries:
        head, eq, tail = entry.partition("=")
        if not eq or not head.strip() or not tail.strip():
            raise LilmapsError(f"--external must be [SCENE/]NAME=PRED[:POINTS], got {entry!r}")
        scene, slash, name = head.rpartition("/")
        if not slash:
            if len(set(stems)) != 1:
                raise LilmapsError(f"--external {entry!r}: with several scenes say which: "
                                   f"SCENE/NAME=PRED, SCENE one of {', '.join(stems)}")
            scene = stems[0]
        elif scene not in stems:
            raise LilmapsError(f"--external {entry!r}: no scene {scene!r} among the "
                               f"positional scenes ({', '.join(stems)})")
        pred, colon, pts = tail.partition(":")
        if not name.strip() or any(e["scene"] == scene and e["name"] == name.strip()
                                   for e in out):
            raise LilmapsError(f"--external {entry!r}: NAME must be given and unique per "
                               "scene")
        out.append({"scene": scene, "name": name.strip(),
                    "prediction": str(Path(pred).expanduser().resolve()),
                    "points": str(Path(pts).expanduser().resolve()) if colon and pts else None})
    return tuple(out)


def parse_taus(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise LilmapsError(f"--taus must be comma-separated numbers, got {text!r}") from None
    if not values or any(not 0 < v < 2 for v in values):
        raise LilmapsError(f"--taus must be cosine distances in (0, 2), got {text!r}")
    return values


def parse_seeds(text: str, flag: str = "--seeds") -> tuple[int, ...]:
    """``"0,1,2"`` -> ``(0, 1, 2)``: distinct non-negative integers, at least one."""
    try:
        values = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise LilmapsError(f"{flag} must be comma-separated integers, got {text!r}") from None
    if not values:
        raise LilmapsError(f"{flag} needs at least one seed, got {text!r}")
    for v in values:
        opt_seed(flag, v)
    if len(set(values)) != len(values):
        raise LilmapsError(f"{flag} lists a seed twice: {text!r}")
    return values


# -- one map ------------------------------------------------------------------------------

def metrics_tables(result: dict[str, Any], title: str) -> tuple[Any, Any, Any]:
    """(summary table, label-set table, per-class table) of an ``EvalResult.to_dict()``,
    each narrow enough for 80 columns; the first's caption states the protocol."""
    from rich.table import Table

    from ..evaluation.protocol import Protocol

    protocol = result.get("protocol")
    caption = None
    if protocol:
        caption = f"protocol: {Protocol.from_dict(protocol).describe()}"
    summary = Table(title=escape(title), title_justify="left", caption=caption,
                    caption_justify="left")
    for col in ("A", "mR", "mP", "mIoU", "mF1", "fmIoU", "coverage", "points"):
        summary.add_column(col, justify="right")
    summary.add_row(*(f"{100 * result.get(k, 0.0):.1f}" for k in (
        "accuracy", "mean_recall", "mean_precision", "miou", "mean_f1", "fmiou", "coverage")),
        str(result.get("n_points", "")))
    over_all = Table(title="means over the label set (absent classes that are predicted "
                           "count 0)", title_justify="left")
    for col in ("mR (all)", "mP (all)", "mIoU (all)", "classes"):
        over_all.add_column(col, justify="right")
    over_all.add_row(*(f"{100 * result[k]:.1f}" for k in (
        "mean_recall_all", "mean_precision_all", "miou_all")),
        f"{result.get('n_classes_present', '')} / {result.get('n_classes_all', '')}")
    per = Table(title="per class (%)", title_justify="left")
    for col in ("class", "recall", "precision", "IoU", "F1", "support"):
        per.add_column(col, justify="left" if col == "class" else "right")
    excluded = set(result.get("excluded", []))
    ignored = (protocol or {}).get("ignore_label")
    for name, m in result["per_class"].items():
        if int(m.get("support", 0)) == 0 and int(m.get("predicted", 0)) == 0:
            continue
        mark = " (ignored)" if name == ignored else " (excl.)" if name in excluded else ""
        per.add_row(escape(name) + mark,
                    *(f"{100 * m[k]:.1f}" for k in ("recall", "precision", "iou", "f1")),
                    str(int(m["support"])))
    return summary, over_all, per


def _resolve_ignore(dataset: Path, ignore_label: str | None) -> str | None:
    """``--ignore-label`` given by name or index -> the dataset's label name."""
    if ignore_label is None:
        return None
    from ..datasets.store import Dataset
    from ..evaluation.protocol import resolve_label

    with Dataset(dataset) as ds:
        names = list(ds.label_names)
    return resolve_label(names, ignore_label.strip(), "--ignore-label")


def _print_result(result: dict[str, Any], title: str, *, json_out: Path | None,
                  common_note: str | None = None) -> None:
    from ..fileio import write_text_atomic

    summary, over_all, per = metrics_tables(result, title)
    out.print(summary)
    out.print(over_all)
    if common_note:
        out.print(escape(common_note))
    out.print(per)
    note = coverage_note(result)
    if note:
        console.print(f"[yellow]note:[/] {escape(note)}", highlight=False)
    for caution in result.get("cautions", []):
        console.print(f"[yellow]caution:[/] {escape(caution)}", highlight=False)
    if json_out is not None:
        write_text_atomic(json_out, json.dumps(result, indent=1, sort_keys=True) + "\n")
        console.print(escape(f"wrote {json_out}"), highlight=False)


def evaluate_prediction_one(pred_path: Path, dataset: Path, *, json_out: Path | None,
                            labels: list[str] | None, points: Path | None,
                            label_names: Path | None, max_distance: float | None,
                            frame: str, exclude: tuple[str, ...] = (),
                            ignore_label: str | None = None, png: Path | None = None,
                            ply: Path | None = None) -> dict[str, Any]:
    """Score another method's prediction file on the dataset, print and optionally save."""
    from ..evaluation.external import evaluate_external
    from ..evaluation.protocol import DEFAULT_MAX_DISTANCE

    ignore = _resolve_ignore(dataset, ignore_label)
    with console.status(f"evaluating {pred_path.name} on {dataset.name}"):
        evaluated = evaluate_external(
            pred_path, dataset, points=points, label_names=label_names,
            max_distance=DEFAULT_MAX_DISTANCE if max_distance is None else max_distance,
            frame=frame, labels=labels, excluded=exclude, ignore_label=ignore,
            keep_points=png is not None or ply is not None)
        result = evaluated.to_dict()
    _print_result(result, f"{pred_path.name} ({result.get('map_kind', '')}) on "
                          f"{dataset.name}, in %", json_out=json_out)
    write_class_figures(evaluated, pred_path, dataset, labels, "support", ignore_label=ignore,
                        png=png, ply=ply)
    return result


def evaluate_one(map_path: Path, dataset: Path, *, json_out: Path | None,
                 labels: list[str] | None, allow_other_dataset: bool = False,
                 region: str = "support", common_with: list[Path] | None = None,
                 exclude: tuple[str, ...] = (), ignore_label: str | None = None,
                 png: Path | None = None, ply: Path | None = None) -> dict[str, Any]:
    from ..evaluation.metrics import evaluate_map

    ignore = _resolve_ignore(dataset, ignore_label)
    with console.status(f"evaluating {map_path.name} on {dataset.name}"):
        evaluated = evaluate_map(map_path, dataset, labels=labels,
                                 allow_other_dataset=allow_other_dataset, region=region,
                                 common_with=list(common_with or []), excluded=exclude,
                                 ignore_label=ignore,
                                 keep_points=png is not None or ply is not None)
        result = evaluated.to_dict()
    where = "" if region == "support" else ", inside = observed finest voxels"
    note = None
    if "common" in result:
        c = result["common"]
        note = (f"common support with {', '.join(p.name for p in common_with or [])}: "
                f"{100 * c['common_coverage']:.1f} % of the GT points; there A "
                f"{100 * c['accuracy']:.1f}, mR {100 * c['mean_recall']:.1f}, mP "
                f"{100 * c['mean_precision']:.1f}, mIoU {100 * c['miou']:.1f}")
    _print_result(result, f"{map_path.name} ({result.get('map_kind', '')}) on "
                          f"{dataset.name}{where}, in %", json_out=json_out, common_note=note)
    write_class_figures(evaluated, map_path, dataset, labels, region, ignore_label=ignore,
                        png=png, ply=ply)
    return result


#: below this coverage ``eval`` says why A is low
LOW_COVERAGE = 0.8


def coverage_note(result: dict[str, Any]) -> str | None:
    """One line when the map covers few GT points: they count as wrong, and what A is on
    the covered ones."""
    cov, n = float(result["coverage"]), int(result.get("n_points", 0))
    if cov >= LOW_COVERAGE or n == 0:
        return None
    covered = n - int(result.get("n_unmapped", 0))
    a_cov = (f"A on the covered points is {100 * result['accuracy'] * n / covered:.1f}"
             if covered else "no GT point is covered")
    where = " (inside: the observed finest voxels, --region fine)" if (
        result.get("region") == "fine") else ""
    return (f"coverage {100 * cov:.1f} %{where}: the GT points outside the map count as "
            f"wrong in A and mR; {a_cov}. To score what the frames observe, prepare the "
            "scene with --gt-region observed and map all of its frames.")


def write_class_figures(evaluated: Any, map_path: Path, dataset: Path,
                        labels: list[str] | None, region: str, *, ignore_label: str | None,
                        png: Path | None, ply: Path | None) -> None:
    """The ``--png`` and ``--ply`` of one evaluated map or prediction (``keep_points``)."""
    import numpy as np

    from ..evaluation.figures import class_ply, eval_png, evaluated_points

    if png is None and ply is None:
        return
    pts = evaluated.points
    points = evaluated_points(dataset, labels, ignore_label=ignore_label)
    pred = np.where(pts.region(region), pts.pred, -1)
    s = evaluated.summary()
    if png is not None:
        title = (f"{map_path.name} on {dataset.name}: A {100 * s['accuracy']:.1f}, "
                 f"mIoU {100 * s['miou']:.1f}, coverage {100 * evaluated.coverage:.1f} %")
        with console.status(f"drawing {png.name}"):
            eval_png(png, points, pts.gt, pred, evaluated.label_names, title=title)
        console.print(escape(f"wrote {png}"), highlight=False)
    if ply is not None:
        class_ply(ply, points, pts.gt, pred, len(evaluated.label_names))
        console.print(escape(f"wrote {ply}"), highlight=False)


# -- the ablation -------------------------------------------------------------------------

def _cell_names(grid: Any) -> dict[str, str]:
    names: dict[str, str] = {}
    multi = len(grid.scenes) > 1
    for r in grid.rows:
        label = r.label if r.table != "tau" else f"LiLMaps_{r.input} tau={r.tau:g}"
        names.setdefault(r.cell_id, f"{r.scene}: {label}" if multi else label)
    for cid, spec in grid.cells.items():
        if spec.method == "vocab-decoder":
            names[cid] = f"pretrain decoder [{(spec.vocab or {}).get('name')}]"
    return names


@contextmanager
def grid_progress(grid: Any, n_done: int) -> Iterator[Any]:
    """A rich display: an overall bar over cells and one frame bar per running cell."""
    from rich.markup import escape
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from ..evaluation.executors import JobEvents
    from .common import PlainProgress, StatsColumn, progress_enabled

    names = {cid: escape(name) for cid, name in _cell_names(grid).items()}
    progress: Any
    if not console.is_terminal:  # logs: plain lines, not spinner frames
        progress = PlainProgress("frames", enabled=progress_enabled())
    else:
        progress = Progress(SpinnerColumn(), TextColumn("[bold]{task.description}"),
                            BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[unit]}"),
                            TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                            StatsColumn(), console=console, transient=False,
                            disable=not progress_enabled())
    with progress:
        overall = progress.add_task("ablation", total=len(grid.cells), completed=n_done,
                                    unit="cells", stats={})
        tasks: dict[str, Any] = {}

        def start(cid: str) -> None:
            if cid not in tasks:
                tasks[cid] = progress.add_task(f"  {names.get(cid, cid)}", total=None,
                                               unit="frames", stats={})

        def step(cid: str, done: int, total: int, stats: Mapping[str, float]) -> None:
            start(cid)
            progress.update(tasks[cid], completed=done, total=total, stats=dict(stats))

        def finish(cid: str) -> None:
            if cid in tasks:
                progress.remove_task(tasks.pop(cid))
            progress.advance(overall)

        def done(cid: str, result: Any) -> None:
            finish(cid)
            m = result.metrics
            tail = (f"A {100 * m['accuracy']:.1f}  mIoU {100 * m['miou']:.1f}  " if m else "")
            progress.console.print(f"[green]done[/] {names.get(cid, cid)}  {tail}"
                                   f"{result.seconds:.1f} s", highlight=False)

        def error(cid: str, message: str) -> None:
            finish(cid)
            progress.console.print(f"[red]failed[/] {names.get(cid, cid)}: {escape(message)}",
                                   highlight=False)

        def retry(cid: str, why: str) -> None:
            if cid in tasks:
                progress.remove_task(tasks.pop(cid))
            progress.console.print(f"[yellow]retry[/] {names.get(cid, cid)}: {escape(why)}; "
                                   "running it once more on a fresh worker", highlight=False)

        yield JobEvents(on_start=start, on_progress=step, on_done=done, on_error=error,
                        on_retry=retry)


def run_ablation_cli(scenes: list[Path], outdir: Path, opts: Any, *, executor: str = "local",
                     jobs: int = 1, ray_address: str | None = None, ray_num_cpus: float = 1.0,
                     ray_num_gpus: float = 0.0, print_tables: bool = True) -> Any:
    """Build the grid, run what is not done yet with a progress display, write the report,
    print the tables. Raises after writing the report when cells failed."""
    from ..evaluation.ablation import run_grid
    from ..evaluation.executors import make_executor
    from ..evaluation.grid import build_grid
    from ..evaluation.report import make_manifest, write_report
    from ..evaluation.result_store import ResultStore
    from ..evaluation.tables import to_rich
    from .common import debug_enabled, locked_output, progress_task

    grid = build_grid([str(p) for p in scenes], opts)
    for note in grid.notes:
        console.print(f"[yellow]note:[/] {escape(note)}", highlight=False)
    ex = make_executor(executor, jobs=jobs, ray_address=ray_address, ray_num_cpus=ray_num_cpus,
                       ray_num_gpus=ray_num_gpus, debug=debug_enabled())
    outdir.mkdir(parents=True, exist_ok=True)
    with locked_output(outdir):  # one run per results folder
        n_done = len(ResultStore(outdir).load_grid(grid))
        console.print(f"ablation: {len(grid.cells)} cells ({n_done} already done) on "
                      f"{len(grid.scenes)} scene(s), executor {ex.name}"
                      + (f" x{jobs}" if ex.name == "processes" else "")
                      + f" -> {escape(str(outdir))}", highlight=False)
        with grid_progress(grid, n_done) as events:
            outcome = run_grid(grid, outdir, ex, events=events)
        manifest = make_manifest(grid, opts, executor=ex.name, argv=sys.argv,
                                 failed=outcome.failed)
        with progress_task("SEM views per voxel", unit="frames", lazy=True) as on_views:
            report = write_report(outdir, grid, outcome.results, manifest=manifest,
                                  failed=outcome.failed,
                                  region=getattr(opts, "region", "support"),
                                  on_progress=on_views)
        if print_tables:
            for t in report.tables:
                out.print(to_rich(t))
        console.print(escape(f"wrote {outdir}/: "
                             + ", ".join(sorted(p.name for p in report.files.values()))),
                      highlight=False)
        if outcome.failed:
            raise CellsFailedError(f"{len(outcome.failed)} of {len(grid.cells)} cells failed "
                                   f"(see {outdir / 'report.md'}); rerun the same command to "
                                   "retry them")
    return grid, outcome, report
