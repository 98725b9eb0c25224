"""Format 5: the label EXR stores depths, mask and the 8-bit matte; latitude, up and pixel heights
are derived on read (orgdata.dataset.format.labels_of). Derived maps equal the traced ones within
the stated precision; format-4 datasets still read and validate; migrate converts and never
overwrites."""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _shards import as_version

from orgdata.dataset import format as fmt
from orgdata.geometry.camera import Camera
from orgdata.geometry.labels import view_labels
from orgdata.geometry.tracer import Tracer

ASSETS = Path(__file__).parent / "assets"


def _meshes():
    """Two licensed assets (normalised onto the ground as a render does) and two procedural shapes."""
    from orgdata.geometry.shapes import box, composite_shape
    from orgdata.pipeline.renderers import EmbreeRenderer

    er = EmbreeRenderer()
    out = {name: er.load(str(ASSETS / name)).triangles for name in ("spot.obj", "Fox.glb")}
    out["box"] = box((1.0, 0.6, 0.4)).triangles
    out["composite"] = composite_shape(np.random.default_rng(3)).triangles
    return out


def _cameras(size: int, tris: np.ndarray):
    """Looking down and up, rolled both ways, a wide and a narrow FoV, and one view with the
    object partly out of frame (the optical axis aimed beside it)."""
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    c = (lo + hi) / 2
    r = float(np.linalg.norm(hi - lo)) / 2
    return [
        Camera.look_at(size, size, 50.0, c + r * np.array([2.0, -2.2, 1.8]), c, roll_deg=12.0),  # pitch down
        Camera.look_at(size, size, 80.0, c + r * np.array([-1.2, -1.6, -0.25]) + [0, 0, r], c, roll_deg=-18.0),
        Camera.look_at(size, size, 25.0, c + r * np.array([0.3, 5.5, 0.6]), c, roll_deg=3.0),  # narrow
        Camera.look_at(size, size, 45.0, c + r * np.array([2.2, -1.5, 1.0]), c + r * np.array([0.9, 0.4, 0.1])),
    ]


def _rec(cam, exr: bytes) -> dict:
    return {"labels_exr": exr, "width": cam.width, "height": cam.height, "K": cam.K, "R": cam.R,
            "camera_position": cam.position}


@pytest.mark.parametrize("size", [256, 512])
def test_derived_channels_equal_the_traced_ones(size):
    meshes = _meshes()
    partly_out = 0
    for name, tris in meshes.items():
        tracer = Tracer(tris)
        for i, cam in enumerate(_cameras(size, tris)):
            if cam.position[2] <= 0:
                continue
            tr = tracer.trace(cam)
            assert tr.invalid_feet == 0 and tr.mask.any(), (name, i)
            traced = view_labels(tr, cam)
            m = tr.mask
            edge = m[0].any() | m[-1].any() | m[:, 0].any() | m[:, -1].any()
            partly_out += bool(edge)
            exr = fmt.encode_labels(traced, camera=cam)
            # what a format-5 row stores: nothing derivable
            assert sorted(fmt.decode_labels(exr)) == ["depth_back", "depth_front", "mask"]
            got = fmt.labels_of(_rec(cam, exr))
            v4 = fmt.decode_labels(fmt.encode_labels(traced, full=True))  # today's stored values
            assert set(got) == set(fmt.LABEL_CHANNELS)
            for k in fmt.LABEL_CHANNELS:
                assert got[k].dtype == np.float32 and got[k].shape == (size, size), k
                assert np.array_equal(np.isnan(got[k]), np.isnan(traced[k])), (name, i, k)
            assert np.array_equal(got["mask"] > 0.5, m) and set(np.unique(got["mask"])) <= {0.0, 1.0}
            for k in ("latitude", "up_x", "up_y"):  # closed form: float32 rounding only
                assert np.nanmax(np.abs(got[k] - traced[k])) < 1e-6, (name, i, k)
            for k in ("ph_front", "ph_back"):
                assert np.nanmax(np.abs(got[k] - traced[k])) <= fmt.PH_BUDGET_PX + 1e-3, (name, i, k)
                assert np.nanmax(np.abs(got[k] - v4[k])) <= 0.05, (name, i, k)
            for k in ("depth_front", "depth_back"):  # ≥ 12 mantissa bits kept
                rel = np.abs(got[k] - traced[k]) / traced[k]
                assert np.nanmax(rel) <= 2.0 ** -13 + 1e-7, (name, i, k)
    assert partly_out >= 2  # the out-of-frame views did leave the frame


