"""`orgdata stats`: counts, distributions, histograms and bytes per view of a dataset."""
from __future__ import annotations


import click

from ._common import DatasetLocation, UsageProblem, remote_origin


@click.command(name="stats")
@click.argument("dataset_dir", metavar="DATASET")
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as JSON.")
@click.option("--out-dir", type=click.Path(file_okay=False), default=None,
              help="Where the histogram PNGs and stats.json go (default DATASET_DIR/stats).")
@click.option("--no-plots", is_flag=True, help="Skip the histogram PNGs (stats.json is still written).")
def stats(dataset_dir, as_json, out_dir, no_plots):
    """Objects, views, failures by class and reason, distributions of vfov/pitch/roll/coverage/pixel
    height. Exit status 2 if DATASET_DIR is not a dataset."""
    from pathlib import Path

    from ..tools.stats import dataset_stats, stats_table, write_histograms, write_stats_json

    from ..dataset.remote import is_remote
    from ._common import json_text, usage_errors

    if out_dir is None and is_remote(dataset_dir):  # said before anything is downloaded
        raise UsageProblem(f"{dataset_dir}: give --out-dir DIR for the statistics of a "
                           "dataset in object storage (stats/ is written next to a local one)")
    dataset_dir = DatasetLocation().convert(dataset_dir, None, click.get_current_context())
    origin = remote_origin(dataset_dir)
    with usage_errors(ValueError, FileNotFoundError):
        s = dataset_stats(dataset_dir)
    if origin:
        s["dataset"] = origin
    target = Path(out_dir) if out_dir else Path(dataset_dir) / "stats"
    written = [write_stats_json(s, target)] if no_plots else write_histograms(s, target)
    if as_json:
        click.echo(json_text({k: v for k, v in s.items() if k != "_values"}))
    else:
        click.echo(stats_table(s))
        if written:
            click.echo(f"\n  wrote {len(written)} files to {written[0].parent}")
