"""`orgdata view`: a read-only browser view of a dataset, or of predictions against one."""
from __future__ import annotations

import click

from ._common import SetupFailed, UsageProblem, say


@click.command(name="view")
@click.argument("dataset")
@click.option("--against", "against", default=None, metavar="DATASET",
              help="DATASET is an `orgdata predict` folder: show it against this ground truth.")
@click.option("--index", "qc_index", default=None, type=click.Path(exists=True, dir_okay=False),
              help="An `orgdata qc` index: its split, verdict and failed rules become filters (of the "
                   "predictions' views, with --against).")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on. Anything but loopback shows the dataset to the network.")
@click.option("--port", type=click.IntRange(0, 65535), default=8765, show_default=True,
              help="Port (0: any free one).")
@click.option("--cache-dir", default=None, type=click.Path(file_okay=False),
              help="Where the index of the filterable columns is cached (default: beside the shard cache).")
def view(dataset, against, qc_index, host, port, cache_dir):
    """Serve a read-only page over DATASET (a folder or s3://bucket/prefix): a grid with filters
    and counts, each view's pictures, labels and metadata. Prints the URL; Ctrl-C or SIGTERM
    stops it (exit 130 / 143). Exit status 2 if DATASET is not there or the port is taken."""
    import time

    import flask  # noqa: F401  (a missing extra is said before the index is built)

    from ..view.app import create_app
    from ..view.serve import LOOPBACK_NAMES, PortUnavailable, is_loopback, make_server, serve_until_stopped
    from ..view.source import open_source

    t0 = time.perf_counter()
    try:
        source = open_source(dataset, cache_dir=cache_dir, qc_index=qc_index)
        truth = open_source(against, cache_dir=cache_dir) if against else None
    except (FileNotFoundError, ValueError) as e:
        raise UsageProblem(say(e)) from None
    except OSError as e:
        raise SetupFailed(f"{dataset}: cannot read it ({e})".replace("\n", " ")) from None
    if against and "status" not in source.facets and not source.predictions:
        raise UsageProblem(f"{dataset}: not an `orgdata predict` folder (no predictions.json or index); "
                           "--against compares one with its dataset")
    loopback = is_loopback(host)
    if not loopback:
        click.echo(f"WARNING: listening on {host}, not loopback: anyone who can reach this machine "
                   "can browse this dataset (the page has no login)", err=True)
    try:
        server = make_server(create_app(source, truth, hosts=set(LOOPBACK_NAMES | {host.lower()}) if loopback else None),
                             host, port)
    except PortUnavailable as e:
        raise SetupFailed(say(e)) from None
    bad = f", {len(source.errors)} shard(s) unreadable" if source.errors else ""
    click.echo(f"{source.location}: {source.n} views in {len(source.shards)} shard(s){bad}, "
               f"indexed in {time.perf_counter() - t0:.1f} s", err=True)

    def ready(url):
        click.echo(url)
        click.echo("Ctrl-C stops it", err=True)

    code = serve_until_stopped(server, ready)
    click.echo("stopped", err=True)
    return code
