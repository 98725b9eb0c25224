"""`orgdata view` on a dataset of >= 100k views: opening it, the first grid page, a filtered page.

The dataset is built cheaply from real rows: 4 procedural primitives (`orgdata.geometry.shapes.simple_shape`) × 2 views rendered with the
Embree renderer at the `test` spec (64²), repeated under new object ids (`copyNNNNNN/<id>`) into
shards of 2048 rows in row groups of 16 (the render default), with a manifest listing them and a
few failures. Parquet's dictionary encoding stores the repeated payloads once per shard, so the
folder stays small while every index, footer and row-group read is what a real one costs.

Timed, each on its own (wall clock, `time.perf_counter`), through a real `werkzeug` server on
127.0.0.1 and 6 client threads (a browser's parallel image requests):

- open, cold: :func:`orgdata.view.source.open_source` with an empty index cache (every shard's
  footer and small columns read, the per-shard index files written);
- open, cached: the same with the cache of the first open (what a second `orgdata view` costs);
- first grid page: the HTML of `/` and the page's 60 thumbnails (row groups read, PNGs drawn);
- filtered page: text + facet + range + sort (`/?q=copy0001&split=train&pitch_deg_max=0&sort=mask_fraction`)
  and its thumbnails;
- one view page: its HTML and its 6 pictures.

Baseline, side by side: :meth:`orgdata.dataset.reader.Dataset.index`, the existing reader's
(object id, view) → location map over every row group, which `preview --objects`, `ls` and
`export --row` build before they show one row. Goal: first grid page and filtered page < 2 s.

    .venv/bin/python benchmarks/bench_view.py [--views 100000]
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from urllib.parse import quote
from urllib.request import urlopen

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import Report  # noqa: E402

ROWS_PER_SHARD = 2048


def build(base: Path, views: int) -> tuple[Path, int, int]:
    """A rendered 8-view dataset repeated into >= ``views`` rows; (folder, rows, shards)."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from orgdata.geometry.shapes import simple_shape, write_obj
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec

    assets = base / "assets"
    rng = np.random.default_rng(0)
    for i in range(4):
        write_obj(simple_shape(rng), assets / f"shape{i}.obj")
    small = base / "small"
    render_dataset([assets], small, load_spec("test"), seed=0, workers=1, renderer="embree", progress=False)
    t = pq.read_table(small / "shards")
    copies = ROWS_PER_SHARD // t.num_rows
    out = base / "big"
    (out / "shards").mkdir(parents=True)
    shards, rows, k = [], 0, 0
    ids = t.column("object_id").to_pylist()
    while rows < views:
        tiled = pa.concat_tables([t] * copies)
        new = [f"copy{k + i // t.num_rows:06d}/{ids[i % t.num_rows]}" for i in range(tiled.num_rows)]
        k += copies
        tiled = tiled.set_column(tiled.schema.get_field_index("object_id"), "object_id", pa.array(new, pa.string()))
        name = f"shards/shard-{len(shards):05d}.parquet"
        pq.write_table(tiled, out / name, row_group_size=16)
        shards.append({"index": len(shards), "file": name, "rows": tiled.num_rows,
                       "bytes": (out / name).stat().st_size})
        rows += tiled.num_rows
    man = json.loads((small / "manifest.json").read_text())
    man.update(shards=shards, failures=[{"object_id": f"broken{i}.obj", "source": f"/x/broken{i}.obj",
                                         "class": "input", "reason": "input: no mesh in the file", "log": ""}
                                        for i in range(5)])
    (out / "manifest.json").write_text(json.dumps(man))
    return out, rows, len(shards)


