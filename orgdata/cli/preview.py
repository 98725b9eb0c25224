"""`orgdata preview`: a contact sheet (or one view large) of dataset views."""
from __future__ import annotations

import click

from ._common import DatasetLocation, UsageProblem, problems, row_option, usage_errors


@click.command(name="preview")
@click.argument("dataset_dir", type=DatasetLocation())
@click.argument("more_objects", nargs=-1, metavar="")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="PNG to write.")
@click.option("--rows", type=click.IntRange(min=0), default=8, show_default=True, help="Views on the sheet (0 = all selected).")
@click.option("--objects", multiple=True,
              help="Only these object ids: --objects A B C (or repeated, or comma-separated).")
@row_option("OBJECT_ID:VIEW: draw this one view large (`orgdata ls DATASET_DIR` lists them).")
@click.option("--dpi", type=click.IntRange(min=10), default=None, help="Resolution of the PNG.")
def preview(dataset_dir, more_objects, out, rows, objects, row_ref, dpi):
    """Draw RGB, perspective field, front/back pixel height and mask per view of DATASET_DIR."""
    if more_objects and not objects:
        raise click.UsageError(f"unexpected argument(s) {' '.join(more_objects)}")
    objects = [o for x in (*objects, *more_objects) for o in x.split(",") if o]
    from pathlib import Path

    if not Path(out).parent.is_dir():  # a typo'd folder is not created: said before any work
        raise UsageProblem(f"--out {out}: the folder {Path(out).parent} does not exist (create it first)")
    from ..dataset.reader import Dataset, parse_row_ref
    from ..tools.preview import contact_sheet, select_records, selected_count, single_view

    kw = {"dpi": dpi} if dpi else {}
    with usage_errors():
        ds = Dataset(dataset_dir)
        if row_ref:
            obj, view = parse_row_ref(row_ref)
            rec = ds.get_record(obj, view)
        else:
            recs = select_records(ds, rows or None, list(objects) or None)
            total = selected_count(ds, list(objects) or None)
    if row_ref:
        with problems():
            path = single_view(rec, out, **kw)
        click.echo(f"wrote {path} (1 view)")
        return
    if not recs:
        raise UsageProblem(f"{dataset_dir}: no views to draw")
    with problems():
        path = contact_sheet(recs, out, **kw)
    n = len(recs)
    note = ""
    if total > n:
        note = (f"; {total - n} more view{'s' * (total - n != 1)} not drawn: --rows 0 draws all {total}, "
                "--objects ID... picks objects")
    click.echo(f"wrote {path} ({n} of {total} view{'s' * (total != 1)}{note})")
