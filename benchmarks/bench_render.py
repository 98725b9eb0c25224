"""`orgdata render` throughput vs a one-Blender-process-per-object loop, and bytes per view.

Side by side on the same objects and spec (preview.toml, 256², 16 spp, Cycles CPU):
- orgdata: warm Blender per loky worker, 1 and 2 workers;
- baseline: a fresh Python + bpy process per object (how the public Objaverse render scripts
  work: `blender -b -P render.py -- obj`), doing the same work (import, render, trace, write),
  run 1 and 2 at a time.
Also bytes per stored view at 256² (preview) and 512² (paper spec, 1 view of 2 objects).
Writes docs/benchmarks/render.json; then format 4 vs format 5 bytes per 512² paper-spec view on
the same rendered views (3 objects × 2 views; docs/benchmarks/render_bytes.json, alone with
``--bytes-only``).

    .venv/bin/python benchmarks/bench_render.py [--views N] [--objects N]
    .venv/bin/python benchmarks/bench_render.py --bytes-only --objects 3 --views 2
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

import pyarrow.parquet as pq  # noqa: E402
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
    from orgdata.pools import reusable_executor

    # A fresh pool, so that every run pays its workers' `import bpy` as a real run does.
    reusable_executor(workers, timeout=120).shutdown(wait=True)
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
        task = {"root": str(out), "object_id": a.object_id, "source": a.source, "spec": plan.spec,
                "seed": 0, "renderer": "blender", "spec_hash": plan.spec_hash}
        p = subprocess.run([sys.executable, "-c", _ONE, json.dumps(task)], capture_output=True,
                           text=True, check=True)
        return json.loads(p.stdout.strip().splitlines()[-1])

    t0 = time.perf_counter()
    with ThreadPoolExecutor(workers) as ex:
        res = list(ex.map(one, assets))
    for s in range(plan.num_shards):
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


def label_bytes(tmp: Path, n_objects: int, views: int) -> None:
    """Bytes per stored 512² paper-spec view, format 4 and format 5 side by side on the same
    rendered views: each object is rendered once (in this process, Blender + the tracer, as a
    worker does) and every row is kept twice, its labels encoded in the format-5 layout (what the
    renderer writes) and in the full format-4 layout from the same traced float64 labels (and the
    same shadow matte); RGB PNG and every other column identical. Writes render_bytes.json."""
    import pyarrow as pa

    import orgdata.pipeline.worker as worker
    from orgdata.dataset import format as fmt
    from orgdata.dataset.store import DatasetStore, write_shard

    src = tmp / "bytes-in"
    shutil.copytree(ROOT / "orgdata" / "assets" / "demo", src)
    assets = discover_assets([src])[:n_objects]
    spec = load_spec("paper").with_overrides(views=views, device="cpu")
    plan = make_plan(assets, spec, 0, "blender")
    out = tmp / "bytes-ds"
    store = DatasetStore(out)
    store.write_or_check_plan(plan)
    store.ensure_manifest(plan)
    full: dict = {}
    build = worker.row_to_record

    def both(row, labels_exr=None):  # the renderer's record, and the same labels in format 4
        full[(row.object_id, int(row.view))] = fmt.encode_labels(row.labels, full=True)
        return build(row, labels_exr)

    worker.row_to_record = both
    t0 = time.perf_counter()
    try:
        for a in assets:
            r = worker.render_object(worker.ObjectTask(str(out), a.object_id, a.source, plan.spec, 0,
                                                       "blender", spec_hash=plan.spec_hash))
            if r.status != "done":
                raise SystemExit(f"{a.object_id}: {r.status} {r.reason}")
    finally:
        worker.row_to_record = build
    for sh in range(plan.num_shards):
        store.finalize_shard(plan, sh, spec.job.row_group_rows)
    wall = time.perf_counter() - t0
    t5 = pa.concat_tables([pq.read_table(p) for p in sorted((out / "shards").glob("*.parquet"))])
    keys = list(zip(t5["object_id"].to_pylist(), t5["view"].to_pylist()))
    i = t5.schema.get_field_index("labels_exr")
    t4 = t5.set_column(i, t5.schema.field(i), pa.array([full[k] for k in keys], pa.binary()))
    t4 = t4.replace_schema_metadata({"orgdata_format": "4"})
    sizes = {}
    for name, t in (("format 4 (full layout)", t4), ("format 5", t5)):
        p = tmp / f"{name.split()[1]}.parquet"
        write_shard(t, p, tmp, spec.job.row_group_rows)
        n = t.num_rows
        png = sum(len(fmt.rgb_png_of({"rgb_png": x})) for x in t["rgb_png"].to_pylist()) / n
        exr = sum(len(x) for x in t["labels_exr"].to_pylist()) / n
        sizes[name] = (png, exr, p.stat().st_size / n)
    chans: dict[str, list] = {}
    recs5 = t5.to_pylist()
    for rec in recs5:
        import io

        import OpenEXR

        for k, c in OpenEXR.File(io.BytesIO(rec["labels_exr"]), separate_channels=True).channels().items():
            one = {"compression": OpenEXR.PXR24_COMPRESSION, "type": OpenEXR.scanlineimage}
            b = io.BytesIO()
            OpenEXR.File(one, {k: c.pixels}).write(b)
            chans.setdefault(k, []).append(len(b.getvalue()))
    bits = [int(fmt.exr_header(r["labels_exr"]).get("orgdata_depth_bits", 15)) for r in recs5]
    (_, e4, v4), (_, e5, v5) = sizes["format 4 (full layout)"], sizes["format 5"]
    ratio = v5 / v4
    rep = Report("render_bytes", "Bytes per stored view at 512²: format 4 vs format 5 (paper spec)", description=(
        f"{len(assets)} objects (the bundled demo assets, `orgdata/assets/demo`) × {views} views rendered once at "
        f"the paper spec (`paper.toml`: 512², {spec.render.samples} spp + OIDN, HDRI + lights, contact shadows, "
        "Cycles CPU), in this process as a render worker does (`orgdata.pipeline.worker.render_object`). Every "
        "row is kept twice: as the renderer writes it (format 5: the EXR stores the depths, rounded per view to "
        "the fewest mantissa bits that keep derived pixel heights within 0.04 px of the traced ones, the mask and "
        "the 8-bit shadow matte) and with the same traced float64 labels and matte encoded in the full format-4 "
        "layout (all 9 channels, PXR24). The RGB PNG and every other column are the same bytes; both tables are "
        "written with the shard writer (`orgdata.dataset.store.write_shard`). Bytes per view = shard file bytes / "
        f"rows. Render wall time {wall:.0f} s (load average {os.getloadavg()[0]:.1f})."))
    rep.table("Bytes per stored view (mean over the views)", ["layout", "RGB PNG / view", "label EXR / view",
                                                              "shard bytes / view", "vs format 4"],
              [[k, f"{p / 1e3:.1f} KB", f"{e / 1e3:.1f} KB", f"{v / 1e3:.1f} KB", f"{100 * v / v4:.0f} %"]
               for k, (p, e, v) in sizes.items()])
    rep.table("Format 5 EXR channels, each alone (PXR24, KB / view)", ["channel", "KB / view"],
              [[k, f"{sum(v) / len(v) / 1e3:.1f}"] for k, v in sorted(chans.items())],
              note="Depth mantissa bits chosen per view: " + ", ".join(map(str, bits)) + ".")
    rep.summary("bytes per 512² paper-spec view, format 5 vs format 4 (same views, RGB unchanged)", "≤ 50 %",
                f"{100 * ratio:.0f} % ({v5 / 1e3:.0f} KB vs {v4 / 1e3:.0f} KB; label EXR {e5 / 1e3:.0f} KB vs "
                f"{e4 / 1e3:.0f} KB)", met=ratio <= 0.5)
    rep.write()
    print(f"format 5 / format 4 bytes per view: {100 * ratio:.1f} %", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--objects", type=int, default=12)
    ap.add_argument("--bytes-only", action="store_true",
                    help="Only the format 4 vs 5 bytes at 512² (render_bytes.json): --objects (≤ the demo "
                         "assets) × --views, paper spec")
    args = ap.parse_args()
    if args.bytes_only:
        tmp = Path(tempfile.mkdtemp(prefix="bench-render-bytes-"))
        try:
            label_bytes(tmp, args.objects, args.views)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return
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
    label_bytes(tmp, 3, 2)
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
