"""`orgdata eval`: the paper's evaluation protocol for ORG predictions and external depth maps."""
from __future__ import annotations

import click


@click.command(name="eval")
@click.argument("paths", nargs=-1, required=True, metavar="[PREDICTIONS] GROUND_TRUTH",
                type=click.Path(exists=True, file_okay=False))
@click.option("--depth", "depth", multiple=True, type=click.Path(exists=True, file_okay=False),
              help="Folder of an external estimator's maps, one per view named <object_id with / as "
                   "__>@<view>.npy|.exr|.png (repeat for several estimators).")
@click.option("--depth-kind", "depth_kinds", multiple=True, type=click.Choice(["depth", "disparity"]),
              help="What the --depth maps hold: depth (default) or disparity = inverse depth "
                   "(MiDaS); one for all folders or one per --depth.")
@click.option("--camera", "cameras", multiple=True, default=("constant",), show_default=True,
              help="Camera for the --depth maps: 'constant' (fixed vfov 50°, pitch -20°, roll 0), "
                   "'recovered' (ORG's camera from PREDICTIONS), a folder of per-view "
                   "<stem>.json camera files, or one .json for every view. Repeat for several rows.")
@click.option("--split", type=click.Choice(["all", "train", "val", "test"]), default=None,
              help="Views of this object split of the run that made the checkpoint (its split seed "
                   "or qc index; default: test).")
@click.option("--checkpoint", "checkpoint", type=click.Path(exists=True), default=None,
              help="Run directory or checkpoint whose split to use (default: the run PREDICTIONS "
                   "record; needed for --depth-only evaluations of a run's test split).")
@click.option("--include-train", is_flag=True,
              help="Score views of objects the checkpoint trained on too (refused otherwise).")
@click.option("--index", "index", type=click.Path(exists=True, dir_okay=False), default=None,
              help="INDEX.parquet from `orgdata qc`: only its kept views (of --split), instead of the run's split.")
@click.option("--split-seed", type=int, default=None,
              help="Seed of the object split when no run is known (default 0; a run's own seed wins).")
@click.option("--json", "as_json", is_flag=True, help="Print the full result (per-view values too) as JSON.")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Evaluate at most this many views.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def evaluate(paths, depth, depth_kinds, cameras, split, checkpoint, include_train, index, split_seed, as_json,
             limit, quiet):
    """Score PREDICTIONS (`orgdata predict` output or any shard set of predicted labels) and/or
    --depth maps against GROUND_TRUTH, on the held-out views of --split (default: the test split of
    the run that made the checkpoint; views of objects it trained on are refused unless
    --include-train).

    Prints which split, how many objects and views, from which run; AbsRel and δ1 in percent, depth
    nRMSE, LSIV, Chamfer distance (LeReS-calibrated, scale-and-shift aligned, raw), L1 and MSE of
    pixel height, latitude and up vector, and camera errors, per method and pitch split, each with
    a 95 % bootstrap interval over objects, beside the flat-depth and mean-predictor references.
    Every row is scored on the same views (those every method could be scored on). Exit status 1
    when a method could not be scored on some views (failed or missing), 2 on a usage problem,
    a refused split or a --checkpoint of another run than the one PREDICTIONS record."""
    import sys

    from ..tools.evaluate import NothingInCommon, SplitRefused, evaluate as run, format_table
    from ._common import Problems, UsageProblem, json_text, say

    if len(paths) > 2:
        raise click.UsageError(f"expected [PREDICTIONS] GROUND_TRUTH, got {len(paths)} paths")
    predictions, ground_truth = (None, paths[0]) if len(paths) == 1 else paths
    if predictions is None and not depth:
        raise click.UsageError("with only GROUND_TRUTH, give --depth DIR (or pass PREDICTIONS first)")
    if depth_kinds and len(depth_kinds) not in (1, len(depth)):
        raise click.UsageError(f"{len(depth_kinds)} --depth-kind for {len(depth)} --depth: give one, "
                               "or one per --depth")
    try:
        result = run(ground_truth, predictions=predictions, depth=depth, depth_kinds=depth_kinds or ("depth",),
                     cameras=cameras, split=split, index=index, limit=limit, progress=not quiet,
                     split_seed=split_seed, checkpoint=checkpoint, include_train=include_train)
    except NothingInCommon as e:  # it ran: no view every method could be scored on
        raise Problems(str(e)) from None
    except (SplitRefused, KeyError, ValueError, FileNotFoundError) as e:  # inputs that do not fit: before scoring
        raise UsageProblem(say(e)) from None
    click.echo(json_text(result, indent=2) if as_json else format_table(result))
    if result["problems"]:
        for p in result["problems"]:
            click.echo(f"problem: {p}", err=True)
        sys.exit(1)
