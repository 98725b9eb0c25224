"""Images per minute of the same render through loky, Dask (LocalCluster) and Ray (local), side by side.

    .venv/bin/python benchmarks/bench_cluster.py                       # embree renderer, 24 objects
    .venv/bin/python benchmarks/bench_cluster.py --renderer blender --spec preview --size 128 --objects 8

Every backend renders the same procedural objects with the same spec into a fresh directory,
twice: "cold" includes starting the engine (loky pool, LocalCluster, ray.init) and the first
import in each worker; "warm" reuses the started engine and workers. Every run's labels are
checked against loky's (byte-identical shard files). Prints a markdown table.
"""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def make_meshes(folder: Path, n: int) -> None:
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        k = i % 3
        if k == 0:
            m = trimesh.creation.box(extents=[1 + 0.05 * i, 0.5, 0.8])
        elif k == 1:
            m = trimesh.creation.cylinder(radius=0.3 + 0.01 * i, height=1.0, sections=32)
        else:
            m = trimesh.creation.icosphere(subdivisions=3, radius=0.5 + 0.01 * i)
        m.export(folder / f"obj{i:03d}.obj")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=24)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--renderer", default="embree", choices=["embree", "blender"])
    ap.add_argument("--spec", default="test")
    ap.add_argument("--size", type=int, default=128, help="image width = height (px)")
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--backends", default="loky,dask,ray")
    a = ap.parse_args()

    from orgdata.pipeline import backends as bk
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec

    spec = load_spec(a.spec).with_overrides(views=a.views)
    spec = dataclasses.replace(spec, image=dataclasses.replace(spec.image, width=a.size, height=a.size))
    tmp = Path(tempfile.mkdtemp(prefix="bench-cluster-"))
    inputs = tmp / "meshes"
    make_meshes(inputs, a.objects)
    rows, ref = [], None
    try:
        for b in a.backends.split(","):
            for phase in ("cold", "warm"):
                out = tmp / f"{b}-{phase}"
                t0 = time.perf_counter()
                s = render_dataset([inputs], out, spec, workers=a.workers, renderer=a.renderer,
                                   backend=b, progress=False)
                wall = time.perf_counter() - t0
                assert s.failed == 0 and s.views == a.objects * a.views, s.table()
                shards = {p.name: p.read_bytes() for p in sorted((out / "shards").glob("*.parquet"))}
                if ref is None:
                    ref = shards
                same = "yes" if shards == ref else "NO"
                rows.append((b, phase, wall, 60 * s.views / wall, same))
                print(f"  {b:5s} {phase}: {wall:6.1f} s", file=sys.stderr, flush=True)
            if b == "ray":
                import ray

                ray.shutdown()
            if b == "dask":
                bk.shutdown()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = {ph: ipm for b, ph, _, ipm, _ in rows if b == "loky"}
    print(f"\n{a.objects} objects × {a.views} views at {a.size}², renderer {a.renderer}, spec {a.spec}, "
          f"{a.workers} workers\n")
    print("| backend | run | wall s | images/min | vs loky | shards identical to loky |")
    print("|---|---|---:|---:|---:|---|")
    for b, ph, wall, ipm, same in rows:
        rel = f"{ipm / base[ph]:.2f}×" if ph in base else "-"
        print(f"| {b} | {ph} | {wall:.1f} | {ipm:.0f} | {rel} | {same} |")


if __name__ == "__main__":
    main()
