"""Completeness is checked, not remembered: a deleted, truncated or bit-flipped shard is
rendered again by the next run (identical rows), a truncated or lost manifest.json is a clear
error naming the file and `orgdata repair`, which rebuilds it from the shards and the plan."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from _shards import shard_rows
from _support import write_spec

from orgdata.geometry.shapes import write_procedural_assets
from orgdata.dataset.records import objects_done

BROKEN = "zz_broken.obj"  # sorts last: an `input` failure in the last shard


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("repair")
    write_procedural_assets(d / "in", 5, seed=8)
    (d / "in" / BROKEN).write_text("v 0 0 0\nf 1 2 3\n")  # a face of missing vertices
    # 2 objects per shard: 3 shards
    write_spec(d / "spec.toml", shard_max_bytes=60000)
    return d


def _orgdata(*args, **kw):
    return subprocess.run([sys.executable, "-m", "orgdata", *map(str, args)], capture_output=True,
                          text=True, timeout=300, **kw)


def _render(work, out, *extra):
    return _orgdata("render", work / "in", "--out", out, "--spec", work / "spec.toml", "--renderer",
                    "embree", "--quiet", *extra)


def _rows(root: Path) -> dict:
    return shard_rows(root, ["labels_exr", "rgb_png", "K"])


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


@pytest.fixture(scope="module")
def reference(work):
    out = work / "ref"
    r = _render(work, out)
    assert r.returncode == 0, r.stderr
    m = _manifest(out)
    assert len(m["shards"]) == 3 and [f["object_id"] for f in m["failures"]] == [BROKEN]
    return out


@pytest.fixture
def ds(reference, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(reference, dst)
    return dst


def _same_as_reference(ds: Path, reference: Path) -> None:
    assert _rows(ds) == _rows(reference)
    m, ref = _manifest(ds), _manifest(reference)
    assert m["complete"] and objects_done(ds) == objects_done(reference)
    assert [(f["object_id"], f["class"], f["reason"]) for f in m["failures"]] == \
        [(f["object_id"], f["class"], f["reason"]) for f in ref["failures"]]
    assert [(s["index"], s["rows"], s["object_count"]) for s in m["shards"]] == \
        [(s["index"], s["rows"], s["object_count"]) for s in ref["shards"]]


def test_deleted_shard_is_rendered_again(work, reference, ds):
    (ds / "shards" / "shard-00001.parquet").unlink()
    r = _render(work, ds)
    assert r.returncode == 0, r.stderr
    assert "shard 1 (shards/shard-00001.parquet) is missing: its objects are rendered again" in r.stderr
    _same_as_reference(ds, reference)
    assert _orgdata("validate", ds).returncode == 0


def test_truncated_shard_is_moved_aside_and_rendered_again(work, reference, ds):
    p = ds / "shards" / "shard-00002.parquet"  # holds the recorded failure: it stays a failure
    p.write_bytes(p.read_bytes()[:5000])
    r = _render(work, ds)
    assert r.returncode == 0, r.stderr
    assert "shard 2 (shards/shard-00002.parquet) has 5000 bytes" in r.stderr
    _same_as_reference(ds, reference)
    assert [x.name.split(".parquet")[0] for x in (ds / "damaged").iterdir()] == ["shard-00002"]


def test_flipped_byte_is_found_under_verify(work, reference, ds):
    p = ds / "shards" / "shard-00000.parquet"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    r = _render(work, ds)
    assert r.returncode == 0 and "rendered again" not in r.stderr, r.stderr  # size only: not seen
    r = _render(work, ds, "--verify")
    assert r.returncode == 0, r.stderr
    assert "shard 0 (shards/shard-00000.parquet) does not match its recorded sha256" in r.stderr
    _same_as_reference(ds, reference)


def test_truncated_manifest_names_the_file_and_repair_rebuilds_it(work, reference, ds):
    mp = ds / "manifest.json"
    mp.write_bytes(mp.read_bytes()[:1434])
    r = _render(work, ds)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"{mp} is damaged: not valid JSON" in r.stderr and f"orgdata repair {ds}" in r.stderr
    v = _orgdata("validate", ds)
    assert v.returncode == 1 and f"orgdata repair {ds}" in v.stdout and "rerun orgdata render" not in v.stdout
    rep = _orgdata("repair", ds)
    assert rep.returncode == 0, rep.stderr
    assert "rebuilt manifest.json from the shards: 3 shards, 5 objects done, 10 rows" in rep.stdout
    # the broken object's failure lived in the manifest only: said, and tried again
    assert "not recoverable: the failure records of 1 objects" in rep.stdout and BROKEN in rep.stdout
    assert list((ds / "damaged").glob("manifest.json.*"))
    r = _render(work, ds)
    assert r.returncode == 0, r.stderr
    _same_as_reference(ds, reference)
    assert _orgdata("validate", ds).returncode == 0


def test_lost_manifest_is_refused_not_rendered_again(work, reference, ds):
    (ds / "manifest.json").unlink()
    r = _render(work, ds)
    assert r.returncode == 2 and f"orgdata repair {ds}" in r.stderr and "3 shard files" in r.stderr, r.stderr
    assert "orgdata repair" in _orgdata("validate", ds).stdout
    rep = _orgdata("repair", ds)
    assert rep.returncode == 0 and "rebuilt manifest.json" in rep.stdout, rep.stdout
    r = _render(work, ds)
    assert r.returncode == 0, r.stderr
    _same_as_reference(ds, reference)


def test_repair_of_a_readable_manifest_checks_the_shards(work, reference, ds):
    (ds / "shards" / "shard-00000.parquet").unlink()
    rep = _orgdata("repair", ds)
    assert rep.returncode == 0, rep.stderr
    assert "manifest.json is readable" in rep.stdout and "shard 0 (shards/shard-00000.parquet) is missing" in rep.stdout
    assert _render(work, ds).returncode == 0
    _same_as_reference(ds, reference)
    nothing = _orgdata("repair", ds)
    assert "fixed" not in nothing.stdout and "the dataset is complete" in nothing.stdout
    assert _orgdata("repair", ds.parent / "nowhere").returncode == 2
