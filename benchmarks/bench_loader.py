"""Loader throughput: decode + augment + target encoding of 512² views on one core.

    .venv/bin/python benchmarks/bench_loader.py [--views 48] [--size 512]

Rows: decode only (PNG + EXR), the validation path (centre square, fields recomputed), the
training path (flip/crop/resize/jitter), each in views/s of one process with one torch thread.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from orgdata.dataset import format as fmt
from orgdata.model._testdata import write_shards
from orgdata.model.data import ShardDataset


def rate(fn, n):
    t = time.perf_counter()
    for i in range(n):
        fn(i)
    return n / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=48)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="bench_loader_"))
    write_shards(work, [f"o{i}" for i in range(a.views // 4)], views=4, size=a.size)
    ds_val = ShardDataset(work, "all", a.size, augment=False)
    ds_aug = ShardDataset(work, "all", a.size, augment=True)
    n = len(ds_val) * a.repeat
    m = len(ds_val)

    def decode(i):
        rec = ds_val.record(i % m)
        fmt.decode_png(rec["rgb_png"])
        fmt.decode_labels(rec["labels_exr"])

    res = [("decode only (PNG + EXR)", rate(decode, n)),
           ("validation item (decode, fields, targets)", rate(lambda i: ds_val[i % m], n)),
           ("training item (decode, flip/crop/resize/jitter, fields, targets)",
            rate(lambda i: ds_aug[(i % m, i)], n))]
    rec = ds_val.record(0)
    print(f"{m} views at {a.size}², row groups of 16, sequential order; PNG {len(rec['rgb_png']) / 1e3:.0f} kB, "
          f"EXR {len(rec['labels_exr']) / 1e3:.0f} kB per view; 1 process, 1 torch thread\n")
    print("| path | views/s | ms/view | goal ≥ 50 views/s |")
    print("|---|---|---|---|")
    for name, r in res:
        print(f"| {name} | {r:.1f} | {1e3 / r:.1f} | {'yes' if r >= 50 else 'no'} |")


if __name__ == "__main__":
    main()
