"""The contact-shadow matte traced through the object's triangles (``shadow_method = "traced"``)
against Cycles' shadow-catcher render, side by side on the same views.

For each asset (the licensed meshes of tests/assets and a procedural shape) and view (the paper
spec's camera, lights and environment map, drawn from the seed) one warm Blender session renders
the object (its alpha: every matte is multiplied by ``1 − alpha``), then three mattes of the same
view: the Cycles shadow render the paper spec used before (quarter size, 8 spp, OIDN), a
converged Cycles shadow render (half size, ``--ref-spp`` samples, no denoiser) and the traced
matte at each ``--traced`` setting (resolution, environment rays). Each matte is compared with
the converged one (and the traced ones also with today's): mean and 99th-percentile |Δ| over the
image, IoU of the > 0.2 regions, total shadow mass ratio; CPU seconds of each matte (the process's
own CPU time: the traced matte includes building the object's Embree scene once per asset,
shared by its views). Writes docs/benchmarks/matte.json.

    .venv/bin/python benchmarks/bench_matte.py [--size 512] [--views 2] [--ref-spp 256]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _report import Report, asset_path  # noqa: E402
from orgdata.geometry.shapes import write_procedural_assets  # noqa: E402
from orgdata.spec import load_spec  # noqa: E402

ASSETS = ["spot.obj", "Fox.glb", "BoxTextured.glb", "alien.glb", "penguin.obj", "hand_lowres.obj", "sword.obj"]
#: The tolerance docs/render.md states for the traced matte against a converged Cycles one:
#: worst view mean and p99 |Δ| and total-shadow ratio, and the mean over views of mean |Δ| no
#: larger than the Cycles matte's the paper spec shipped before (IoU > 0.2 is reported, not held:
#: on faint shadows it swings for both mattes).
TOLERANCE = {"mean_abs": 0.015, "p99_abs": 0.15, "mass_lo": 0.85, "mass_hi": 1.15}


def agreement(ref: np.ndarray, m: np.ndarray) -> dict:
    """How matte ``m`` agrees with ``ref`` (both (H, W) in [0, 1]): mean and 99th-percentile
    |Δ|, IoU of the > 0.2 regions (NaN when neither has one), ratio of total shadow."""
    d = np.abs(ref - m)
    union = ((ref > 0.2) | (m > 0.2)).sum()
    iou = float(((ref > 0.2) & (m > 0.2)).sum() / union) if union else float("nan")
    return {"mean_abs": float(d.mean()), "p99_abs": float(np.quantile(d, 0.99)), "iou_02": iou,
            "mass_ratio": float(m.sum() / max(ref.sum(), 1e-9))}


def _cpu() -> float:
    return time.process_time()  # every thread of this process (Cycles', Embree's), ns resolution


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--ref-spp", type=int, default=256)
    ap.add_argument("--assets", type=int, default=len(ASSETS))
    ap.add_argument("--traced", default="0.25:64,0.5:64,0.5:128",
                    help="traced settings, scale:rays, comma-separated")
    args = ap.parse_args()

    from orgdata.blender import rendering
    from orgdata.blender.session import BlenderSession
    from orgdata.blender.world import hdri_names, resolve_hdri
    from orgdata.geometry.sampler import sample_lights, sample_view, sample_world
    from orgdata.geometry.tracer import Tracer, bounding_sphere
    import bpy

    paper = load_spec("paper")
    traced = [(float(a), int(b)) for a, b in (x.split(":") for x in args.traced.split(","))]
    tmp = Path(tempfile.mkdtemp(prefix="bench-matte-"))
    items = [(n, asset_path(n)) for n in ASSETS[:args.assets]]
    items += [(p.name, p) for p in write_procedural_assets(tmp / "shapes", 1, seed=5)]
    main_st = dataclasses.replace(paper.render, samples=16, denoise=False, crop_to_object=True, device="cpu",
                                  contact_shadows=False)
    today = dataclasses.replace(paper.render, device="cpu", contact_shadows=True, shadow_method="cycles",
                                shadow_scale=0.25, shadow_samples=8, shadow_denoise=True)
    conv = dataclasses.replace(today, shadow_scale=0.5, shadow_samples=args.ref_spp, shadow_denoise=False)
    maps = hdri_names(paper.lights)
    rows, t0 = [], time.perf_counter()
    session = BlenderSession(device="cpu")
    try:
        for name, path in items:
            lo = session.load_object(path)
            centre, radius = bounding_sphere(lo.triangles)
            c0 = _cpu()
            tracer = Tracer(lo.triangles)
            build_s = _cpu() - c0
            for v in range(args.views):
                sv = sample_view(paper.camera, args.size, args.size, 0, name, v, centre, radius)
                lights, _ = sample_lights(paper.lights, 0, name, v, centre, radius)
                ws = sample_world(paper.lights, 0, name, v, maps)
                hdri = (resolve_hdri(ws.hdri, ""), ws.rotation_deg)
                cam = sv.camera
                out = session.render_view(cam, lights, ws.strength, main_st, hdri=hdri)
                scene = bpy.context.scene
                mattes, cpu = {}, {}
                for label, st in (("cycles", today), ("converged", conv)):
                    c0 = _cpu()
                    mattes[label] = rendering.render_contact_shadow(scene, st, out.rgba, session._env())
                    cpu[label] = _cpu() - c0
                for scale, rays in traced:
                    st = dataclasses.replace(today, shadow_method="traced", shadow_scale=scale, shadow_rays=rays)
                    c0 = _cpu()
                    m = rendering.traced_contact_shadow(tracer, cam, lights, ws.strength, scene.world, hdri, st,
                                                        out.rgba)
                    label = f"traced {scale:g}, {rays} rays"
                    mattes[label], cpu[label] = m, _cpu() - c0
                ref = mattes["converged"]
                desc = f"{ws.hdri.split('/')[-1]} + {'/'.join(l.type for l in lights) or 'no lights'}"
                for label, m in mattes.items():
                    if label == "converged":
                        continue
                    row = {"asset": name, "view": v, "lighting": desc, "label": label, "cpu_s": cpu[label],
                           "ref_cpu_s": cpu["converged"], "ref_mass": float(ref.sum()),
                           **agreement(ref, m)}
                    if label.startswith("traced"):
                        row["vs_cycles"] = agreement(mattes["cycles"], m)
                        row["build_s"] = build_s
                    rows.append(row)
                    print(f"{name} v{v} [{desc}] {label}: {row['cpu_s']:.2f} CPU s, mean {row['mean_abs']:.4f} "
                          f"p99 {row['p99_abs']:.3f} IoU {row['iou_02']:.3f} mass {row['mass_ratio']:.3f}",
                          flush=True)
    finally:
        session.close()
        shutil.rmtree(tmp, ignore_errors=True)
    rep = report(rows, args, traced, time.perf_counter() - t0)
    rep.write()


def _worst(sel: list[dict], key="") -> list:
    g = (lambda r: r[key]) if key else (lambda r: r)
    vals = [g(r) for r in sel]
    iou = [x["iou_02"] for x in vals if np.isfinite(x["iou_02"])]
    return [max(x["mean_abs"] for x in vals), max(x["p99_abs"] for x in vals), min(iou) if iou else float("nan"),
            min(x["mass_ratio"] for x in vals), max(x["mass_ratio"] for x in vals)]


def report(rows: list[dict], args, traced, run_s: float) -> Report:
    rep = Report("matte", "Contact shadow: the traced matte vs Cycles' shadow render",
                 description=__doc__.split("\n\n", 1)[1].rsplit("\n\n", 1)[0])
    labels = list(dict.fromkeys(r["label"] for r in rows))
    n_views = len({(r["asset"], r["view"]) for r in rows})
    ref_cpu = float(np.mean([r["ref_cpu_s"] for r in rows if r["label"] == "cycles"]))
    agg = []
    for lab in labels:
        sel = [r for r in rows if r["label"] == lab]
        agg.append([lab, float(np.mean([r["cpu_s"] for r in sel])), *_worst(sel),
                    float(np.mean([r["mean_abs"] for r in sel]))])
    rep.table(f"Against the converged Cycles matte (half size, {args.ref_spp} spp, no denoiser; {ref_cpu:.1f} CPU s "
              f"per view), worst of {n_views} views",
              ["matte", "CPU s / view", "mean |Δ| max", "p99 |Δ| max", "IoU > 0.2 min", "mass ratio min", "max",
               "mean |Δ| mean"], agg)
    vs = []
    for lab in labels:
        sel = [r for r in rows if r["label"] == lab and "vs_cycles" in r]
        if sel:
            vs.append([lab, *_worst(sel, "vs_cycles")])
    rep.table("Traced against the Cycles matte the paper spec used before (quarter size, 8 spp, OIDN), worst view",
              ["matte", "mean |Δ| max", "p99 |Δ| max", "IoU > 0.2 min", "mass ratio min", "max"], vs)
    rep.table("Per view", ["asset", "view", "lighting", "matte", "CPU s", "mean |Δ|", "p99 |Δ|", "IoU > 0.2",
                           "mass ratio"],
              [[r["asset"], r["view"], r["lighting"], r["label"], r["cpu_s"], r["mean_abs"], r["p99_abs"],
                r["iou_02"], r["mass_ratio"]] for r in rows])
    cyc = next(a for a in agg if a[0] == "cycles")
    tol = TOLERANCE
    for a in agg:
        if not a[0].startswith("traced"):
            continue
        ok = (a[2] <= tol["mean_abs"] and a[3] <= tol["p99_abs"] and tol["mass_lo"] <= a[5] and a[6] <= tol["mass_hi"]
              and a[7] <= cyc[7])
        rep.summary(f"{a[0]} vs converged Cycles: within the stated tolerance (worst view mean |Δ| ≤ "
                    f"{tol['mean_abs']}, p99 ≤ {tol['p99_abs']}, mass {tol['mass_lo']}–{tol['mass_hi']}; mean |Δ| "
                    f"over views ≤ the Cycles matte's, {cyc[7]:.4f})", "yes",
                    f"worst mean {a[2]:.4f}, p99 {a[3]:.3f}, mass {a[5]:.2f}–{a[6]:.2f} (IoU > 0.2 min {a[4]:.2f}); "
                    f"over views {a[7]:.4f}; {a[1]:.3f} CPU s vs {cyc[1]:.2f} for the Cycles matte "
                    f"({a[1] / cyc[1]:.2f}×)", met=ok)
    worst = [(r["asset"], r["lighting"], r["mean_abs"]) for r in rows if r["label"] == "traced 0.25, 128 rays"]
    w = max(worst, key=lambda x: x[2]) if worst else None
    beats = sum(1 for r in rows if r["label"] == "traced 0.25, 128 rays" and r["mean_abs"] <= next(
        x["mean_abs"] for x in rows if x["label"] == "cycles" and (x["asset"], x["view"]) == (r["asset"], r["view"])))
    rep.text(f"The Cycles matte before (quarter size, 8 spp, OIDN) against the converged one: worst view mean "
             f"|Δ| {cyc[2]:.4f}, p99 {cyc[3]:.3f}, IoU > 0.2 {cyc[4]:.2f}, mass ratio {cyc[5]:.2f}–{cyc[6]:.2f}, mean "
             f"|Δ| over views {cyc[7]:.4f}, at {cyc[1]:.2f} CPU s per view. "
             + (f"The traced matte at quarter size with 128 rays is closer to the converged matte than the Cycles "
                f"one on {beats} of {len(worst)} views; its worst is {w[0]} under {w[1]} (mean |Δ| {w[2]:.4f}). "
                if w else "")
             + f"{n_views} views ({args.views} per asset, {args.size}²); run time "
             f"{run_s:.0f} s, load average at the end {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs.")
    rep.figures["rows"] = rows
    return rep


if __name__ == "__main__":
    main()
