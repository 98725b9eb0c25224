"""`orgdata render` throughput vs a one-Blender-process-per-object loop, and bytes per view.

Side by side on the same objects and spec (preview.toml, 256², 16 spp, Cycles CPU):
- orgdata: warm Blender per loky worker, 1 and 2 workers;
- baseline: a fresh Python + bpy process per object (how the public Objaverse render scripts
  work: `blender -b -P render.py -- obj`), doing the same work (import, render, trace, write),
  run 1 and 2 at a time.
Also bytes per stored view at 256² (preview) and 512² (paper spec, 1 view of 2 objects).
Writes docs/benchmarks/render.json.

    .venv/bin/python benchmarks/bench_render.py [--views N] [--objects N]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _report import Report  # noqa: E402
from orgdata.dataset.format import rgb_png_of  # noqa: E402
from orgdata.dataset.reader import Dataset  # noqa: E402
from orgdata.geometry.shapes import write_procedural_assets  # noqa: E402
from orgdata.meshes import discover_assets  # noqa: E402
from orgdata.pipeline.run import make_plan, render_dataset  # noqa: E402
from orgdata.spec import load_spec  # noqa: E402

_ONE = """
import json, sys
from orgdata.pipeline.worker import ObjectTask, render_object
t = ObjectTask(**json.loads(sys.argv[1]))
r = render_object(t)
print(json.dumps({"status": r.status, "render_s": r.render_s, "seconds": r.seconds}))
"""


def _inputs(tmp: Path, n_objects: int) -> Path:
    src = tmp / "in"
    shutil.copytree(ROOT / "orgdata" / "assets" / "demo", src)
    extra = max(0, n_objects - len(discover_assets([src])))
    if extra:
        write_procedural_assets(src / "more", extra, seed=11)
    return src


#: Goals: speed-up over one process per object, share of wall time outside the render call,
#: bytes per stored 256² view.
MIN_SPEEDUP, MAX_OUTSIDE, MAX_VIEW_BYTES = 1.5, 0.10, 200e3


def ours(src, out, spec, workers):
    """(wall s, views, seconds inside render calls, share of warm worker time outside them).

    "Warm" leaves out each worker process's first object, whose time includes ``import bpy``
    and the first Cycles start: what is left is the steady state of a long run."""
    from joblib.executor import get_memmapping_executor

    # A fresh pool, so that every run pays its workers' `import bpy` as a real run does.
    get_memmapping_executor(workers, timeout=120).shutdown(wait=True)
    t0 = time.perf_counter()
    s = render_dataset([src], out, spec, seed=0, workers=workers, renderer="blender", progress=False)
    wall = time.perf_counter() - t0
    if s.failed:
        raise SystemExit(f"orgdata render failed on {s.failed} objects:\n{s.table()}")
    seen, warm = set(), []
    for r in s.results:  # in completion order: a worker's first result is its first object
        if r.pid in seen:
            warm.append(r)
        seen.add(r.pid)
    warm_out = 1 - sum(r.render_s for r in warm) / sum(r.seconds for r in warm) if warm else float("nan")
    return wall, s.views, s.render_s, warm_out


def baseline(src, out, spec, workers):
    from orgdata.dataset.store import DatasetStore

    assets = discover_assets([src])
    plan = make_plan(assets, spec, 0, "blender")
    store = DatasetStore(out)
    store.write_or_check_plan(plan)
    store.ensure_manifest(plan)

    def one(a):
        task = {"root": str(out), "object_id": a.object_id, "source": a.source, "spec": plan["spec"],
                "seed": 0, "renderer": "blender", "spec_hash": plan["spec_hash"]}
        p = subprocess.run([sys.executable, "-c", _ONE, json.dumps(task)], capture_output=True,
                           text=True, check=True)
        return json.loads(p.stdout.strip().splitlines()[-1])

    t0 = time.perf_counter()
    with ThreadPoolExecutor(workers) as ex:
        res = list(ex.map(one, assets))
    for s in range(plan["num_shards"]):
        store.finalize_shard(plan, s, spec.job.row_group_rows)
    wall = time.perf_counter() - t0
    return wall, spec.job.views * sum(r["status"] == "done" for r in res), sum(r["render_s"] for r in res)


def bytes_per_view(root) -> tuple[float, float, float]:
    ds = Dataset(root)
    recs = list(ds.records(columns=["rgb_png", "labels_exr"]))
    png = sum(len(rgb_png_of(r)) for r in recs) / len(recs)
    exr = sum(len(r["labels_exr"]) for r in recs) / len(recs)
    files = sum(p.stat().st_size for p in ds.shard_paths) / len(recs)
    return png, exr, files


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--objects", type=int, default=12)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-render-"))
    src = _inputs(tmp, args.objects)
    n_obj = len(discover_assets([src]))
    spec = load_spec("preview").with_overrides(views=args.views, device="cpu")
    W = spec.image.width
    rep = Report("render", "Render throughput: `orgdata render` vs one Blender process per object",
                 description=(
        f"The same {n_obj} objects (the bundled demo assets in `orgdata/assets/demo` + procedural shapes), "
        f"the same spec (`preview.toml`: {W}², {spec.render.samples} spp, Cycles CPU, {args.views} views per "
        "object) and the same work per object (import, renders, trace, labels, encode, stage, commit "
        "shards), run side by side in one script:\n\n"
        "- **orgdata**: `render_dataset`, one warm Blender per loky worker, labels traced and encoded on a "
        "side thread while Cycles renders.\n"
        "- **per-process**: a fresh `python + import bpy` process per object running the same "
        "`render_object` task (how the public Objaverse scripts work: `blender -b -P script.py` per "
        "object), 1 or 2 at a time.\n"
        "- \"time outside render\" = 1 − (time inside the renderer's render call, i.e. Cycles + reading "
        "its image) / (workers × wall). It includes the workers' first `import bpy` and the driver. "
        "\"warm\" = the same share of worker time for every object after each worker's first one "
        "(the steady state of a long run).\n\n"
        "Bytes per stored view = Parquet shard bytes / rows (RGB PNG + EXR labels + camera columns), at "
        f"{W}² (preview) and 512² (paper spec, 1 view of 2 objects); the label channels' precision is "
        "given in docs/format.md."))
    rows = []
    for workers in (1, 2):
        load = os.getloadavg()[0]  # other processes' load skews the wall-time ratios: show it
        w_o, v_o, r_o, warm_o = ours(src, tmp / f"ours{workers}", spec, workers)
        print(f"orgdata, {workers} worker(s): {w_o:.1f} s", flush=True)
        w_b, v_b, r_b = baseline(src, tmp / f"base{workers}", spec, workers)
        print(f"per-process, {workers} at a time: {w_b:.1f} s", flush=True)
        rows.append(dict(workers=workers, load=load, ipm=60 * v_o / w_o, out=1 - r_o / (workers * w_o), warm=warm_o,
                         ipm_b=60 * v_b / w_b, out_b=1 - r_b / (workers * w_b), x=(v_o / w_o) / (v_b / w_b)))
    rep.table(f"{n_obj} objects × {args.views} views, spec preview ({W}², {spec.render.samples} spp, Cycles CPU)",
              ["workers", "load average at start", "orgdata img/min", "orgdata time outside render",
               "… warm objects", "per-process img/min", "per-process time outside render", "speed-up"],
              [[r["workers"], f"{r['load']:.1f}", f"{r['ipm']:.1f}", f"{100 * r['out']:.0f} %", f"{100 * r['warm']:.0f} %",
                f"{r['ipm_b']:.1f}", f"{100 * r['out_b']:.0f} %", f"{r['x']:.2f}×"] for r in rows])

    png, exr, per = bytes_per_view(tmp / "ours1")
    out512 = tmp / "paper"
    paper = load_spec("paper").with_overrides(views=1, device="cpu")
    render_dataset([src], out512, paper, seed=0, workers=2, limit=2, renderer="blender", progress=False)
    png5, exr5, per5 = bytes_per_view(out512)
    P = paper.image.width
    rep.table("Bytes per stored view", ["size", "spec", "PNG / view", "EXR labels / view", "shard bytes / view"],
              [[f"{W}²", "preview", f"{png / 1e3:.1f} KB", f"{exr / 1e3:.1f} KB", f"{per / 1e3:.1f} KB"],
               [f"{P}²", f"paper ({paper.render.samples} spp{' + denoise' if paper.render.denoise else ''})",
                f"{png5 / 1e3:.1f} KB", f"{exr5 / 1e3:.1f} KB", f"{per5 / 1e3:.1f} KB"]])
    shutil.rmtree(tmp, ignore_errors=True)

    xs = [r["x"] for r in rows]
    warm = max(r["warm"] for r in rows)
    outs = [f"{100 * o:.0f}" for o in sorted(r["out"] for r in rows)]
    span = outs[0] if outs[0] == outs[-1] else f"{outs[0]}–{outs[-1]}"
    rep.summary(f"`orgdata render` vs one Blender process per object (preview, {W}²)", f"≥ {MIN_SPEEDUP:g}×",
                ", ".join(f"{r['x']:.2f}× ({r['workers']} worker{'s' if r['workers'] > 1 else ''})"
                          for r in rows), met=min(xs) >= MIN_SPEEDUP)
    rep.summary("wall time outside Blender's render call", f"≤ {100 * MAX_OUTSIDE:.0f} %",
                f"{100 * warm:.0f} % warm steady state; {span} % over a "
                f"{n_obj}-object run including each worker's `import bpy`", met=warm <= MAX_OUTSIDE)
    rep.summary(f"bytes per {W}² view (RGB + all labels)", f"≤ {MAX_VIEW_BYTES / 1e3:.0f} KB",
                f"{per / 1e3:.0f} KB ({P}² paper spec: {per5 / 1e3:.0f} KB)", met=per <= MAX_VIEW_BYTES)
    r1, r2 = rows
    gain = r2["ipm"] / r1["ipm"]
    cpus = os.cpu_count() or 1
    loads = [r["load"] for r in rows]
    quiet = max(loads) < cpus
    rep.text(f"`orgdata render` is {r1['x']:.2f}× (1 worker) and {r2['x']:.2f}× (2 workers) as fast as one "
             f"process per object (goal ≥ {MIN_SPEEDUP:g}×: {'met' if min(xs) >= MIN_SPEEDUP else '**not met**'}). "
             f"A second worker gives {gain:.2f}× the images/min of one"
             + (": Cycles already renders on every core, so parallel objects add little."
                if 1 <= gain < 1.3 and quiet else ".")
             + ("" if quiet else f" The machine was loaded by other processes (load average "
                f"{min(loads):.1f}–{max(loads):.1f} on {cpus} cores at the start of the runs), so these "
                "wall-time ratios are noisy; the shares of time outside the render call (each process's own "
                "clock) are less affected, the bytes per view not at all.")
             + f" Warm objects spend {100 * r1['warm']:.0f} % (1 worker) / {100 * r2['warm']:.0f} % (2 workers) "
             f"of their time outside the render call (goal ≤ {100 * MAX_OUTSIDE:.0f} %: "
             f"{'met' if warm <= MAX_OUTSIDE else '**not met**'}). A {W}² view takes {per / 1e3:.0f} KB "
             f"(goal ≤ {MAX_VIEW_BYTES / 1e3:.0f} KB: {'met' if per <= MAX_VIEW_BYTES else '**not met**'}), "
             f"{100 * exr / (png + exr):.0f} % of it the EXR labels.")
    rep.write()


if __name__ == "__main__":
    main()
