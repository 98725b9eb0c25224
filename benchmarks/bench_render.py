"""`orgdata render` throughput vs a one-Blender-process-per-object loop, and bytes per view.

Side by side on the same objects and spec (preview.toml, 256², 16 spp, Cycles CPU):
- orgdata: warm Blender per loky worker, 1 and 2 workers;
- baseline: a fresh Python + bpy process per object (how the public Objaverse render scripts
  work: `blender -b -P render.py -- obj`), doing the same work (import, render, trace, write),
  run 1 and 2 at a time.
Also bytes per stored view at 256² (preview) and 512² (paper spec, 1 view of 2 objects).

    .venv/bin/python benchmarks/bench_render.py [--views N] [--objects N]
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orgdata.dataset.reader import Dataset  # noqa: E402
from orgdata.geometry.shapes import write_procedural_assets  # noqa: E402
from orgdata.pipeline.assets import discover_assets  # noqa: E402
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


def ours(src, out, spec, workers):
    t0 = time.perf_counter()
    s = render_dataset([src], out, spec, seed=0, workers=workers, renderer="blender", progress=False)
    wall = time.perf_counter() - t0
    return wall, s.views, s.render_s


def baseline(src, out, spec, workers):
    from orgdata.dataset.store import DatasetStore

    assets = discover_assets([src])
    plan = make_plan(assets, spec, 0, "blender")
    store = DatasetStore(out)
    store.write_or_check_plan(plan)
    store.ensure_manifest(plan)

    def one(a):
        task = {"root": str(out), "object_id": a.object_id, "source": a.source, "spec": plan["spec"],
                "seed": 0, "renderer": "blender", "device": "cpu"}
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
    png = sum(len(r["rgb_png"]) for r in recs) / len(recs)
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
    spec = load_spec("preview").with_overrides(views=args.views, device="cpu")
    rows = []
    for workers in (1, 2):
        w_o, v_o, r_o = ours(src, tmp / f"ours{workers}", spec, workers)
        w_b, v_b, r_b = baseline(src, tmp / f"base{workers}", spec, workers)
        rows.append((workers, 60 * v_o / w_o, 1 - r_o / (workers * w_o), 60 * v_b / w_b,
                     1 - r_b / (workers * w_b), (v_o / w_o) / (v_b / w_b)))
    print(f"objects: {len(discover_assets([src]))}, views/object: {args.views}, spec: preview (256², "
          f"{spec.render.samples} spp, Cycles CPU)\n")
    print("| workers | orgdata img/min | orgdata time outside render | per-process img/min | "
          "per-process time outside render | speed-up |")
    print("|---|---|---|---|---|---|")
    for w, io, so, ib, sb, x in rows:
        print(f"| {w} | {io:.1f} | {100 * so:.0f} % | {ib:.1f} | {100 * sb:.0f} % | {x:.2f}× |")

    png, exr, per = bytes_per_view(tmp / "ours1")
    out512 = tmp / "paper"
    paper = load_spec("paper").with_overrides(views=1, device="cpu")
    render_dataset([src], out512, paper, seed=0, workers=2, limit=2, renderer="blender", progress=False)
    png5, exr5, per5 = bytes_per_view(out512)
    print("\n| size | spec | PNG / view | EXR labels / view | shard bytes / view |")
    print("|---|---|---|---|---|")
    print(f"| 256² | preview | {png / 1e3:.1f} KB | {exr / 1e3:.1f} KB | {per / 1e3:.1f} KB |")
    print(f"| 512² | paper (128 spp + denoise) | {png5 / 1e3:.1f} KB | {exr5 / 1e3:.1f} KB | {per5 / 1e3:.1f} KB |")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
