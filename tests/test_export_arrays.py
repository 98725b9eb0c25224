"""`orgdata export DIR --format arrays --out DIR2`: every label map as a numeric array column,
read back by pyarrow and real `datasets` and compared with the one reader (`labels_of`)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from orgdata.dataset import format as fmt

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}


def _export(src, out):
    return subprocess.run([sys.executable, "-m", "orgdata", "export", str(src), "--format", "arrays",
                           "--out", str(out)], capture_output=True, text=True, env=ENV, timeout=300)


def _same(a, b):
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def test_arrays_copy_holds_every_map_and_datasets_reads_images_and_arrays(embree_dataset, tmp_path):
    import datasets
    from PIL import Image

    out = tmp_path / "arrays"
    r = _export(embree_dataset, out)
    assert r.returncode == 0, r.stdout + r.stderr
    src = sorted(p.name for p in (embree_dataset / "shards").glob("*.parquet"))
    assert sorted(p.name for p in (out / "shards").iterdir()) == src  # shard for shard
    assert not (out / ".tmp").exists()
    info = json.loads((out / "export.json").read_text())
    assert [s["file"] for s in info["shards"]] == [f"shards/{n}" for n in src] and not info["failures"]

    rows = {(r["object_id"], r["view"]): r for p in sorted((embree_dataset / "shards").glob("*.parquet"))
            for r in pq.read_table(p).to_pylist()}
    channels = list(fmt.labels_of(next(iter(rows.values()))))
    assert {"ph_front", "ph_back", "depth_front", "depth_back", "latitude", "up_x", "up_y", "mask"} <= set(channels)
    for name in src:
        p = out / "shards" / name
        pf = pq.ParquetFile(p)
        # row groups as in the input shard; float maps BYTE_STREAM_SPLIT + ZSTD
        assert pf.num_row_groups == pq.ParquetFile(embree_dataset / "shards" / name).num_row_groups
        cols = {pf.metadata.row_group(0).column(i).path_in_schema: pf.metadata.row_group(0).column(i)
                for i in range(pf.metadata.num_columns)}
        for c in channels:
            cc = cols[f"{c}.list.element.list.element"]
            assert cc.compression == "ZSTD"
            assert ("BYTE_STREAM_SPLIT" in cc.encodings) == (c != "mask"), (c, cc.encodings)
        t = pq.read_table(p)
        assert "labels_exr" not in t.column_names
        for rec in t.to_pylist():
            want = rows[(rec["object_id"], rec["view"])]
            labels = fmt.labels_of(want)
            for c in channels:
                assert _same(rec[c], labels[c]), c
            assert fmt.rgb_png_of(rec) == fmt.rgb_png_of(want)
            nan_free = lambda v: "NaN" if isinstance(v, float) and v != v else v  # noqa: E731 - NaN == NaN here
            assert {k: nan_free(v) for k, v in rec.items() if k not in channels and k != "rgb_png"} == \
                   {k: nan_free(v) for k, v in want.items() if k not in ("labels_exr", "rgb_png")}

    datasets.disable_progress_bars()
    ds = datasets.load_dataset("parquet", data_files=str(out / "shards" / "*.parquet"), split="train",
                               cache_dir=str(tmp_path / "hf-cache"))
    assert ds.features["rgb_png"] == datasets.Image()
    H, W = info["shape"]
    assert ds.features["depth_front"] == datasets.List(datasets.List(datasets.Value("float32"), length=W), length=H)
    assert ds.features["mask"] == datasets.List(datasets.List(datasets.Value("uint8"), length=W), length=H)
    row = ds[0]
    assert isinstance(row["rgb_png"], Image.Image)
    want = rows[(row["object_id"], row["view"])]
    assert np.array_equal(np.asarray(row["rgb_png"].convert("RGBA")), fmt.decode_png(fmt.rgb_png_of(want)))
    npy = ds.with_format("numpy")[:2]
    assert npy["depth_front"].shape == (2, H, W) and npy["depth_front"].dtype == np.float32
    assert np.issubdtype(npy["mask"].dtype, np.integer)  # datasets widens uint8 to int64
    labels = fmt.labels_of(rows[(str(npy["object_id"][1]), int(npy["view"][1]))])
    assert _same(npy["ph_back"][1], labels["ph_back"]) and _same(npy["mask"][1], labels["mask"])


def test_a_bad_input_shard_is_named_and_costs_no_other(embree_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(embree_dataset, root)
    m = json.loads((root / "manifest.json").read_text())
    good = m["shards"][0]
    (root / "shards" / "shard-00007.parquet").write_bytes(b"PAR1 not really" * 100)
    m["shards"].insert(0, {**good, "index": 7, "file": "shards/shard-00007.parquet"})
    (root / "manifest.json").write_text(json.dumps(m))
    out = tmp_path / "arrays"
    r = _export(root, out)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "Traceback" not in r.stderr and "shard-00007.parquet" in r.stderr, r.stderr
    assert sorted(p.name for p in (out / "shards").iterdir()) == [Path(good["file"]).name]
    info = json.loads((out / "export.json").read_text())
    assert len(info["failures"]) == 1 and "shard-00007.parquet" in info["failures"][0]
    assert not (out / ".tmp").exists() or not any((out / ".tmp").iterdir())  # no partial file


def test_a_non_empty_out_is_refused_and_kept(embree_dataset, tmp_path):
    out = tmp_path / "arrays"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    r = _export(embree_dataset, out)
    assert r.returncode == 2 and "is not empty" in r.stderr and r.stdout == "", r.stdout + r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt"] and (out / "mine.txt").read_text() == "keep me"


def test_an_optional_map_some_rows_lack_is_null_there(embree_dataset):
    import pyarrow as pa
    import pytest

    from orgdata.tools.arrays import _channels, arrays_schema, to_arrays

    t = pq.read_table(next((embree_dataset / "shards").glob("*.parquet"))).slice(0, 3)
    recs = t.to_pylist()
    labels = fmt.labels_of(recs[0])
    sa = np.where(labels["mask"] > 0.5, 0, 0.5).astype(np.float16)
    exr = [fmt.encode_labels({**fmt.decode_labels(recs[0]["labels_exr"]), "shadow_alpha": sa})] + \
          [r["labels_exr"] for r in recs[1:]]
    t = t.set_column(t.schema.get_field_index("labels_exr"), "labels_exr", pa.array(exr, pa.binary()))
    first = t.slice(0, 1).to_pylist()[0]
    chans = _channels(first)
    assert "shadow_alpha" in chans
    schema = arrays_schema(chans, recs[0]["height"], recs[0]["width"])
    out = to_arrays(t, schema, "probe.parquet").to_pylist()
    assert _same(out[0]["shadow_alpha"], fmt.labels_of(first)["shadow_alpha"]) and out[1]["shadow_alpha"] is None and out[2]["shadow_alpha"] is None
    # a row with a map the copy has no column for is refused, naming the row
    schema = arrays_schema(_channels(recs[1]), recs[0]["height"], recs[0]["width"])
    with pytest.raises(ValueError, match=r"probe\.parquet row 0 .*shadow_alpha"):
        to_arrays(t, schema, "probe.parquet")