def test_channels_limit_the_work_and_the_result():
    from orgdata.geometry.shapes import box

    cam = Camera.look_at(64, 64, 50.0, (2.0, -2.0, 1.5), (0, 0, 0.3), roll_deg=7)
    traced = view_labels(Tracer(box((1, 0.6, 0.4)).triangles).trace(cam), cam)
    sa = np.where(traced["mask"] > 0.5, 0.0, 0.3)
    exr = fmt.encode_labels({**traced, "shadow_alpha": sa}, camera=cam)
    # the mask alone needs no camera at all
    assert set(fmt.labels_of({"labels_exr": exr}, ["mask"])) == {"mask"}
    got = fmt.labels_of(_rec(cam, exr), ["ph_back", "shadow_alpha"])
    assert set(got) == {"ph_back", "shadow_alpha"}
    assert np.array_equal(got["shadow_alpha"], np.round(sa * 255).astype(np.float32) / np.float32(255))


def _write_like(ds: Path, fn, version: int):
    """Rewrite every shard of ``ds`` with ``fn(table)``, its schema metadata saying ``version``,
    and re-sign it in the manifest (as that version's writer would have)."""
    m = json.loads((ds / "manifest.json").read_text())
    for sh in m["shards"]:
        p = ds / sh["file"]
        t = fn(pq.read_table(p))
        t = as_version(t, version)
        pq.write_table(t, p, row_group_size=16, compression="zstd")
        sh.update(rows=t.num_rows, bytes=p.stat().st_size, sha256=hashlib.sha256(p.read_bytes()).hexdigest())
    m["format_version"] = version
    (ds / "manifest.json").write_text(json.dumps(m))


def _traced_full(rec: dict) -> bytes:
    """The label EXR a format-4 writer stored for this row: its view re-traced (float64), every
    channel in the full layout."""
    from orgdata.pipeline.renderers import EmbreeRenderer

    cam = fmt.camera_of(rec)
    tr = Tracer(EmbreeRenderer().load(rec["source"]).triangles).trace(cam)
    return fmt.encode_labels(view_labels(tr, cam), full=True)


def _full_layout(rows=None):
    """``fn(table)`` putting rows ``rows`` (all: None) into the format 3/4 label layout."""
    def fn(t):
        recs = t.to_pylist()
        exrs = [_traced_full(r) if rows is None or i in rows else r["labels_exr"] for i, r in enumerate(recs)]
        i = t.schema.get_field_index("labels_exr")
        return t.set_column(i, t.schema.field(i), pa.array(exrs, pa.binary()))
    return fn


@pytest.fixture
def v4_dataset(embree_dataset, tmp_path):
    ds = tmp_path / "v4"
    shutil.copytree(embree_dataset, ds)
    _write_like(ds, _full_layout(), 4)
    return ds


def _tree_digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_v4_dataset_reads_validates_and_trains(v4_dataset, embree_dataset):
    from orgdata.dataset.reader import Dataset
    from orgdata.model.data import ShardDataset
    from orgdata.tools.validate import validate_dataset

    rec = pq.read_table(v4_dataset / "shards").slice(0, 1).to_pylist()[0]
    assert fmt.labels_version(rec) == 4 and "latitude" in fmt.decode_labels(rec["labels_exr"])
    rep = validate_dataset(v4_dataset, deep=True)
    assert rep.ok, [str(p) for p in rep.problems]
    # the same maps as the format-5 original, through the one reader
    new = Dataset(embree_dataset)
    for r in pq.read_table(v4_dataset / "shards").to_pylist():
        a, b = fmt.labels_of(r), fmt.labels_of(new.get_record(r["object_id"], r["view"]))
        for k in fmt.LABEL_CHANNELS:  # within the stated precisions (docs/format.md §3)
            tol = {"ph_front": 0.05, "ph_back": 0.05, "depth_front": 1e-3, "depth_back": 1e-3}.get(k, 1e-3)
            assert np.allclose(a[k].astype(np.float32), b[k], rtol=0, atol=tol, equal_nan=True), k
    item = ShardDataset(v4_dataset, "all", 32)[0]
    assert item["target"].shape == (5, 32, 32) and bool(item["valid"][0].any())


def test_mixed_rows_validate_and_merge(embree_dataset, tmp_path):
    """A shard holding format-4 and format-5 rows (a resumed or retried old run): each row says its
    own layout, so validate and merge accept the mixture."""
    from orgdata.dataset.merge import merge_dataset
    from orgdata.tools.validate import validate_dataset

    ds = tmp_path / "mixed"
    shutil.copytree(embree_dataset, ds)
    _write_like(ds, _full_layout(rows={0, 3, 5}), 5)
    versions = [fmt.labels_version(r) for r in pq.read_table(ds / "shards").to_pylist()]
    assert versions.count(4) == 3 and versions.count(5) == 5
    rep = validate_dataset(ds)
    assert rep.ok, [str(p) for p in rep.problems]
    assert merge_dataset(ds, verify_sha256=True).complete


