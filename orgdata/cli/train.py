"""``orgdata train``: train the ORG network on a shard set (needs the ``train`` extra)."""
from __future__ import annotations

import contextlib
import os
import sys

import click

from ._common import say, SetupFailed, UsageProblem, json_text, rerun_command


@click.command(name="train", help="Train the ORG network on shards (resumes when RUN_DIR has a checkpoint). "
               "Under torchrun, or with --nproc N, trains with DistributedDataParallel.")
@click.option("--data", "data", required=True, callback=lambda ctx, p, v: _dataset_location(v),
              help="Dataset directory (DATASET_DIR/shards/*.parquet) or an s3://bucket/prefix URI "
                   "(endpoint and credentials from the standard AWS environment, docs/storage.md).")
@click.option("--config", "config", default="paper", show_default=True,
              help="Built-in name (paper, tiny, paper-depth, tiny-depth) or a .toml/.json file of training keys.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Run directory.")
@click.option("--objective", type=click.Choice(["org", "depth"]), default=None,
              help="org: pixel heights + perspective fields (the paper); depth: the Table-3 depth ablation.")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Override the number of steps.")
@click.option("--batch-size", type=click.IntRange(min=1), default=None,
              help="Override the global batch size (split evenly over the processes).")
@click.option("--lr", type=float, default=None, help="Override the base learning rate.")
@click.option("--size", type=click.IntRange(min=32), default=None, help="Override the square training size (pixels).")
@click.option("--workers", type=click.IntRange(min=0), default=None,
              help="Override the DataLoader worker count (per process).")
@click.option("--init", "init", type=click.Path(exists=True), default=None,
              help="Initial weights: a Hugging Face PvtV2 directory, an original PVTv2 .pth checkpoint, "
                   "or orgdata weights (.safetensors or a run directory).")
@click.option("--index", "index", type=click.Path(exists=True, dir_okay=False), default=None,
              help="An `orgdata qc` index: train on keep & split == train, validate on val.")
@click.option("--split-seed", type=int, default=None, help="Seed of the 8:1:1 object split (without --index).")
@click.option("--loader", type=click.Choice(["map", "stream"]), default=None,
              help="map: random access, batches fixed by (seed, step) for any process count (default); "
                   "stream: sequential reads with a shard shuffle and a shuffle buffer (docs/model.md).")
@click.option("--device", default=None, help="auto (default), cpu or cuda (one GPU per process).")
@click.option("--force", is_flag=True, help="Resume even though schedule or data settings changed.")
@click.option("--time-limit", "time_limit", type=click.FloatRange(min=0), default=None,
              help="Stop (after a checkpoint) at the first step past this many seconds; rerun to resume.")
@click.option("--nproc", type=click.IntRange(min=1), default=None,
              help="Launch this many local processes with torchrun (CPU: gloo; CUDA: NCCL, one GPU each).")
@click.option("--json", "as_json", is_flag=True, help="End with the last logged scalars as one JSON line "
              "(for scripts) instead of the summary line.")
@click.pass_context
def train(ctx, data, config, out, objective, steps, batch_size, lr, size, workers, init, index,
          split_seed, loader, device, force, time_limit, nproc, as_json):
    import importlib.util

    from ..model.config import load_config  # torch-free: `--nproc` only launches torchrun
    from ..signals import exit_code

    if importlib.util.find_spec("torch") is None:  # before `--nproc` launches ranks that would fail
        raise SetupFailed(f"{_NEEDS_TRAIN_EXTRA}: No module named 'torch'")
    try:
        cfg = load_config(config, steps=steps, batch_size=batch_size, lr=lr, size=size, workers=workers,
                          init=init, device=device, objective=objective, split_seed=split_seed, loader=loader,
                          index=os.path.abspath(index) if index else None)
    except ValueError as e:
        raise UsageProblem(say(e)) from None
    if nproc is not None:
        _launch(ctx, nproc, cfg.batch_size)
        return
    try:
        from ..model.train import TrainingInterrupted, train as run_train
    except ImportError as e:
        raise SetupFailed(f"{_NEEDS_TRAIN_EXTRA}: {e}") from None
    try:
        last = run_train(data, cfg, out, force=force, time_limit_s=time_limit,
                         echo=lambda s: click.echo(s, err=True))
    except TrainingInterrupted as e:
        # under `--nproc` the launcher says it once and exits with the signal's status
        launched = os.environ.get(_LAUNCHED) == "1"
        if int(os.environ.get("RANK", "0")) == 0 and not launched:
            click.echo(f"train: {e}; resume with: {rerun_command()}", err=True)
        sys.exit(0 if launched else exit_code(e.signum))
    except (ValueError, FileNotFoundError) as e:  # config, data or a refused resume: before step 1
        raise UsageProblem(say(e)) from None
    if int(os.environ.get("RANK", "0")) == 0:
        click.echo(json_text(last, indent=None) if as_json else _summary_line(out, last))


