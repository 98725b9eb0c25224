"""`orgdata plan` and `orgdata merge`: the two ends of a render cut into independent slices."""
from __future__ import annotations

import shlex
import sys

import click

from ._common import say, DatasetLocation, SetupFailed, UsageProblem, remote_origin, plan_options, resolve_objects


@click.command(name="plan")
@plan_options
@click.option("--num-slices", type=click.IntRange(min=1), default=None,
              help="Print the command of each of this many slices (default: one per shard, at most 8 shown).")
def plan(inputs, objects, id_from, licenses, up_axis, out, spec_path, views, seed, limit, renderer, num_slices):
    """Write DATASET_DIR/plan.json: every object under INPUTS → its shard, deterministically.

    Every machine that runs `orgdata render` with the same INPUTS, spec, seed and limit computes
    the same plan; slices (--slice-index I --num-slices N) then render disjoint sets of shards
    into the same directory, and `orgdata merge` checks the result."""
    from ..dataset.remote import join
    from ..dataset.staged import RemoteUnavailable, open_store
    from ..dataset.store import ManifestDamaged, PlanMismatch
    from ..pipeline.run import make_plan
    from ..spec import SpecError, load_spec

    try:
        spec = load_spec(spec_path).with_overrides(views=views)
    except (SpecError, FileNotFoundError, ValueError) as e:
        raise UsageProblem(say(e)) from None
    assets, note, left_out = resolve_objects(inputs, objects, id_from, licenses, up_axis, renderer)
    if note:
        click.echo(f"objects: {note}")
    if limit is not None:
        assets = assets[:limit]
    store = open_store(out)  # an s3:// --out: the plan goes to the bucket (docs/storage.md)
    try:
        p = store.write_or_check_plan(make_plan(assets, spec, seed, renderer))
        store.ensure_manifest(p, left_out=left_out)
    except (PlanMismatch, ManifestDamaged) as e:
        raise UsageProblem(say(e)) from None
    except RemoteUnavailable as e:
        raise SetupFailed(say(e)) from None
    n = p.num_shards
    click.echo(f"plan written to {join(store.location, 'plan.json')}")
    click.echo(f"  objects {len(p.objects)}, views/object {p.views}, rows {len(p.objects) * p.views}")
    click.echo(f"  shards {n} ({p.objects_per_shard} objects each, the last may hold fewer)")
    if left_out:
        from ..meshes import left_out_lines

        click.echo(f"  left out (not objects): {len(left_out)} files")
        for line in left_out_lines(left_out):
            click.echo(f"    {line}")
    k = num_slices or n
    base = ["orgdata", "render", *inputs, "--out", out, "--spec", spec_path, "--seed", str(seed),
            "--renderer", renderer]
    if objects:
        base += ["--objects", objects] + (["--id-from", id_from] if id_from != "auto" else [])
        base += ["--license", licenses] if licenses else []
    if up_axis and up_axis != "auto":
        base += ["--up-axis", up_axis]
    if views is not None:
        base += ["--views", str(views)]
    if limit is not None:
        base += ["--limit", str(limit)]
    click.echo(f"render it as {k} independent slices (any order, any machines, same paths), e.g.:")
    for i in range(min(k, 8)):
        click.echo("  " + shlex.join(base + ["--slice-index", str(i), "--num-slices", str(k)]))
    if k > 8:
        click.echo(f"  ... up to --slice-index {k - 1}")
    click.echo(f"then: orgdata merge {shlex.quote(out)}")


@click.command(name="merge")
@click.argument("dataset_dir", type=DatasetLocation())
@click.option("--verify-sha256", is_flag=True, help="Also re-hash every shard file (reads all bytes).")
def merge(dataset_dir, verify_sha256):
    """Combine rendered slices in DATASET_DIR into one dataset and mark it complete.

    Commits shards whose objects are all staged, checks every planned shard (file, size, rows,
    no duplicate rows), and lists what is still missing. Exit status 1 if incomplete."""
    from ..dataset.merge import merge_dataset
    from ..dataset.store import ManifestDamaged

    try:
        rep = merge_dataset(dataset_dir, verify_sha256=verify_sha256)
    except (FileNotFoundError, ManifestDamaged) as e:  # not a planned dataset, or its manifest is damaged
        raise UsageProblem(say(e)) from None
    click.echo(f"merge of {remote_origin(dataset_dir) or dataset_dir}:")
    click.echo(rep.text())
    sys.exit(0 if rep.complete else 1)
