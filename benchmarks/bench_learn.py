"""Proof that the ORG network learns: train ``tiny`` on the CPU on procedural views and compare
its held-out per-channel MSE (objects never seen in training) with predicting the training mean.

    .venv/bin/python benchmarks/bench_learn.py [--minutes 10] [--objects 120] [--views 2]

Prints a markdown table. Camera ranges: the ``--spec`` render spec (default ``test``); views traced at 128²
(``--render-size``), the network runs at ``--size`` (default 128).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from orgdata.model._testdata import write_shards
from orgdata.model.data import ShardDataset
from orgdata.model.targets import CHANNELS
from orgdata.model.train import TrainConfig, evaluate, load_checkpoint, train


def channel_stats(ds):
    """Per-channel mean of the valid targets and the MSE of predicting a given constant."""
    s = np.zeros(5)
    n = np.zeros(5)
    items = [ds[i] for i in range(len(ds))]
    for it in items:
        t, v = it["target"].double().numpy(), it["valid"].numpy()
        s += (t * v).sum(axis=(1, 2))
        n += v.sum(axis=(1, 2))
    return s / n, items


def const_mse(items, mean):
    se = np.zeros(5)
    n = np.zeros(5)
    for it in items:
        t, v = it["target"].double().numpy(), it["valid"].numpy()
        se += (((t - mean[:, None, None]) ** 2) * v).sum(axis=(1, 2))
        n += v.sum(axis=(1, 2))
    return se / n


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--objects", type=int, default=120)
    ap.add_argument("--heldout", type=int, default=24)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--render-size", type=int, default=128, help="traced image side")
    ap.add_argument("--size", type=int, default=128, help="network input side (training and held-out)")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--work", default=None, help="work directory (default: a temp dir)")
    ap.add_argument("--spec", default="test",
                    help="render spec whose camera ranges the views use (test: roll ±10°; paper: ±20°)")
    a = ap.parse_args()
    work = Path(a.work or tempfile.mkdtemp(prefix="bench_learn_"))
    t0 = time.perf_counter()
    train_ids = [f"train-{i:04d}" for i in range(a.objects)]
    held_ids = [f"heldout-{i:04d}" for i in range(a.heldout)]
    if not (work / "train" / "shards").exists():
        write_shards(work / "train", train_ids, views=a.views, spec=a.spec, size=a.render_size)
        write_shards(work / "heldout", held_ids, views=a.views, spec=a.spec, size=a.render_size)
    t_data = time.perf_counter() - t0

    tr_ds = ShardDataset(work / "train", "all", a.size)
    ho_ds = ShardDataset(work / "heldout", "all", a.size)
    mean, _ = channel_stats(tr_ds)
    _, ho_items = channel_stats(ho_ds)
    base = const_mse(ho_items, mean)

    # Calibrate the step count to the time budget so the LR schedule's decays happen.
    probe = TrainConfig(model="tiny", steps=5, batch_size=a.batch_size, size=a.size, workers=0,
                        val_fraction=0.0, ckpt_every=10**9, log_every=5, val_every=10**9)
    import shutil

    shutil.rmtree(work / "probe", ignore_errors=True)
    last = train(work / "train", probe, work / "probe", progress=False)
    s_step = last["s_per_step"]
    steps = max(20, int(a.minutes * 60 / s_step))
    cfg = TrainConfig(model="tiny", steps=steps, batch_size=a.batch_size, size=a.size, lr=a.lr,
                      workers=a.workers, val_fraction=0.0, val_every=10**9, ckpt_every=200,
                      log_every=20, seed=0)
    run = work / f"run-{int(time.time())}"
    t1 = time.perf_counter()
    train(work / "train", cfg, run, progress=sys.stderr.isatty(), time_limit_s=a.minutes * 60)
    t_train = time.perf_counter() - t1
    net, _, done = load_checkpoint(run)
    loader = torch.utils.data.DataLoader(ho_ds, batch_size=8, num_workers=0)
    ho = evaluate(net, loader, torch.device("cpu"), max_batches=10**9)
    model = np.array([ho[f"val/{c}"] for c in CHANNELS])
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    spp = [r["s_per_step"] for r in log if "s_per_step" in r]

    print(f"train views {len(tr_ds)} ({a.objects} objects), held-out views {len(ho_ds)} "
          f"({a.heldout} other objects), traced at {a.render_size}², network at {a.size}², "
          f"data build {t_data:.0f} s")
    print(f"tiny: {done}/{steps} steps, batch {a.batch_size}, lr {a.lr}, {t_train / 60:.1f} min, "
          f"median {np.median(spp):.2f} s/step (torch threads {torch.get_num_threads()})\n")
    print("| channel | held-out MSE (model) | MSE of training mean | ratio | goal ≤ 0.5 |")
    print("|---|---|---|---|---|")
    for c, m, b in zip(CHANNELS, model, base):
        print(f"| {c} | {m:.5f} | {b:.5f} | {m / b:.3f} | {'yes' if m / b <= 0.5 else 'no'} |")
    # The paper's Table-4 metrics on the held-out views (predict → orgdata eval).
    try:
        from orgdata.model.predict import predict_dataset
        from orgdata.tools.evaluate import evaluate_datasets, format_table
    except ImportError:
        pass
    else:
        predict_dataset(net, a.size, work / "heldout", run / "pred-heldout", progress=False)
        print("\n" + format_table(evaluate_datasets(run / "pred-heldout", work / "heldout")))
    print(f"\nwork dir: {work}, run {run}")


if __name__ == "__main__":
    main()