def test_validate_names_a_damaged_format5_row(embree_dataset, tmp_path):
    from orgdata.tools.validate import validate_dataset

    ds = tmp_path / "bad"
    shutil.copytree(embree_dataset, ds)

    def damage(t):
        recs = t.to_pylist()
        L = fmt.labels_of(recs[0])
        m = L["mask"] > 0.5
        L["depth_back"] = np.where(m, L["depth_front"] * 0.9, np.nan)  # back in front of the front
        exrs = [r["labels_exr"] for r in recs]
        exrs[0] = fmt.encode_labels(L)
        i = t.schema.get_field_index("labels_exr")
        return t.set_column(i, t.schema.field(i), pa.array(exrs, pa.binary()))

    _write_like(ds, damage, 5)
    msgs = [p.message for p in validate_dataset(ds).problems]
    assert any("depth_back < depth_front" in s for s in msgs), msgs


def test_migrate_converts_and_the_copy_validates_and_resumes(v4_dataset, embree_dataset, tmp_path):
    from click.testing import CliRunner

    from orgdata.cli import main
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec
    from orgdata.tools.validate import validate_dataset

    before = _tree_digest(v4_dataset)
    out = tmp_path / "v5"
    r = CliRunner().invoke(main, ["migrate", str(v4_dataset), "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "8 re-encoded" in r.output and "format 4 8" in r.output
    assert _tree_digest(v4_dataset) == before  # the source is only read
    recs = pq.read_table(out / "shards").to_pylist()
    assert [fmt.labels_version(x) for x in recs] == [5] * 8
    assert pq.ParquetFile(next((out / "shards").glob("*.parquet"))).schema_arrow.metadata[b"orgdata_format"] == b"5"
    assert json.loads((out / "manifest.json").read_text())["format_version"] == 5
    rep = validate_dataset(out, deep=True)
    assert rep.ok and rep.rows == 8, [str(p) for p in rep.problems]
    old = {(x["object_id"], x["view"]): x for x in pq.read_table(v4_dataset / "shards").to_pylist()}
    for x in recs:
        a, b = fmt.labels_of(old[(x["object_id"], x["view"])]), fmt.labels_of(x)
        assert np.nanmax(np.abs(a["ph_front"] - b["ph_front"])) <= 0.05
        assert x["rgb_png"] == old[(x["object_id"], x["view"])]["rgb_png"] or np.array_equal(
            fmt.decode_png(fmt.rgb_png_of(x)), fmt.decode_png(fmt.rgb_png_of(old[(x["object_id"], x["view"])])))
    # a render resumed into the copy finds everything done
    s = render_dataset([embree_dataset.parent / "assets"], out, load_spec("test"), seed=0, workers=1,
                       renderer="embree", progress=False)
    assert s.skipped == 4 and s.views == 0 and s.failed == 0


def test_migrate_refuses_to_overwrite(v4_dataset, tmp_path):
    import subprocess
    import sys

    from test_exit_codes import ENV, assert_usage_error

    before = _tree_digest(v4_dataset)
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    for out, words in ((full, ("exists and is not empty",)), (v4_dataset / "inside", ("inside",)),
                       (v4_dataset, ("inside",))):
        r = subprocess.run([sys.executable, "-m", "orgdata", "migrate", str(v4_dataset), "--out", str(out)],
                           capture_output=True, text=True, env=ENV, timeout=120)
        assert_usage_error(r, *words)
    assert (full / "keep.txt").read_text() == "mine" and sorted(p.name for p in full.iterdir()) == ["keep.txt"]
    assert _tree_digest(v4_dataset) == before
    r = subprocess.run([sys.executable, "-m", "orgdata", "migrate", str(tmp_path), "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, env=ENV, timeout=120)
    assert_usage_error(r, "no plan.json")


def test_labels_that_are_not_the_cameras_are_stored_whole():
    """row_to_record with a network's (or edited) labels must not swap them for the camera's:
    such a row keeps the full layout and reads back as given."""
    from orgdata.geometry.shapes import box

    cam = Camera.look_at(64, 64, 50.0, (2.0, -2.0, 1.5), (0, 0, 0.3), roll_deg=7)
    traced = view_labels(Tracer(box((1, 0.6, 0.4)).triangles).trace(cam), cam)
    for name, edit in (("ph_front", lambda a: a * 0.5), ("latitude", lambda a: a + 0.01)):
        lab = {**traced, name: edit(traced[name])}
        exr = fmt.encode_labels(lab, camera=cam)
        assert fmt.labels_version(_rec(cam, exr)) == 4, name
        got = fmt.labels_of(_rec(cam, exr))
        assert np.allclose(got[name], lab[name], atol=1e-3, equal_nan=True), name
    assert fmt.labels_version(_rec(cam, fmt.encode_labels(traced, camera=cam))) == 5
