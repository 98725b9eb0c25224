"""Images per minute of the same render through loky, Dask (LocalCluster) and Ray (local), side by side.

    .venv/bin/python benchmarks/bench_cluster.py                      # embree (24 objects) and blender (8)
    .venv/bin/python benchmarks/bench_cluster.py --renderer blender --spec preview --size 128 --objects 8

Every backend renders the same procedural objects with the same spec into a fresh directory,
twice: "cold" includes starting the engine (loky pool, LocalCluster, ray.init) and the first
import in each worker; "warm" reuses the started engine and workers. Every run's shard files
are compared with loky's (byte-identical). Writes docs/benchmarks/cluster.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _report import Report

#: Per renderer: (spec, image side px, objects, views per object) of the default run.
DEFAULTS = {"embree": ("test", 128, 24, 3), "blender": ("preview", 128, 8, 2)}


def stop_engine(backend: str, workers: int) -> None:
    """End the engine a backend started, so that the next "cold" run starts it afresh."""
    if backend == "loky":
        from orgdata.pools import reusable_executor

        reusable_executor(workers, timeout=120).shutdown(wait=True)
    elif backend == "dask":
        from orgdata.pipeline import backends as bk

        bk.shutdown()
    elif backend == "ray":
        import ray

        ray.shutdown()


def run_config(renderer, spec_name, size, objects, views, workers, backends, warm_repeats,
               tmp: Path) -> list[dict]:
    from orgdata.geometry.shapes import write_procedural_assets
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec

    spec = load_spec(spec_name).with_overrides(views=views)
    spec = dataclasses.replace(spec, image=dataclasses.replace(spec.image, width=size, height=size))
    inputs = tmp / f"shapes-{renderer}"
    write_procedural_assets(inputs, objects, seed=0)
    rows, ref = [], None
    for b in backends:
        for phase in ("cold", "warm"):
            walls, sames = [], []
            for i in range(1 if phase == "cold" else warm_repeats):
                out = tmp / f"{renderer}-{b}-{phase}-{i}"
                t0 = time.perf_counter()
                s = render_dataset([inputs], out, spec, workers=workers, renderer=renderer, backend=b,
                                   progress=False)
                walls.append(time.perf_counter() - t0)
                if s.failed or s.views != objects * views:
                    raise SystemExit(f"{renderer}/{b}/{phase}: {s.failed} objects failed, {s.views} of "
                                     f"{objects * views} views written:\n{s.table()}")
                shards = {p.name: p.read_bytes() for p in sorted((out / "shards").glob("*.parquet"))}
                if ref is None:  # the first run is the reference of all others
                    ref = shards
                else:
                    sames.append(shards == ref)
                shutil.rmtree(out, ignore_errors=True)
            wall, same = statistics.median(walls), (all(sames) if sames else None)
            rows.append(dict(backend=b, phase=phase, wall=wall, ipm=60 * s.views / wall, same=same))
            print(f"  {renderer} {b:5s} {phase}: {wall:6.1f} s", flush=True)
        stop_engine(b, workers)
    base = {r["phase"]: r["ipm"] for r in rows if r["backend"] == backends[0]}
    for r in rows:
        r["rel"] = r["ipm"] / base[r["phase"]]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--renderer", default="both", choices=["embree", "blender", "both"])
    ap.add_argument("--spec", default=None, help="default: test (embree), preview (blender)")
    ap.add_argument("--size", type=int, default=None, help="image width = height (px); default 128")
    ap.add_argument("--objects", type=int, default=None, help="default: 24 (embree), 8 (blender)")
    ap.add_argument("--views", type=int, default=None, help="default: 3 (embree), 2 (blender)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--backends", default="loky,dask,ray", help="comma list; the first is the reference")
    ap.add_argument("--warm-repeats", type=int, default=3, help="warm runs per backend (median reported)")
    a = ap.parse_args()
    backends = a.backends.split(",")
    renderers = ["embree", "blender"] if a.renderer == "both" else [a.renderer]
    configs = []
    for r in renderers:
        d = DEFAULTS[r]
        configs.append((r, a.spec or d[0], a.size or d[1], a.objects or d[2], a.views or d[3]))

    ref = backends[0]
    rep = Report("cluster", f"Cluster backends: {' vs '.join(backends)} on one machine", description=(
        f"The same procedural objects (`write_procedural_assets`, seed 0) and spec through each backend, "
        f"{a.workers} workers, on this machine. \"cold\" includes starting the engine (loky pool / "
        "`LocalCluster` / `ray.init`) and each worker's first import (trimesh/Embree, or bpy); \"warm\" "
        f"renders a fresh directory again with the engine already running (median of {a.warm_repeats} runs); "
        "the engine is stopped "
        f"before the next backend's cold run. Images/min are compared with {ref}'s in the same phase, "
        f"and every run's shard files with {ref}'s first run (byte for byte; RGB too, for Blender). "
        "Dask runs one future per object on a `LocalCluster` (one thread per worker), Ray one task per "
        "object (`num_cpus=1`) on a local instance; all three keep their worker processes (and their "
        "Blender) between calls. The tests start a scheduler and two workers with the `dask` CLI "
        "and a local Ray instance: see `tests/test_cluster.py` (marker `cluster`)."))
    tmp = Path(tempfile.mkdtemp(prefix="bench-cluster-"))
    results = {}
    try:
        for cfg in configs:
            results[cfg] = run_config(*cfg, a.workers, backends, a.warm_repeats, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    for (renderer, spec_name, size, objects, views), rows in results.items():
        rep.table(f"{objects} objects × {views} views at {size}², renderer {renderer}, spec {spec_name}, "
                  f"{a.workers} workers",
                  ["backend", "run", "wall s", "images/min", f"vs {ref}", f"shards identical to {ref}"],
                  [[r["backend"], r["phase"], f"{r['wall']:.1f}", f"{r['ipm']:.0f}", f"{r['rel']:.2f}×",
                    {None: "(reference)", True: "yes", False: "**NO**"}[r["same"]]] for r in rows])
    all_rows = [(cfg[0], r) for cfg, rows in results.items() for r in rows]
    parts = []
    for b in backends[1:]:
        rel = [r["rel"] for _, r in all_rows if r["backend"] == b]
        parts.append(f"{b} {min(rel):.2f}–{max(rel):.2f}× {ref}")
    compared = [r["same"] for _, r in all_rows if r["same"] is not None]
    rep.summary(f"{' vs '.join(backends)} images/min ({', '.join(renderers)}; cold and warm)", "—",
                "; ".join(parts) if parts else "one backend only")
    rep.summary(f"shards of every run identical to {ref}'s first run", "byte-identical",
                f"{sum(compared)}/{len(compared)} runs", met=all(compared))
    lines = []
    for b in backends[1:]:
        per = []
        for phase in ("cold", "warm"):
            rel = [f"{r['rel']:.2f}× ({k})" for k, r in all_rows if r["backend"] == b and r["phase"] == phase]
            per.append(f"{phase} {', '.join(rel)}")
        lines.append(f"- **{b}** vs {ref}, images/min: " + "; ".join(per) + ".")
    if lines:
        rep.text("\n".join(lines))
    rep.write()


if __name__ == "__main__":
    sys.exit(main())
