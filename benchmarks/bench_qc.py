"""The quality filter on a labelled corpus: every `orgdata qc` rule's precision and recall.

Real Cycles renders (96², 8 spp, 3 views per object; 1–2 lights of 1–3 W / sun 0.2–0.8, world
0.3–0.5: light that leaves a plain grey object unclipped, so over-exposure is the white
material's alone; exposure rule off) of a corpus whose defects are known by construction:

- clean: procedural single primitives (`orgdata.geometry.shapes.simple_shape`) and the meshes
  shipped in tests/assets (textured, skinned, multi-part), except the sword, which is shown
  but not scored: it is thin (1–2.5 % of the image) and its blade breaks up at 96², so
  `too_small` and `several_objects` are right about it;
- `slab`: a clean object on a thin slab 0.5× its size wider on each side (a baked-in floor);
- `pair`: two clean objects side by side, 1.2× the larger one's size apart (a scene, not one
  object; closer pairs overlap in every view from the spec's elevations);
- `black`: a material with diffuse and specular 0; `white`: a white emissive material (always
  at the clip point);
- `misaligned`: labels shifted 4 px against the image (the worker's `misalign:` fault drill);
- `small`: clean objects rendered with `camera.fill` pushed to [0.08, 0.1] (< 1 % of the image),
  in a second dataset;
- `unlit`: clean objects rendered with lights that failed (lights of 0.02–0.05 W, sun and world
  ≤ 0.003: a white surface shows 1–5 % grey), in a third dataset.

Sound but unusual objects, scored as clean (a negative for every rule):

- `dark`: a primitive with a black texture and bright grid lines (most of its pixels near
  black, as real dark materials are);
- `chair`: a chair on wire legs thinner than a pixel at 96² (`orgdata.geometry.shapes.wire_chair`):
  its silhouette breaks into the seat and the floor runners in many views.

Each rule is scored per view against the defects it is meant to catch (the `flat` rule: black
and white, which have no contrast; `unlit` views, nearly blank too, are left out of its score);
every other view, clean, unusual or with another defect, is a negative for it. Goal: precision and recall ≥ 0.95 for every default rule.

    .venv/bin/python benchmarks/bench_qc.py [--clean N] [--per-defect N] [--views N]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import Report, asset_path  # noqa: E402

from orgdata.geometry.shapes import (grid_texture, on_slab, separated_pair, simple_shape,  # noqa: E402
                                     wire_chair, write_obj, write_textured_obj)
from orgdata.meshes import Asset  # noqa: E402
from orgdata.pipeline.run import render_dataset  # noqa: E402
from orgdata.spec import load_spec  # noqa: E402
from orgdata.tools.qc import load_rules, run_qc  # noqa: E402

SHIPPED = ["spot.obj", "penguin.obj", "hand_lowres.obj", "Fox.glb", "BoxTextured.glb", "alien.glb"]
#: Shipped meshes that are not clean by the rules' own definitions, shown but not scored: the
#: sword is thin (1–2.5 % of the image at any fill ≤ 0.85; its blade breaks into pieces at 96²).
UNSCORED = {"sword.obj": "thin"}
#: rule → the defects it is meant to catch
TARGETS = {"too_small": {"small"}, "misaligned": {"misaligned"}, "overexposed": {"white"},
           "too_dark": {"black", "unlit"}, "flat": {"black", "white"}, "several_objects": {"pair"},
           "ground_plane": {"slab"}}
#: rule → defects left out of its score: another rule's defect this one may or may not catch
#: too (an unlit render is nearly blank: `flat` firing there is no error, and not its job).
IGNORED = {"flat": {"unlit"}}
#: Sound objects that look like defects to an image-only rule (scored as clean).
UNUSUAL = ("dark", "chair")


def build_corpus(d: Path, n_clean: int, n_defect: int, seed: int = 7):
    """[(object_id, path, defect or 'clean')] for the main dataset, the small one and the unlit one."""
    rng = np.random.default_rng(seed)
    main, small, unlit = [], [], []
    for i in range(n_clean):
        main.append((f"clean/shape{i:02d}", write_obj(simple_shape(rng), d / f"clean{i:02d}.obj"), "clean"))
    for name in SHIPPED:
        main.append((f"clean/{name}", asset_path(name), "clean"))
    for name, kind in UNSCORED.items():
        main.append((f"{kind}/{name}", asset_path(name), kind))
    for i in range(n_defect):
        main.append((f"slab/{i}", write_obj(on_slab(simple_shape(rng)), d / f"slab{i}.obj"), "slab"))
        main.append((f"pair/{i}", write_obj(separated_pair(simple_shape(rng), simple_shape(rng), gap=1.2),
                                            d / f"pair{i}.obj"), "pair"))
        main.append((f"black/{i}", write_obj(simple_shape(rng), d / f"black{i}.obj", color=(0, 0, 0)), "black"))
        main.append((f"white/{i}", write_obj(simple_shape(rng), d / f"white{i}.obj", color=(1, 1, 1),
                                             emission=(1, 1, 1)), "white"))
        main.append((f"misaligned/{i}", write_obj(simple_shape(rng), d / f"mis{i}.obj"), "misaligned"))
        small.append((f"small/{i}", write_obj(simple_shape(rng), d / f"small{i}.obj"), "small"))
    rng = np.random.default_rng(seed + 1)  # its own stream: the objects above stay as they were
    for i in range(n_defect):
        unlit.append((f"unlit/{i}", write_obj(simple_shape(rng), d / f"unlit{i}.obj"), "unlit"))
        line = tuple(int(c) for c in rng.integers(120, 256, size=3))
        main.append((f"dark/{i}", write_textured_obj(simple_shape(rng), d / f"dark{i}.obj",
                                                     grid_texture(line=line, width=2 + i % 3)), "dark"))
        main.append((f"chair/{i}", write_obj(wire_chair(leg_width=float(rng.uniform(0.006, 0.014))),
                                             d / f"chair{i}.obj"), "chair"))
    return main, small, unlit


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--clean", type=int, default=20, help="procedural clean objects (plus the 7 shipped meshes)")
    ap.add_argument("--per-defect", type=int, default=6)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep", action="store_true", help="keep the rendered datasets (their path is printed)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-qc-"))
    main_objs, small_objs, unlit_objs = build_corpus(tmp / "in", args.clean, args.per_defect)
    base = load_spec("test")
    # Lights that leave a plain grey (0.8) object unclipped: "white" is then the only
    # over-exposed kind by construction (the exposure rule is off, as in `test`).
    spec = dataclasses.replace(base, image=dataclasses.replace(base.image, width=96, height=96),
                               render=dataclasses.replace(base.render, samples=8),
                               lights=dataclasses.replace(base.lights, energy_w=(1.0, 3.0), sun_strength=(0.2, 0.8),
                                                          world_strength=(0.3, 0.5)),
                               job=dataclasses.replace(base.job, views=args.views))
    small_spec = dataclasses.replace(spec, camera=dataclasses.replace(spec.camera, fill=(0.08, 0.1)))
    unlit_spec = dataclasses.replace(spec, lights=dataclasses.replace(
        spec.lights, energy_w=(0.02, 0.05), sun_strength=(0.001, 0.002), world_strength=(0.001, 0.003)))
    os.environ["ORGDATA_FAULT_INJECT"] = ",".join(f"misalign:{o}" for o, _, k in main_objs if k == "misaligned")
    t0 = time.perf_counter()
    truth = {}
    indexes = []
    for name, objs, sp in (("main", main_objs, spec), ("small", small_objs, small_spec),
                           ("unlit", unlit_objs, unlit_spec)):
        assets = [Asset(o, str(p)) for o, p, _ in objs]
        truth.update({o: k for o, _, k in objs})
        s = render_dataset([], tmp / name, sp, seed=0, workers=args.workers, renderer="blender",
                           progress=False, assets=assets)
        if s.failures:
            raise SystemExit(f"{name}: {len(s.failures)} objects failed to render: {s.failures[:3]}")
        run_qc(tmp / name, tmp / f"{name}.parquet", load_rules())
        indexes.append(tmp / f"{name}.parquet")
    wall = time.perf_counter() - t0
    import pyarrow.parquet as pq

    all_rows = [r for p in indexes for r in pq.read_table(p).to_pylist()]
    rows = [r for r in all_rows if truth[r["object_id"]] not in UNSCORED.values()]
    rep = Report("qc", "Quality filter: precision and recall of every rule on a labelled corpus",
                 description=__doc__.split("\n\n    .venv")[0])
    table = []
    all_met = True
    for rule, defects in TARGETS.items():
        scored = [r for r in rows if truth[r["object_id"]] not in IGNORED.get(rule, ())]
        pos = np.array([truth[r["object_id"]] in defects for r in scored])
        hit = np.array([rule in r["failed_rules"] for r in scored])
        tp, fp, fn = int((pos & hit).sum()), int((~pos & hit).sum()), int((pos & ~hit).sum())
        prec = tp / (tp + fp) if tp + fp else float("nan")
        rec = tp / (tp + fn) if tp + fn else float("nan")
        met = prec >= 0.95 and rec >= 0.95
        all_met &= met
        fp_kinds = sorted({truth[r["object_id"]] for r, p, h in zip(scored, pos, hit) if h and not p})
        for r, p, h in zip(scored, pos, hit):
            if h != p:
                print(f"{rule}: {'FP' if h else 'FN'} {r['object_id']}:{r['view']}",
                      {k: r.get(k) for k in ("mask_fraction", "alpha_iou", "clipped_fraction", "dark_fraction",
                                             "luminance_std", "mask_components", "ground_contact_fraction", "light_level",
                                             "bodies")})
        table.append([rule, ", ".join(sorted(defects)), int(pos.sum()), tp, fp, fn, round(prec, 3), round(rec, 3),
                      ", ".join(fp_kinds) or "-"])
        rep.summary(f"qc rule `{rule}` (catches {', '.join(sorted(defects))})", "precision and recall ≥ 0.95",
                    f"{prec:.3f}, {rec:.3f} ({tp} TP, {fp} FP, {fn} FN of {len(scored)} views)", met=met)
    unusual = [r for r in rows if truth[r["object_id"]] in UNUSUAL]
    for k in UNUSUAL:
        rs = [r for r in unusual if truth[r["object_id"]] == k]
        kept = sum(r["keep"] for r in rs)
        rep.summary(f"qc keeps sound `{k}` objects ({'black texture, bright lines' if k == 'dark' else 'sub-pixel wire legs'})",
                    "every view kept", f"{kept} of {len(rs)} views kept", met=kept == len(rs))
        all_met &= kept == len(rs)
    defects = [r for r in rows if truth[r["object_id"]] not in ("clean",) + UNUSUAL]
    caught = sum(not r["keep"] for r in defects)
    rep.summary("qc drops every defect view (by any rule)", "every defect view dropped",
                f"{caught} of {len(defects)} views dropped", met=caught == len(defects))
    all_met &= caught == len(defects)
    rep.table("Per rule, per view", ["rule", "meant to catch", "positive views", "TP", "FP", "FN", "precision",
                                     "recall", "false positives from"], table)
    # what each kind of object triggered
    kinds = sorted(set(truth.values()))
    per_kind = []
    for k in kinds:
        rs = [r for r in all_rows if truth[r["object_id"]] == k]
        counts = defaultdict(int)
        for r in rs:
            for f in r["failed_rules"]:
                counts[f] += 1
        per_kind.append([k + (" (not scored)" if k in UNSCORED.values() else ""),
                         len({r["object_id"] for r in rs}), len(rs), sum(r["keep"] for r in rs),
                         ", ".join(f"{f} {v}" for f, v in sorted(counts.items())) or "-"])
    rep.table("What each kind of object triggered", ["objects", "count", "views", "views kept", "rules failed (views)"],
              per_kind)
    clean = [r for r in rows if truth[r["object_id"]] in ("clean",) + UNUSUAL]
    iou = np.array([r["alpha_iou"] for r in clean], dtype=float)
    rep.table("Measures of the sound views (clean, dark, chair)", ["measure", "min", "median", "max"], [
        [c, float(np.nanmin(v)), float(np.nanmedian(v)), float(np.nanmax(v))]
        for c, v in (("alpha_iou", iou), ("mask_fraction", np.array([r["mask_fraction"] for r in clean])),
                     ("light_level", np.array([r.get("light_level", np.nan) for r in clean], dtype=float)),
                     ("bodies", np.array([r.get("bodies", np.nan) for r in clean], dtype=float)),
                     ("clipped_fraction", np.array([r["clipped_fraction"] for r in clean], dtype=float)),
                     ("dark_fraction", np.array([r["dark_fraction"] for r in clean], dtype=float)),
                     ("luminance_std", np.array([r["luminance_std"] for r in clean], dtype=float)),
                     ("mask_components", np.array([r["mask_components"] for r in clean], dtype=float)),
                     ("ground_contact_fraction", np.array([r["ground_contact_fraction"] for r in clean], dtype=float)))])
    n_obj = len(truth)
    rep.text(f"{n_obj} objects ({sum(v in ('clean',) + UNUSUAL for v in truth.values())} sound), {len(rows)} views at "
             f"96², {spec.render.samples} spp, rendered and checked in {wall:.0f} s with {args.workers} workers. "
             + ("Every rule reaches precision and recall ≥ 0.95." if all_met else
                "Not every rule reaches 0.95: see the table for where the false positives come from."))
    rep.write()
    if args.keep:
        print(f"datasets kept under {tmp}")
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    print("\n".join(" | ".join(map(str, r)) for r in table))
    return 0 if all_met else 1


if __name__ == "__main__":
    sys.exit(main())
