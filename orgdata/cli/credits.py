"""`orgdata credits`: write the attribution list of a dataset, grouped by licence."""
from __future__ import annotations

import sys

import click

from ._common import say, DatasetLocation, UsageProblem


@click.command(name="credits")
@click.argument("dataset_dir", type=DatasetLocation())
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
              help="File to write (CREDITS.md, credits.csv, credits.json).")
@click.option("--format", "fmt", type=click.Choice(["md", "csv", "json"]), default=None,
              help="md (Markdown, every field escaped), csv or json; default from --out's suffix, else md.")
@click.option("--index", "index", default=None, type=click.Path(exists=True, dir_okay=False),
              help="Only objects with a view kept in this `orgdata qc` index.")
@click.option("--objects", "objects", default=None, type=click.Path(exists=True, dir_okay=False),
              help="Take licence, attribution and URL from this object table instead of the rows "
                   "(a table corrected after rendering).")
@click.option("--title", default="Credits", show_default=True)
def credits(dataset_dir, out, fmt, index, objects, title):
    """Write the attribution list that CC-BY requires: every rendered object with its author and
    source, grouped by licence; objects under licences orgdata does not recognise are listed under
    "Licence unknown — check before use". Exit status 1 if an object under an attribution licence
    has no attribution recorded (the file is written and lists them), 2 on a usage problem."""
    from ..fileio import atomic_write_bytes
    from ..tools.credits import collect_credits, credits_csv, credits_json, credits_markdown

    from ..dataset.reader import require_dataset

    try:
        require_dataset(dataset_dir)
        c = collect_credits(dataset_dir, index=index, objects_table=objects)
    except (ValueError, FileNotFoundError) as e:
        raise UsageProblem(say(e)) from None
    from pathlib import Path

    if fmt is None:
        fmt = {".csv": "csv", ".json": "json"}.get(Path(out).suffix.lower(), "md")
    text = {"md": lambda: credits_markdown(c, title), "csv": lambda: credits_csv(c),
            "json": lambda: credits_json(c, title)}[fmt]()
    atomic_write_bytes(Path(out), text.encode("utf-8"))
    click.echo(f"wrote {out} ({fmt}): {c.objects} objects under {len(c.by_license)} licence(s): "
               + ", ".join(f"{k} {len(v)}" for k, v in c.by_license.items()))
    if c.unrecognised:
        n = sum(len(c.by_license[k]) for k in c.unrecognised)
        click.echo(f"warning: {n} object(s) under licences orgdata does not recognise "
                   f"({', '.join(c.unrecognised[:5])}): listed under 'licence unknown — check before use'",
                   err=True)
    if c.missing_attribution:
        click.echo(f"warning: {len(c.missing_attribution)} object(s) need attribution but have none recorded, "
                   f"e.g. {', '.join(c.missing_attribution[:5])}", err=True)
        sys.exit(1)
