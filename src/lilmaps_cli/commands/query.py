"""``lilmaps query MAP.h5 "TEXT" -o OUT.ply``: open-vocabulary 3D detection on a map."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import console, guarded, out


@guarded
def query_command(
    map_path: Path = typer.Argument(..., help="Map file (LiLMaps, fusion3d or vlmaps2d)."),
    text: str = typer.Argument(..., help="What to look for, e.g. 'sofa' or 'a place to sit'."),
    output: Path = typer.Option(..., "-o", "--output", help="PLY point cloud coloured by score."),
    top: int | None = typer.Option(None, "--top",
                                   help="Number of best points shown in red [default: top 2%]."),
    png: Path | None = typer.Option(None, "--png", help="Also write a top-down PNG."),
    text_encoder: str | None = typer.Option(
        None, "--text-encoder",
        help="Text encoder for text that is not a label name (default: the map's own)."),
    clusters: int = typer.Option(10, "--clusters", help="Clusters to list (>= 1)."),
) -> None:
    """Score the map's occupied region by similarity to TEXT; write a PLY with the best
    matches in red and list their clusters."""
    from rich.markup import escape
    from rich.table import Table

    from ..query import run_query

    with console.status(escape(f"querying {map_path.name} for {text!r}")):
        res = run_query(map_path, text, output, top_k=top, png=png,
                        text_encoder_override=text_encoder, max_clusters=clusters)
    table = Table(title=escape(f"{text!r} in {map_path.name} ({res.map_kind}): best clusters"),
                  title_justify="left")
    for col in ("#", "points", "centroid x, y, z (m)", "extent x, y, z (m)", "mean cos",
                "max cos", "relevancy"):
        table.add_column(col, justify="left" if col.startswith("centroid") else "right")
    for c in res.clusters:
        table.add_row(str(c.rank), str(c.size),
                      ", ".join(f"{v:.2f}" for v in c.centroid),
                      ", ".join(f"{v:.2f}" for v in c.extent),
                      f"{c.mean_score:.3f}", f"{c.max_score:.3f}", f"{c.mean_relevancy:+.3f}")
    out.print(table)
    console.print(f"embedding: {res.embedding_source}; {res.n_top} of {res.n_points} points "
                  f"in red (cos >= {res.threshold:.3f}); clusters of the scored region, "
                  f"{int(res.region.sum())} points (cos >= {res.region_threshold:.3f})",
                  highlight=False)
    console.print(f"wrote {res.ply_path}" + (f" and {res.png_path}" if res.png_path else ""),
                  highlight=False)
