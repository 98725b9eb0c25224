"""`orgdata export`: one view as plain files, the images of many views for an external estimator,
or the whole dataset as a copy with numeric label arrays (--format arrays)."""
from __future__ import annotations

import click

from ._common import DatasetLocation, Problems, UsageProblem, row_option, usage_errors


@click.command(name="export")
@click.argument("dataset_dir", type=DatasetLocation())
@row_option("OBJECT_ID:VIEW of the view to export (with --out; `orgdata ls DATASET_DIR` lists them).")
@click.option("--out", default=None, type=click.Path(file_okay=False),
              help="With --row or --format: directory to write into (for --format: new or empty).")
@click.option("--format", "fmt", type=click.Choice(["arrays"]), default=None,
              help="Instead of --row: copy every row with each label map (derived ones included) as a "
                   "numeric array column and rgb_png as an image, for loaders without an EXR decoder "
                   "(docs/format.md).")
@click.option("--images", "images_dir", default=None, type=click.Path(file_okay=False),
              help="Instead of --row: write one <object_id with / as __>@<view>.png per view here.")
@click.option("--split", type=click.Choice(["all", "train", "val", "test"]), default=None,
              help="With --images: views of this object split (default: test) of --checkpoint's run, "
                   "or of --index.")
@click.option("--checkpoint", "checkpoint", type=click.Path(exists=True), default=None,
              help="With --images: the run (directory or checkpoint) whose split seed / qc index to use.")
@click.option("--index", "index", type=click.Path(exists=True, dir_okay=False), default=None,
              help="With --images: INDEX.parquet from `orgdata qc` (its kept views of --split).")
@click.option("--split-seed", type=int, default=None,
              help="With --images and no --checkpoint: seed of the object split (default 0).")
@click.option("--rgb", is_flag=True, help="With --images: RGB over black (what the network sees) instead "
                                          "of the stored RGBA.")
def export(dataset_dir, row_ref, out, fmt, images_dir, split, checkpoint, index, split_seed, rgb):
    """Write view OBJECT_ID:VIEW of DATASET_DIR as plain PNG/EXR/JSON files (--row, --out), the
    images of a split named by view for an external depth estimator (--images DIR; by default the
    test split of --checkpoint's run, the views `orgdata eval` scores), or a copy of every shard
    with the label maps as arrays (--format arrays --out DIR)."""
    from ..dataset.reader import Dataset, parse_row_ref

    if sum(map(bool, (row_ref, images_dir, fmt))) != 1:
        raise click.UsageError("give --row OBJECT_ID:VIEW --out DIR, --images DIR, or --format arrays "
                               "--out DIR (one of them)")
    if fmt:
        if split is not None or index or rgb or checkpoint or split_seed is not None:
            raise click.UsageError("--split / --index / --checkpoint / --split-seed / --rgb go with --images")
        if not out:
            raise click.UsageError("--format arrays needs --out DIR")
        from ..dataset.reader import require_dataset
        from ..tools.arrays import check_out_dir, export_arrays

        with usage_errors():
            check_out_dir(out)
            require_dataset(dataset_dir)
        with usage_errors():  # no readable row at all: nothing to export
            rep = export_arrays(dataset_dir, out, progress=True)
        click.echo(rep.text())
        if rep.failures:
            raise Problems(f"{len(rep.failures)} input shard(s) not exported, first: {rep.failures[0]}")
        return
    if images_dir:
        if out:
            raise click.UsageError("--out goes with --row; --images takes the directory itself")
        from ..tools.export import export_images
        from ..tools.runsplit import RunSplit, run_split

        split = split or "test"
        with usage_errors():
            rs = run_split(checkpoint) if checkpoint else RunSplit(None, split_seed or 0)
            if rs is None:
                raise UsageProblem(f"{checkpoint}: not a run directory or checkpoint (no config.json)")
            if checkpoint and split_seed is not None and split_seed != rs.seed:
                raise UsageProblem(f"--split-seed {split_seed} contradicts the split seed {rs.seed} of {rs.run}")
            ds = Dataset(dataset_dir)
            keys = rs.select(ds.keys(), split, index)
        if not keys:
            raise UsageProblem(f"{dataset_dir}: no view of split {split!r} under {rs.describe()}"
                                       + (f" in {index}" if index else ""))
        paths = export_images(ds, images_dir, keys, rgb=rgb, progress=True)
        click.echo(f"wrote {len(paths)} images of split {split} ({rs.describe()}: "
                   f"{len({o for o, _ in keys})} objects) to {images_dir} "
                   f"(names: orgdata.dataset.viewfiles.view_stem, e.g. {paths[0].name})")
        return
    if split is not None or index or rgb or checkpoint or split_seed is not None:
        raise click.UsageError("--split / --index / --checkpoint / --split-seed / --rgb go with --images")
    if not out:
        raise click.UsageError("--row needs --out DIR")
    from ..tools.export import export_view

    with usage_errors():
        obj, view = parse_row_ref(row_ref)
        rec = Dataset(dataset_dir).get_record(obj, view)
    paths = export_view(rec, out)
    click.echo(f"wrote {len(paths)} files to {out}: " + ", ".join(p.name for p in paths))
