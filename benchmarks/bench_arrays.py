"""Bytes of the arrays copy (`orgdata export --format arrays`) against the EXR dataset it copies.

    .venv/bin/python benchmarks/bench_arrays.py [--objects 8] [--views 2] [--spec paper] [--data DIR]

Renders procedural objects (embree renderer, spec --spec: ``paper`` is 512²) once into --data, exports
the arrays copy, and compares, per view: the shard bytes of both layouts, the label bytes (the
EXR column vs the map columns) and each map's compressed bytes, plus the same maps written with
plain encoding + ZSTD (the baseline for BYTE_STREAM_SPLIT), side by side from the same rows.
Writes docs/benchmarks/arrays.json.
"""
from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

from _report import Report


def column_bytes(paths) -> Counter:
    """Compressed bytes per top-level column over the Parquet files ``paths``."""
    import pyarrow.parquet as pq

    c: Counter = Counter()
    for p in paths:
        md = pq.ParquetFile(p).metadata
        for g in range(md.num_row_groups):
            rg = md.row_group(g)
            for i in range(rg.num_columns):
                c[rg.column(i).path_in_schema.split(".")[0]] += rg.column(i).total_compressed_size
    return c


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=8)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--spec", default="paper")
    ap.add_argument("--data", default="/tmp/orgdata-bench-arrays")
    a = ap.parse_args()

    import shutil

    import pyarrow.parquet as pq

    from orgdata.dataset.reader import Dataset
    from orgdata.geometry.shapes import write_procedural_assets
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec
    from orgdata.tools.arrays import ZSTD_LEVEL, export_arrays

    spec = load_spec(a.spec).with_overrides(views=a.views)
    root = Path(a.data)
    src = root / f"ds-{a.spec}-{a.objects}x{a.views}"
    if not (src / "manifest.json").exists() or not Dataset(src).manifest.get("complete"):
        write_procedural_assets(root / "shapes", a.objects, seed=0)
        s = render_dataset([root / "shapes"], src, spec, seed=0, workers=2, renderer="embree", progress=False)
        print(f"rendered {s.views} views", flush=True)
    out = root / "arrays"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    rep_x = export_arrays(src, out)
    export_s = time.perf_counter() - t0
    if rep_x.failures:
        raise SystemExit("export failed: " + "; ".join(rep_x.failures))
    n = rep_x.rows
    ds = Dataset(src)
    in_files = ds.shard_paths
    out_files = sorted((out / "shards").glob("*.parquet"))
    plain = root / "arrays-plain"
    shutil.rmtree(plain, ignore_errors=True)
    plain.mkdir(parents=True)
    for p in out_files:  # the same rows and maps, plain encoding: what BYTE_STREAM_SPLIT saves
        pf = pq.ParquetFile(p)
        t = pf.read()
        pq.write_table(t, plain / p.name, compression="zstd", compression_level=ZSTD_LEVEL, use_dictionary=False,
                       row_group_size=pf.metadata.row_group(0).num_rows)
    cin, cout, cplain = column_bytes(in_files), column_bytes(out_files), column_bytes(sorted(plain.glob("*.parquet")))
    fin = sum(p.stat().st_size for p in in_files)
    fout = sum(p.stat().st_size for p in out_files)
    maps = rep_x.channels
    lab_out = sum(cout[c] for c in maps)
    lab_plain = sum(cplain[c] for c in maps)
    kb = lambda b: f"{b / n / 1024:.1f}"  # noqa: E731 - KiB per view
    H, W = rep_x.shape
    rep = Report("arrays", f"The arrays copy (`export --format arrays`) vs the EXR dataset at {W}×{H}",
                 description=(
        f"{a.objects} procedural objects (`write_procedural_assets`, seed 0) × {a.views} views, spec "
        f"`{a.spec}` ({W}×{H}), embree renderer (shaded RGB, traced labels), rendered once into `{src}`. "
        "`orgdata.tools.arrays.export_arrays` copies it; bytes are Parquet compressed column-chunk bytes "
        "(file bytes for the totals), per view. The plain baseline rewrites the copy's tables with "
        "plain encoding + ZSTD at the same level (no BYTE_STREAM_SPLIT), the same rows. The EXR column "
        "holds the maps this checkout's format stores; the copy holds every map, derived ones included "
        "(a format that stores fewer maps in the EXR makes the ratio larger)."))
    rep.table(f"KiB per view ({n} views)", ["layout", "shard file", "labels", "rgb_png", "labels × EXR"], [
        ["EXR dataset (labels_exr)", kb(fin), kb(cin["labels_exr"]), kb(cin["rgb_png"]), "1.00"],
        ["arrays copy (BYTE_STREAM_SPLIT + ZSTD)", kb(fout), kb(lab_out), kb(cout["rgb_png"]),
         f"{lab_out / cin['labels_exr']:.2f}"],
        ["arrays, plain + ZSTD (baseline)", "", kb(lab_plain), "", f"{lab_plain / cin['labels_exr']:.2f}"],
    ])
    rep.table("Per map, KiB per view", ["map", "dtype", "BYTE_STREAM_SPLIT + ZSTD", "plain + ZSTD"],
              [[c, str(pq.read_schema(out_files[0]).field(c).type.value_type.value_type), kb(cout[c]),
                kb(cplain[c])] for c in maps])
    ratio = fout / fin
    rep.summary(f"arrays copy bytes vs the EXR dataset ({W}², {n} views)", "—",
                f"{ratio:.2f}× ({fout / n / 1024:.0f} vs {fin / n / 1024:.0f} KiB per view)")
    rep.text(f"The arrays copy is **{ratio:.2f}×** the EXR dataset's bytes at {W}×{H} "
             f"({fout / n / 1024:.0f} vs {fin / n / 1024:.0f} KiB per view): its {len(maps)} maps take "
             f"{lab_out / n / 1024:.0f} KiB per view against the EXR's {cin['labels_exr'] / n / 1024:.0f} KiB; "
             f"BYTE_STREAM_SPLIT makes them {lab_out / lab_plain:.2f}× the plain-encoded size. "
             f"The export took {export_s:.1f} s ({1e3 * export_s / n:.0f} ms per view, one process).")
    rep.write()


if __name__ == "__main__":
    main()
