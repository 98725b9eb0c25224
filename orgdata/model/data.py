"""Map-style torch Dataset over ``DATASET_DIR/shards/*.parquet`` and the sampler that feeds it.

- The index comes from the Parquet footers (row counts per row group) plus one read of the
  ``object_id`` and ``view`` columns per file: no payload is touched when the dataset is built.
- Files are opened lazily in the process that reads them (after a DataLoader worker forks,
  each worker opens its own handles). Decoded row groups are kept in a small LRU cache
  (``cache_groups``), so a sampler that stays within a few row groups decodes each group once.
- Splits are by object (all views of an object on one side): train/val/test 8:1:1 from
  :func:`orgdata.dataset.splits.split_of` (seeded object hash), adjusted for tiny datasets by
  :func:`object_splits`; or from an ``orgdata qc`` index (``index=``, read with
  :class:`orgdata.dataset.splits.ViewIndex`): ``keep & split == <split>``.
- Works with any sampler over ``range(len(ds))`` (``DistributedSampler`` included). An item may
  also be a pair ``(index, aug_seed)``: the augmentation is then drawn from ``aug_seed``, which
  makes training reproducible whatever the worker count (used by :class:`StepBatchSampler`).
"""
from __future__ import annotations

import math
import os
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from ..dataset import format as fmt
from ..dataset.remote import is_remote, list_shards, open_location
from ..dataset.splits import DEFAULT_FRACTIONS, SPLITS, ViewIndex, object_splits
from . import malloc
from .augment import AugmentConfig, View, augment, center_square, to_planes
from .backgrounds import composite_view
from .config import SAMPLERS
from .targets import encode_targets

__all__ = ["ShardDataset", "StepBatchSampler", "SAMPLERS", "object_splits", "shard_paths",
           "open_parquet", "depth_targets"]

#: the stored columns an item is made from
ROW_COLUMNS = ["object_id", "view", "width", "height", "K", "R", "camera_position", "rgb_png",
               "labels_exr"]


def shard_paths(root) -> list:
    """The shards of a dataset location (:func:`orgdata.dataset.remote.list_shards`: those
    ``manifest.json`` lists, else ``shards/*.parquet``, or ``*.parquet``, or ``root`` itself if
    it is a file), sorted: ``Path`` objects for a local location, URIs for a remote one."""
    found = list_shards(root)
    return found if is_remote(str(root)) else [Path(p) for p in found]


def open_parquet(path, cache=None):
    """A ``pyarrow.parquet.ParquetFile`` on a shard: a local path as it is; a remote URI through
    ``cache`` (a :class:`~orgdata.dataset.remote.ShardCache`: the whole shard, cached on local
    disk) or, when ``cache`` is None, read in place through the remote filesystem."""
    if not is_remote(str(path)):
        return pq.ParquetFile(path)
    if cache is not None:
        return pq.ParquetFile(cache.open(str(path)))
    fs, rp = open_location(str(path))
    return pq.ParquetFile(fs.open_input_file(rp))


@dataclass(frozen=True)
class _Index:
    file: np.ndarray   # file number per item
    group: np.ndarray  # row group within the file
    row: np.ndarray    # row within the row group
    object_id: np.ndarray
    view: np.ndarray


def _file_index(p) -> tuple[list[int], list, list]:
    """Rows per row group, object ids and views of one shard (footer + two small columns)."""
    try:
        pf = open_parquet(p)  # remote shards are read in place: no payload is fetched
    except Exception as e:  # noqa: BLE001 - name the file
        raise ValueError(f"{p}: not a readable Parquet file ({e})") from None
    missing = set(ROW_COLUMNS) - set(pf.schema_arrow.names)
    if missing:
        raise ValueError(f"{p}: missing columns {sorted(missing)}")
    t = pf.read(columns=["object_id", "view"])
    sizes = [pf.metadata.row_group(gi).num_rows for gi in range(pf.metadata.num_row_groups)]
    return sizes, t.column(0).to_pylist(), t.column(1).to_pylist()


