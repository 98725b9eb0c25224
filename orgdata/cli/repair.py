"""`orgdata repair`: rebuild a lost or damaged manifest.json from the shards and the plan."""
from __future__ import annotations

import sys

import click

from ._common import say, SetupFailed, UsageProblem


@click.command(name="repair", epilog="""\b
Exit status:
  0  the manifest is readable now (rebuilt, or checked and fixed)
  2  nothing to repair from (no plan.json), or a render holds the dataset""")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--verify", is_flag=True, help="Also read every shard whole and check its page checksums "
                                             "(rebuild) or its recorded sha256 (check).")
def repair(dataset_dir, verify):
    """Rebuild DATASET_DIR/manifest.json from the shards' own rows and plan.json when it is lost
    or damaged (a readable manifest is checked instead: every committed shard present with its
    recorded size). Says what it recovered and what it could not (failure records, import
    warnings: those objects are rendered again by the next `orgdata render`)."""
    from ..dataset.repair import repair_dataset
    from ..dataset.store import DatasetLocked

    try:
        rep = repair_dataset(dataset_dir, verify=verify)
    except FileNotFoundError as e:
        raise UsageProblem(say(e)) from None
    except DatasetLocked as e:
        raise SetupFailed(say(e)) from None
    click.echo(f"repair of {dataset_dir}:")
    click.echo(rep.text())
    sys.exit(0)
