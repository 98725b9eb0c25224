"""`orgdata eval`: the paper's Table-4 metrics of predictions against ground truth."""
from __future__ import annotations

import click


@click.command(name="eval")
@click.argument("predictions", type=click.Path(exists=True, file_okay=False))
@click.argument("ground_truth", type=click.Path(exists=True, file_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the full result as JSON.")
@click.option("--limit", type=int, default=None, help="Evaluate at most this many views.")
def evaluate(predictions, ground_truth, as_json, limit):
    """Score PREDICTIONS (shard format) against GROUND_TRUTH on the views both contain."""
    import json

    from ..tools.evaluate import evaluate_datasets, format_table

    try:
        result = evaluate_datasets(predictions, ground_truth, limit=limit)
    except (KeyError, ValueError, FileNotFoundError) as e:
        raise click.ClickException(str(e.args[0] if e.args else e)) from None
    click.echo(json.dumps(result, indent=2) if as_json else format_table(result))
