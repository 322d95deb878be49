"""``lilmaps query MAP.h5 "TEXT" -o OUT.ply``: open-vocabulary 3D detection on a map."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from .common import console, guarded, out


@guarded
def query_command(
    map_path: Path = typer.Argument(..., help="Map file (LiLMaps, fusion3d or vlmaps2d)."),
    text: str = typer.Argument(..., help="What to look for, e.g. 'sofa' or 'a place to sit'."),
    output: Path = typer.Option(..., "-o", "--out", help="PLY point cloud coloured by score."),
    top: int | None = typer.Option(None, "--top",
                                   help="Number of best points, the top (default the top 2 %)."),
    png: Path | None = typer.Option(None, "--png", help="Also write a top-down PNG."),
    text_encoder: str | None = typer.Option(
        None, "--text-encoder",
        help="Text encoder for text that is not a label name (default the map's own)."),
    clusters: int = typer.Option(10, "--clusters", help="Clusters to list (>= 1)."),
    json_out: Path | None = typer.Option(
        None, "--json", help="Also write the result as JSON: the clusters (size, centroid, "
        "extent, scores, whether each is the query) and the counts."),
) -> None:
    """Score the map's occupied region by similarity to TEXT; write a PLY coloured by the
    cosine on a fixed scale (grey below the scored region) and list the clusters."""
    from rich.markup import escape
    from rich.table import Table

    from ..fileio import check_outputs, write_text_atomic
    from ..query import query_summary, run_query

    if json_out is not None:  # -o and --png are checked by run_query, --json with them
        check_outputs({"-o": output, "--png": png, "--json": json_out}, {"the map": map_path})
    with console.status(escape(f"querying {map_path.name} for {text!r}")):
        res = run_query(map_path, text, output, top_k=top, png=png,
                        text_encoder_override=text_encoder, max_clusters=clusters)
    table = Table(title=escape(f"{text!r} in {map_path.name} ({res.map_kind}): best clusters"),
                  title_justify="left")
    for col in ("#", "points", "centroid x, y, z (m)", "extent x, y, z (m)", "mean cos",
                "max cos", "relevancy", f"as {escape(res.own_label)}"):
        table.add_column(col, justify="left" if col.startswith("centroid") else "right")
    for c in res.clusters:
        table.add_row(str(c.rank), str(c.size),
                      ", ".join(f"{v:.2f}" for v in c.centroid),
                      ", ".join(f"{v:.2f}" for v in c.extent),
                      f"{c.mean_score:.3f}", f"{c.max_score:.3f}", f"{c.mean_relevancy:+.3f}",
                      f"{100 * c.query_share:.0f} %")
    out.print(table)
    console.print(escape(query_summary(res)), highlight=False)
    console.print(f"embedding: {res.embedding_source}; the top {res.n_top} of {res.n_points} "
                  f"points (cos >= {res.threshold:.3f}); clusters of the scored region, "
                  f"{int(res.region.sum())} points (cos >= {res.region_threshold:.3f})",
                  highlight=False)
    if json_out is not None:
        write_text_atomic(json_out, json.dumps(res.to_dict(), indent=1) + "\n")
    written = [res.ply_path, *(p for p in (res.png_path, json_out) if p is not None)]
    console.print(escape("wrote " + ", ".join(str(p) for p in written)), highlight=False)