def page_seconds(base_url: str, path: str, pool: ThreadPoolExecutor) -> tuple[float, int]:
    """Seconds until ``path``'s HTML and every image it names have arrived; the images' count."""
    import re

    t0 = time.perf_counter()
    html = urlopen(base_url + path, timeout=120).read().decode()
    srcs = [s.replace("&amp;", "&") for s in re.findall(r'<img src="([^"]+)"', html)]
    for data in pool.map(lambda s: urlopen(base_url + s, timeout=120).read(), srcs):
        assert data[:8] == b"\x89PNG\r\n\x1a\n", data[:200]
    return time.perf_counter() - t0, len(srcs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=100_000)
    args = ap.parse_args(argv)
    from orgdata.dataset.reader import Dataset
    from orgdata.view.app import create_app
    from orgdata.view.serve import make_server
    from orgdata.view.source import Query, open_source

    rep = Report("view", f"orgdata view: a {args.views // 1000}k-view dataset in the browser",
                 description=__doc__.split("\n\n", 1)[1].split("\n    .venv")[0])
    tmp = Path(tempfile.mkdtemp(prefix="bench-view-"))
    try:
        t0 = time.perf_counter()
        ds, rows, n_shards = build(tmp, args.views)
        build_s = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in (ds / "shards").glob("*.parquet"))
        print(f"built {rows} views in {n_shards} shards ({size / 2**20:.0f} MiB) in {build_s:.0f} s")
        cache = tmp / "cache"
        t0 = time.perf_counter()
        open_source(ds, cache_dir=cache)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        src = open_source(ds, cache_dir=cache)
        warm = time.perf_counter() - t0
        assert src.n == rows and not src.errors
        t0 = time.perf_counter()
        base_n = len(Dataset(ds).index())
        baseline = time.perf_counter() - t0
        assert base_n == rows
        server = make_server(create_app(src), "127.0.0.1", 0)
        th = threading.Thread(target=server.serve_forever, daemon=True)
        th.start()
        url = f"http://127.0.0.1:{server.server_port}"
        flt = "/?q=copy0001&split=train&pitch_deg_max=0&sort=mask_fraction"
        with ThreadPoolExecutor(6) as pool:
            first, n_first = page_seconds(url, "/", pool)
            filtered, n_filtered = page_seconds(url, flt, pool)
            total_filtered = src.query(Query.from_args(
                {"q": "copy0001", "split": "train", "pitch_deg_max": "0", "sort": "mask_fraction"})).total
            one, n_one = page_seconds(url, "/view/" + quote(src.ref(rows // 2), safe=""), pool)
            again, _ = page_seconds(url, "/", pool)
        server.shutdown()
        server.server_close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rep.table("Times (wall clock, s)", ["step", "seconds", "images", "note"], [
        ["build the dataset (render 8 views, repeat)", round(build_s, 1), "", f"{rows} views, {n_shards} shards, "
                                                                          f"{size / 2**20:.0f} MiB"],
        ["baseline: Dataset.index() (existing reader)", round(baseline, 2), "", "object_id/view of every row group"],
        ["open, cold index cache", round(cold, 2), "", "footers + small columns of every shard"],
        ["open, cached index", round(warm, 2), "", "the per-shard index files"],
        ["first grid page", round(first, 2), n_first, "HTML + thumbnails"],
        ["filtered page", round(filtered, 2), n_filtered, f"{flt} ({total_filtered} views match)"],
        ["one view page", round(one, 2), n_one, "HTML + pictures (matplotlib)"],
        ["first grid page again", round(again, 2), n_first, "thumbnails cached"],
    ])
    rep.summary(f"first grid page, {rows} views", "< 2 s", f"{first:.2f} s", met=first < 2.0)
    rep.summary("filtered page (text + facet + range + sort)", "< 2 s", f"{filtered:.2f} s", met=filtered < 2.0)
    rep.summary("open, cold / cached index", "seconds", f"{cold:.2f} s / {warm:.2f} s", met=cold < 10.0)
    rep.summary("cold open vs the existing reader's index", "—", f"{cold / baseline:.2f}× its time", met=None)
    rep.text(f"A {rows}-view dataset opens in {cold:.1f} s with an empty cache ({cold / baseline:.2f}× the time "
             f"`Dataset.index()` takes for ids alone) and in {warm:.2f} s from the cached index; the first grid "
             f"page ({n_first} thumbnails) arrives in {first:.2f} s and a filtered one in {filtered:.2f} s.")
    rep.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
