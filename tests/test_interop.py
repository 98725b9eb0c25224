"""Shards and exported views read with the tools people already use, no orgdata in the reading code.

The reading code runs in a fresh interpreter (``python -c``) whose ``sys.modules`` is checked:
``orgdata`` is never imported there."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from orgdata.dataset.format import decode_labels, labels_of


def run_reader(code: str) -> dict:
    """Run ``code`` (which sets ``result``) in a clean interpreter; assert no orgdata import."""
    prog = (code + "\nimport sys, json\n"
            "assert not [m for m in sys.modules if m.split('.')[0] == 'orgdata'], 'orgdata imported'\n"
            "print(json.dumps(result))\n")
    res = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def expected(embree_dataset):
    t = pq.read_table(embree_dataset / "shards", columns=["object_id", "view", "vfov_deg", "mask_fraction"])
    return {"n": t.num_rows, "avg_vfov": float(np.mean(t["vfov_deg"].to_numpy())),
            "objects": sorted(set(t["object_id"].to_pylist()))}


def test_duckdb(embree_dataset, expected):
    r = run_reader(f"""
import duckdb
con = duckdb.connect()
n, avg = con.execute("SELECT count(*), avg(vfov_deg) FROM '{embree_dataset}/shards/*.parquet'").fetchone()
objs = [o for (o,) in con.execute("SELECT DISTINCT object_id FROM '{embree_dataset}/shards/*.parquet' ORDER BY 1").fetchall()]
k0 = con.execute("SELECT K[1], octet_length(labels_exr) FROM '{embree_dataset}/shards/*.parquet' LIMIT 1").fetchone()
result = {{"n": n, "avg_vfov": avg, "objects": objs, "f": k0[0], "exr_bytes": k0[1]}}
""")
    assert r["n"] == expected["n"] == 8
    assert np.isclose(r["avg_vfov"], expected["avg_vfov"])
    assert r["objects"] == expected["objects"]
    assert r["f"] > 0 and r["exr_bytes"] > 1000


def test_polars(embree_dataset, expected):
    r = run_reader(f"""
import polars as pl
df = pl.read_parquet("{embree_dataset}/shards/*.parquet", columns=["object_id", "view", "vfov_deg", "K"])
agg = df.select(pl.len(), pl.col("vfov_deg").mean()).row(0)
lazy = pl.scan_parquet("{embree_dataset}/shards/*.parquet").filter(pl.col("view") == 0).select(pl.len()).collect().item()
result = {{"n": agg[0], "avg_vfov": agg[1], "view0": lazy, "k_len": len(df["K"][0])}}
""")
    assert r["n"] == expected["n"] and np.isclose(r["avg_vfov"], expected["avg_vfov"])
    assert r["view0"] == 4 and r["k_len"] == 9


def test_huggingface_datasets(embree_dataset, expected, tmp_path):
    r = run_reader(f"""
import io, numpy as np, OpenEXR
from datasets import load_dataset
ds = load_dataset("parquet", data_files="{embree_dataset}/shards/*.parquet", split="train",
                  cache_dir="{tmp_path}/hf-cache")
row = ds[0]
exr = OpenEXR.File(io.BytesIO(row["labels_exr"]), separate_channels=True)
ch = exr.channels()
mask = ch["mask"].pixels
result = {{"n": len(ds), "avg_vfov": float(np.mean(ds["vfov_deg"])), "object": row["object_id"],
          "view": row["view"], "channels": sorted(ch), "mask_sum": float(mask.sum()),
          "depth_type": str(ch["depth_front"].pixels.dtype), "mask_type": str(ch["mask"].pixels.dtype)}}
""")
    assert r["n"] == expected["n"] and np.isclose(r["avg_vfov"], expected["avg_vfov"])
    t = pq.read_table(embree_dataset / "shards")
    rec = t.slice(0, 1).to_pylist()[0]
    assert (r["object"], r["view"]) == (rec["object_id"], rec["view"])
    L = decode_labels(rec["labels_exr"])  # format 5: what the row stores (the rest is derived)
    assert r["channels"] == sorted(L) == ["depth_back", "depth_front", "mask"]
    assert r["mask_sum"] == float(L["mask"].sum())
    assert (r["depth_type"], r["mask_type"]) == ("float32", "float16")


def test_openexr_reads_exported_labels(embree_dataset, tmp_path):
    from click.testing import CliRunner

    from orgdata.cli import main

    res = CliRunner().invoke(main, ["export", str(embree_dataset), "--row", "box.obj:0", "--out", str(tmp_path / "v")])
    assert res.exit_code == 0, res.output
    r = run_reader(f"""
import numpy as np, OpenEXR
with OpenEXR.File("{tmp_path}/v/labels.exr", separate_channels=True) as f:
    h = f.header()
    ch = f.channels()
    ph = ch["ph_front"].pixels
    m = ch["mask"].pixels > 0.5
    result = {{"compression": str(h["compression"]), "channels": {{k: str(v.pixels.dtype) for k, v in ch.items()}},
              "nan_off_mask": bool(np.isnan(ph[~m]).all()), "finite_on_mask": bool(np.isfinite(ph[m]).all()),
              "ph_max": float(np.nanmax(ph)), "shape": list(ph.shape)}}
""")
    assert "PXR24" in r["compression"]
    assert r["channels"] == {"ph_front": "float32", "ph_back": "float32", "depth_front": "float32",
                             "depth_back": "float32", "latitude": "float16", "up_x": "float16",
                             "up_y": "float16", "mask": "float16"}
    assert r["nan_off_mask"] and r["finite_on_mask"] and r["shape"] == [64, 64]
    rec = pq.read_table(embree_dataset / "shards").slice(0, 1).to_pylist()[0]
    assert rec["object_id"] == "box.obj" and np.isclose(r["ph_max"], np.nanmax(labels_of(rec)["ph_front"]))
