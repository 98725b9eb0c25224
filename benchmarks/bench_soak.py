"""Soak: 500 objects in one run (2 workers, small spec), then the same run with kill -9 of a worker
every ~60 s; nothing may be lost, duplicated or left behind.

The corpus: procedural meshes of mixed size (single primitives of 0.1k–80k triangles and
composite shapes), a few broken files (empty, binary garbage, NaN vertices, a text file named
.glb, a row whose file does not exist) and an object table (CSV) with licences. Spec `test`
(64², 4 spp, 2 views), Cycles CPU. Reported and asserted:

- worker RSS after the last object ≤ 1.5× after the 20th (each object reports its worker's RSS);
- throughput of the last 100 objects ≥ 0.9× the first 100: per worker CPU-second (what the
  workers cost: a leak or a growing scene shows there) and by wall-clock completion time (which
  also follows the other jobs on a shared machine; the load average is recorded);
- no scratch folders of dead processes left in the temp folder, nothing left in the dataset's
  `staging/` and `.tmp/`; the manifest complete; every broken file an `input` failure;
- kill run: every object's rows identical (labels, camera, RGB) to the clean run's, no
  duplicate `(object_id, view)`, the same failures, `orgdata validate` clean.

    .venv/bin/python benchmarks/bench_soak.py [--objects 500] [--kill-every 60]
"""
from __future__ import annotations

import argparse
import csv
import os
import random
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import Report  # noqa: E402

from orgdata.geometry.shapes import composite_shape, simple_shape, write_obj  # noqa: E402
from orgdata.pipeline.objects import read_object_table  # noqa: E402
from orgdata.pipeline.run import render_dataset  # noqa: E402
from orgdata.spec import load_spec  # noqa: E402

BROKEN = ("broken/empty.obj", "broken/garbage.obj", "broken/nan.obj", "broken/text.glb", "broken/missing.obj")
LICENSES = ["by", "cc0", "by-nc", "by-sa", "CC-BY 4.0", "MIT License"]


