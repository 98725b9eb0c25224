"""Proof that the ORG network learns: train ``tiny`` on the CPU on procedural views and compare its
held-out errors (objects never seen in training) with predicting the training mean.

    .venv/bin/python benchmarks/bench_learn.py [--steps 4000] [--objects 400] [--views 3] [--size 64]

Writes docs/benchmarks/learn.json (``benchmarks/_report.py``).
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import Report  # noqa: E402

from orgdata.model._testdata import write_shards  # noqa: E402
from orgdata.model.data import ShardDataset  # noqa: E402
from orgdata.model.targets import CHANNELS  # noqa: E402
from orgdata.model.augment import AugmentConfig  # noqa: E402
from orgdata.model.train import TrainConfig, load_checkpoint, train  # noqa: E402

DESCRIPTION = """\
One procedural dataset (`orgdata/model/_testdata.py`: composite objects of 1–3 stacked boxes,
cylinders, spheres and cones, Lambert-shaded from the traced normals, real labels), cameras from a
render spec (default `paper`: its vfov, elevation and roll ranges), traced at `--render-size` and
split 8:1:1 by object hash (`orgdata.dataset.splits.split_of`): the network (`tiny`, PVTv2-b0
widths) trains on the train split with the `orgdata train` loop (AdamW, LR × 0.1 at 50/67/83 % of
the steps, augmentations on, the `window` sampler) for a fixed number of steps, and is scored on
the **test** split: objects it never saw. Baseline: predicting the per-channel mean of the training
targets. Channels are the encoded targets of `orgdata.model.targets` (MSE over each channel's
valid pixels, pooled over views). The up field is scored as an angle: per valid pixel, the angle
between the predicted (cos θ, sin θ) pair and the true up vector, in degrees (both up channels
together; for small roll sin θ_up is nearly constant, so its own MSE ratio measures noise); the
mean predictor's angle is that of the mean (sin, cos) pair. The step count is fixed (not
calibrated to the clock), so the result does not depend on the machine's load; CPU seconds
(all threads, loader workers included) are reported with the wall time.
"""

ROTATE_NOTE = """
Variant: the training augmentations add an in-plane rotation drawn in ±`--rotate-deg`
(`TrainConfig.rotate_deg`, `orgdata.model.augment.rotate`: an exact camera roll); everything else
as above, so the two result files compare the rotation alone.
"""


def targets_of(ds):
    items = [ds[i] for i in range(len(ds))]
    t = np.stack([it["target"].double().numpy() for it in items])
    v = np.stack([it["valid"].numpy() for it in items])
    return t, v


def channel_mean(t, v):
    return (t * v).sum(axis=(0, 2, 3)) / v.sum(axis=(0, 2, 3))


def mse(pred, t, v):
    return (((pred - t) ** 2) * v).sum(axis=(0, 2, 3)) / v.sum(axis=(0, 2, 3))


def up_angle_deg(pred_sin, pred_cos, t, v):
    """Mean angle (degrees) between the predicted up direction and the true one over pixels
    where both up channels are valid."""
    ok = v[:, 3] & v[:, 4]
    d = np.arctan2(pred_sin, pred_cos) - np.arctan2(t[:, 3], t[:, 4])
    d = np.abs((d + np.pi) % (2 * np.pi) - np.pi)
    return float(np.degrees(d[ok]).mean())


@torch.no_grad()
def predict(net, ds, batch=16):
    out = []
    for s in range(0, len(ds), batch):
        x = torch.stack([ds[i]["image"] for i in range(s, min(len(ds), s + batch))])
        out.append(net(x).double().numpy())
    return np.concatenate(out)


def cpu_seconds() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--objects", type=int, default=400)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--render-size", type=int, default=128, help="traced image side")
    ap.add_argument("--size", type=int, default=64, help="network input side (training and held-out)")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--lr", type=float, default=5e-4, help="base learning rate (the paper's 5e-4)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: on a shared machine more threads spin-wait for each other)")
    ap.add_argument("--spec", default="paper", help="render spec whose camera ranges the views use")
    ap.add_argument("--work", default=None, help="work directory (default: a temp dir)")
    ap.add_argument("--rotate-deg", type=float, default=None,
                    help="train with in-plane rotation ±DEG (TrainConfig.rotate_deg); writes the "
                         "variant's own result file, learn_rotate.json")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.rotate_deg is None:
        rep = Report("learn", "The network learns: held-out errors vs the training mean (CPU, tiny)",
                     description=DESCRIPTION)
    else:
        rep = Report("learn_rotate", f"The same with in-plane rotation ±{a.rotate_deg:g}° in training",
                     description=DESCRIPTION + ROTATE_NOTE)
    work = Path(a.work or tempfile.mkdtemp(prefix="bench_learn_"))
    data = work / f"data-{a.spec}-{a.objects}x{a.views}-{a.render_size}"
    t0 = time.perf_counter()
    reused = (data / "shards").exists()
    if not reused:
        write_shards(data, [f"obj-{i:05d}" for i in range(a.objects)], views=a.views, spec=a.spec,
                     size=a.render_size, views_per_shard=256, row_group_size=32)
    t_data = time.perf_counter() - t0

    cfg = TrainConfig(model="tiny", steps=a.steps, batch_size=a.batch_size, size=a.size, lr=a.lr,
                      workers=a.workers, val_every=max(1, a.steps // 4), val_batches=8,
                      ckpt_every=max(1, a.steps // 10), log_every=50, seed=0, device="cpu",
                      **({} if a.rotate_deg is None else {"augment": AugmentConfig(rotate_deg=a.rotate_deg)}))
    run = work / f"run-{int(time.time())}"
    cpu0, t1 = cpu_seconds(), time.perf_counter()
    train(data, cfg, run, progress=sys.stderr.isatty())
    t_train, cpu_train = time.perf_counter() - t1, cpu_seconds() - cpu0
    net, _, done = load_checkpoint(run)

    tr_t, tr_v = targets_of(ShardDataset(data, "train", a.size))
    mean = channel_mean(tr_t, tr_v)
    test = ShardDataset(data, "test", a.size)
    t, v = targets_of(test)
    pred = predict(net, test)
    base = mse(np.broadcast_to(mean[None, :, None, None], t.shape), t, v)
    model = mse(pred, t, v)
    up_model = up_angle_deg(pred[:, 3], pred[:, 4], t, v)
    up_base = up_angle_deg(np.full(t.shape[0:1] + t.shape[2:], mean[3]), np.full(t.shape[0:1] + t.shape[2:], mean[4]), t, v)
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    start = log[0]
    spp = [r["s_per_step"] for r in log if "s_per_step" in r]

    built = "reused from the work directory" if reused else f"in {t_data:.0f} s"
    rep.text(f"{a.objects} objects × {a.views} views (spec `{a.spec}`), traced at {a.render_size}² {built}; "
             f"{start['train_views']} training views, {len(test)} held-out test views of "
             f"{len(test.object_ids)} other objects; network at {a.size}², batch {a.batch_size}, lr {a.lr}, "
             f"{done} steps in {t_train / 60:.1f} min wall, {cpu_train / 60:.1f} min CPU "
             f"({cpu_train:.0f} CPU s; median {np.median(spp):.2f} s/step, {a.threads} torch threads, "
             f"{a.workers} loader worker).")
    rows = []
    for c, mm, bb in zip(CHANNELS, model, base):
        rows.append([c, mm, bb, mm / bb, "yes" if mm / bb <= 0.5 else "no"])
    rows.append(["up angle (°, sin and cos together)", up_model, up_base, up_model / up_base,
                 "yes" if up_model / up_base <= 0.5 else "no"])
    rep.table("Held-out errors: model vs the training mean", ["channel", "model", "training mean", "ratio",
                                                             "≤ 0.5"], rows,
              note="MSE of the encoded targets over valid pixels; the last row is a mean angle in degrees.")
    ratios = {c: mm / bb for c, mm, bb in zip(CHANNELS, model, base)}
    for c in ("ph_front", "ph_back", "latitude"):
        rep.summary(f"tiny net learns {c}: held-out MSE / training-mean MSE", "≤ 0.5",
                    f"{ratios[c]:.3f}", met=ratios[c] <= 0.5)
    rep.summary("tiny net learns the up field: held-out angular error / mean predictor's", "≤ 0.5",
                f"{up_model / up_base:.3f} ({up_model:.2f}° vs {up_base:.2f}°)", met=up_model / up_base <= 0.5)
    rep.summary("bench_learn run cost", "≤ ~15 CPU min", f"{cpu_train / 60:.1f} CPU min, {t_train / 60:.1f} min wall",
                met=cpu_train <= 15 * 60 * 1.1)
    met = [c for c in ("ph_front", "ph_back", "latitude") if ratios[c] <= 0.5]
    rep.text(f"Pixel heights and latitude: {len(met)} of 3 channels at ≤ 0.5× the training-mean MSE "
             f"({', '.join(f'{c} {ratios[c]:.2f}×' for c in ('ph_front', 'ph_back', 'latitude'))}). "
             f"Up field: {up_model:.2f}° mean angular error against {up_base:.2f}° for the mean direction "
             f"({up_model / up_base:.2f}×); per channel up_sin {ratios['up_sin']:.2f}× and up_cos "
             f"{ratios['up_cos']:.2f}× of their mean-predictor MSE.")

    # the paper's Table-4 metrics on the same test views (predict → eval)
    from orgdata.model.predict import load_predictor
    from orgdata.tools.evaluate import evaluate, format_table
    from orgdata.tools.predictions import predict_dataset

    predict_dataset(load_predictor(run, "cpu"), data, run / "pred-test", split="test", pictures=False,
                    progress=False)
    rep.text("`orgdata predict --dataset --split test` then `orgdata eval` on the same views:\n\n"
             + format_table(evaluate(data, predictions=run / "pred-test", split="test")))
    rep.figures["learn"] = {"channels": list(CHANNELS), "model_mse": model.tolist(), "mean_mse": base.tolist(),
                            "up_angle_deg": [up_model, up_base], "steps": done, "cpu_s": cpu_train,
                            "wall_s": t_train, "nan_free": bool(np.isfinite(pred).all()),
                            "loss_curve": [[r["step"], r["loss"]] for r in log if "loss" in r]}
    rep.write()
    print(f"work dir: {work}, run {run}")


if __name__ == "__main__":
    main()
