"""Shadows from pixel height vs Cycles shadow-catcher truth (IoU), and casting speed.

For every object (the shipped meshes in tests/assets and procedural shapes) and view: Blender
imports and normalises it (BlenderSession.load_object); the view's ground-truth labels are traced
from Blender's own triangles (Tracer + view_labels, as the render pipeline does); a sun is drawn
at random; then hard-shadow masks on the ground, all excluding the object's pixels:

- truth:    Cycles, shadow-catcher plane at z = 0, alpha > 0.5 (benchmarks/_cycles_truth.py);
- ours:     slab from GT ph_front/ph_back with the row's camera (orgdata.shadow);
- fields:   the same from GT fields only: camera recovered from latitude/up (scale-free, yaw 0,
            light azimuth turned into that frame);
- baseline: "depth only, ground through the lowest point": the GT front depth as the only
            surface (open sheet), true camera orientation, ground plane at its lowest point;
- mesh:     our caster on the true triangles (checks the caster itself against Cycles).

    .venv/bin/python benchmarks/bench_shadow.py           # tables, figure, timing → docs/benchmarks/shadow.json
    .venv/bin/python benchmarks/bench_shadow.py --timing  # timing only, printed (under `taskset -c 0`)

Writes docs/shadow_comparison.png (rows: RGB | ours | Blender truth | baseline).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _report import ROOT, Report, asset_path

#: The shipped meshes compared (tests/assets, licences in its LICENSES.md).
ASSETS = ["BoxTextured.glb", "Fox.glb", "alien.glb", "hand_lowres.obj", "penguin.obj", "spot.obj",
          "sword.obj"]
#: Goals: mean IoU per object with the Cycles shadow from GT labels; 512² hard shadow CPU s.
MIN_IOU, MAX_HARD_S = 0.85, 0.2


def iou(a, b) -> float:
    u = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / u) if u else 1.0


# procedural shapes (Z up), written as Y-up OBJ so Blender's importer puts them back upright ---
def procedural_meshes() -> dict:
    import trimesh

    from orgdata.geometry import shapes

    def up(m):
        m = m.copy()
        m.apply_translation((0, 0, -m.bounds[0][2]))
        return m

    box = shapes.box((0.6, 0.4, 0.8))
    cyl = shapes.cylinder(radius=0.3, height=0.9, sections=48)
    sph = up(trimesh.creation.icosphere(subdivisions=4, radius=0.5))
    cone = up(trimesh.creation.cone(radius=0.4, height=0.9, sections=48))
    torus = up(trimesh.creation.torus(major_radius=0.35, minor_radius=0.12))
    parts = [trimesh.creation.box((0.9, 0.6, 0.06), trimesh.transformations.translation_matrix((0, 0, 0.57)))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(trimesh.creation.box(
                (0.06, 0.06, 0.54), trimesh.transformations.translation_matrix((sx * 0.38, sy * 0.24, 0.27))))
    table = trimesh.util.concatenate(parts)
    return {"box": box, "cylinder": cyl, "sphere": sph, "cone": cone, "torus": torus, "table": table}


def write_procedural(folder: Path) -> list[Path]:
    out = []
    for name, m in procedural_meshes().items():
        m = m.copy()
        # Z-up → Y-up file: Blender's OBJ import maps file (x, y, z) to (x, -z, y).
        m.vertices = np.stack([m.vertices[:, 0], m.vertices[:, 2], -m.vertices[:, 1]], axis=1)
        p = folder / f"proc_{name}.obj"
        m.export(p)
        out.append(p)
    return out


# ---------------------------------------------------------------------------------------------
def one_view(tris, cam, az, el, yaw_deg):
    """Our masks for one view: (labels, dict of masks, per-method seconds)."""
    from orgdata.geometry.labels import view_labels
    from orgdata.geometry.tracer import Tracer
    from orgdata.shadow import Light, build_slab, depth_sheet, hard_shadow, input_from_fields

    tr = Tracer(tris).trace(cam)
    labels = view_labels(tr, cam)
    mask = tr.mask
    light = Light(az, el)
    out, sec = {}, {}
    t0 = time.perf_counter()
    slab = build_slab(cam, labels["ph_front"], labels["ph_back"], mask)
    out["ours"] = hard_shadow(slab.scene(), cam, light, skip=mask) > 0.5
    sec["ours"] = time.perf_counter() - t0
    # fields only: recovered camera (yaw 0, height 1): the light turns with the frame
    rgba = np.zeros(mask.shape + (4,), np.uint8)
    rgba[mask, 3] = 255
    inp = input_from_fields(rgba, labels)
    s2 = build_slab(inp.camera, inp.ph_front, inp.ph_back, inp.mask, up=inp.up)
    out["fields"] = hard_shadow(s2.scene(), inp.camera, Light(az - yaw_deg, el),
                                skip=mask) > 0.5
    t0 = time.perf_counter()
    sheet = depth_sheet(cam, labels["depth_front"], mask)
    out["baseline"] = hard_shadow(sheet.scene(), cam, light, ground_z=sheet.ground_z,
                                  skip=mask) > 0.5
    sec["baseline"] = time.perf_counter() - t0
    out["mesh"] = hard_shadow(Tracer(tris), cam, light, skip=mask) > 0.5
    return labels, mask, out, sec


def pick_light(tris, cam, rng, min_fraction=0.005, tries=12):
    """A random sun (azimuth uniform, elevation 25–60°) whose true shadow is visible: at least
    ``min_fraction`` of the image, judged on the true mesh (never on our reconstruction)."""
    from orgdata.geometry.tracer import Tracer
    from orgdata.shadow import Light, hard_shadow

    tracer = Tracer(tris)
    mask = tracer.trace(cam).mask
    best = None
    for _ in range(tries):
        az, el = float(rng.uniform(0, 360)), float(rng.uniform(25, 60))
        n = int((hard_shadow(tracer, cam, Light(az, el), skip=mask) > 0.5).sum())
        if n >= min_fraction * mask.size:
            return az, el
        if best is None or n > best[0]:
            best = (n, az, el)
    return best[1], best[2]


def run_iou(args):
    from orgdata.blender import BlenderSession
    from _cycles_truth import (render_lit, render_shadow_catcher,
                               shadow_mask_from_alpha)
    from orgdata.geometry.sampler import sample_view
    from orgdata.shadow import light_direction
    from orgdata.spec import CameraSpec, load_spec

    tmp = Path(tempfile.mkdtemp(prefix="bench_shadow_"))
    paths = [asset_path(n) for n in ASSETS] + write_procedural(tmp)
    if args.limit:
        paths = paths[:args.limit]
    cspec = CameraSpec(vfov_deg=(30.0, 60.0), elevation_deg=(10.0, 45.0), roll_deg=(-10.0, 10.0),
                       fill=(0.55, 0.75))
    settings = load_spec("test").render
    S = args.size
    session = BlenderSession(device="cpu", log_path=str(tmp / "blender.log"))
    rows, figure, soft_rows = [], [], []
    for p in paths:
        name = p.stem
        obj = session.load_object(p)
        tris = obj.triangles
        lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
        center = (lo + hi) / 2
        radius = float(np.linalg.norm(tris.reshape(-1, 3) - center, axis=1).max())
        for view in range(args.views):
            sv = sample_view(cspec, S, S, 7, name, view, center, radius)
            az, el = pick_light(tris, sv.camera, np.random.default_rng([7, view, len(name)]))
            labels, mask, ours, sec = one_view(tris, sv.camera, az, el, sv.yaw_deg)
            t0 = time.perf_counter()
            cat = render_shadow_catcher(session, sv.camera, light_direction(az, el), settings,
                                        samples=args.samples)
            t_bl = time.perf_counter() - t0
            truth = shadow_mask_from_alpha(cat, mask)
            r = {"object": name, "view": view, "az": az, "el": el, "pitch": -sv.elevation_deg,
                 "truth_px": int(truth.sum()), "blender_s": t_bl, **{f"t_{k}": v for k, v in sec.items()}}
            for k, m in ours.items():
                r[k] = iou(m, truth)
            r["over_px"] = int(np.count_nonzero(ours["ours"] & ~truth))   # slab shadow Cycles lacks
            r["under_px"] = int(np.count_nonzero(truth & ~ours["ours"]))  # Cycles shadow the slab misses
            rows.append(r)
            r.update(mirror_view(session, settings, tris, sv.camera, mask, labels))
            print(f"{name:>14s} v{view} az {az:5.1f} el {el:4.1f} truth {truth.sum():6d}px  "
                  + "  ".join(f"{k} {r[k]:.3f}" for k in ours)
                  + f"  | mirror {r['refl_ours']:.3f} (mesh {r['refl_mesh']:.3f})", flush=True)
            if view == 0 and args.soft_angle > 0:
                soft_rows.append(soft_view(session, settings, tris, sv.camera, az, el, mask,
                                           labels, name, args))
            if f"{name}:{view}" in args.figure:
                rgb = render_lit(session, sv.camera, light_direction(az, el), settings)
                figure.append((f"{name} (view {view})", rgb, cat, mask, ours, truth))
    session.close()
    return rows, figure, soft_rows


def mirror_view(session, settings, tris, cam, mask, labels) -> dict:
    """Mirror reflection: Cycles (white-emitting object over a perfect mirror ground) vs the
    coverage of our reflection, IoU at 0.5; the 1-pixel ring around the object is left out of
    both (Cycles' antialiased object edge is bright there)."""
    from scipy.ndimage import binary_dilation

    from _cycles_truth import reflection_mask_from_rgb, render_mirror_truth
    from orgdata.geometry.tracer import Tracer
    from orgdata.shadow import build_slab, reflection

    keep = ~binary_dilation(mask)
    truth = reflection_mask_from_rgb(render_mirror_truth(session, cam, settings), mask) & keep
    rgba = np.zeros(mask.shape + (4,), np.uint8)
    rgba[mask] = 255
    slab = build_slab(cam, labels["ph_front"], labels["ph_back"], mask)
    _, c_ours = reflection(slab.scene(), cam, rgba, skip=mask)
    _, c_mesh = reflection(Tracer(tris), cam, rgba, skip=mask)
    return {"refl_px": int(truth.sum()), "refl_ours": iou((c_ours > 0.5) & keep, truth),
            "refl_mesh": iou((c_mesh > 0.5) & keep, truth)}


def soft_view(session, settings, tris, cam, az, el, mask, labels, name, args):
    """Soft sun of ``args.soft_angle`` degrees: Cycles catcher density vs our sampled shadow."""
    from _cycles_truth import render_shadow_catcher
    from orgdata.geometry.tracer import Tracer
    from orgdata.shadow import Light, build_slab, light_direction, soft_shadow

    cat = render_shadow_catcher(session, cam, light_direction(az, el), settings,
                                samples=args.samples * 2, sun_angle_deg=args.soft_angle)
    truth = cat[..., 3].astype(float) / 255 * ~mask
    light = Light(az, el, args.soft_angle)
    slab = build_slab(cam, labels["ph_front"], labels["ph_back"], mask)
    ours = soft_shadow(slab.scene(), cam, light, samples=64, skip=mask)
    mesh = soft_shadow(Tracer(tris), cam, light, samples=64, skip=mask)
    region = (truth > 0.02) | (ours > 0.02) | (mesh > 0.02)
    r = {"object": name, "region_px": int(region.sum()),
         "penumbra_truth": int(((truth > 0.1) & (truth < 0.9)).sum())}
    for k, m in (("ours", ours), ("mesh", mesh)):
        r[f"mad_{k}"] = float(np.abs(m - truth)[region].mean())
        r[f"iou_{k}"] = iou(m > 0.5, truth > 0.5)
        r[f"pen_{k}"] = int(((m > 0.1) & (m < 0.9)).sum())
    print(f"{name:>14s} soft {args.soft_angle:.0f}°  mean|Δ| ours {r['mad_ours']:.3f} mesh "
          f"{r['mad_mesh']:.3f}  IoU@0.5 ours {r['iou_ours']:.3f}", flush=True)
    return r


def soft_report(rep: Report, rows, angle: float, samples: int) -> None:
    mo, mm = np.mean([r["mad_ours"] for r in rows]), np.mean([r["mad_mesh"] for r in rows])
    worst = max(rows, key=lambda r: r["mad_ours"])
    more = sum(r["penumbra_truth"] > r["pen_mesh"] for r in rows)
    rep.table(f"Soft shadows (view 0 of each object, sun of {angle:g}° angular diameter)",
              [f"object (view 0, sun {angle:g}°)", "shadow px", "penumbra px (Cycles / ours / mesh)",
               "mean abs density error, ours", "… true mesh", "IoU at 0.5, ours", "… true mesh"],
              [[r["object"], r["region_px"], f"{r['penumbra_truth']} / {r['pen_ours']} / {r['pen_mesh']}",
                f"{r['mad_ours']:.3f}", f"{r['mad_mesh']:.3f}", f"{r['iou_ours']:.3f}", f"{r['iou_mesh']:.3f}"]
               for r in rows]
              + [["**mean**", "", ""] + [f"**{np.mean([r[k] for r in rows]):.3f}**"
                                         for k in ("mad_ours", "mad_mesh", "iou_ours", "iou_mesh")]],
              note=f"Cycles: the same catcher with the sun's angle set to {angle:g}° ({2 * samples} spp); "
                   "ours: `soft_shadow` on the slab with 64 stratified samples; the error is the mean "
                   "|density difference| over the pixels where any of the three has density > 0.02; "
                   "penumbra = density in (0.1, 0.9).\n\n"
                   f"Our sampled caster on the true mesh differs from Cycles by {mm:.3f} in density on "
                   f"average, the slab by {mo:.3f} ({mo - mm:+.3f} from the slab). Cycles counts more penumbra "
                   f"pixels than the true-mesh caster for {more} of {len(rows)} objects, the mark of its own "
                   f"sampling noise at {2 * samples} spp, which puts a floor under both columns. The largest "
                   f"error is {worst['object']}'s ({worst['mad_ours']:.3f}, true mesh {worst['mad_mesh']:.3f}; a "
                   f"shadow of {worst['region_px']} px, {worst['penumbra_truth']} of them penumbra in Cycles).")


def iou_report(rep: Report, rows) -> dict:
    """IoU tables, each with its reading; returns the per-object and overall means."""
    keys = ["ours", "fields", "baseline", "mesh"]
    objs = sorted({r["object"] for r in rows})
    per = {o: {k: float(np.mean([r[k] for r in rows if r["object"] == o])) for k in keys} for o in objs}
    mean = {k: float(np.mean([per[o][k] for o in objs])) for k in keys}
    views = max(r["view"] for r in rows) + 1
    low = min(rows, key=lambda r: r["ours"])
    n_ok = sum(per[o]["ours"] >= MIN_IOU for o in objs)
    n_base = sum(per[o]["baseline"] >= MIN_IOU for o in objs)
    d_fields = max(abs(r["fields"] - r["ours"]) for r in rows)
    rep.table(f"IoU with the Cycles shadow (mean over {views} view{'s' if views > 1 else ''})",
              ["object (mean over views)", "ours", "ours (fields only)", "baseline (depth only)",
               "true mesh (caster check)"],
              [[o] + [f"{per[o][k]:.3f}" for k in keys] for o in objs]
              + [["**mean over objects**"] + [f"**{mean[k]:.3f}**" for k in keys],
                 [f"objects ≥ {MIN_IOU}"] + [f"{sum(per[o][k] >= MIN_IOU for o in objs)}/{len(objs)}"
                                             for k in keys]],
              note=f"Goal ≥ {MIN_IOU} from ground-truth labels: {'met' if n_ok == len(objs) else '**not met**'} "
                   f"for {n_ok} of {len(objs)} objects (mean {mean['ours']:.3f}; per view the lowest is "
                   f"{low['ours']:.3f}, {low['object']} view {low['view']}). The depth-only baseline averages "
                   f"{mean['baseline']:.3f} and reaches {MIN_IOU} for {n_base} of {len(objs)} objects. \"Fields "
                   f"only\" is within ±{d_fields:.3f} of \"ours\" in every view: the camera recovered from exact "
                   "fields reproduces the true one, and the scale-free frame casts the same sun shadow. Our "
                   f"caster on the true mesh agrees with Cycles to {mean['mesh']:.3f} on average (what remains is "
                   "antialiasing at the 0.5 alpha threshold, the sun's angle and small shadows).")
    weak = sorted((r for r in rows if r["ours"] < 0.9), key=lambda r: r["ours"])
    note = ""
    if weak:
        over = sum(r["over_px"] > r["under_px"] for r in weak)
        note = (f"**Weakest views** (ours < 0.9): {len(weak)} of {len(rows)}; in {over} of them the slab casts "
                "more shadow than it misses, the signature of hidden geometry filled in and gaps bridged (see "
                "the method above):\n\n"
                + "\n".join(f"- {r['object']} view {r['view']}: {r['ours']:.3f} (true mesh {r['mesh']:.3f}, "
                             f"baseline {r['baseline']:.3f}); too much / too little shadow {r['over_px']} / "
                             f"{r['under_px']} px of {r['truth_px']} truth px" for r in weak))
    rep.table("IoU per view",
              ["object", "view", "light az / el (°)", "cam pitch (°)", "truth px", "ours", "ours (fields only)",
               "baseline (depth only)", "true mesh (caster check)", "ours: too much / too little px"],
              [[r["object"], r["view"], f"{r['az']:.0f} / {r['el']:.0f}", f"{r['pitch']:.0f}", r["truth_px"]]
               + [f"{r[k]:.3f}" for k in keys] + [f"{r['over_px']} / {r['under_px']}"] for r in rows], note=note)
    if "refl_ours" in rows[0]:
        refl = {o: (float(np.mean([r["refl_px"] for r in rows if r["object"] == o])),
                    float(np.mean([r["refl_ours"] for r in rows if r["object"] == o])),
                    float(np.mean([r["refl_mesh"] for r in rows if r["object"] == o]))) for o in objs}
        mo, mm = np.mean([v[1] for v in refl.values()]), np.mean([v[2] for v in refl.values()])
        lo = min(rows, key=lambda r: r["refl_ours"])
        rep.table("Mirror reflections (all views)",
                  ["object (mean over views)", "mirror reflection px", "IoU ours", "IoU true mesh (caster check)"],
                  [[o, f"{v[0]:.0f}", f"{v[1]:.3f}", f"{v[2]:.3f}"] for o, v in refl.items()]
                  + [["**mean over objects**", "", f"**{mo:.3f}**", f"**{mm:.3f}**"]],
                  note="Cycles: the object as a white emitter over a perfect mirror ground (metallic, roughness "
                       "0), ground pixels brighter than 0.5 (`render_mirror_truth`); ours: the coverage of "
                       "`reflection` on the slab. The 1-pixel ring around the object is left out of both "
                       "(Cycles' antialiased object edge is bright there).\n\n"
                       f"The slab reaches {mo:.3f} mean IoU with Cycles, our caster on the true mesh {mm:.3f}: "
                       "the mirror sees mostly the object's underside, which the back surface describes. The "
                       f"lowest view is {lo['object']} view {lo['view']} ({lo['refl_ours']:.3f}, true mesh "
                       f"{lo['refl_mesh']:.3f}; a reflection of {lo['refl_px']} px).")
    return {"per": per, "mean": mean}


def draw_figure(figure, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def over_white(rgba, shadow=None, outline=None):
        img = rgba[..., :3].astype(float) / 255
        a = rgba[..., 3:].astype(float) / 255
        bg = np.ones_like(img)
        if shadow is not None:
            bg = bg * (1 - 0.55 * shadow[..., None])
        out = bg * (1 - a) + img * a
        if outline is not None:
            from scipy.ndimage import binary_erosion
            edge = outline & ~binary_erosion(outline)
            out[edge] = (0.9, 0.1, 0.1)
        return out

    n = len(figure)
    fig, axes = plt.subplots(n, 4, figsize=(10, 2.6 * n))
    axes = np.atleast_2d(axes)
    for i, (name, rgb, cat, mask, ours, truth) in enumerate(figure):
        obj_only = rgb.copy()
        obj_only[~mask, 3] = 0
        catcher = cat[..., 3].astype(float) / 255 * ~mask  # Cycles' caught shadow density
        cols = [("RGB (Cycles)", over_white(obj_only)),
                (f"ours  IoU {iou(ours['ours'], truth):.2f}",
                 over_white(obj_only, ours["ours"].astype(float), truth)),
                ("Blender truth (shadow catcher)", over_white(obj_only, catcher)),
                (f"baseline: depth only  IoU {iou(ours['baseline'], truth):.2f}",
                 over_white(obj_only, ours["baseline"].astype(float), truth))]
        for j, (title, im) in enumerate(cols):
            ax = axes[i, j]
            ax.imshow(np.clip(im, 0, 1))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(title, fontsize=8)
            if j == 0:
                ax.set_ylabel(name, fontsize=9)
    fig.suptitle("Hard sun shadow on the ground from ground-truth pixel height. Grey: the method's "
                 "shadow; red outline: Cycles shadow-catcher truth", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.985))
    fig.savefig(path, dpi=110)
    plt.close(fig)


# timing ---------------------------------------------------------------------------------------
def run_timing(size=512, reps=11) -> dict:
    import trimesh

    from orgdata.geometry.camera import Camera
    from orgdata.geometry.labels import view_labels
    from orgdata.geometry.normalize import YUP_TO_ZUP, apply_transform, ground_normalisation
    from orgdata.geometry.tracer import Tracer
    from orgdata.shadow import Light, build_slab, depth_sheet, hard_shadow, reflection, soft_shadow

    m = trimesh.load(asset_path("spot.obj"), force="mesh")
    tris = apply_transform(m.triangles, YUP_TO_ZUP)
    tris = apply_transform(tris, ground_normalisation(tris))
    cam = Camera.look_at(size, size, 45, (1.4, -1.9, 1.3), (0, 0, 0.45), roll_deg=4)
    tr = Tracer(tris).trace(cam)
    lab = view_labels(tr, cam)
    mask = tr.mask
    light = Light(30, 40)

    def med(f, reps=reps):
        """(median wall s, median process CPU s): on a shared, loaded machine CPU time is the
        honest one-core figure (the process is pinned to one core)."""
        ts, cs = [], []
        for _ in range(reps):
            t0, c0 = time.perf_counter(), time.process_time()
            f()
            ts.append(time.perf_counter() - t0)
            cs.append(time.process_time() - c0)
        return float(np.median(ts)), float(np.median(cs))

    slab = build_slab(cam, lab["ph_front"], lab["ph_back"], mask)
    tracer = slab.scene()
    rgba = np.zeros((size, size, 4), np.uint8)
    rgba[mask] = (200, 150, 100, 255)
    t_slab = med(lambda: build_slab(cam, lab["ph_front"], lab["ph_back"], mask))
    t_bvh = med(slab.scene)
    t_hard = med(lambda: hard_shadow(tracer, cam, light, skip=mask))
    t_all = med(lambda: hard_shadow(build_slab(cam, lab["ph_front"], lab["ph_back"], mask).scene(),
                                    cam, light, skip=mask))
    t_all2 = med(lambda: hard_shadow(build_slab(cam, lab["ph_front"], lab["ph_back"], mask, stride=2).scene(),
                                     cam, light, skip=mask))
    t_soft = med(lambda: soft_shadow(tracer, cam, Light(30, 40, 8.0), samples=16, skip=mask), 3)
    t_mirror = med(lambda: reflection(tracer, cam, rgba, skip=mask))
    t_gloss = med(lambda: reflection(tracer, cam, rgba, skip=mask, glossiness_deg=5, samples=16), 3)
    sheet = depth_sheet(cam, lab["depth_front"], mask)
    t_base = med(lambda: hard_shadow(depth_sheet(cam, lab["depth_front"], mask).scene(), cam,
                                     light, ground_z=sheet.ground_z, skip=mask))
    ground = int(np.count_nonzero(~mask))
    rows = [("slab mesh (reproject front+back, triangulate)", t_slab),
            ("Embree scene (indexed mesh + BVH build on first query)", t_bvh),
            ("hard shadow, sun (trace only)", t_hard),
            ("hard shadow end to end (slab + BVH + trace)", t_all),
            ("hard shadow end to end, slab stride 2", t_all2),
            ("soft shadow, 16 samples, 8° sun", t_soft),
            ("mirror reflection", t_mirror),
            ("glossy reflection, 16 samples", t_gloss),
            ("baseline: depth sheet end to end", t_base)]
    return {"size": size, "object_px": int(mask.sum()), "ground_px": ground,
            "slab_triangles": len(slab.triangles), "reps": reps,
            "affinity": sorted(os.sched_getaffinity(0)), "load_avg": os.getloadavg()[0],
            "rows": [(n, t[1], t[0]) for n, t in rows]}


def timing_report(rep: Report, t: dict) -> None:
    S = t["size"]
    by = {n: (c, w) for n, c, w in t["rows"]}
    c, w = by["hard shadow end to end (slab + BVH + trace)"]
    met = c <= MAX_HARD_S
    rep.table(f"Speed (one core): {S}² spot, {t['object_px']} object px, {t['ground_px']} ground px, slab "
              f"{t['slab_triangles']} triangles, median of {t['reps']} (soft/glossy 3), CPU affinity "
              f"{t['affinity']}, load average {t['load_avg']:.1f}",
              ["stage", "CPU s (one core)", "wall s"],
              [[n, f"{c_:.4f}", f"{w_:.4f}"] for n, c_, w_ in t["rows"]],
              note="The process is pinned to one core (`taskset -c 0`; Embree's threads inherit it), so CPU "
                   "time is the one-core figure on a shared machine; wall time includes waiting for the core.\n\n"
                   f"A {S}² hard shadow end to end — reprojecting both maps, building the closed slab "
                   f"({t['slab_triangles']:,} triangles), the Embree BVH and tracing the ground pixels (only those "
                   "in the image box of the slab's shadow footprint reach Embree) — takes "
                   f"**{c:.3f} s CPU** ({w:.3f} s wall; goal ≤ {MAX_HARD_S:g} s: {'met' if met else '**not met**'}); "
                   f"the trace alone {by['hard shadow, sun (trace only)'][0]:.3f} s; `stride=2` (4× fewer "
                   "triangles, outline accurate to about a pixel) "
                   f"{by['hard shadow end to end, slab stride 2'][0]:.3f} s. Soft shadows and glossy reflections "
                   "scale with the sample count; glossy reflections sample only the pixels whose clipped lobe "
                   "(3.5 σ) can reach the slab's bounding sphere.")
    rep.summary(f"{S}² hard shadow, one core", f"≤ {MAX_HARD_S:g} s", f"{c:.2f} s CPU", met=met)


DESCRIPTION = """\
**Setup.** {n_obj} objects, shipped meshes of tests/assets and procedural shapes ({names}),
{views} view(s) each at {size}². Each object is imported and normalised by
`BlenderSession.load_object`; each view's camera comes from `sample_view` (vfov 30–60°, camera
elevation 10–45°, roll ±10°, fill 0.55–0.75); the ground-truth labels are traced from Blender's own
evaluated triangles (`Tracer.trace` + `view_labels`, exactly what the render pipeline stores). The
sun's azimuth is uniform and its elevation 25–60°, redrawn (judged on the true mesh only) until its
shadow covers ≥ 0.5 % of the image, so that there is something to compare.

**Masks** (all on the ground, object pixels excluded):

- *truth*: Cycles ({samples} spp), a 400×400 shadow-catcher plane at z = 0, black world, one sun
  (Blender's default 0.526° angle), alpha > 0.5 (`orgdata/blender/shadow_catcher.py`);
- *ours*: `build_slab` from GT `ph_front`/`ph_back` with the row's camera, `hard_shadow`;
- *ours (fields only)*: the same from the GT fields only: camera recovered from latitude/up
  (`recover_camera`, scale-free, yaw 0, the light azimuth turned into that frame);
- *baseline (depth only)*: as in the paper: GT front depth as the only surface (an open sheet), the
  camera's true orientation, the ground plane through the lowest reconstructed point;
- *true mesh*: our caster on the true triangles (`Tracer`): checks the caster itself, and isolates
  the slab's own error.

**Where the slab must fail.** Each pixel ray gives only its first entry and last exit; everything
between is taken as solid, and neighbouring pixels are joined across depth jumps. So hidden
geometry is filled in and gaps are bridged (the space under a table top or between an animal's
legs, the gap between thumb and palm seen edge-on): the slab then casts *too much* shadow, and
the per-view table counts those pixels. Thin parts a few pixels wide make every boundary pixel
count. The depth-only baseline has no back surface: its sheet casts the shadow of a relief, not
of a volume, and its ground through the lowest *visible* point floats above a hidden contact.

Speed is measured in a separate process pinned to one core (`taskset -c 0`).
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timing", action="store_true",
                    help="timing only: a table on stderr and JSON on stdout, nothing written")
    ap.add_argument("--no-timing", action="store_true")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples of the catcher render")
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--soft-angle", type=float, default=10.0,
                    help="sun angle (°) of the soft-shadow comparison on view 0 (0 = skip)")
    ap.add_argument("--figure", nargs="*", default=["Fox:0", "penguin:0", "spot:1", "proc_box:1",
                                                     "proc_table:1", "sword:0"],
                    help="OBJECT:VIEW rows of the figure")
    ap.add_argument("--figure-path", default=str(ROOT / "docs" / "shadow_comparison.png"))
    args = ap.parse_args()
    if args.timing:
        t = run_timing()
        for n, c, w in t["rows"]:
            print(f"{n:58s} CPU {c:.4f} s  wall {w:.4f} s", file=sys.stderr)
        print(json.dumps(t))
        return
    for n in ASSETS:  # a missing mesh stops the run before any work
        asset_path(n)
    names = [Path(n).stem for n in ASSETS] + [f"proc_{n}" for n in procedural_meshes()]
    names = names[:args.limit] if args.limit else names  # the order run_iou uses
    rep = Report("shadow", "Shadows from pixel height vs Cycles (`orgdata shadow`)", description=DESCRIPTION.format(
        n_obj=len(names), names=", ".join(names), views=args.views, size=args.size, samples=args.samples))
    rows, figure, soft_rows = run_iou(args)
    res = iou_report(rep, rows)
    per = res["per"]
    worst_obj = min(per, key=lambda o: per[o]["ours"])
    rep.summary("shadow IoU vs Cycles from GT labels", f"≥ {MIN_IOU}",
                f"{res['mean']['ours']:.3f} mean (every object ≥ {per[worst_obj]['ours']:.3f}, lowest "
                f"{worst_obj}; baseline {res['mean']['baseline']:.3f})",
                met=all(v["ours"] >= MIN_IOU for v in per.values()))
    if soft_rows:
        soft_report(rep, soft_rows, args.soft_angle, args.samples)
    if figure:
        draw_figure(figure, Path(args.figure_path))
        rep.image(args.figure_path, "Hard sun shadow from ground-truth pixel height: RGB | ours | Blender "
                                    "truth (shadow catcher) | baseline (depth only); red outline: Cycles truth")
        print(f"\nfigure: {args.figure_path}")
    if not args.no_timing:
        # one core: a fresh process pinned with taskset (Embree threads inherit the affinity)
        cmd = ["taskset", "-c", "0", sys.executable, __file__, "--timing"]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        timing_report(rep, json.loads(out.strip().splitlines()[-1]))
    rep.write()


if __name__ == "__main__":
    main()
