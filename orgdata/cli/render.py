"""`orgdata render`: mesh folders → Blender RGB + aligned labels → Parquet shards."""
from __future__ import annotations

import os
import sys

import click

from ._common import (RENDER_EXIT_CODES, option_of, say, say_text, SetupFailed, UsageProblem, plan_options, rerun_command,
                      resolve_objects, slice_options)


@click.command(name="render", epilog=RENDER_EXIT_CODES)
@plan_options
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes (one Blender each).")
@click.option("--device", type=click.Choice(["auto", "cpu", "gpu"]), default=None,
              help="Cycles device (default: the spec's). An execution setting: a resume or another "
                   "slice may use another device.")
@click.option("--backend", type=click.Choice(["loky", "dask", "ray"]), default="loky", show_default=True,
              help="Where workers run: local processes, a Dask cluster or a Ray cluster.")
@click.option("--address", default=None, help="Dask scheduler / Ray cluster address.")
@slice_options
@click.option("--retry-failed", is_flag=True,
              help="Render failed objects again (by default those failed as timeout, crash or "
                   "internal; `input` failures only when --class names them).")
@click.option("--class", "retry_classes", default=None, metavar="CLASSES",
              help="With --retry-failed: comma-separated failure classes to retry "
                   "(input, timeout, crash, internal).")
@click.option("--verify", is_flag=True,
              help="Also check the sha256 of every committed shard of this slice before rendering "
                   "(its size is always checked); a damaged shard is rendered again.")
@click.option("--break-lock", "break_lock", is_flag=True,
              help="Break another host's lock on these shards when its heartbeat is older than "
                   "10 minutes (its run is gone: a node that died). A live lock is never broken.")
@click.option("--stage", "stage", default=None, type=click.Path(file_okay=False),
              help="With an s3:// --out: the local staging folder shards are closed in before "
                   "they are uploaded (default: under the temp folder, named after --out, so a "
                   "rerun on this host resumes from it). docs/storage.md.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def render(inputs, objects, id_from, licenses, up_axis, out, spec_path, views, seed, workers, limit, device,
           renderer, backend, address, slice_index, num_slices, retry_failed, retry_classes, verify,
           break_lock, stage, quiet):
    """Render every mesh file under INPUTS (every suffix of the format registry, listed in
    docs/render.md; a .zip is an archive of one mesh), or every row of --objects TABLE,
    into the dataset at --out.

    Rerunning the same command resumes. A different spec (in any key that changes the rows),
    seed, renderer or object set into the same directory is refused, naming each difference;
    execution settings (--device, --workers, --backend, timeouts) may change freely."""
    from ..dataset.staged import RemoteUnavailable
    from ..dataset.store import DatasetLocked, ManifestDamaged, PlanMismatch
    from ..pipeline.interrupt import RunInterrupted
    from ..signals import exit_code
    from ..errors import FAILURE_CLASSES, RETRY_DEFAULT_CLASSES, BackendUnavailable, SetupError
    from ..pipeline.run import render as run_render
    from ..spec import SpecError, load_spec

    classes = None
    if retry_classes is not None:
        if not retry_failed:
            raise click.UsageError("--class goes with --retry-failed")
        classes = tuple(c.strip() for c in retry_classes.split(",") if c.strip())
        bad = [c for c in classes if c not in FAILURE_CLASSES]
        if bad or not classes:
            raise click.UsageError(f"--class: unknown failure classes {bad} (choose from {', '.join(FAILURE_CLASSES)})")
    elif retry_failed:
        classes = RETRY_DEFAULT_CLASSES
    try:
        spec = load_spec(spec_path).with_overrides(views=views, device=device)
    except SpecError as e:
        raise UsageProblem(say(e)) from None
    from ..pipeline.interrupt import StopRequest
    from ..signals import catch

    try:
        with catch(StopRequest()):  # a signal while the objects are listed (render_dataset has its own)
            assets, note, left_out = resolve_objects(inputs, objects, id_from, licenses, up_axis, renderer)
    except RunInterrupted as e:
        click.echo(f"render: stopped by {e.name} before rendering started; nothing was written. "
                   f"Rerun: {rerun_command()}", err=True)
        sys.exit(exit_code(e.signum))
    if note:
        click.echo(f"objects: {note}", err=True)
    req = render_request(click.get_current_context().params, spec, classes, assets, left_out)
    try:
        summary = run_render(req)
    except RunInterrupted as e:
        click.echo(f"render: {e}; resume with: {rerun_command()}", err=True)
        if backend != "loky":
            # Dask's and Ray's exit handlers would wait on the processes the run has ended
            # already; everything is committed and released at this point.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(exit_code(e.signum))
        sys.exit(exit_code(e.signum))
    except (DatasetLocked, ManifestDamaged, RemoteUnavailable) as e:
        raise SetupFailed(say(e)) from None
    except SetupError as e:
        raise SetupFailed(f"{say(e)}\nThis is a setup error: nothing was recorded against any object; fix "
                          "the setup and rerun the same command.") from None
    except BackendUnavailable as e:
        raise SetupFailed(say(e)) from None
    except PlanMismatch as e:
        raise UsageProblem(say(e)) from None
    except ValueError as e:
        raise UsageProblem(say(e)) from None
    click.echo(f"render summary for {out}:")
    click.echo(summary.table(option_of))
    sys.exit(summary.exit_code)


def render_request(params: dict, spec, retry_classes, assets, left_out):
    """The :class:`~orgdata.pipeline.run.RenderRequest` of ``orgdata render`` from its parsed
    ``params`` (click's), the loaded ``spec`` (views applied), the failure classes to retry and
    the objects resolved from the inputs. The one place the command's options become a request."""
    from ..pipeline.run import RenderRequest

    return RenderRequest(
        inputs=tuple(params["inputs"]), out=params["out"], spec=spec, seed=params["seed"],
        workers=params["workers"], limit=params["limit"], device=params["device"],
        renderer=params["renderer"], backend=params["backend"], address=params["address"],
        slice_index=params["slice_index"], num_slices=params["num_slices"],
        progress=not params["quiet"], assets=tuple(assets), retry_failed=retry_classes,
        echo=lambda m: click.echo(say_text(m), err=True), left_out=tuple(left_out), verify=params["verify"],
        break_lock=params["break_lock"], stage=params["stage"])
