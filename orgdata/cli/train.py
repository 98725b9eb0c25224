"""``orgdata train``: train the ORG network on a shard set (needs the ``train`` extra)."""
from __future__ import annotations

import json

import click


@click.command(name="train", help="Train the ORG network on shards (resumes when RUN_DIR has a checkpoint).")
@click.option("--data", "data", required=True, type=click.Path(exists=True, file_okay=False),
              help="Dataset directory (DATASET_DIR/shards/*.parquet).")
@click.option("--config", "config", default="paper", show_default=True,
              help="Built-in name (paper, tiny) or a .toml/.json file of training keys.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Run directory.")
@click.option("--steps", type=int, default=None, help="Override the number of steps.")
@click.option("--batch-size", type=int, default=None, help="Override the batch size.")
@click.option("--lr", type=float, default=None, help="Override the base learning rate.")
@click.option("--size", type=int, default=None, help="Override the square training size (pixels).")
@click.option("--workers", type=int, default=None, help="Override the DataLoader worker count.")
@click.option("--init", "init", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Initial weights (.safetensors or torch state dict) for the encoder or the net.")
@click.option("--device", default=None, help="auto (default), cpu or cuda[:N].")
def train(data, config, out, steps, batch_size, lr, size, workers, init, device):
    try:
        from ..model.train import load_config, train as run_train
    except ImportError as e:
        raise click.ClickException(f"training needs the 'train' extra (pip install 'orgdata[train]'): {e}")
    try:
        cfg = load_config(config, steps=steps, batch_size=batch_size, lr=lr, size=size,
                          workers=workers, init=init, device=device)
        last = run_train(data, cfg, out)
    except (ValueError, FileNotFoundError) as e:
        raise click.ClickException(str(e))
    click.echo(json.dumps(last))
