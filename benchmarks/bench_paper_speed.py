"""The paper spec end to end: the settings it had before issue 27 vs now, through
`orgdata render` itself, side by side on the same objects and views.

- **before**: the paper spec before issue 27 (32 spp + OIDN with prefilter NONE over the whole
  frame, the contact-shadow render at half size and 8 spp); the spec keys ``crop_to_object =
  false``, ``samples = 32``, ``shadow_scale = 0.5``, ``shadow_method = "cycles"`` reproduce it;
- **now**: `render_specs/paper.toml` as shipped;
- **now, Cycles shadow** (``--cycles-shadow``): paper.toml with ``shadow_method = "cycles"``, the
  quarter-size shadow render instead of the traced matte (what the traced matte saves).

Both are rendered by `render_dataset` with one worker at 512² on the licensed test meshes plus
procedural shapes (environment maps plus lights, contact shadows and the exposure rule in
both); CPU seconds per view come from the worker processes (import share, render, shadow,
exposure, labels, encode, commit), images/min from the worker's own time. The paper-size line
scales the measured CPU seconds and bytes per view to the paper's 3.36M views. Writes
docs/benchmarks/paper_speed.json.

    .venv/bin/python benchmarks/bench_paper_speed.py [--objects 6] [--views 1] [--repeats 2] [--cycles-shadow]
"""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _report import Report, asset_path  # noqa: E402
from orgdata.geometry.shapes import write_procedural_assets  # noqa: E402
from orgdata.pipeline.run import render_dataset  # noqa: E402
from orgdata.spec import load_spec  # noqa: E402

ASSETS = ["spot.obj", "Fox.glb", "BoxTextured.glb", "alien.glb", "penguin.obj"]


#: The paper's dataset: 560k objects × 6 views (the ORG paper's size).
PAPER_VIEWS = 3_360_000
GOAL_CPU_RATIO = 0.5


def write_inputs(src: Path, objects: int) -> list[Path]:
    """The bench's objects in folder ``src``: the first ``objects - 1`` of :data:`ASSETS` (at
    least one; spot.obj with its material and texture) and procedural shapes for the rest (at
    least one). Returns the mesh files."""
    src.mkdir(parents=True)
    sources = []
    for name in ASSETS[:max(1, min(len(ASSETS), objects - 1))]:
        shutil.copy2(asset_path(name), src / name)
        if name == "spot.obj":  # its material and texture
            for side in ("cow.mtl", "cow_texture.png"):
                shutil.copy2(asset_path(side), src / side)
        sources.append(src / name)
    return sources + write_procedural_assets(src / "shapes", max(1, objects - len(sources)), seed=5)


def before_spec(now):
    """The paper spec's render settings before issue 27 (from its git history)."""
    r = dataclasses.replace(now.render, samples=32, denoise=True, denoise_prefilter="NONE", denoise_quality="HIGH",
                            adaptive_threshold=0.0, light_tree=True, contact_shadows=True, shadow_samples=8,
                            shadow_scale=0.5, shadow_denoise=True, crop_to_object=False, shadow_method="cycles",
                            exact_rim_alpha=False)
    return dataclasses.replace(now, name="paper-before", render=r)


