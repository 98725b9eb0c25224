"""`orgdata validate`: manifest, schema, values and physics of a dataset (exit 1 on any problem)."""
from __future__ import annotations

import sys

import click

from ._common import DatasetLocation, json_text, option_of, remote_origin


@click.command(name="validate")
@click.argument("dataset_dir", type=DatasetLocation())
@click.option("--deep", is_flag=True, help="Also re-import each source asset and re-trace its views.")
@click.option("--jobs", "-j", type=int, default=1, show_default=True,
              help="Parallel worker processes (units: shard row groups; -1 = all cores).")
@click.option("--max-details", type=click.IntRange(min=0), default=200, show_default=True,
              help="Problem lines to print (0 = all).")
@click.option("--max-failed-fraction", type=click.FloatRange(0.0, 1.0), default=None,
              help="Also fail when more than this share of the planned objects failed (any class).")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON instead.")
@click.option("--quiet", is_flag=True, help="No progress bar (there is none without a terminal either).")
def validate(dataset_dir, deep, jobs, max_details, max_failed_fraction, as_json, quiet):
    """Check DATASET_DIR against docs/format.md. Exit 0 only if every check holds; a dataset
    with no rows fails. Recorded failures are counted by class (input, timeout, crash, internal)."""
    from ..tools.validate import validate_dataset

    rep = validate_dataset(dataset_dir, deep=deep, jobs=jobs, max_failed_fraction=max_failed_fraction,
                           progress=not quiet)
    origin = remote_origin(dataset_dir)

    def echo(text: str):  # a dataset in object storage is named by its URL, not by the local copy
        click.echo(text.replace(str(dataset_dir), origin) if origin else text)

    if as_json:
        echo(json_text(rep.to_dict()))
    else:
        echo(rep.summary_table())
        for n in rep.notes:
            echo(f"  note: {n}")
        if rep.problems:
            echo("details:")
            echo(rep.details(None if max_details == 0 else max_details, option_of))
    sys.exit(0 if rep.ok else 1)
