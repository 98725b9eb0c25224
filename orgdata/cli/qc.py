"""`orgdata qc`: apply the quality rules to a dataset and write the view index (keep, split)."""
from __future__ import annotations

import click

from ._common import say, DatasetLocation, UsageProblem


def _show_rules(ctx, _param, value):
    if value:
        from ..tools.qc import default_rules_text

        click.echo(default_rules_text(), nl=False)
        ctx.exit()


@click.command(name="qc")
@click.argument("dataset_dir", required=False, type=DatasetLocation())
@click.option("--out", "out", required=False, type=click.Path(dir_okay=False),
              help="Index file to write (INDEX.parquet: one row per view with keep, failed_rules, split).")
@click.option("--rules", "rules", default=None, type=click.Path(exists=True, dir_okay=False),
              help="Rules TOML; its tables override the defaults by name (`orgdata qc --show-rules` prints them).")
@click.option("--no-default-rules", is_flag=True, help="Use only the rules of --rules.")
@click.option("--license", "licenses", default=None, metavar="IDS",
              help="Also drop views whose licence is not one of these ids or patterns (cc-by-4.0,cc0-*).")
@click.option("--show-rules", is_flag=True, is_eager=True, expose_value=False, callback=_show_rules,
              help="Print the default rules (a file to copy) and exit.")
@click.option("--quiet", is_flag=True, help="No progress bar (there is none without a terminal either).")
def qc(dataset_dir, out, rules, no_default_rules, licenses, quiet):
    """Apply quality rules to every view of DATASET_DIR and write an index: which views to keep
    and the train/val/test split of each (8:1:1 by object). Shards are never changed."""
    from ..tools.qc import QCError, load_rules, run_qc

    if dataset_dir is None or out is None:
        raise click.UsageError("DATASET_DIR and --out are required (or --show-rules)")
    if no_default_rules and rules is None:
        raise click.UsageError("--no-default-rules needs --rules FILE")
    wanted = [x.strip() for x in licenses.split(",") if x.strip()] if licenses else None
    try:
        cfg = load_rules(rules, use_defaults=not no_default_rules)
        rep = run_qc(dataset_dir, out, cfg, licenses=wanted, progress=not quiet)
    except (QCError, FileNotFoundError) as e:
        raise UsageProblem(say(e)) from None
    click.echo(rep.table())
