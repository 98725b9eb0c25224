"""`orgdata export`: one view as rgb.png, labels.exr, per-channel PNGs and camera.json."""
from __future__ import annotations

import click


@click.command(name="export")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--row", "row_ref", required=True, help="OBJECT_ID:VIEW of the view to export.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Directory to write into.")
def export(dataset_dir, row_ref, out):
    """Write view OBJECT_ID:VIEW of DATASET_DIR as plain PNG/EXR/JSON files."""
    from ..dataset.reader import Dataset, parse_row_ref
    from ..tools.export import export_view

    try:
        obj, view = parse_row_ref(row_ref)
        rec = Dataset(dataset_dir).get_record(obj, view)
    except (KeyError, ValueError) as e:
        raise click.ClickException(str(e.args[0] if e.args else e)) from None
    paths = export_view(rec, out)
    click.echo(f"wrote {len(paths)} files to {out}: " + ", ".join(p.name for p in paths))
