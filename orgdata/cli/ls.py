"""`orgdata ls`: the views (or objects) of a dataset, one per line, for --row and scripts."""
from __future__ import annotations

import click

from ._common import DatasetLocation, UsageProblem, usage_errors


@click.command(name="ls")
@click.argument("dataset_dir", type=DatasetLocation())
@click.option("--objects", "objects_only", is_flag=True, help="One line per object id instead of per view.")
@click.option("--split", type=click.Choice(["all", "train", "val", "test"]), default="all", show_default=True,
              help="Only views of this object split (8:1:1 by object hash) or of --index.")
@click.option("--index", "index", type=click.Path(exists=True, dir_okay=False), default=None,
              help="INDEX.parquet from `orgdata qc`: only its kept views (of --split).")
@click.option("--split-seed", type=int, default=0, show_default=True, help="Seed of the object split.")
def ls(dataset_dir, objects_only, split, index, split_seed):
    """Print the views of DATASET_DIR as OBJECT_ID:VIEW, one per line in shard order (what --row
    takes), or with --objects each object id once. Also reads a prediction folder."""
    from ..dataset.reader import require_dataset
    from ..dataset.splits import ViewIndex, select_views

    with usage_errors():
        ds = require_dataset(dataset_dir)
        keys = select_views(ds.keys(), split, ViewIndex(index) if index else None, seed=split_seed)
    if not keys and split != "all":
        raise UsageProblem(f"{dataset_dir}: no view of split {split!r}" + (f" in {index}" if index else ""))
    if objects_only:
        click.echo("\n".join(dict.fromkeys(o for o, _ in keys)))
    else:
        click.echo("\n".join(f"{o}:{v}" for o, v in keys))
