"""`orgdata render`: OBJ/GLB folders → Blender RGB + aligned labels → Parquet shards."""
from __future__ import annotations

import sys

import click

from ._common import plan_options


@click.command(name="render")
@plan_options
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes (one Blender each).")
@click.option("--device", type=click.Choice(["auto", "cpu", "gpu"]), default=None,
              help="Cycles device (default: the spec's).")
@click.option("--backend", type=click.Choice(["loky", "dask", "ray"]), default="loky", show_default=True,
              help="Where workers run: local processes, a Dask cluster or a Ray cluster.")
@click.option("--address", default=None, help="Dask scheduler / Ray cluster address.")
@click.option("--shard-index", type=int, default=None, help="Render only this slice of the plan (0-based).")
@click.option("--num-shards", type=int, default=None, help="Number of slices the plan is cut into.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def render(inputs, out, spec_path, views, seed, workers, limit, device, renderer, backend, address,
           shard_index, num_shards, quiet):
    """Render every .obj/.glb/.gltf/.ply/.stl under INPUTS into the dataset at --out.

    Rerunning the same command resumes; a different spec or seed into the same directory is refused."""
    from ..dataset.store import PlanMismatch
    from ..pipeline.run import render_dataset
    from ..spec import SpecError, load_spec

    if (shard_index is None) != (num_shards is None):
        raise click.UsageError("--shard-index and --num-shards go together")
    try:
        spec = load_spec(spec_path).with_overrides(views=views, device=device)
    except SpecError as e:
        raise click.ClickException(str(e)) from None
    if workers < 1:
        raise click.UsageError("--workers must be ≥ 1")
    from ..pipeline.assets import discover_assets

    try:
        assets = discover_assets(list(inputs))
        if not assets:
            raise click.ClickException(f"no .obj/.glb/.gltf/.ply/.stl files under {', '.join(inputs)}")
        summary = render_dataset(list(inputs), out, spec, seed=seed, workers=workers, limit=limit,
                                 device=spec.render.device, renderer=renderer, backend=backend,
                                 address=address, shard_index=shard_index, num_shards=num_shards,
                                 progress=not quiet, assets=assets)
    except (PlanMismatch, FileNotFoundError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"render summary for {out}:")
    click.echo(summary.table())
    sys.exit(0)