def run(src: Path, out: Path, spec) -> dict:
    t0 = time.perf_counter()
    s = render_dataset([src], out, spec, workers=1, device="cpu", progress=False)
    wall = time.perf_counter() - t0
    assert s.exit_code == 0, s.table()
    work = sum(r.seconds for r in s.results)
    cpu = sum(getattr(r, "cpu_s", 0.0) for r in s.results)
    nbytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"views": s.views, "wall_s": wall, "worker_s": work, "cpu_s": cpu, "bytes_per_view": nbytes / s.views,
            "images_per_min": 60.0 * s.views / work if work else 0.0,
            "cpu_s_per_view": cpu / s.views if s.views else float("nan")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=6)
    ap.add_argument("--views", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2, help="interleaved before/now pairs")
    ap.add_argument("--cycles-shadow", action="store_true",
                    help="also paper.toml with shadow_method = \"cycles\" (the shadow render instead of the traced matte)")
    args = ap.parse_args()
    rep = Report("paper_speed", "The paper spec end to end: before vs after issue 27",
                 description=__doc__.split("\n\n", 1)[1].rsplit("\n\n", 1)[0])
    tmp = Path(tempfile.mkdtemp(prefix="bench-paper-speed-"))
    src = tmp / "in"
    write_inputs(src, args.objects)
    now = load_spec("paper").with_overrides(views=args.views)
    before = before_spec(now)
    # paper.toml with the contact shadow rendered by Cycles (quarter size), as before the traced matte
    cycles_shadow = dataclasses.replace(now, render=dataclasses.replace(now.render, shadow_method="cycles"))
    rows, res = [], {}
    for k in range(args.repeats):
        for label, spec in (("before", before), ("now", now), ("now, Cycles shadow", cycles_shadow))[:3 if args.cycles_shadow else 2]:
            tag = f"{label} ({k + 1})"
            r = run(src, tmp / f"{label}_{k}", spec)
            res.setdefault(label, []).append(r)
            rows.append([tag, r["views"], f"{r['images_per_min']:.2f}", f"{r['cpu_s_per_view']:.2f}",
                         f"{r['bytes_per_view'] / 1e3:.0f}", f"{r['worker_s']:.0f}", f"{r['wall_s']:.0f}"])
    rep.table("Interleaved runs (one worker, 512², Cycles CPU)",
              ["settings", "views", "images/min (worker time)", "CPU s / view", "KB / view", "worker s", "wall s"],
              rows)
    ipm = {k: sum(x["images_per_min"] for x in v) / len(v) for k, v in res.items()}
    cpv = {k: sum(x["cpu_s_per_view"] for x in v) / len(v) for k, v in res.items()}
    bpv = {k: sum(x["bytes_per_view"] for x in v) / len(v) for k, v in res.items()}
    ratio = cpv["now"] / cpv["before"]
    rep.summary("paper spec end to end (`orgdata render`, 512²): CPU per view now ÷ before issue 27",
                f"≤ {GOAL_CPU_RATIO:g}×", f"{ratio:.2f}× ({cpv['now']:.2f} vs {cpv['before']:.2f} CPU s per view)",
                met=ratio <= GOAL_CPU_RATIO)
    hours = {k: v * PAPER_VIEWS / 3600.0 for k, v in cpv.items()}
    tb = {k: v * PAPER_VIEWS / 1e12 for k, v in bpv.items()}
    rep.summary(f"paper-size dataset ({PAPER_VIEWS / 1e6:.2f}M views of 512², this CPU)", "≤ 3,000 CPU-hours",
                f"{hours['now']:,.0f} CPU-hours, {tb['now']:.2f} TB (before: {hours['before']:,.0f} CPU-hours, "
                f"{tb['before']:.2f} TB)", met=hours["now"] <= 3000)
    rep.text(f"Averaged over {args.repeats} interleaved run(s) each: CPU seconds per view {cpv['before']:.2f} before, "
             f"{cpv['now']:.2f} now ({ratio:.2f}×); {ipm['before']:.2f} → {ipm['now']:.2f} images/min of worker time; "
             f"{bpv['before'] / 1e3:.0f} → {bpv['now'] / 1e3:.0f} KB per view. At the paper's size "
             f"({PAPER_VIEWS:,} views) that is {hours['before']:,.0f} → {hours['now']:,.0f} CPU-hours and "
             f"{tb['before']:.2f} → {tb['now']:.2f} TB.")
    if "now, Cycles shadow" in cpv:
        c = cpv["now, Cycles shadow"]
        rep.summary("the traced contact shadow end to end: CPU per view, paper.toml ÷ paper.toml with the Cycles "
                    "shadow render", "< 1×", f"{cpv['now'] / c:.2f}× ({cpv['now']:.2f} vs {c:.2f} CPU s per view; "
                    f"{c / cpv['before']:.2f}× before issue 27 with the shadow render)", met=cpv["now"] < c)
    rep.text("On a GPU node (Cycles OptiX/CUDA, not measurable here) we expect the same relative gain from "
             "`crop_to_object` (a border render is a device-independent Cycles feature: fewer pixels "
             "sampled and denoised) and from the smaller shadow render, but a smaller absolute share: on "
             "a GPU the per-render fixed costs (scene sync, the EXR of the light passes, PNG encode, "
             "labels on the CPU) weigh more than the samples, so the CPU-side work per view, not "
             "Cycles, would bound the throughput. That is an expectation, not a measurement.")
    rep.figures["paper_speed"] = {"runs": res, "images_per_min": ipm, "cpu_s_per_view": cpv,
                                  "bytes_per_view": bpv, "ratio": ratio, "paper_cpu_hours": hours, "paper_tb": tb}
    rep.write()
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
