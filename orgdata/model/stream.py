"""Streaming loader: a ``torch.utils.data.IterableDataset`` over a shard set, local or on S3.

It reads row groups sequentially (each once per epoch and stream), which suits object storage
and large datasets, and produces exactly the items of :class:`~orgdata.model.data.ShardDataset`
(same split rules, same decode, augmentation and item dicts: it calls
:meth:`ShardDataset.item <orgdata.model.data.ShardDataset.item>` on the rows it reads).

**Order.** The views of the split are cut into *units* (a row group, or a slice of one when the
dataset has fewer than ``4 × streams`` row groups' worth of views per stream). Epoch ``e`` is
drawn from ``(seed, e)``: the shards in a random order, each shard's units in a random order
(the shard-level shuffle). That list is cut into ``S = world_size × workers`` contiguous runs of
about ``N / S`` views each (whole units; unit ``u`` goes to stream ``⌊start_u · S / N⌋`` where
``start_u`` is the number of views before it), so every stream reads its own shards, and each
stream passes its views through a shuffle buffer of ``shuffle_buffer`` rows drawn from
``(seed, e, stream)``; the buffer is drained (in random order) at the epoch's end.

**Guarantees.** Within an epoch every view of the split is yielded exactly once across all
ranks × workers: no view is dropped and none repeats (streams differ in length by at most one
unit; a stream that finishes its epoch goes on with its share of the next, so batches near an
epoch end may mix views of two epochs — the only remainder rule). The whole stream is a pure
function of ``(seed, world_size, workers, batch_size)``: two runs with those equal read the
same batches in the same order. Rank ``r``'s DataLoader worker ``w`` serves stream
``r · W + ((w + start_step) mod W)``; the DataLoader takes batches from its workers round-robin,
so rank-local batch ``j`` is always cut from stream ``r · W + (j mod W)``.

**Resume.** The position is the number of rank-local batches already consumed (the training
step): a dataset built with ``start_step = N`` skips, in each stream, the views of the batches
``< N`` it served (by replaying the order on indices alone, no payload) and so yields batch
``N`` exactly as an uninterrupted run would, views and augmentations alike. The augmentation of
a view is seeded by ``(seed, epoch, item)``, not by the process that draws it. A resumed run
must keep ``world_size``, ``workers`` and ``batch_size`` (:class:`StreamPosition` records them;
:meth:`StreamPosition.rebase` starts a new layout at the start of the current epoch).

Remote shards are read through a :class:`~orgdata.dataset.remote.ShardCache` (whole shards on
local disk, LRU under a size limit); the next shard of a stream is fetched in a background
thread while the current one is decoded.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ..dataset.remote import is_remote
from ..errors import ParameterError
from .config import LOADERS
from .data import ROW_COLUMNS, ShardDataset, open_parquet


__all__ = ["StreamDataset", "StreamPosition", "DEFAULT_SHUFFLE_BUFFER", "LOADERS", "stream_loader",
           "ResumeRefused"]



class ResumeRefused(ParameterError):
    """The run directory holds a run whose settings differ from the requested ones (here, the
    loader's stream cut; :mod:`orgdata.model.train` raises it for every other setting)."""


#: rows held for shuffling per stream (~100 MB of encoded 512² paper-spec rows)
DEFAULT_SHUFFLE_BUFFER = 256


@dataclass(frozen=True)
class StreamPosition:
    """Where a run's stream stands: the layout it was cut for (``world`` ranks × ``workers``
    DataLoader workers, ``batch`` rows per rank-local batch) and the base it counts from
    (``epoch`` started at training step ``step``); stored in checkpoints."""

    world: int
    workers: int
    batch: int
    epoch: int = 0
    step: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> StreamPosition:
        try:
            return cls(**{k: int(d[k]) for k in ("world", "workers", "batch", "epoch", "step")})
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"malformed stream position {d!r} in the checkpoint: {e}") from None

    def same_layout(self, other: StreamPosition) -> bool:
        return (self.world, self.workers, self.batch) == (other.world, other.workers, other.batch)


