"""``lilmaps view MAP.h5 [--dataset DS.h5]``: the map in a browser (viser), served on
127.0.0.1 until Ctrl-C."""

from __future__ import annotations

import contextlib
import io
import time
from pathlib import Path

import typer

from .common import console, guarded


@guarded
def view_command(
    map_path: Path = typer.Argument(..., help="Map file (LiLMaps, fusion3d or vlmaps2d)."),
    dataset: Path | None = typer.Option(
        None, "--dataset", help="Prepared dataset: show its labelled GT points (GT, prediction "
        "and errors views) and its cameras."),
    host: str = typer.Option("127.0.0.1", "--host",
                             help="Address to listen on. Anything but a loopback address "
                             "shows the map to everyone who can reach this machine."),
    port: int = typer.Option(8080, "--port", help="Port to listen on (0: any free port)."),
    max_points: int = typer.Option(300_000, "--max-points",
                                   help="Points sent to the browser at most (a fixed random "
                                   "subsample beyond)."),
    max_cameras: int = typer.Option(100, "--max-cameras",
                                    help="Camera frustums drawn at most (evenly spaced)."),
    text_encoder: str | None = typer.Option(
        None, "--text-encoder",
        help="Text encoder for queries that are not a label name (default: the map's own)."),
    allow_other_dataset: bool = typer.Option(
        False, "--allow-other-dataset",
        help="Show a dataset the map was not built from (its labels classify the points)."),
) -> None:
    """Serve the map as a 3D point cloud coloured by class, with a legend, an
    open-vocabulary query box and (with --dataset) GT / prediction / errors views and the
    camera poses. Open the printed URL in a browser; Ctrl-C stops."""
    from rich.markup import escape

    from ..datasets.store import Dataset
    from ..evaluation.metrics import check_same_dataset
    from ..maps import load_map
    from ..validate.options import integer
    from ..viewer import (
        LOOPBACK_HOSTS,
        MapViewer,
        ViewOptions,
        build_scene,
        check_can_listen,
        make_server,
        require_viser,
        server_url,
    )

    integer("--max-points", max_points, low=1)
    integer("--max-cameras", max_cameras, low=0)
    check_can_listen(host, port)  # before minutes of decoding, not after
    require_viser()
    options = ViewOptions(max_points=max_points, max_frustums=max_cameras,
                          text_encoder=text_encoder)
    m = load_map(map_path)
    with console.status(escape(f"decoding {map_path.name}")):
        if dataset is not None:
            with Dataset(dataset) as ds:
                if not allow_other_dataset:
                    check_same_dataset(m.header, ds)
                scene = build_scene(m, ds, options)
        else:
            scene = build_scene(m, None, options)
    if dataset is not None and scene.gt is None:
        console.print(escape(f"{dataset.name} has no labelled GT points: showing the map's "
                             "own points, without GT and errors views"), highlight=False)
    server = make_server(host, port)
    try:
        MapViewer(server, m, scene, map_path.name, options)
        bound = int(server.get_port())
        if host not in LOOPBACK_HOSTS:
            console.print(f"[yellow]caution:[/] listening on {escape(host)}: anyone who can "
                          "reach this machine on that port sees the map", highlight=False)
        console.print(escape(f"viewing {map_path} at {server_url(host, bound)} (Ctrl-C to "
                             "stop)"), highlight=False)
        while True:
            time.sleep(0.5)
    finally:
        with contextlib.redirect_stdout(io.StringIO()):  # viser's own "server stopped" line
            server.stop()
