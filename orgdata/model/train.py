"""Training loop: AdamW, step LR decay, the objective's loss, atomic resumable checkpoints, DDP.

Run directory layout::

    RUN_DIR/config.json                 the resolved TrainConfig + network (rewritten only by --force)
    RUN_DIR/log.jsonl                   one JSON object per logged step (train and val scalars, events)
    RUN_DIR/checkpoints/step_XXXXXXX.safetensors   model weights (+ BatchNorm buffers)
    RUN_DIR/checkpoints/step_XXXXXXX.optim.pt      optimiser state (torch.save)
    RUN_DIR/checkpoints/latest.json     {"step": N, "weights": ..., "optim": ..., "objective": ...}

Every file goes through :func:`orgdata.fileio.atomic_write_bytes` (temporary name,
fsync, ``os.replace``), ``latest.json`` last, so a ``kill -9`` at any moment leaves the previous
checkpoint usable. Restarting the same command resumes from ``latest.json``; batches and
augmentations are a pure function of ``(seed, step)`` (:class:`~orgdata.model.data.StepBatchSampler`),
so a resumed run reproduces an uninterrupted one. Resuming with other schedule or data settings
is refused unless ``force`` (each difference is named with both values); another network,
objective or seed is always refused.

Under ``torchrun`` (``WORLD_SIZE > 1``) each process trains its slice of the global batch with
``DistributedDataParallel``; see :mod:`orgdata.model.distributed`.
"""
from __future__ import annotations

import dataclasses
import io
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..errors import ParameterError
from ..fileio import atomic_write_bytes, atomic_write_json
from . import distributed as D
from .config import (AUGMENT_KEYS, BUILTIN_CONFIGS, FREE_KEYS, HARD_KEYS, TRAIN_STOP_SIGNALS, TrainConfig,
                     checkpoint_objective, config_from_dict, latest_checkpoint, load_config, read_run_config,
                     schedule_text)
from .data import ShardDataset, StepBatchSampler
from .stream import ResumeRefused, stream_loader
from .network import build_network, count_parameters
from .objectives import OBJECTIVES, get_objective
from .infer import resolve_device
from ..signals import signal_name, ignore_in_worker, catch
from ..dataset.remote import ShardCache, is_remote

# the configuration's names (orgdata.model.config) stay importable from here
__all__ = ["TrainConfig", "AUGMENT_KEYS", "BUILTIN_CONFIGS", "load_config", "config_from_dict", "schedule_text",
           "masked_mse", "train", "evaluate", "latest_checkpoint", "load_checkpoint", "checkpoint_objective",
           "resume_differences", "ResumeRefused", "TrainingInterrupted", "TRAIN_STOP_SIGNALS"]




