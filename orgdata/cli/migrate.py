"""`orgdata migrate`: an older dataset rewritten in the current row format, in a new folder."""
from __future__ import annotations

import sys

import click

from ._common import say, UsageProblem


@click.command(name="migrate")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--out", "out", required=True, type=click.Path(), help="New (or empty) directory to write the copy into.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def migrate(dataset_dir, out, no_progress):
    """Convert DATASET_DIR (format 3 or 4) into the current format at --out: every row rebuilt
    through the renderer's record builder (format 5: the label EXR keeps depths, mask and shadow
    matte; latitude, up and pixel heights are derived on read), plan and manifest carried over
    so that validate, qc and a resumed render work on the copy. DATASET_DIR is only read; a
    non-empty --out is refused. Exit status 1 if some shard could not be converted."""
    from ..dataset.migrate import MigrateRefused, migrate_dataset

    try:
        rep = migrate_dataset(dataset_dir, out, progress=not no_progress)
    except MigrateRefused as e:
        raise UsageProblem(say(e)) from None
    click.echo(f"migrate {dataset_dir} → {out}:")
    click.echo(rep.text())
    sys.exit(1 if rep.problems else 0)