def build(d: Path, n: int) -> Path:
    import trimesh

    rng = np.random.default_rng(21)
    rows = []
    n_ok = n - len(BROKEN)
    for i in range(n_ok):
        kind = i % 4
        if kind == 0:  # a dense sphere: 5k to 80k triangles
            m = trimesh.creation.icosphere(subdivisions=int(rng.integers(4, 7)), radius=0.5)
        elif kind == 1:
            m = composite_shape(rng)
        else:
            m = simple_shape(rng)
        rel = f"objs/{i // 100:02d}/obj{i:04d}.obj"
        write_obj(m, d / rel)
        rows.append({"object_id": f"obj{i:04d}", "path": rel, "license": LICENSES[i % len(LICENSES)],
                     "attribution": f"Object {i} by Author {i % 17}"})
    (d / "broken").mkdir(parents=True, exist_ok=True)
    (d / "broken" / "empty.obj").write_text("")
    (d / "broken" / "garbage.obj").write_bytes(bytes(rng.integers(0, 256, 4096, dtype=np.uint8)))
    (d / "broken" / "nan.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    (d / "broken" / "text.glb").write_text("not a binary glTF")
    for rel in BROKEN:
        rows.append({"object_id": rel, "path": rel, "license": "by", "attribution": "broken"})
    table = d / "objects.csv"
    with open(table, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return table


def _stale_tmp() -> list[str]:
    """Scratch folders of processes of this host that no longer exist."""
    import socket

    host = socket.gethostname().replace("_", "-")
    out = []
    for prefix in ("orgdata_blender_", "orgdata_embree_"):
        for p in Path(tempfile.gettempdir()).glob(f"{prefix}{host}_*"):
            try:
                pid = int(p.name[len(prefix):].split("_")[1])
                os.kill(pid, 0)
            except ProcessLookupError:
                out.append(p.name)
            except (ValueError, IndexError, PermissionError):
                pass
    return out


def _shutdown_pool():
    from orgdata.pools import reusable_executor

    reusable_executor().shutdown(wait=True)


def _rows(root):
    from orgdata.dataset.reader import Dataset

    out = {}
    dup = 0
    for r in Dataset(root).records(columns=["object_id", "view", "labels_exr", "K", "R", "rgb_png"]):
        k = (r["object_id"], r["view"])
        dup += k in out
        out[k] = (r["labels_exr"], tuple(r["K"]), tuple(r["R"]), r["rgb_png"])
    return out, dup


def _killer(stop: threading.Event, every: float, log: list):
    import psutil

    me = psutil.Process()
    rnd = random.Random(3)
    while not stop.wait(every * rnd.uniform(0.8, 1.2)):
        kids = []
        for c in me.children(recursive=True):  # render workers only, not loky's resource trackers
            try:
                if "popen_loky_posix" in " ".join(c.cmdline()):
                    kids.append(c)
            except psutil.Error:
                pass
        if kids:
            victim = rnd.choice(kids)
            try:
                os.kill(victim.pid, signal.SIGKILL)
                log.append((time.time(), victim.pid))
                print(f"kill -9 {victim.pid}", flush=True)
            except ProcessLookupError:
                pass


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=500)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--kill-every", type=float, default=60.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-soak-"))
    table = build(tmp / "in", args.objects)
    assets = read_object_table(table).assets
    spec = load_spec("test")
    rep = Report("soak", f"Soak: {args.objects} objects, {args.workers} workers, with and without kill -9",
                 description=__doc__.split("\n\n    .venv")[0])
    import psutil

    load0 = os.getloadavg()
    t0 = time.perf_counter()
    s = render_dataset([], tmp / "clean", spec, seed=0, workers=args.workers, renderer="blender",
                       progress=False, assets=assets)
    wall = time.perf_counter() - t0
    _shutdown_pool()
    res = sorted(s.results, key=lambda r: r.finished)
    ok = [r for r in res if r.status == "done"]
    rss20, rss_last = ok[19].rss_mb, ok[-1].rss_mb
    fin = np.array([r.finished for r in res])
    cpu = np.array([r.cpu_s for r in res])
    # wall-clock throughput follows the machine's other load; objects per worker CPU-second
    # measure what the workers themselves cost (a leak or a growing scene shows there)
    first = 100 / (fin[99] - fin[0]) if len(fin) >= 200 else float("nan")
    last = 100 / (fin[-1] - fin[-100]) if len(fin) >= 200 else float("nan")
    first_cpu, last_cpu = 100 / cpu[:100].sum(), 100 / cpu[-100:].sum()
    broken = {f["object_id"]: f for f in s.failures}
    stale = _stale_tmp()
    left = [p.name for d in ("staging", ".tmp") for p in (tmp / "clean" / d).iterdir()]
    import json

    m = json.loads((tmp / "clean" / "manifest.json").read_text())
    checks = [
        ("worker RSS after the last object / after the 20th", "≤ 1.5×",
         f"{rss_last / rss20:.2f}× ({rss_last:.0f} MB / {rss20:.0f} MB)", rss_last <= 1.5 * rss20),
        ("throughput of the last 100 objects / the first 100, per worker CPU-second", "≥ 0.9×",
         f"{last_cpu / first_cpu:.2f}× ({last_cpu * 60:.1f} / {first_cpu * 60:.1f} objects per CPU-minute)",
         last_cpu >= 0.9 * first_cpu),
        ("throughput of the last 100 objects / the first 100, wall clock (shared machine)", "≥ 0.9×",
         f"{last / first:.2f}× ({last * 60:.1f} / {first * 60:.1f} objects/min)", last >= 0.9 * first),
        ("scratch folders of dead processes left in the temp folder", "none", f"{len(stale)}", not stale),
        ("files left in staging/ and .tmp/", "none", f"{len(left)}", not left),
        ("manifest complete", "yes", f"{m['complete']}, {m['objects_done_count']} done, {len(m['failures'])} failed",
         bool(m["complete"]) and m["objects_done_count"] + len(m["failures"]) == args.objects),
        ("broken files classified `input`", f"all {len(BROKEN)}",
         ", ".join(sorted(f"{k.split('/')[-1]}: {v['class']}" for k, v in broken.items())),
         set(broken) == set(BROKEN) and all(v["class"] == "input" for v in broken.values())),
    ]
    # the kill run
    kills: list = []
    stop = threading.Event()
    th = threading.Thread(target=_killer, args=(stop, args.kill_every, kills), daemon=True)
    t1 = time.perf_counter()
    th.start()
    s2 = None
    for attempt in range(3):  # a killed pool is recovered inside render_dataset; rerun only if it gave up
        s2 = render_dataset([], tmp / "killed", spec, seed=0, workers=args.workers, renderer="blender",
                            progress=False, assets=assets)
        if s2.complete:
            break
    stop.set()
    th.join()
    wall2 = time.perf_counter() - t1
    _shutdown_pool()
    a, dup_a = _rows(tmp / "clean")
    b, dup_b = _rows(tmp / "killed")
    same = sum(a[k] == b.get(k) for k in a)
    f2 = {f["object_id"]: f["class"] for f in s2.failures}
    from orgdata.tools.validate import validate_dataset

    val = validate_dataset(tmp / "killed", jobs=2)
    stale2 = _stale_tmp()
    checks += [
        ("kill run: kill -9 of a worker", f"every ~{args.kill_every:.0f} s", f"{len(kills)} kills in {wall2:.0f} s", len(kills) > 0),
        ("kill run: views identical to the clean run (labels, K, R, PNG)", f"all {len(a)}", f"{same}",
         same == len(a) == len(b)),
        ("kill run: duplicate (object_id, view) rows", "0", f"{dup_b}", dup_b == 0 and dup_a == 0),
        ("kill run: failures", "the broken files, as input",
         ", ".join(f"{k.split('/')[-1]}: {v}" for k, v in sorted(f2.items())),
         f2 == {k: "input" for k in BROKEN}),
        ("kill run: orgdata validate", "OK", "OK" if val.ok else f"{len(val.problems)} problems", val.ok),
        ("kill run: scratch folders of dead (killed) processes left", "none", f"{len(stale2)}", not stale2),
    ]
    for what, goal, got, met in checks:
        rep.summary(what, goal, got, met=met)
    rep.table("Runs", ["run", "objects", "views", "wall s", "objects/min", "load avg (1, 5, 15 min) at start"], [
        ["clean", args.objects, s.views, round(wall, 1), round(60 * args.objects / wall, 1), str(load0)],
        ["kill -9 every ~60 s", args.objects, s2.views, round(wall2, 1), round(60 * args.objects / wall2, 1),
         str(os.getloadavg())]])
    rss = [(i + 1, round(r.rss_mb)) for i, r in enumerate(ok) if i in (0, 9, 19, 49, 99, 199, 299, 399) or r is ok[-1]]
    rep.table("Worker RSS after the n-th object (clean run; workers recycle every 50 objects)", ["n", "RSS MB"], rss)
    rep.text(f"{args.objects} objects with {args.workers} workers: {wall:.0f} s clean, {wall2:.0f} s with "
             f"{len(kills)} worker kills; the machine's load average was {load0[0]:.1f} (1 min) at the start on "
             f"{os.cpu_count()} cores (other jobs share it).")
    rep.write()
    all_met = all(c[3] for c in checks)
    for c in checks:
        print(("OK  " if c[3] else "FAIL"), c[0], "|", c[2])
    shutil.rmtree(tmp, ignore_errors=True)
    return 0 if all_met else 1


if __name__ == "__main__":
    sys.exit(main())