def _read_index(paths) -> _Index:
    if any(is_remote(str(p)) for p in paths):
        # object storage answers each request in milliseconds: overlap them (order kept)
        with ThreadPoolExecutor(16) as ex:
            per_file = list(ex.map(_file_index, paths))
    else:
        per_file = [_file_index(p) for p in paths]
    f_, g_, r_, o_, v_ = [], [], [], [], []
    for fi, (sizes, oids, views) in enumerate(per_file):
        for gi, n in enumerate(sizes):
            f_ += [fi] * n
            g_ += [gi] * n
            r_ += list(range(n))
        o_ += oids
        v_ += views
    a = lambda x: np.asarray(x, np.int64)  # noqa: E731
    return _Index(a(f_), a(g_), a(r_), np.asarray(o_, dtype=object), a(v_))


def _select(ix: _Index, keep: np.ndarray) -> _Index:
    return _Index(ix.file[keep], ix.group[keep], ix.row[keep], ix.object_id[keep], ix.view[keep])


def depth_targets(depth: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Target ``(1, H, W)`` float32 (camera z-depth, 0 where undefined) and validity ``(1, H, W)``
    (object pixels with a finite positive depth) of the ``depth`` objective."""
    d = np.asarray(depth, np.float32)
    valid = (np.asarray(mask) > 0.5) & np.isfinite(d) & (d > 0)
    return np.where(valid, d, 0.0).astype(np.float32)[None], valid[None]


class ShardDataset(torch.utils.data.Dataset):
    """Views of a shard set as training samples.

    ``split``: ``"train"``, ``"val"``, ``"test"`` or ``"all"``; ``index``: an ``orgdata qc``
    index (path or :class:`~orgdata.dataset.splits.ViewIndex`) that decides which views are kept
    and their split (else every view, split by :func:`object_splits` with ``split_seed``);
    ``size``: square network input side; ``augment``: random flip/crop/jitter (else a centred
    square crop resized to ``size``); ``targets``: ``"org"`` (5 channels) or ``"depth"``.
    ``root`` may be an ``s3://`` URI (:mod:`orgdata.dataset.remote`); ``shard_cache`` then keeps
    whole shards on local disk (else row groups are read in place).

    Each item is a dict of tensors: ``image`` (3, S, S) float32 = RGB × alpha (premultiplied,
    i.e. over black) in [0, 1]; ``target`` and ``valid`` (5 or 1, S, S) (see
    :mod:`orgdata.model.targets`, :func:`depth_targets`); ``mask`` (1, S, S); ``K`` (3, 3) of the
    transformed camera; ``index`` (the item number).
    """

    def __init__(self, root, split: str = "all", size: int = 512, augment: bool = False,
                 aug: AugmentConfig = AugmentConfig(), recompute_fields: bool = True, seed: int = 0,
                 index=None, split_seed: int = 0, split_fractions=DEFAULT_FRACTIONS,
                 targets: str = "org", cache_groups: int = 4, backgrounds=None, shard_cache=None):
        if split not in SPLITS + ("all",):
            raise ValueError(f"split must be train, val, test or all, got {split!r}")
        if targets not in ("org", "depth"):
            raise ValueError(f"targets must be org or depth, got {targets!r}")
        self.root = root
        self.paths = shard_paths(root)
        #: a :class:`~orgdata.dataset.remote.ShardCache` for remote shards (None: read in place)
        self.shard_cache = shard_cache
        full = _read_index(self.paths)
        self.split = split
        self.view_index = index if isinstance(index, ViewIndex) or index is None else ViewIndex(index)
        if self.view_index is not None:
            keep = np.array([self.view_index.selects(o, v, split) for o, v in
                             zip(full.object_id, full.view)], dtype=bool)
            if len(full.file) and not keep.any() and split in ("train", "all"):
                n_known = sum((o, v) in self.view_index for o, v in zip(full.object_id, full.view))
                raise ValueError(f"{self.view_index.path}: selects no {split} view of {root} "
                                 f"({n_known} of its {len(full.file)} views are in the index; "
                                 f"index counts {self.view_index.counts()})")
            self.splits = None
        else:
            self.splits = object_splits(full.object_id.tolist(), split_seed, split_fractions)
            keep = (np.ones(len(full.file), bool) if split == "all" else
                    np.array([self.splits[o] == split for o in full.object_id], dtype=bool))
        self.index = _select(full, keep)
        self.size, self.augment, self.aug = int(size), bool(augment), aug
        self.recompute_fields, self.seed, self.targets = recompute_fields, int(seed), targets
        self.cache_groups = max(1, int(cache_groups))
        #: A :class:`~orgdata.model.backgrounds.BackgroundConfig` (None: objects over black).
        self.backgrounds = backgrounds
        self._pid = None
        self._files: dict = {}
        self._cache: OrderedDict = OrderedDict()
        self.groups_read = 0  # row groups decoded by this process (the cache's misses)

    def __len__(self) -> int:
        return len(self.index.file)

    @property
    def object_ids(self) -> list[str]:
        return sorted(set(self.index.object_id.tolist()))

    def keys(self) -> list[tuple[str, int]]:
        """``(object_id, view)`` of every item, in item order."""
        return [(o, int(v)) for o, v in zip(self.index.object_id, self.index.view)]

    # lazy per-process file handles ----------------------------------------------------------
    def _group(self, fi: int, gi: int):
        if self._pid != os.getpid():  # new process (forked worker): drop inherited handles
            self._pid, self._files, self._cache, self.groups_read = os.getpid(), {}, OrderedDict(), 0
        key = (fi, gi)
        rows = self._cache.get(key)
        if rows is None:
            pf = self._files.get(fi)
            if pf is None:
                pf = self._files[fi] = open_parquet(self.paths[fi], self.shard_cache)
            rows = pf.read_row_group(gi, columns=ROW_COLUMNS).to_pylist()
            self.groups_read += 1
            self._cache[key] = rows
            while len(self._cache) > self.cache_groups:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return rows

    def record(self, i: int) -> dict:
        """The raw row (dict of the stored columns) of item ``i``."""
        return self._group(int(self.index.file[i]), int(self.index.group[i]))[int(self.index.row[i])]

    def view(self, i: int, stored_fields: bool = True) -> View:
        """Decoded :class:`View` of item ``i`` (no augmentation); ``stored_fields``: keep the
        stored latitude/up maps. ``depth`` is the front camera z-depth."""
        return self._decode(i, stored_fields)[0]

    def where(self, i: int) -> str:
        """Shard and row group of item ``i`` (for error messages)."""
        return f"{self.paths[int(self.index.file[i])]} row group {int(self.index.group[i])}"

    def _decode(self, i: int, stored_fields: bool) -> tuple[View, dict]:
        """:meth:`view` and the decoded label channels it came from (the loader takes
        ``shadow_alpha`` from them: one EXR decode per item)."""
        return self.decode_record(self.record(i), self.where(i), stored_fields)

    def decode_record(self, rec: dict, where: str, stored_fields: bool) -> tuple[View, dict]:
        """The :class:`View` of a raw row and its decoded label channels; ``where`` names the
        row's place in errors."""
        # only the maps this item is made from: a format-5 row derives each asked one on read
        want = ["ph_front", "ph_back", "mask"]
        if stored_fields:
            want += ["latitude", "up_x", "up_y"]
        if self.targets == "depth":
            want.append("depth_front")
        if self.backgrounds is not None:
            want.append("shadow_alpha")
        try:
            rgba = fmt.decode_png(fmt.rgb_png_of(rec))
            lab = fmt.labels_of(rec, want)
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{where}: cannot decode view {rec['object_id']}/{rec['view']}: {e}") from None
        cam = fmt.camera_of(rec)
        if rgba.shape[:2] != (cam.height, cam.width):
            raise ValueError(f"{where}: image {rgba.shape[:2]} does not match camera {cam.height}x{cam.width}")
        f32 = lambda k: np.asarray(lab[k], np.float32)  # noqa: E731
        depth = None
        if self.targets == "depth":
            if "depth_front" not in lab:
                raise ValueError(f"{where}: view {rec['object_id']}/{rec['view']} has no depth_front "
                                 "channel (needed by the depth objective)")
            depth = f32("depth_front")
        fields = (f32("latitude"), f32("up_x"), f32("up_y")) if stored_fields else (None, None, None)
        return View(rgba, f32("ph_front"), f32("ph_back"), lab["mask"] > 0.5, cam, *fields, depth=depth), lab

    def __getitem__(self, key):
        if isinstance(key, (tuple, list)):
            i, aug_seed = int(key[0]), int(key[1])
        else:
            i = int(key)
            aug_seed = None
        return self.item(self.record(i), i, aug_seed)

    def item(self, rec: dict, i: int, aug_seed: int | None = None) -> dict:
        """The training item (see the class docstring) of item ``i`` from its raw row ``rec``;
        ``aug_seed`` seeds the augmentation and background draws (None: fresh randomness).
        The streaming loader (:mod:`orgdata.model.stream`) calls this with the rows it read."""
        malloc.tune()  # once per process: recycle the item's large arrays (model/malloc.py)
        v, lab = self.decode_record(rec, self.where(i), stored_fields=not self.recompute_fields)
        if self.backgrounds is not None:  # before the geometric augmentations: they crop it too

            bg_rng = np.random.default_rng([self.seed, aug_seed if aug_seed is not None else i, 1]) \
                if aug_seed is not None or not self.augment else np.random.default_rng()
            v = composite_view(v, lab.get("shadow_alpha"), bg_rng, self.backgrounds)
        if self.augment:
            if aug_seed is None:  # plain samplers: fresh randomness per worker and call
                rng = np.random.default_rng()
            else:
                rng = np.random.default_rng([self.seed, aug_seed])
            v, planes = augment(v, self.size, rng, self.aug)
        else:
            v = center_square(v, self.size)
            planes = to_planes(v.rgba)
        if self.targets == "depth":
            t, valid = depth_targets(v.depth, v.mask)
        else:
            lat, ux, uy = v.fields(self.recompute_fields, dtype=np.float32)
            t, valid = encode_targets(v.ph_front_px, v.ph_back_px, lat, ux, uy, v.mask, v.camera.height,
                                      unit_up=self.recompute_fields)
        return {
            "image": torch.from_numpy(planes[:3] * planes[3:4]),
            "target": torch.from_numpy(t),
            "valid": torch.from_numpy(valid),
            "mask": torch.from_numpy(np.ascontiguousarray(v.mask[None], dtype=np.float32)),
            "K": torch.from_numpy(v.camera.K.astype(np.float32)),
            "index": torch.tensor(i),
        }


class StepBatchSampler(torch.utils.data.Sampler):
    """Global batches as a pure function of ``(seed, step)``: yields, for this rank, lists of
    ``(index, aug_seed)`` for steps ``start_step .. steps-1``. Resuming at step N therefore
    replays exactly the batches an uninterrupted run would have seen, with any process count.

    ``batch_size`` is the **global** batch; with ``world_size > 1`` rank ``r`` takes slots
    ``[r b, (r+1) b)`` of every batch (``b = batch_size / world_size``, which must be whole).

    The item stream: epoch ``e`` is a permutation drawn from ``(seed, e)``; for ``grouped`` and
    ``window`` it shuffles the row groups and the rows inside each group (row-group locality),
    for ``shuffle`` it is a plain permutation of all items. ``grouped`` cuts batches straight
    from that stream (a batch holds the views of the few objects of one row group).
    ``window`` reads the stream in windows of ``m`` batches (``m = max(window_batches, most
    views of one object)``), lays each window's views out object after object (objects in stream
    order, their views shuffled), cuts that list into ``batch_size`` chunks of ``m`` and makes
    batch ``j`` of the window from the ``π(j)``-th view of every chunk (``π`` a random
    permutation). Views of one object are adjacent in the list, so no two of them share a batch
    as long as an object has at most ``m`` views in the window: every batch holds
    ``batch_size`` distinct objects, away from epoch ends. A window spans ``m · batch_size``
    consecutive stream rows (a few row groups; each rank touches about ``1/world_size`` of
    them), so a dataset cache of :attr:`cache_groups` groups decodes every group once per
    window and process. Every item is used once per epoch, up to the window that straddles an
    epoch's end.
    """

    def __init__(self, dataset, batch_size: int, steps: int, seed: int = 0, start_step: int = 0,
                 rank: int = 0, world_size: int = 1, mode: str = "window", window_batches: int = 8):
        idx = getattr(dataset, "index", dataset)
        self.n = len(idx.file)
        if self.n == 0:
            raise ValueError("StepBatchSampler: the dataset is empty")
        if mode not in SAMPLERS:
            raise ValueError(f"sampler must be one of {', '.join(SAMPLERS)}, got {mode!r}")
        self.bs, self.steps, self.seed = int(batch_size), int(steps), int(seed)
        self.start, self.rank, self.world = int(start_step), int(rank), int(world_size)
        if self.bs < 1 or self.bs % self.world:
            raise ValueError(f"the global batch size {self.bs} must be a positive multiple of the "
                             f"process count {self.world}")
        self.local = self.bs // self.world
        self.mode = mode
        key = np.asarray(idx.file) * 1_000_000 + np.asarray(idx.group)
        _, inv = np.unique(key, return_inverse=True)
        self.groups = [np.flatnonzero(inv == g) for g in range(inv.max() + 1)]
        _, self._obj, counts = np.unique(np.asarray(idx.object_id, dtype=str), return_inverse=True,
                                         return_counts=True)
        self.window_batches = max(int(window_batches), int(counts.max())) if mode == "window" else 1
        rows_per_group = self.n / len(self.groups)
        if mode == "window":
            share = self.window_batches * self.local  # rows one rank reads per window
            self.cache_groups = int(math.ceil(share / rows_per_group)) + 2
        else:
            self.cache_groups = 1 if mode == "shuffle" else 2
        self._perm_cache: dict[int, np.ndarray] = {}
        self._win: tuple[int, np.ndarray] | None = None

    def _perm(self, epoch: int) -> np.ndarray:
        p = self._perm_cache.get(epoch)
        if p is None:
            rng = np.random.default_rng([self.seed, epoch, 7])
            if self.mode == "shuffle":
                p = rng.permutation(self.n)
            else:
                p = np.concatenate([rng.permutation(self.groups[g]) for g in rng.permutation(len(self.groups))])
            if len(self._perm_cache) >= 2:
                self._perm_cache.pop(min(self._perm_cache))
            self._perm_cache[epoch] = p
        return p

    def _stream(self, pos: np.ndarray) -> np.ndarray:
        out = np.empty(len(pos), np.int64)
        ep = pos // self.n
        for e in np.unique(ep):
            sel = ep == e
            out[sel] = self._perm(int(e))[pos[sel] % self.n]
        return out

    def _window(self, w: int) -> np.ndarray:
        """The items of window ``w`` in batch order (``m`` batches of ``batch_size``)."""
        if self._win is not None and self._win[0] == w:
            return self._win[1]
        m, B = self.window_batches, self.bs
        items = self._stream(np.arange(w * m * B, (w + 1) * m * B))
        rng = np.random.default_rng([self.seed, w, 13])
        codes = self._obj[items]
        _, first = np.unique(codes, return_index=True)  # where each object first appears
        first_of = dict(zip(codes[np.sort(first)], np.arange(len(first))))
        shuffled = items[rng.permutation(len(items))]
        order = np.argsort([first_of[c] for c in self._obj[shuffled]], kind="stable")
        chunks = shuffled[order].reshape(B, m)
        out = chunks[:, rng.permutation(m)].T.reshape(-1)
        self._win = (w, out)
        return out

    def batch(self, step: int) -> list[tuple[int, int]]:
        lo, hi = self.rank * self.local, (self.rank + 1) * self.local
        aug = [step * self.bs + k for k in range(lo, hi)]
        if self.mode == "window":
            m = self.window_batches
            b = self._window(step // m)[(step % m) * self.bs:(step % m + 1) * self.bs]
            items = b[lo:hi]
        else:
            items = self._stream(np.asarray(aug, np.int64))
        return [(int(i), int(a)) for i, a in zip(items, aug)]

    def __iter__(self):
        for s in range(self.start, self.steps):
            yield self.batch(s)

    def __len__(self) -> int:
        return max(0, self.steps - self.start)
