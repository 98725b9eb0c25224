"""Multi-process training: process-group setup, a batch norm over the global batch, the launcher.

``torchrun --nproc_per_node N -m orgdata train ...`` (or ``orgdata train --nproc N``, which runs
exactly that) starts N processes; each reads its place from the environment torchrun sets
(``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT``), joins a process
group (NCCL on CUDA, gloo on the CPU) and trains its slice of every global batch under
``DistributedDataParallel``.

A distributed step computes what one process computes on the whole global batch:

- the loss is normalised by the counts of the *global* batch (objectives return sums and counts,
  :mod:`orgdata.model.objectives`; the counts are all-reduced before dividing), and each process
  scales its part by the world size, which DDP's gradient averaging divides out again;
- batch norm uses the statistics of the global batch (:class:`GlobalBatchNorm2d`; torch's
  ``SyncBatchNorm`` accepts only accelerator tensors, so gloo on the CPU needs this one, and one
  implementation serves both).

Only rank 0 writes (config, log, checkpoints) and prints; every rank reads the checkpoint when
resuming, so a run can resume under another process count (same global batch, same batches).
The launcher's command line (:func:`launch_command`) lives in :mod:`orgdata.model.config`, which
imports no torch.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.nn as nn

from .config import free_port, launch_command  # torch-free, for the launcher; kept importable here

__all__ = ["DistEnv", "env_from_os", "init_process_group", "shutdown", "all_reduce_sum",
           "GlobalBatchNorm2d", "convert_batchnorm", "launch_command", "free_port"]


@dataclass(frozen=True)
class DistEnv:
    """This process's place in the job (``world == 1``: not distributed)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def env_from_os() -> DistEnv:
    """The torchrun environment variables, or a single process when they are absent."""
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
    except ValueError as e:
        raise ValueError(f"malformed torchrun environment (RANK/WORLD_SIZE/LOCAL_RANK): {e}") from None
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"malformed torchrun environment: RANK={rank}, WORLD_SIZE={world}")
    return DistEnv(rank, world, local)


_BN_GROUP = None


def init_process_group(env: DistEnv, device: torch.device, timeout_s: float = 1800) -> None:
    """Join the job's process group (NCCL on CUDA, gloo otherwise) and create the group the
    batch norms reduce over (kept apart from DDP's gradient reductions)."""
    import torch.distributed as dist  # lazy: missing from some torch builds (is_available())

    global _BN_GROUP
    if dist.is_initialized():
        return
    backend = "nccl" if device.type == "cuda" else "gloo"
    kw = {}
    if device.type == "cuda":
        torch.cuda.set_device(device)  # this process's GPU for every default allocation
        kw["device_id"] = device
    dist.init_process_group(backend, rank=env.rank, world_size=env.world,
                            timeout=timedelta(seconds=timeout_s), **kw)
    _BN_GROUP = dist.new_group(backend=backend)


def shutdown() -> None:
    import torch.distributed as dist  # lazy: missing from some torch builds (is_available())

    global _BN_GROUP
    if dist.is_initialized():
        dist.destroy_process_group()
    _BN_GROUP = None


def all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
    """Sum over processes (no gradient); the tensor itself when not distributed."""
    import torch.distributed as dist  # lazy: missing from some torch builds (is_available())

    if not (dist.is_available() and dist.is_initialized()):
        return t
    t = t.clone()
    dist.all_reduce(t)
    return t


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """``BatchNorm2d`` whose training statistics are those of the global batch (all processes).

    Same parameters, buffers and state-dict keys as ``nn.BatchNorm2d``, so checkpoints are
    interchangeable. Two differentiable all-reduces per call (the sum, then the squared
    deviations from the global mean: no cancellation); evaluation uses the running statistics,
    which are updated from the global statistics and so stay identical on every rank."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist  # lazy: missing from some torch builds (is_available())

        if not self.training or not (dist.is_available() and dist.is_initialized()):
            return super().forward(x)
        # lazy: torch.distributed is missing from some torch builds (is_available())
        from torch.distributed.nn.functional import all_reduce  # lazy: torch.distributed, missing from some torch builds

        C = x.shape[1]
        n_local = x.new_tensor([x.numel() / C])
        stats = all_reduce(torch.cat([x.sum(dim=(0, 2, 3)), n_local]), group=_BN_GROUP)
        n = stats[-1]
        mean = stats[:-1] / n
        d = x - mean.view(1, C, 1, 1)
        var = all_reduce((d * d).sum(dim=(0, 2, 3)), group=_BN_GROUP) / n
        y = d * torch.rsqrt(var + self.eps).view(1, C, 1, 1)
        if self.affine:
            y = y * self.weight.view(1, C, 1, 1) + self.bias.view(1, C, 1, 1)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * (n / (n - 1).clamp_min(1)), alpha=m)
        return y


def convert_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every ``nn.BatchNorm2d`` of ``module`` (in place) by a :class:`GlobalBatchNorm2d`
    holding the same parameters and buffers."""
    for name, child in module.named_children():
        if type(child) is nn.BatchNorm2d:
            g = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine,
                                  child.track_running_stats)
            g.load_state_dict(child.state_dict())
            g.to(next(child.parameters(), child.running_mean).device)
            setattr(module, name, g)
        else:
            convert_batchnorm(child)
    return module