def masked_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per-channel MSE over valid pixels of the batch: ``(C,)``; channels with no valid pixel give 0."""
    num, den = OBJECTIVES["org"].loss_terms(pred, target, valid)
    return num / den.clamp_min(1.0)


# checkpoints --------------------------------------------------------------------------------


def save_checkpoint(run_dir: Path, step: int, net, opt, keep: int, objective: str = "org",
                    extra: dict | None = None) -> None:
    """Weights, optimiser state, then ``latest.json`` (plus the ``extra`` keys, e.g. the
    streaming loader's ``stream`` position), each written atomically."""
    from safetensors.torch import save  # lazy: safetensors, the train extra, checkpoints only

    ck = run_dir / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    w = ck / f"step_{step:07d}.safetensors"
    o = ck / f"step_{step:07d}.optim.pt"
    sd = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    atomic_write_bytes(w, save(sd, metadata={"step": str(step), "objective": objective}))
    buf = io.BytesIO()
    torch.save({"optimizer": opt.state_dict(), "step": step}, buf)
    atomic_write_bytes(o, buf.getvalue())
    atomic_write_json(ck / "latest.json", {"step": step, "weights": w.name, "optim": o.name,
                                           "objective": objective, **(extra or {})})
    old = sorted(ck.glob("step_*.safetensors"))[:-keep] if keep > 0 else []
    for p in old:
        p.unlink(missing_ok=True)
        p.with_name(p.name.replace(".safetensors", ".optim.pt")).unlink(missing_ok=True)




def load_checkpoint(path_or_run, device="cpu", objective: str | None = "org"):
    """``(net, TrainConfig, step)`` from a run directory (latest checkpoint) or a ``.safetensors``
    file inside one. ``objective``: the objective the caller needs (``"org"`` for field
    predictions, ``"depth"``); a checkpoint of another objective is refused. None accepts any."""
    from safetensors.torch import load_file  # lazy: safetensors, the train extra, checkpoints only

    p = Path(path_or_run)
    if p.is_dir():
        info = latest_checkpoint(p)
        if info is None:
            raise FileNotFoundError(f"{p}: no checkpoint (checkpoints/latest.json missing)")
        run, wpath, step = p, Path(info["weights"]), int(info["step"])
    else:
        run, wpath, step = p.parent.parent, p, -1
    cfg_p = run / "config.json"
    if not cfg_p.exists():
        raise FileNotFoundError(f"{cfg_p}: missing (the run's config is needed to build the network)")
    d = read_run_config(cfg_p)
    cfg = config_from_dict(d["train"], str(cfg_p))
    if objective is not None and cfg.objective != objective:
        raise ParameterError(f"{p}: a checkpoint of the {cfg.objective!r} objective; this needs one of the "
                             f"{objective!r} objective (train it with $objective {objective})")
    net = build_network(d["network"])
    net.load_state_dict(load_file(str(wpath)))
    return net.to(device).eval(), cfg, step




def resume_differences(old: dict, new: dict) -> tuple[list[str], list[str]]:
    """``(hard, soft)``: the differences between a run's recorded config (``config.json``:
    ``train``, ``network``, ``data``) and the requested one, as ``"key: OLD (run) → NEW (now)"``.
    ``hard`` can never be resumed (network, objective, seed); ``soft`` only with ``force``."""
    hard, soft = [], []
    if old.get("network") != new["network"]:
        keys = sorted(k for k in set(old.get("network", {})) | set(new["network"])
                      if old.get("network", {}).get(k) != new["network"].get(k))
        hard += [f"network.{k}: {old.get('network', {}).get(k)} (run) → {new['network'].get(k)} (now)"
                 for k in keys]
    ot, nt = old["train"], new["train"]
    for k in nt:
        a, b = ot.get(k, TrainConfig().to_dict()[k]), nt[k]
        if k in FREE_KEYS or a == b:
            continue
        (hard if k in HARD_KEYS else soft).append(f"{k}: {a} (run) → {b} (now)")
    if old.get("data") != new["data"]:
        soft.append(f"data: {old.get('data')} (run) → {new['data']} (now)")
    return hard, soft


# training -----------------------------------------------------------------------------------
def _device(name: str, env: D.DistEnv) -> torch.device:
    dev = torch.device(resolve_device(name))
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", env.local_rank)  # one GPU per local process
    return dev


def _log_writer(run_dir: Path, resume_step: int, enabled: bool):
    """Append-only JSONL on rank 0; on resume drop lines past the checkpoint (they will be redone)."""
    if not enabled:
        return (lambda rec: None), None
    log = run_dir / "log.jsonl"
    if log.exists():
        keep = [ln for ln in log.read_text().splitlines() if ln.strip()
                and json.loads(ln).get("step", 0) <= resume_step]
        atomic_write_bytes(log, "".join(k + "\n" for k in keep).encode())
    fh = open(log, "a")
    tb = None
    try:
        from tensorboardX import SummaryWriter  # lazy: tensorboardX, optional, not a dependency

        tb = SummaryWriter(str(run_dir / "tb"))
    except ImportError:
        pass

    def write(rec: dict):
        fh.write(json.dumps(rec) + "\n")
        fh.flush()
        if tb is not None:
            for k, v in rec.items():
                if k != "step" and isinstance(v, (int, float)):
                    tb.add_scalar(k, v, rec["step"])
    return write, fh


@torch.no_grad()
def evaluate(net, loader, device, max_batches: int, objective="org") -> dict[str, float]:
    """The objective's terms over up to ``max_batches`` batches, pooled (sums over counts) and,
    in a distributed run, over all processes: ``{"val/<term>": value, "val/loss": Σ w·term}``.
    For ``org`` the terms are the per-channel MSEs over the valid pixels."""
    obj = get_objective(objective) if isinstance(objective, str) else objective
    was = net.training
    net.eval()
    num = torch.zeros(len(obj.terms), dtype=torch.float64)
    den = torch.zeros(len(obj.terms), dtype=torch.float64)
    for b, batch in enumerate(loader):
        if b >= max_batches:
            break
        pred = net(batch["image"].to(device)).double()
        n, d = obj.loss_terms(pred, batch["target"].to(device).double(), batch["valid"].to(device))
        num += n.cpu()
        den += d.cpu()
    net.train(was)
    tot = D.all_reduce_sum(torch.cat([num, den]).to(device)).cpu()
    num, den = tot[:len(obj.terms)], tot[len(obj.terms):]
    out = {f"val/{t}": float(v) for t, v in zip(obj.terms, (num / den.clamp_min(1)).tolist())}
    out["val/loss"] = float(obj.loss(num, den))
    return out


class TrainingInterrupted(Exception):
    """Training stopped on a signal (SIGTERM, SIGUSR1, SIGINT, SIGHUP) after saving the
    checkpoint of ``step``; rerunning the same command resumes there."""

    def __init__(self, signum: int, step: int, steps: int, run: Path):
        super().__init__(f"stopped by {signal_name(signum)} at step {step} of {steps}; the checkpoint "
                         f"of step {step} is saved in {run}")
        self.signum, self.step, self.steps, self.run = int(signum), step, steps, run


def _ignore_stop_signals(worker_id: int) -> None:
    """DataLoader workers leave stop signals to the training process (Ctrl-C reaches the whole
    process group; a worker dying of it would fail the step instead of checkpointing)."""
    ignore_in_worker(TRAIN_STOP_SIGNALS)


def train(data, cfg: TrainConfig, out, stop_at: int | None = None, progress: bool = True,
          time_limit_s: float | None = None, force: bool = False, echo=None) -> dict:
    """Train (or resume) into ``out``; under torchrun, as one process of a distributed job.

    ``stop_at`` ends this process early after that step's checkpoint (the schedule still
    follows ``cfg.steps``); ``time_limit_s`` does the same after the first step that ends past
    that many seconds (all processes stop at the same step). ``force``: resume even though
    schedule/data settings changed (see :func:`resume_differences`). ``echo``: a callable for
    one-line notices (rank 0 only). Returns the last logged scalars.

    A stop signal (:data:`TRAIN_STOP_SIGNALS`) ends the run after the step in progress: every
    process stops at the same step, the checkpoint is saved, then :class:`TrainingInterrupted`
    is raised; the resumed run ends with the weights of an uninterrupted one."""
    env = D.env_from_os()
    device = _device(cfg.device, env)
    if env.enabled:
        D.init_process_group(env, device)
    try:
        got: list[int] = []
        with catch(lambda signum: got.append(signum), TRAIN_STOP_SIGNALS):
            return _train(data, cfg, Path(out), env, device, stop_at, progress, time_limit_s, force,
                          echo if env.is_main else None, got)
    finally:
        if env.enabled:
            D.shutdown()


def _check_run_dir(run: Path, record: dict, force: bool) -> list[str]:
    cfg_path = run / "config.json"
    if not cfg_path.exists():
        return []
    old = read_run_config(cfg_path)
    hard, soft = resume_differences(old, record)
    if hard:
        raise ResumeRefused(f"{cfg_path}: this run directory holds another run ({'; '.join(hard)}); "
                            "use a new $out")
    if soft and not force:
        raise ResumeRefused(f"{cfg_path}: resuming would change {'; '.join(soft)}. Pass $force to "
                            "resume with the new values, or use a new $out")
    return soft


def _train(data, cfg, run, env, device, stop_at, progress, time_limit_s, force, echo,
           signalled: list[int] | None = None) -> dict:
    bgs = cfg.background_config  # (a property that builds and validates one)
    if bgs is not None:
        bgs.check()  # a missing background folder fails before anything is written
    obj = get_objective(cfg.objective)
    if cfg.batch_size % env.world:
        raise ValueError(f"batch_size {cfg.batch_size} (the global batch) must be a multiple of the "
                         f"{env.world} processes")
    local_bs = cfg.batch_size // env.world
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    info = latest_checkpoint(run)
    start = int(info["step"]) if info is not None else 0
    # The init weights matter only for a fresh run; a resumed one loads its checkpoint.
    net = build_network(cfg.model, init=cfg.init if start == 0 else None, out_channels=obj.out_channels)

    remote = is_remote(str(data))
    record = {"train": cfg.to_dict(), "network": net.cfg.to_dict(),
              "data": str(data).rstrip("/") if remote else str(Path(data).resolve())}
    changed = _check_run_dir(run, record, force)
    ds_kw = dict(size=cfg.size, index=cfg.index, split_seed=cfg.split_seed,
                 split_fractions=tuple(cfg.split_fractions), targets=obj.name,
                 shard_cache=ShardCache(cfg.cache_dir, int(cfg.cache_gb * 2**30)) if remote else None)
    train_ds = ShardDataset(data, "train", augment=True, aug=cfg.augment, seed=cfg.seed, backgrounds=bgs,
                            **ds_kw)
    val_ds = ShardDataset(data, "val", augment=False, seed=cfg.seed,
                          backgrounds=bgs if cfg.background_val else None, **ds_kw)
    if len(train_ds) == 0:
        raise ValueError(f"{data}: no training views ({len(val_ds)} val views; "
                         f"{'index ' + str(cfg.index) if cfg.index else 'split by object hash'})")
    if env.is_main:  # once the data is known to be readable: a bad --data leaves no run directory
        run.mkdir(parents=True, exist_ok=True)
        if changed or not (run / "config.json").exists():
            atomic_write_json(run / "config.json", record)
    if env.enabled:
        D.convert_batchnorm(net)
    net.to(device).train()
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if info is not None:
        from safetensors.torch import load_file  # lazy: safetensors, the train extra, checkpoints only

        net.load_state_dict(load_file(info["weights"], device=str(device)))
        opt.load_state_dict(torch.load(info["optim"], map_location=device, weights_only=True)["optimizer"])
    model = net
    if env.enabled:
        from torch.nn.parallel import DistributedDataParallel  # lazy: multi-process runs only

        model = DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
    log, log_fh = _log_writer(run, start, env.is_main)

    ck_extra = lambda step: {}  # noqa: E731 - what a checkpoint records about the loader
    worker_init = _ignore_stop_signals if cfg.workers else None
    if cfg.loader == "stream":
        loader, ck_extra, note = stream_loader(train_ds, local_bs, cfg.seed, env.rank, env.world,
                                               cfg.workers, cfg.shuffle_buffer, start, info, force,
                                               pin_memory=device.type == "cuda",
                                               worker_init_fn=worker_init)
        if note and echo:
            echo(note)
    else:
        sampler = StepBatchSampler(train_ds, cfg.batch_size, cfg.steps, cfg.seed, start_step=start,
                                   rank=env.rank, world_size=env.world, mode=cfg.sampler,
                                   window_batches=cfg.shuffle_window)
        train_ds.cache_groups = sampler.cache_groups
        loader = torch.utils.data.DataLoader(train_ds, batch_sampler=sampler, num_workers=cfg.workers,
                                             persistent_workers=False, pin_memory=device.type == "cuda",
                                             worker_init_fn=worker_init)
    # Validation: the first val_batches global batches of the val split, each rank its share.
    n_val = min(len(val_ds), cfg.val_batches * cfg.batch_size)
    val_loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(val_ds, list(range(env.rank, n_val, env.world))), batch_size=local_bs,
        shuffle=False, num_workers=min(cfg.workers, 1)) if n_val else None
    if start == 0:
        rep = net.init_report
        log({"step": 0, "event": "start", "params": count_parameters(net), "objective": obj.name,
             "train_views": len(train_ds), "val_views": len(val_ds), "device": str(device),
             "processes": env.world, "global_batch": cfg.batch_size, "batch_per_process": local_bs,
             **({"init": rep.to_dict()} if rep is not None else {})})
        if rep is not None and echo:
            echo(rep.summary())
    else:
        log({"step": start, "event": "resume", "processes": env.world,
             **({"forced_changes": changed} if changed else {})})
        if echo:
            echo(f"resuming {run} at step {start}" + (f" with changes: {'; '.join(changed)}" if changed else ""))
    if echo:  # what this run trains on, where, and how, before its bar
        split = (f"qc index {cfg.index}" if cfg.index else
                 f"split seed {cfg.split_seed}, {'/'.join(f'{f:g}' for f in cfg.split_fractions)} by object")
        echo(f"train: {len(train_ds)} train and {len(val_ds)} val views of {data} ({split}); device {device}"
             + (f" × {env.world} processes" if env.world > 1 else "")
             + f"; {cfg.steps} steps of batch {cfg.batch_size} at {cfg.size}²; run directory {run}")
        echo(f"train: {schedule_text(cfg)}")
    last: dict = {}
    end = cfg.steps if stop_at is None else min(cfg.steps, int(stop_at))
    bar = tqdm(total=cfg.steps, initial=start, disable=not (progress and env.is_main), desc="train",
               unit="step")
    T = len(obj.terms)
    acc = torch.zeros(2 * T, dtype=torch.float64)
    acc_n = 0
    step = start
    stop_signal = None
    t0 = t_start = time.perf_counter()
    try:
        for batch in loader:
            if step >= end:
                break
            for g in opt.param_groups:
                g["lr"] = cfg.lr_at(step)
            pred = model(batch["image"].to(device, non_blocking=True))
            num, den = obj.loss_terms(pred, batch["target"].to(device), batch["valid"].to(device))
            over = time_limit_s is not None and time.perf_counter() - t_start > time_limit_s
            sig = float(signalled[0]) if signalled else 0.0
            # One reduction per step: the global counts (the loss is normalised by them), the
            # sums (for the log) and the stop flags, time and signal (every process stops at the
            # same step, also when only one of them got the signal).
            tot = D.all_reduce_sum(torch.cat([num.detach(), den.detach(),
                                              num.new_tensor([float(over), float(sig > 0), sig])]))
            g_num, g_den = tot[:T], tot[T:2 * T]
            n_sig = float(tot[-2])
            over = bool(tot[-3] > 0) or n_sig > 0
            if n_sig > 0 and stop_signal is None:
                stop_signal = int(round(float(tot[-1]) / n_sig))
            loss_global = obj.loss(g_num, g_den)
            if not torch.isfinite(loss_global):
                raise FloatingPointError(f"step {step}: loss is {loss_global.item()} (diverged)")
            # DDP averages the gradients over processes: scale the local part by the world size.
            loss_local = obj.loss(num, g_den) * env.world
            opt.zero_grad(set_to_none=True)
            loss_local.backward()
            opt.step()
            step += 1
            if over:
                end = step
            acc += torch.cat([g_num, g_den]).detach().double().cpu()
            acc_n += 1
            bar.update(1)
            if step % cfg.log_every == 0 or step == end:
                dt = time.perf_counter() - t0
                a_num, a_den = acc[:T], acc[T:]
                m = (a_num / a_den.clamp_min(1)).tolist()
                last = {"step": step, "loss": float(obj.loss(a_num, a_den)), "lr": cfg.lr_at(step - 1),
                        "s_per_step": dt / acc_n, **{f"train/{c}": v for c, v in zip(obj.terms, m)}}
                log(last)
                bar.set_postfix(loss=f"{last['loss']:.4f}")
                acc.zero_()
                acc_n = 0
                t0 = time.perf_counter()
            if val_loader is not None and (step % cfg.val_every == 0 or step == cfg.steps):
                v = evaluate(model.module if env.enabled else model, val_loader, device,
                             cfg.val_batches, obj)
                log({"step": step, **v})
                last.update(v)
            if env.is_main and (step % cfg.ckpt_every == 0 or step == end):
                save_checkpoint(run, step, net, opt, cfg.keep_checkpoints, obj.name, ck_extra(step))
        if stop_signal is not None and step < cfg.steps:
            log({"step": step, "event": "stopped", "signal": signal_name(stop_signal)})
    finally:
        bar.close()
        if log_fh is not None:
            log_fh.close()
    if step < end:
        raise RuntimeError(f"the loader stopped at step {step} before {end}")
    if stop_signal is not None and step < cfg.steps:
        raise TrainingInterrupted(stop_signal, step, cfg.steps, run)
    return last
