"""`orgdata stats`: counts, distributions, histograms and bytes per view of a dataset."""
from __future__ import annotations

import json

import click


@click.command(name="stats")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as JSON.")
@click.option("--out-dir", type=click.Path(file_okay=False), default=None,
              help="Where the histogram PNGs and stats.json go (default DATASET_DIR/stats).")
@click.option("--no-plots", is_flag=True, help="Skip the histogram PNGs.")
def stats(dataset_dir, as_json, out_dir, no_plots):
    """Objects, views, failures by reason, distributions of vfov/pitch/roll/coverage/pixel height."""
    from pathlib import Path

    from ..tools.stats import dataset_stats, stats_table, write_histograms

    s = dataset_stats(dataset_dir)
    written = [] if no_plots else write_histograms(s, out_dir or Path(dataset_dir) / "stats")
    if as_json:
        click.echo(json.dumps({k: v for k, v in s.items() if k != "_values"}, indent=1))
    else:
        click.echo(stats_table(s))
        if written:
            click.echo(f"\n  wrote {len(written)} files to {written[0].parent}")