class StreamDataset(torch.utils.data.IterableDataset):
    """The items of a split as an endless (or ``epochs``-long) stream; see the module docstring.

    ``source``: a :class:`~orgdata.model.data.ShardDataset` (its split, size, augmentation,
    targets and backgrounds are used as they are), or a dataset location (local path or
    ``s3://`` URI), in which case one is built from ``split`` and ``dataset_kw`` (the
    ShardDataset keywords: ``size``, ``augment``, ``aug``, ``index``, ``split_seed``, ...).
    ``batch_size``: rows per rank-local batch (what the DataLoader collates; the resume
    position counts in these); ``rank``/``world_size``: this process's place in a DDP job;
    ``start_step``: rank-local batches already consumed; ``base``: a :class:`StreamPosition`
    whose ``epoch``/``step`` the count starts from (default epoch 0 at step 0).
    ``epochs``: stop after that many epochs (None: never; a training loop stops it).

    >>> ds = StreamDataset("s3://bucket/ds", "train", batch_size=8, size=512, augment=True)  # doctest: +SKIP
    >>> loader = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=4)               # doctest: +SKIP
    """

    def __init__(self, source, split: str = "train", *, batch_size: int = 1, seed: int = 0,
                 rank: int = 0, world_size: int = 1, shuffle_buffer: int = DEFAULT_SHUFFLE_BUFFER,
                 start_step: int = 0, base: StreamPosition | None = None, epochs: int | None = None,
                 shard_cache=None, **dataset_kw):
        super().__init__()
        if isinstance(source, ShardDataset):
            if dataset_kw:
                raise ValueError(f"dataset keywords {sorted(dataset_kw)} given with a built ShardDataset")
            self.items = source
        else:
            self.items = ShardDataset(source, split, seed=seed, shard_cache=shard_cache, **dataset_kw)
        if shard_cache is not None:
            self.items.shard_cache = shard_cache
        self.batch_size, self.seed = int(batch_size), int(seed)
        self.rank, self.world = int(rank), int(world_size)
        self.buffer = int(shuffle_buffer)
        self.start_step = int(start_step)
        self.base_epoch, self.base_step = (base.epoch, base.step) if base is not None else (0, 0)
        self.epochs = None if epochs is None else int(epochs)
        if self.batch_size < 1 or self.buffer < 1:
            raise ValueError("batch_size and shuffle_buffer must be ≥ 1")
        if not 0 <= self.rank < self.world:
            raise ValueError(f"rank {rank} outside world_size {world_size}")
        if self.start_step < self.base_step:
            raise ValueError(f"start_step {start_step} before the stream's base step {self.base_step}")
        ix = self.items.index
        self.n = len(ix.file)
        if self.n == 0:
            raise ValueError(f"{self.items.root}: the {self.items.split} split is empty")
        # units: runs of consecutive rows of one row group (item numbers in row order)
        key = ix.file * (1 << 32) + ix.group
        order = np.lexsort((ix.row, key))
        _, starts = np.unique(key[order], return_index=True)
        self._groups = np.split(order, starts[1:])
        self._unit_cache: dict = {}  # streams → _units(streams)
        self._pos_cache: dict = {}
        self._epoch_cache: dict = {}
        self._executor = None  # (pid, prefetch thread pool, shards submitted)
        self._open = None      # (pid, shard number, ParquetFile)
        self.groups_read = 0   # row groups this process read

    # the order (pure functions of the seed and the layout) ---------------------------------
    def _units(self, streams: int) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, list[np.ndarray]]:
        """``(units, file of each unit, views in each unit, the units of each shard)`` for
        ``streams`` streams: row groups, or slices of them small enough that every stream gets
        several units per epoch."""
        got = self._unit_cache.get(streams)
        if got is None:
            if streams > self.n:
                raise ValueError(f"{self.items.root}: {self.n} {self.items.split} views for {streams} "
                                 "streams (ranks × workers): use fewer workers or processes")
            cap = max(1, self.n // (4 * streams))
            units = []
            for g in self._groups:
                units += [g[i:i + cap] for i in range(0, len(g), cap)] if len(g) > cap else [g]
            files = np.array([int(self.items.index.file[u[0]]) for u in units], np.int64)
            sizes = np.array([len(u) for u in units], np.int64)
            order = np.argsort(files, kind="stable")  # units of a shard in unit order
            _, first = np.unique(files[order], return_index=True)
            by_file = np.split(order, first[1:])
            got = self._unit_cache[streams] = (units, files, sizes, by_file)
        return got

    def epoch_units(self, epoch: int, streams: int) -> list[np.ndarray]:
        """Unit numbers of each stream in epoch ``epoch`` (a list of ``streams`` arrays)."""
        key = (epoch, streams)
        got = self._epoch_cache.get(key)
        if got is not None:
            return got
        _, _, sizes, by_file = self._units(streams)
        rng = np.random.default_rng([self.seed, epoch, 17])
        seq = np.concatenate([rng.permutation(by_file[k]) for k in rng.permutation(len(by_file))])
        start = np.concatenate([[0], np.cumsum(sizes[seq])[:-1]])
        owner = (start * streams) // self.n
        got = [seq[owner == s] for s in range(streams)]
        if len(self._epoch_cache) >= 4:
            self._epoch_cache.pop(next(iter(self._epoch_cache)))
        self._epoch_cache[key] = got
        return got

    def epoch_order(self, epoch: int, stream: int, streams: int) -> np.ndarray:
        """Item numbers stream ``stream`` of ``streams`` yields in epoch ``epoch``, in order."""
        key = (epoch, stream, streams)
        got = self._pos_cache.get(key)
        if got is not None:
            return got
        units = self._units(streams)[0]
        mine = self.epoch_units(epoch, streams)[stream]
        items = np.concatenate([units[u] for u in mine]) if len(mine) else np.zeros(0, np.int64)
        B = self.buffer
        if len(items) <= B:
            out = np.random.default_rng([self.seed, epoch, stream, 23]).permutation(items)
        else:
            rng = np.random.default_rng([self.seed, epoch, stream, 23])
            draws = rng.integers(0, B, size=len(items) - B).tolist()
            buf = items[:B].tolist()
            out_l = []
            for it, j in zip(items[B:].tolist(), draws):
                out_l.append(buf[j])
                buf[j] = it
            out = np.asarray(out_l + rng.permutation(np.asarray(buf)).tolist(), np.int64)
        if len(self._pos_cache) >= 4:
            self._pos_cache.pop(next(iter(self._pos_cache)))
        self._pos_cache[key] = out
        return out

    def epoch_length(self, epoch: int, stream: int, streams: int) -> int:
        """Views stream ``stream`` of ``streams`` yields in epoch ``epoch``."""
        return int(self._units(streams)[2][self.epoch_units(epoch, streams)[stream]].sum())

    def stream_of(self, role: int, workers: int) -> int:
        return self.rank * workers + role

    def locate(self, stream: int, streams: int, consumed: int) -> tuple[int, int]:
        """``(epoch, offset)`` of the ``consumed``-th view of a stream (counted from the base)."""
        e, left = self.base_epoch, int(consumed)
        while True:
            n = self.epoch_length(e, stream, streams)
            if left < n:
                return e, left
            left -= n
            e += 1

    def _skipped(self, step: int, role: int, W: int) -> int:
        """Views stream ``role`` (of ``W`` per rank) served in the batches before ``step``."""
        done = step - self.base_step  # rank-local batches since the base
        return max(0, -(-(done - role) // W)) * self.batch_size

    # reading ---------------------------------------------------------------------------------
    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        W, w = (info.num_workers, info.id) if info is not None else (1, 0)
        role = (w + self.start_step - self.base_step) % W
        S = self.world * W
        stream = self.stream_of(role, W)
        epoch, offset = self.locate(stream, S, self._skipped(self.start_step, role, W))
        units = self._units(S)[0]
        unit_of = np.empty(self.n, np.int32)
        for u, members in enumerate(units):
            unit_of[members] = u
        while self.epochs is None or epoch < self.base_epoch + self.epochs:
            order = self.epoch_order(epoch, stream, S)
            yield from self._read(order, offset, epoch, units, unit_of, self.epoch_units(epoch, S)[stream])
            epoch, offset = epoch + 1, 0

    def _read(self, order, offset, epoch, units, unit_of, my_units):
        """Yield the items of ``order[offset:]``, reading each unit's rows once when its first
        pending item comes up; a row is dropped as soon as its item is yielded, so memory holds
        about ``shuffle_buffer`` rows."""
        ix = self.items.index
        pos = np.full(self.n, -1, np.int32)  # where each of this stream's views comes in the order
        pos[order] = np.arange(len(order), dtype=np.int32)
        rows: dict[int, dict] = {}
        files = [int(ix.file[units[u][0]]) for u in my_units]
        runs = [f for k, f in enumerate(files) if k == 0 or files[k - 1] != f]
        next_file = dict(zip(runs, runs[1:]))
        for p in range(offset, len(order)):
            it = int(order[p])
            if it not in rows:
                members = units[int(unit_of[it])]
                f = int(ix.file[it])
                self._prefetch(next_file.get(f))
                table = self._row_group(f, int(ix.group[it]))
                for m in members[pos[members] >= p].tolist():
                    rows[m] = table[int(ix.row[m])]
            yield self.items.item(rows.pop(it), it, aug_seed=epoch * self.n + it)

    def _row_group(self, f: int, g: int) -> list[dict]:
        """Rows of row group ``g`` of shard ``f`` (one shard open per stream and process)."""
        ds = self.items
        if self._open is None or self._open[:2] != (os.getpid(), f):
            self._open = (os.getpid(), f, open_parquet(ds.paths[f], ds.shard_cache))
        self.groups_read += 1
        return self._open[2].read_row_group(g, columns=ROW_COLUMNS).to_pylist()

    def _prefetch(self, f: int | None) -> None:
        """Start fetching shard ``f`` into the cache in the background (remote shards only)."""
        ds = self.items
        if f is None or ds.shard_cache is None or not is_remote(str(ds.paths[f])):
            return
        if self._executor is None or self._executor[0] != os.getpid():
            self._executor = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="shard-prefetch"), set())
        _, ex, started = self._executor
        if f not in started:
            started.add(f)
            ex.submit(ds.shard_cache.path, str(ds.paths[f]))

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_executor"] = d["_open"] = None  # per process
        return d


def stream_loader(train_ds: ShardDataset, local_bs: int, seed: int, rank: int, world: int,
                  workers: int, shuffle_buffer: int, start: int, info: dict | None, force: bool,
                  pin_memory: bool = False, worker_init_fn=None):
    """The training DataLoader of ``orgdata train --loader stream`` resuming at step ``start``
    from a checkpoint's ``info`` (``latest.json``; None for a fresh run); ``worker_init_fn``
    runs in each DataLoader worker.

    Returns ``(loader, checkpoint_extra, notice)``: ``checkpoint_extra(step)`` is the dict to
    merge into ``latest.json`` (``{"stream": StreamPosition...}``), ``notice`` a line to print or
    None. A checkpoint cut for another layout (process count, workers, per-process batch) is
    refused unless ``force``; forced, the new layout starts at the beginning of the epoch the run
    was in (``⌊views consumed / views per epoch⌋``): views of that epoch are seen again."""

    now = StreamPosition(world, max(1, int(workers)), local_bs)
    old = StreamPosition.from_dict(info["stream"]) if info is not None and info.get("stream") else None
    notice = None
    if start == 0:
        base = now
    elif old is not None and old.same_layout(now):
        base = old
    else:
        was = (f"{old.world} processes × {old.workers} workers, batch {old.batch} per process"
               if old is not None else "the map-style loader (no stream position)")
        if not force:
            raise ResumeRefused(f"the checkpoint at step {start} holds a stream cut for {was}; this run has "
                                f"{now.world} × {now.workers}, batch {now.batch}. Resume with the same "
                                "$nproc and $workers, or pass $force to restart the stream at the "
                                "beginning of the current epoch")
        n = len(train_ds)
        if old is not None:
            epoch = old.epoch + (start - old.step) * old.batch * old.world // n
        else:
            epoch = start * local_bs * world // n
        base = StreamPosition(now.world, now.workers, now.batch, epoch, start)
        notice = f"stream: new layout from step {start}, restarting epoch {epoch}"
    ds = StreamDataset(train_ds, batch_size=local_bs, seed=seed, rank=rank, world_size=world,
                       shuffle_buffer=shuffle_buffer, start_step=start, base=base)
    loader = torch.utils.data.DataLoader(ds, batch_size=local_bs, num_workers=int(workers),
                                         persistent_workers=False, pin_memory=pin_memory,
                                         worker_init_fn=worker_init_fn)

    def extra(step: int) -> dict:
        views = (step - base.step) * local_bs * world
        return {"stream": {**base.to_dict(), "epoch_now": base.epoch + views // len(train_ds)}}

    return loader, extra, notice
