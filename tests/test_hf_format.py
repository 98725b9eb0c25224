"""Format 5's RGB column: the Hugging Face image struct with `datasets` feature metadata, read by
real `datasets`; shards of earlier versions (a binary column) stay readable and are converted
when the store rewrites them with new rows."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _shards import as_version

from orgdata.dataset import format as fmt
from orgdata.fileio import sha256_file
from orgdata.dataset.store import DatasetStore
from orgdata.dataset.records import Failure, FailureClass


def _load_hf(files, tmp_path):
    import datasets

    datasets.disable_progress_bars()
    return datasets.load_dataset("parquet", data_files=[str(p) for p in files], split="train",
                                 cache_dir=str(tmp_path / "hf-cache"))


def test_datasets_yields_the_rgb_column_as_pil_images(embree_dataset, tmp_path):
    import datasets
    from PIL import Image

    shards = sorted((embree_dataset / "shards").glob("*.parquet"))
    ds = _load_hf(shards, tmp_path)
    assert ds.features["rgb_png"] == datasets.Image()
    assert ds.features["labels_exr"] == datasets.Value("binary")
    assert ds.features["K"] == datasets.List(datasets.Value("float64"), length=9)
    # every other column typed as its Arrow type says (what datasets infers without metadata)
    bare = datasets.Features.from_arrow_schema(pq.read_schema(shards[0]).remove_metadata())
    assert {k: v for k, v in ds.features.items() if k != "rgb_png"} == \
           {k: v for k, v in bare.items() if k != "rgb_png"}
    rows = {(r["object_id"], r["view"]): r for p in shards for r in pq.read_table(p).to_pylist()}
    assert len(ds) == len(rows) == 8
    for r in ds:
        im = r["rgb_png"]
        assert isinstance(im, Image.Image) and im.size == (r["width"], r["height"])
        want = fmt.decode_png(fmt.rgb_png_of(rows[(r["object_id"], r["view"])]))
        assert np.array_equal(np.asarray(im.convert("RGBA")), want)


def _as_version_4(path):
    """Rewrite shard ``path`` as format 4 wrote it: ``rgb_png`` binary, no `datasets` metadata."""
    t = as_version(pq.read_table(path), 4)
    pq.write_table(t, path, compression="zstd", row_group_size=16)
    return t


def _recommit(root, path):
    m = json.loads((root / "manifest.json").read_text())
    for sh in m["shards"]:
        if (root / sh["file"]).resolve() == path.resolve():
            sh["bytes"], sh["sha256"] = path.stat().st_size, sha256_file(path)
    (root / "manifest.json").write_text(json.dumps(m))


def test_version_4_shards_read_validate_and_merge_with_new_rows(embree_dataset, tmp_path):
    from orgdata.dataset.merge import merge_dataset
    from orgdata.dataset.reader import Dataset
    from orgdata.tools.validate import validate_dataset

    root = tmp_path / "ds"
    shutil.copytree(embree_dataset, root)
    (shard,) = sorted((root / "shards").glob("*.parquet"))
    before = {(r["object_id"], r["view"]): r["rgb_png"]["bytes"] for r in pq.read_table(shard).to_pylist()}
    _as_version_4(shard)
    _recommit(root, shard)
    # readable as it is, and valid as a version-4 shard
    ds = Dataset(root)
    for k, png in before.items():
        assert fmt.rgb_png_of(ds.get_record(*k)) == png
        assert np.array_equal(ds.get(*k).rgba, fmt.decode_png(png))
    rep = validate_dataset(root)
    assert rep.ok, rep.problems
    # its arrays copy has images (the column is converted there too)
    from orgdata.tools.arrays import export_arrays

    assert not export_arrays(root, tmp_path / "arrays").failures
    (copy,) = (tmp_path / "arrays" / "shards").glob("*.parquet")
    hf = _load_hf([copy], tmp_path)
    assert np.array_equal(np.asarray(hf[0]["rgb_png"].convert("RGBA")),
                          fmt.decode_png(before[(hf[0]["object_id"], hf[0]["view"])]))
    # a retried object of the old shard: its new rows (format 5) and the kept old rows (format 4)
    # are rewritten as one shard of this version's schema
    store = DatasetStore(root)
    plan = store.read_plan()
    oid = sorted({k[0] for k in before})[1]
    new_rows = [r for r in pq.read_table(embree_dataset / "shards" / shard.name).to_pylist() if r["object_id"] == oid]
    m = store.read_manifest()
    m.retrying = {oid: Failure(oid, reason="test", failure_class=FailureClass.INTERNAL, attempts=1)}
    store.write_manifest(m)
    store.stage_rows(oid, new_rows)
    (store.retry_marker_path(oid)).write_bytes(b"")
    rep = merge_dataset(root)
    assert rep.complete, rep.text()
    t = pq.read_table(shard)
    s = pq.read_schema(shard)
    assert s.equals(fmt.SCHEMA) and s.metadata == fmt.SCHEMA.metadata
    assert {(r["object_id"], r["view"]): r["rgb_png"]["bytes"] for r in t.to_pylist()} == before
    assert validate_dataset(root).ok
    hf = _load_hf([shard], tmp_path)
    assert np.array_equal(np.asarray(hf[0]["rgb_png"].convert("RGBA")),
                          fmt.decode_png(before[(hf[0]["object_id"], hf[0]["view"])]))


def test_rows_that_do_not_convert_are_refused_naming_the_file(embree_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(embree_dataset, root)
    store = DatasetStore(root)
    bad = root / "staging" / "x.parquet"
    t = pq.read_table(next((root / "shards").glob("*.parquet")))
    t = t.set_column(t.schema.get_field_index("rgb_png"), "rgb_png", pa.array([1] * t.num_rows, pa.int64()))
    pq.write_table(t, bad)
    with pytest.raises(ValueError, match=r"x\.parquet.*'rgb_png'"):
        store._read_rows(bad)


def test_validate_names_a_version_5_shard_without_the_datasets_features(embree_dataset, tmp_path):
    from orgdata.tools.validate import validate_dataset

    root = tmp_path / "ds"
    shutil.copytree(embree_dataset, root)
    (shard,) = sorted((root / "shards").glob("*.parquet"))
    t = pq.read_table(shard)
    pq.write_table(t.replace_schema_metadata({"orgdata_format": str(fmt.FORMAT_VERSION)}), shard)
    _recommit(root, shard)
    rep = validate_dataset(root)
    assert not rep.ok
    assert any(p.check == "schema" and "huggingface" in p.message for p in rep.problems), rep.problems


def test_every_writer_writes_the_same_schema_with_features(embree_dataset, tmp_path):
    """Rendered shards, the test helper's shards and a prediction index all carry the
    `datasets` features, so each loads with images."""
    import datasets

    from orgdata.dataset.reader import Dataset
    from orgdata.model._testdata import write_shards
    from orgdata.tools.predictions import INDEX_NAME, PredictionFolder

    (rendered,) = sorted((embree_dataset / "shards").glob("*.parquet"))
    (helper,) = write_shards(tmp_path / "helper", ["a", "b"], views=1, size=32)
    for p in (rendered, helper):
        s = pq.read_schema(p)
        assert s.equals(fmt.SCHEMA) and s.metadata == fmt.SCHEMA.metadata, p
    d = Dataset(embree_dataset)
    folder = PredictionFolder(tmp_path / "pred", {"path": "ground truth", "sha256": "0" * 64, "step": 0}, 64)
    keys = d.keys()[:2]
    with folder.writing(keys):
        for k in keys:
            row = d.get(*k)
            folder.add(k, row.source, row.rgba, row.labels, pictures=False)
    hf = _load_hf([tmp_path / "pred" / INDEX_NAME], tmp_path)
    assert hf.features["rgb_png"] == datasets.Image() and hf.features["status"] == datasets.Value("string")
    assert np.array_equal(np.asarray(hf[0]["rgb_png"].convert("RGBA")), d.get(hf[0]["object_id"], hf[0]["view"]).rgba)
