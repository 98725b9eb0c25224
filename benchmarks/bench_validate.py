"""Benchmark ``orgdata validate`` on a 1,000-view 256² dataset (embree renderer, no Blender).

    .venv/bin/python benchmarks/bench_validate.py [--objects 50] [--views 20] [--data DIR]

Renders the dataset once into --data (kept for reruns), then times, side by side in this
process: decoding every row (PNG + EXR, the floor of any content check), ``validate`` with
1 and 2 jobs, and ``validate --deep`` with 2 jobs. Prints a markdown table.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def make_assets(d: Path, n: int) -> None:
    import trimesh

    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        kind = i % 3
        if kind == 0:
            m = trimesh.creation.box(extents=rng.uniform(0.2, 1.0, 3))
        elif kind == 1:
            m = trimesh.creation.cylinder(radius=rng.uniform(0.1, 0.5), height=rng.uniform(0.3, 1.2), sections=48)
        else:
            m = trimesh.creation.icosphere(subdivisions=3, radius=rng.uniform(0.2, 0.6))
        m.export(d / f"obj{i:03d}.obj")


def cpu_seconds() -> float:
    """CPU time of this process, its live children (the loky workers) and its children that
    have exited and been reaped (workers the pool replaced), so the difference never goes negative."""
    import psutil

    me = psutil.Process()
    t = me.cpu_times()
    total = t.user + t.system + t.children_user + t.children_system
    for c in me.children(recursive=True):
        try:
            ct = c.cpu_times()
            total += ct.user + ct.system
        except psutil.Error:
            pass
    return total


def timed(fn):
    """(wall s, CPU s over this process and its workers, result); workers are reused across calls,
    so their CPU is measured as a difference while they live."""
    c0, t0 = cpu_seconds(), time.perf_counter()
    r = fn()
    return time.perf_counter() - t0, cpu_seconds() - c0, r


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=50)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--data", default="/tmp/orgdata-bench-validate")
    ap.add_argument("--no-deep", action="store_true")
    a = ap.parse_args()

    from orgdata.dataset.reader import Dataset
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec
    from orgdata.tools.validate import validate_dataset

    root = Path(a.data)
    out = root / f"ds-{a.objects}x{a.views}"
    if not (out / "manifest.json").exists() or not Dataset(out).manifest.get("complete"):
        make_assets(root / "assets", a.objects)
        t = time.perf_counter()
        s = render_dataset([root / "assets"], out, load_spec("preview").with_overrides(views=a.views),
                           seed=0, workers=2, renderer="embree", progress=False)
        print(f"rendered {s.views} views in {time.perf_counter() - t:.1f} s")
    ds = Dataset(out)
    n = len(ds)
    size = sum(p.stat().st_size for p in ds.shard_paths)

    rows = []

    def decode_all():
        for _ in ds.rows(decode=True):
            pass

    wall, cpu, _ = timed(decode_all)
    base = wall
    rows.append(("decode every row (baseline, 1 process)", wall, cpu))
    for jobs in (1, 2):
        wall, cpu, rep = timed(lambda: validate_dataset(out, jobs=jobs))
        rows.append((f"validate --jobs {jobs}", wall, cpu))
        assert rep.ok, rep.details()
    if not a.no_deep:
        wall, cpu, rep = timed(lambda: validate_dataset(out, deep=True, jobs=2))
        rows.append(("validate --deep --jobs 2", wall, cpu))
        assert rep.ok and rep.deep_rows == n, rep.details()

    W = ds.get(*ds.keys()[0], decode=False).width
    print(f"\n{n} views at {W}², {len(ds.shard_paths)} shard(s), {size / 2**20:.1f} MiB "
          f"({size / n / 1024:.0f} KiB per view)\n")
    import os

    print(f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
          "(CPU s counts this process and its workers; CPU s / 2 = wall on 2 idle cores)\n")
    print("| run | wall s | CPU s | views / wall s | wall × baseline |")
    print("|---|---:|---:|---:|---:|")
    for name, wall, cpu in rows:
        print(f"| {name} | {wall:.2f} | {cpu:.2f} | {n / wall:.0f} | {wall / base:.2f} |")


if __name__ == "__main__":
    main()