def _summary_line(out, last: dict) -> str:
    """How the run ended, for a person: step, losses, the checkpoint to predict with."""
    from ..model.config import latest_checkpoint

    info = latest_checkpoint(out)
    parts = [f"trained to step {last.get('step', info['step'] if info else 0)}"]
    if "loss" in last:
        parts.append(f"loss {last['loss']:.4g}")
    if "val/loss" in last:
        parts.append(f"val loss {last['val/loss']:.4g}")
    where = f"checkpoint {info['weights']}" if info else f"run directory {out}"
    return ", ".join(parts) + f"; {where} (log: {out}/log.jsonl; --json prints the scalars)"


def _dataset_location(value: str) -> str:
    """A local dataset directory that exists, or a remote URI (checked when it is read)."""
    from ..dataset.remote import is_remote

    if is_remote(value):
        return value
    if not os.path.isdir(value):
        raise click.BadParameter(f"{value}: no such dataset directory", param_hint="'--data'")
    return value


def _launch(ctx, nproc: int, batch_size: int) -> None:
    """Rerun this command under torchrun in ``nproc`` processes; exit with its status."""
    import subprocess

    from ..model.config import launch_command

    if "WORLD_SIZE" in os.environ:
        raise click.UsageError("--nproc given inside a torchrun job: run `orgdata train` without it")
    if batch_size % nproc:
        raise click.UsageError(f"the global batch size {batch_size} must be a multiple of --nproc {nproc}")

    args = ["train"]
    for p in ctx.command.params:
        v = ctx.params.get(p.name)
        if p.name == "nproc" or v is None or v is False:
            continue
        args += [p.opts[0]] if v is True else [p.opts[0], str(v)]
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // nproc)))
    env[_LAUNCHED] = "1"
    # torchrun in a session of its own: a stop signal (Ctrl-C to the terminal's group, SIGTERM
    # to this process) reaches the training processes once, from here, and torchrun never sees
    # it (it would tear its workers down and report a failure instead of letting them checkpoint).
    proc = subprocess.Popen(launch_command(nproc, args), env=env, start_new_session=True,
                            preexec_fn=_end_with_parent)
    got: list[int] = []

    def forward(signum: int) -> None:
        import psutil

        if got:
            return
        got.append(signum)
        try:
            ranks = psutil.Process(proc.pid).children()
        except psutil.Error:
            ranks = []
        for p in ranks:
            with contextlib.suppress(psutil.Error):
                p.send_signal(signum)

    from ..model.config import TRAIN_STOP_SIGNALS, latest_checkpoint
    from ..signals import catch, exit_code, signal_name

    with catch(forward, TRAIN_STOP_SIGNALS):
        rc = proc.wait()
    if got:
        info = latest_checkpoint(ctx.params["out"])
        step = info["step"] if info else 0
        click.echo(f"train: stopped by {signal_name(got[0])} at step {step}; the checkpoint of step {step} "
                   f"is saved in {ctx.params['out']}; resume with: {rerun_command()}", err=True)
        raise SystemExit(exit_code(got[0]) if rc == 0 else rc)
    if rc != 0:
        raise SystemExit(rc)


def _end_with_parent() -> None:
    """In torchrun (Linux): SIGTERM when this launcher dies, even by SIGKILL, so that a job
    killed from outside leaves no training processes behind (they checkpoint and exit)."""
    import ctypes
    import signal

    with contextlib.suppress(Exception):
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


#: The setup error of a machine without torch (or with a broken one).
_NEEDS_TRAIN_EXTRA = "training needs the 'train' extra (pip install 'orgdata[train]')"

#: Set by `--nproc` for the processes it launches: they leave the signal's exit status to it.
_LAUNCHED = "ORGDATA_TRAIN_LAUNCHED"

