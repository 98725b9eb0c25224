"""`orgdata reconstruct`: camera JSON, depth EXR/PNG, coloured PLY cloud and a new-view PNG."""
from __future__ import annotations

import click

from ._common import DatasetLocation, problems, row_option, usage_errors


@click.command(name="reconstruct")
@click.argument("dataset_dir", type=DatasetLocation())
@row_option("OBJECT_ID:VIEW of the view to reconstruct (`orgdata ls DATASET_DIR` lists them).", required=True)
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Directory to write into.")
@click.option("--source", default="gt", show_default=True,
              help="'gt' (stored camera and pixel heights) or a PREDICTIONS directory in the "
                   "same shard format (camera recovered from its fields, scale-free cloud).")
def reconstruct(dataset_dir, row_ref, out, source):
    """Reconstruct view OBJECT_ID:VIEW of DATASET_DIR as a point cloud standing on the ground."""
    from pathlib import Path

    from ..dataset.reader import Dataset, parse_row_ref
    from ..tools.reconstruct import run

    if source != "gt" and not Path(source).is_dir():
        raise click.UsageError(f"--source {source}: not 'gt' and not a predictions directory")
    obj, view = parse_row_ref(row_ref)
    with usage_errors():  # the view must exist before any work
        for d in [dataset_dir] + ([source] if source != "gt" else []):
            Dataset(d).get_record(obj, view)
    with problems():
        summary = run(dataset_dir, obj, view, out, source)
    click.echo(f"{summary['points']} points ({summary['frame']} frame) + {summary['ground_points']} "
               f"ground points; wrote {', '.join(summary['files'])} to {out}")
