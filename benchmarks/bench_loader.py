"""Loader throughput and batch mixing: the three samplers side by side, one core.

    .venv/bin/python benchmarks/bench_loader.py [--objects 72] [--views 6] [--size 512] [--repeat 3]

Writes docs/benchmarks/loader.json (``benchmarks/_report.py``).
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import Report  # noqa: E402

from orgdata.dataset import format as fmt  # noqa: E402
from orgdata.model._testdata import write_shards  # noqa: E402
from orgdata.model.data import SAMPLERS, ShardDataset, StepBatchSampler, _Index  # noqa: E402

DESCRIPTION = """\
Procedural objects (`orgdata/model/_testdata.py`) traced at the paper's 512², written the way the
renderer writes them: an object's views adjacent, row groups of 32 rows (`render_specs/paper.toml`
`row_group_rows`). For each sampler of `orgdata.model.data.StepBatchSampler` (`window`, the new
default; `grouped`, the former default: batches cut from one row group at a time; `shuffle`: a plain
permutation) a fresh `ShardDataset` with the row-group cache size the sampler asks for reads whole
epochs of training items (decode PNG + EXR, flip/crop/resize/jitter, closed-form fields, target
encoding) in the sampler's order, batch 8, in one process with one torch thread. Rates are views
per CPU second of that process (`time.process_time`: on a machine shared with other jobs this is
what one dedicated core would do; wall-clock rates are listed too). Samplers are interleaved over
the repeats (ABC ABC) and the median is kept. The dataset has several times more row groups than
the window sampler's cache, so the cache cannot hold it whole. "Distinct objects" counts the objects in each batch of 8, on this dataset and
on a paper-sized index (no payload: the sampler alone) of 6-view objects in 32-row groups.
"""


def distinct_objects(sampler: StepBatchSampler, object_id, steps: int) -> float:
    return float(np.mean([len({object_id[i] for i, _ in sampler.batch(s)}) for s in range(steps)]))


def paper_index(objects: int, views: int, group_rows: int) -> _Index:
    pos = np.arange(objects * views)
    return _Index(file=pos // (group_rows * 64), group=(pos // group_rows) % 64, row=pos % group_rows,
                  object_id=np.array([f"o{i // views}" for i in pos], dtype=object), view=pos % views)


def read_epochs(root, size: int, mode: str, epochs: int, batch: int) -> tuple[float, float, int, int]:
    """(views per CPU s, views per wall s, items, row groups decoded) reading ``epochs`` epochs in
    the sampler's order."""
    probe = ShardDataset(root, "all", size)
    steps = epochs * len(probe) // batch
    s = StepBatchSampler(probe, batch, steps, seed=1, mode=mode)
    ds = ShardDataset(root, "all", size, augment=True, cache_groups=s.cache_groups)
    t, c = time.perf_counter(), time.process_time()
    n = 0
    for b in s:
        for key in b:
            ds[key]
            n += 1
    return n / (time.process_time() - c), n / (time.perf_counter() - t), n, ds.groups_read


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=72)
    ap.add_argument("--views", type=int, default=6, help="views per object (paper: 6)")
    ap.add_argument("--row-group", type=int, default=32, help="rows per Parquet row group (paper: 32)")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--epochs", type=int, default=1, help="epochs read per sampler and repeat")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--batch", type=int, default=8)
    a = ap.parse_args()
    torch.set_num_threads(1)
    rep = Report("loader", f"Loader: throughput and batch mixing of the samplers ({a.size}², one core)",
                 description=DESCRIPTION)
    work = Path(tempfile.mkdtemp(prefix="bench_loader_"))
    t0 = time.perf_counter()
    write_shards(work, [f"o{i:03d}" for i in range(a.objects)], views=a.views, size=a.size,
                 spec="paper", views_per_shard=10**6, row_group_size=a.row_group)
    t_data = time.perf_counter() - t0
    ds_val = ShardDataset(work, "all", a.size, augment=False)
    m = len(ds_val)

    def decode(i):
        rec = ds_val.record(i % m)
        fmt.decode_png(fmt.rgb_png_of(rec))
        fmt.labels_of(rec)

    def rate(fn, n):  # views per CPU second of this process
        c = time.process_time()
        for i in range(n):
            fn(i)
        return n / (time.process_time() - c)

    r_decode = rate(decode, 2 * m)
    r_val = rate(lambda i: ds_val[i % m], 2 * m)

    warm = ShardDataset(work, "all", a.size, augment=True)
    for i in range(min(m, 8)):  # first-call costs (imports, allocations) out of the timed runs
        warm[(i, i)]
    runs = {k: [] for k in SAMPLERS}
    for _ in range(a.repeat):
        for mode in SAMPLERS:
            runs[mode].append(read_epochs(work, a.size, mode, a.epochs, a.batch))
    rate_of = {k: statistics.median(r[0] for r in v) for k, v in runs.items()}
    wall_of = {k: statistics.median(r[1] for r in v) for k, v in runs.items()}
    groups_of = {k: v[0][3] for k, v in runs.items()}
    items = runs["window"][0][2]
    n_groups = len({(int(f), int(g)) for f, g in zip(ds_val.index.file, ds_val.index.group)})

    steps = 2000
    big = paper_index(2000, a.views, a.row_group)
    here = {k: distinct_objects(StepBatchSampler(ds_val, a.batch, steps, seed=1, mode=k),
                                ds_val.index.object_id, steps) for k in SAMPLERS}
    paper = {k: distinct_objects(StepBatchSampler(big, a.batch, steps, seed=1, mode=k), big.object_id, steps)
             for k in SAMPLERS}
    ratio = rate_of["window"] / rate_of["grouped"]

    rec = ds_val.record(0)
    rep.text(f"{m} views ({a.objects} objects × {a.views}) at {a.size}², {n_groups} row groups of ≤ {a.row_group} "
             f"rows; PNG {len(fmt.rgb_png_of(rec)) / 1e3:.0f} kB and EXR {len(rec['labels_exr']) / 1e3:.0f} kB per "
             f"view; data written in {t_data:.0f} s; {a.epochs} epochs ({items} items) per sampler and repeat, "
             f"{a.repeat} repeats; torch threads {torch.get_num_threads()}.")
    rep.table("Samplers side by side (training items, batch 8)",
              ["sampler", "views per CPU s (median)", "CPU ms/view", "views per wall s", "row groups decoded per epoch",
               "distinct objects per batch (this set)", "distinct objects per batch (paper-sized index)",
               "cache (row groups)"],
              [[k, rate_of[k], 1e3 / rate_of[k], wall_of[k], groups_of[k] / a.epochs, here[k], paper[k],
                StepBatchSampler(ds_val, a.batch, 1, mode=k).cache_groups] for k in SAMPLERS],
              note=f"Paper-sized index: 2000 objects × {a.views} views, {a.row_group}-row groups, {steps} steps. "
                   f"Every repeat (views per CPU s): " + "; ".join(
                       f"{k} " + ", ".join(f"{r[0]:.1f}" for r in v) for k, v in runs.items()))
    rep.table("Item paths (one process, one torch thread, sequential order)",
              ["path", "views per CPU s", "CPU ms/view"],
              [["decode only (PNG + EXR)", r_decode, 1e3 / r_decode],
               ["validation item (decode, centre square, fields, targets)", r_val, 1e3 / r_val],
               ["training item, window sampler (decode, flip/crop/resize/jitter, fields, targets)",
                rate_of["window"], 1e3 / rate_of["window"]]])
    # the label layouts side by side: the same objects and views, format 4 (every map stored)
    # against format 5 (depths, mask; pixel heights derived on read), interleaved repeats
    full = Path(tempfile.mkdtemp(prefix="bench_loader_full_"))
    write_shards(full, [f"o{i:03d}" for i in range(a.objects)], views=a.views, size=a.size, spec="paper",
                 views_per_shard=10**6, row_group_size=a.row_group, full_labels=True)
    dirs = {"format 4 (full layout)": full, "format 5": work}
    lay: dict[str, dict[str, list]] = {k: {"decode": [], "item": [], "exr": []} for k in dirs}
    for _ in range(a.repeat):
        for k, d in dirs.items():
            dv = ShardDataset(d, "all", a.size, augment=False)
            want = ["ph_front", "ph_back", "mask"]  # what a training item reads (ShardDataset)
            lay[k]["decode"].append(rate(lambda i: (fmt.decode_png(fmt.rgb_png_of(dv.record(i % m))),
                                                    fmt.labels_of(dv.record(i % m), want)), 2 * m))
            lay[k]["item"].append(read_epochs(d, a.size, "window", a.epochs, a.batch)[0])
            lay[k]["exr"] = [len(dv.record(i)["labels_exr"]) for i in range(m)]
    med = {k: {q: statistics.median(v[q]) for q in ("decode", "item")} for k, v in lay.items()}
    f4, f5 = med["format 4 (full layout)"], med["format 5"]
    rep.table("Label layouts side by side (same objects and views; one process, one torch thread)",
              ["layout", "EXR kB / view", "decode per view: PNG + labels the item reads (views per CPU s)",
               "CPU ms/view", "training item, window sampler (views per CPU s)", "CPU ms/item"],
              [[k, float(np.mean(lay[k]["exr"])) / 1e3, med[k]["decode"], 1e3 / med[k]["decode"],
                med[k]["item"], 1e3 / med[k]["item"]] for k in dirs],
              note="Format 5 derives ph_front/ph_back from the depths on read (float32, "
                   "`orgdata.geometry.tracer.heights_from_depth`); the items' latitude/up come from the "
                   "camera after augmentation in both. Every repeat (decode; item): " + "; ".join(
                       f"{k}: " + ", ".join(f"{x:.1f}" for x in v["decode"]) + "; "
                       + ", ".join(f"{x:.1f}" for x in v["item"]) for k, v in lay.items()))
    rep.summary(f"format 5 decode + derive per view vs format 4 decode ({a.size}²)", "≥ 1.00×",
                f"{f5['decode'] / f4['decode']:.2f}× ({f5['decode']:.0f} vs {f4['decode']:.0f} views per CPU s)",
                met=f5["decode"] >= f4["decode"])
    rep.summary(f"training items per CPU s at {a.size}², format 5", "≥ 50",
                f"{f5['item']:.1f} (format 4: {f4['item']:.1f})", met=f5["item"] >= 50)
    shutil.rmtree(full, ignore_errors=True)
    rep.summary("window sampler: distinct objects per batch of 8 (paper-sized index)", "≥ 7",
                f"{paper['window']:.2f} (grouped {paper['grouped']:.2f}, shuffle {paper['shuffle']:.2f})",
                met=paper["window"] >= 7)
    rep.summary("window sampler throughput vs the former grouped sampler", "≥ 0.90×",
                f"{ratio:.2f}× ({rate_of['window']:.1f} vs {rate_of['grouped']:.1f} views per CPU s; "
                f"shuffle {rate_of['shuffle']:.1f})", met=ratio >= 0.9)
    rep.summary(f"loader decode + augment at {a.size}², one core", "≥ 50 views/s (per CPU s)",
                f"{r_decode:.0f} decode-only, {r_val:.0f} validation item, {rate_of['window']:.0f} training item",
                met=min(r_val, rate_of["window"]) >= 50)
    rep.text(f"The window sampler puts {paper['window']:.2f} distinct objects in a batch of 8 on the paper-sized "
             f"index ({here['window']:.2f} on this {a.objects}-object set), against {paper['grouped']:.2f} for the "
             f"former grouped sampler and {paper['shuffle']:.2f} for a plain shuffle, and reads "
             f"{ratio:.2f}× the grouped sampler's views per CPU second ({rate_of['window']:.1f} vs "
             f"{rate_of['grouped']:.1f}); it decodes {groups_of['window'] / a.epochs:.1f} row groups per epoch "
             f"({groups_of['grouped'] / a.epochs:.1f} grouped), where the plain shuffle decodes "
             f"{groups_of['shuffle'] / a.epochs:.0f} (a whole {a.row_group}-row group for nearly every item) and "
             f"reaches {rate_of['shuffle'] / rate_of['grouped']:.2f}× the grouped rate.")
    rep.write()


if __name__ == "__main__":
    main()
