"""``orgdata predict``: run a trained network on pictures (needs the ``train`` extra)."""
from __future__ import annotations

import sys

import click

from ._common import say, DatasetLocation, SetupFailed, UsageProblem


@click.command(name="predict")
@click.option("--checkpoint", required=True, type=click.Path(exists=True),
              help="Run directory (latest checkpoint) or a .safetensors file inside RUN_DIR/checkpoints.")
@click.option("--images", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="Image files (repeat the option, or pass several after one --images).")
@click.option("--dataset", type=DatasetLocation(), default=None,
              help="Instead of --images: predict the views of a dataset (keeps object ids, for `eval`).")
@click.option("--split", type=click.Choice(["all", "train", "val", "test"]), default=None,
              help="With --dataset: views of this object split of the checkpoint's run (its split seed "
                   "or qc index; default: test) or of --index.")
@click.option("--index", "index", type=click.Path(exists=True, dir_okay=False), default=None,
              help="With --dataset: INDEX.parquet from `orgdata qc` (its kept views of --split).")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="With --dataset: at most N views.")
@click.option("--mask", "masks", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="Object mask per image, in order (nonzero = object); default the image's alpha.")
@click.option("--mask-model", type=click.Path(exists=True, dir_okay=False), default=None,
              help="A U²-Net ONNX file (e.g. rembg's u2net.onnx) to cut out images without alpha, "
                   "run offline by rembg (pip install 'rembg[cpu]'; not installed with orgdata).")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="Prediction folder: new, empty, or an earlier prediction of the same checkpoint "
                   "(resumed: views it holds are skipped).")
@click.option("--redo", is_flag=True, help="Predict again the views OUT already holds (default: skip them).")
@click.option("--size", type=click.IntRange(min=16), default=None, help="Network input size (default: the run's).")
@click.option("--device", default="auto", show_default=True)
@click.option("--pictures/--no-pictures", default=True, show_default=True,
              help="Write fields.png, ph_front.png, ph_back.png per view.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.argument("more_images", nargs=-1, type=click.Path(exists=True, dir_okay=False))
def predict(checkpoint, images, dataset, split, index, limit, masks, mask_model, out, redo, size, device,
            pictures, quiet, more_images):
    """Run a trained ORG network on images (or a dataset's views) and write, per view, the fields,
    pixel heights, camera, depth and a ground-standing point cloud, plus an index for `orgdata eval`.

    A view whose camera cannot be recovered keeps its fields and pictures, without camera, depth and
    cloud; a picture that cannot be read, predicted or drawn is skipped. Both are listed with their
    reason (on stderr and in OUT/predictions.json) and the run goes on. Rerunning into the same OUT
    resumes (the views it holds are skipped; --redo predicts them again). Exit status 0 when every
    view was predicted, 1 when some failed, 2 on a usage problem or a refused --out (another
    checkpoint's predictions, a dataset, other files: predict into another --out)."""
    images = list(images) + list(more_images)
    if bool(images) == bool(dataset):
        raise click.UsageError("give --images PATH... or --dataset DIR (one of them)")
    if dataset and (masks or mask_model):
        raise click.UsageError("--mask / --mask-model go with --images (a dataset view's mask is its alpha)")
    if images and (index or limit or split is not None):
        raise click.UsageError("--split / --index / --limit go with --dataset")
    if masks and len(masks) != len(images):
        raise click.UsageError(f"{len(masks)} --mask for {len(images)} images: give one per image")
    if masks and mask_model:
        raise click.UsageError("give --mask files or --mask-model, not both")
    try:
        from ..model.predict import RembgMasker, image_has_alpha, load_predictor
        from ..tools.predictions import FolderRefused, predict_dataset, predict_images
    except ImportError as e:
        raise SetupFailed(f"prediction needs the 'train' extra (pip install 'orgdata[train]'): {e}") from None
    if images and not masks and not mask_model:
        bare = []
        for p in images:
            try:
                if not image_has_alpha(p):
                    bare.append(p)
            except ValueError:
                pass  # unreadable: recorded as that image's failure, the others go on
        if bare:
            more = f" and {len(bare) - 3} more" if len(bare) > 3 else ""
            raise click.UsageError(
                f"{len(bare)} image(s) have no alpha channel and no mask ({', '.join(bare[:3])}{more}): "
                "give --mask FILE per image (nonzero = object; e.g. cut out with rembg), or "
                "--mask-model U2NET.onnx (needs rembg). A whole-image mask gives meaningless pixel heights.")
    try:
        from ..model.config import checkpoint_objective

        if dataset and checkpoint_objective(checkpoint) == "depth":  # Table-3 ablation: depth maps
            from ..model.depth import predict_depth_dataset

            from ..model.infer import resolve_device

            dev = resolve_device(device)
            click.echo(str(predict_depth_dataset(checkpoint, dataset, out, split or "test", index, size, dev,
                                                 not quiet, limit=limit)))
            return
        masker = RembgMasker(mask_model) if mask_model else None
        predictor = load_predictor(checkpoint, device, size)
        if dataset:
            summary = predict_dataset(predictor, dataset, out, split, index, limit, pictures, not quiet,
                                      redo=redo)
        else:
            summary = predict_images(predictor, images, out, list(masks) or None, masker, pictures, not quiet,
                                     redo=redo)
    except (FolderRefused, ValueError, FileNotFoundError) as e:  # a refused --out or checkpoint: before any view
        raise UsageProblem(say(e)) from None
    if summary.get("split"):
        click.echo(f"views: {summary['split']}")
    if summary["skipped"]:
        click.echo(f"resumed: {summary['skipped']} view(s) already predicted in {summary['out']} skipped "
                   "(--redo predicts them again)")
    click.echo(f"predicted {summary['ok'] + summary['failed']} view(s) into {summary['out']}: "
               f"{summary['ok']} ok, {summary['failed']} failed; index {summary['index']}")
    earlier = summary.get("failed_earlier", [])
    if earlier:
        click.echo(f"{len(earlier)} of the skipped view(s) had failed in an earlier run and still have no "
                   "geometry (--redo predicts them again)")
    for f in summary["failures"]:
        click.echo(f"failed {f['object_id']}:{f['view']}: {f['reason']}", err=True)
    for f in earlier:
        click.echo(f"failed earlier {f['object_id']}:{f['view']}: {f['reason']}", err=True)
    sys.exit(1 if summary["failed"] or earlier else 0)
