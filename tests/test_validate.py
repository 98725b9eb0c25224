"""orgdata validate: a clean dataset passes; each kind of corruption is caught and named."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from click.testing import CliRunner

from orgdata.cli import main
from orgdata.dataset.format import camera_of, encode_labels, labels_of
from orgdata.fileio import sha256_file
from orgdata.tools.validate import validate_dataset

SHARD = "shards/shard-00000.parquet"


def run_validate(ds, *args):
    res = CliRunner().invoke(main, ["validate", str(ds), *args])
    return res.exit_code, res.output


def rewrite_shard(ds, fn, row_group_size=16, update_manifest=True):
    """Rewrite the shard as ``fn(table)``; optionally re-sign it in the manifest so that only
    the content checks can notice."""
    path = ds / SHARD
    table = fn(pq.read_table(path))
    pq.write_table(table, path, row_group_size=row_group_size, compression="zstd")
    if update_manifest:
        m = json.loads((ds / "manifest.json").read_text())
        s = m["shards"][0]
        s.update(rows=table.num_rows, bytes=path.stat().st_size, sha256=sha256_file(path))
        (ds / "manifest.json").write_text(json.dumps(m))
    return table


def set_column(table, name, values):
    i = table.schema.get_field_index(name)
    return table.set_column(i, table.schema.field(i), pa.array(values, type=table.schema.field(i).type))


def test_clean_dataset_passes(embree_dataset):
    code, out = run_validate(embree_dataset, "--deep")
    assert code == 0, out
    assert "OK - 0 problem(s); 8 views, 4 objects done" in out
    assert "8 views re-traced" in out
    rep = validate_dataset(embree_dataset, jobs=2)
    assert rep.ok and rep.rows == 8 and rep.objects == 4


def test_corrupt_byte(embree_dataset_copy):
    ds = embree_dataset_copy
    path = ds / SHARD
    data = bytearray(path.read_bytes())
    i = len(data) // 2  # inside the payload pages
    data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    code, out = run_validate(ds)
    assert code == 1
    assert f"[manifest] {SHARD}: sha256" in out and "bytes changed since it was written" in out


def test_deleted_row_group(embree_dataset_copy):
    ds = embree_dataset_copy
    # the shard with groups of 2 rows, properly signed: then drop its second group unsigned
    rewrite_shard(ds, lambda t: t, row_group_size=2)
    assert validate_dataset(ds).ok
    pf = pq.ParquetFile(ds / SHARD)
    assert pf.num_row_groups == 4
    kept = pa.concat_tables([pf.read_row_group(g) for g in (0, 2, 3)])
    lost = pf.read_row_group(1).to_pylist()
    pq.write_table(kept, ds / SHARD, row_group_size=2)
    code, out = run_validate(ds)
    assert code == 1
    assert f"{SHARD}: holds 6 rows, manifest says 8" in out
    assert [(r["object_id"], r["view"]) for r in lost] == [("cylinder.obj", 0), ("cylinder.obj", 1)]
    assert "(cylinder.obj): done object lacks view(s) [0, 1]" in out
    assert f"{SHARD}: objects in the file differ from the manifest's list; listed but no rows: ['cylinder.obj']" in out


def test_truncated_shard(embree_dataset_copy):
    ds = embree_dataset_copy
    path = ds / SHARD
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    code, out = run_validate(ds)
    assert code == 1
    assert f"{SHARD}: file is {len(data) * 2 // 3} bytes, manifest says {len(data)}" in out
    assert f"{SHARD}: not a readable Parquet file" in out
    # every done object then lacks all its views
    assert out.count("done object lacks view(s) [0, 1]") == 4


def test_swapped_pitch_roll_columns(embree_dataset_copy):
    ds = embree_dataset_copy
    t = rewrite_shard(ds, lambda t: set_column(set_column(t, "pitch_deg", t["roll_deg"].to_pylist()),
                                               "roll_deg", t["pitch_deg"].to_pylist()))
    rep = validate_dataset(ds)
    bad = [p for p in rep.problems if p.check == "camera"]
    assert {(p.object_id, p.view) for p in bad} == set(zip(t["object_id"].to_pylist(), t["view"].to_pylist()))
    assert all("R differs from rotation_from_angles" in p.message for p in bad)
    assert not [p for p in rep.problems if p.check == "manifest"]  # re-signed: content checks only
    code, out = run_validate(ds)
    assert code == 1 and f"[camera] {SHARD} row 0 (box.obj:0): R differs" in out


def full_labels(t, i):
    """Every label map of row ``i`` of table ``t`` (format 5 derives some from the camera)."""
    return labels_of(t.slice(i, 1).to_pylist()[0])


def test_swapped_ph_front_back_channels(embree_dataset_copy):
    """Rows in the full layout (formats 3/4: pixel heights stored beside the depths)."""
    ds = embree_dataset_copy

    def swap(t):
        payload = []
        for i in range(t.num_rows):
            L = full_labels(t, i)
            L["ph_front"], L["ph_back"] = L["ph_back"], L["ph_front"]
            payload.append(encode_labels(L, full=True))
        return set_column(t, "labels_exr", payload)

    rewrite_shard(ds, swap)
    rep = validate_dataset(ds)
    msgs = [p.message for p in rep.problems]
    assert rep.problems and {p.check for p in rep.problems} == {"physics"}
    assert sum("ph_front:" in m and "recomputed from depth_front" in m for m in msgs) == 8
    assert sum("ph_back:" in m and "recomputed from depth_back" in m for m in msgs) == 8
    code, out = run_validate(ds)
    assert code == 1 and "[physics]" in out


def test_bad_values_and_bookkeeping(embree_dataset_copy):
    ds = embree_dataset_copy

    def damage(t):
        L = full_labels(t, 0)
        m = L["mask"] > 0.5
        L["ph_front"] = np.where(m, L["ph_front"], 1.0).astype(np.float32)  # values off the mask
        L["up_x"] = (L["up_x"] * 1.1).astype(np.float16)                     # not unit any more
        payload = t["labels_exr"].to_pylist()
        payload[0] = encode_labels(L, full=True)  # a full-layout (format 4) row among format-5 ones
        t = set_column(t, "labels_exr", payload)
        pos = t["camera_position"].to_pylist()
        pos[1] = [pos[1][0], pos[1][1], -0.5]                               # under the ground
        t = set_column(t, "camera_position", pos)
        return pa.concat_tables([t, t.slice(2, 1)])                          # a duplicate row

    rewrite_shard(ds, damage)
    (ds / "shards" / ".shard-00001.parquet.123.part").write_bytes(b"x")
    m = json.loads((ds / "manifest.json").read_text())
    m["retrying"]["tower.obj"] = {"object_id": "tower.obj", "reason": "reopened"}  # yet complete
    (ds / "manifest.json").write_text(json.dumps(m))
    code, out = run_validate(ds, "--jobs", "2")
    assert code == 1
    for text in ["row 0 (box.obj:0): ph_front: ", "pixels off the mask have a value (must be NaN)",
                 "row 0 (box.obj:0): up: ", "|up_x² + up_y² - 1| > 0.003",
                 "row 0 (box.obj:0): up differs from up_at(K, R)",
                 "row 1 (box.obj:1): camera position z = -0.5 is not above the ground",
                 "row 8 (cylinder.obj:0): duplicate row cylinder.obj:0 (also in shards/shard-00000.parquet row 2)",
                 "shards/.shard-00001.parquet.123.part: temporary file under shards/",
                 "(tower.obj): planned object is neither done nor a recorded failure"]:
        assert text in out, text


def test_deep_catches_a_changed_source(embree_dataset_copy, tmp_path):
    import trimesh

    ds = embree_dataset_copy
    other = tmp_path / "fatter_box.obj"
    trimesh.creation.box(extents=(1.0, 0.9, 0.7)).export(other)
    rewrite_shard(ds, lambda t: set_column(t, "source", [str(other) if o == "box.obj" else s for o, s in
                                                         zip(t["object_id"].to_pylist(), t["source"].to_pylist())]))
    plan = json.loads((ds / "plan.json").read_text())
    for o in plan["objects"]:
        if o[0] == "box.obj":
            o[1] = str(other)
    (ds / "plan.json").write_text(json.dumps(plan))
    assert validate_dataset(ds).ok  # the stored rows are self-consistent ...
    rep = validate_dataset(ds, deep=True)  # ... but no longer what the source gives
    bad = {(p.object_id, p.view) for p in rep.problems}
    assert bad == {("box.obj", 0), ("box.obj", 1)}
    assert all(p.check == "deep" for p in rep.problems)
    assert any("mask differs from the re-traced hit mask" in p.message for p in rep.problems)


def test_shadow_alpha_channel_checked(embree_dataset_copy):
    """The optional contact-shadow channel: a row with a valid one passes, a shadow over the
    object's own opaque pixels (or outside [0, 1]) is named."""
    from orgdata.dataset.format import decode_png

    ds = embree_dataset_copy

    def add(bad):
        def fn(t):
            payload = []
            for i, png in enumerate(t["rgb_png"].to_pylist()):
                L = full_labels(t, i)
                a = decode_png(png["bytes"])[..., 3] / 255.0
                sa = (0.5 * (1 - a)).astype(np.float16)  # a valid shadow: never over the object
                if bad and i == 0:
                    sa = np.full_like(sa, 0.7)  # also over the opaque object pixels
                if bad and i == 1:
                    sa[0, 0] = np.float16(1.5)
                cam = camera_of(t.slice(i, 1).to_pylist()[0])
                payload.append(encode_labels({**L, "shadow_alpha": sa}, camera=cam))
            return set_column(t, "labels_exr", payload)
        return fn

    rewrite_shard(ds, add(False))
    assert "shadow_alpha" in full_labels(pq.read_table(ds / SHARD), 0)
    rep = validate_dataset(ds)
    assert rep.ok, [p.message for p in rep.problems]
    rewrite_shard(ds, add(True))
    msgs = [(p.view, p.message) for p in validate_dataset(ds).problems]
    assert any("shadow_alpha:" in m and "above 1 - alpha" in m for _, m in msgs), msgs
    assert any("shadow_alpha: 1 pixels outside [0, 1]" in m for _, m in msgs), msgs


def test_shadow_alpha_is_stored_as_an_8bit_matte():
    """shadow_alpha is rounded to k/255 on the way in: noise below what an 8-bit composite can
    show is not stored, and 0 ≤ shadow_alpha ≤ 1 − alpha still holds for alpha = j/255."""
    rng = np.random.default_rng(0)
    H = W = 64
    alpha = rng.integers(0, 256, (H, W)) / 255.0
    noisy = np.clip((1 - alpha) * rng.uniform(0, 1, (H, W)) + rng.normal(0, 1e-3, (H, W)), 0, 1 - alpha)
    lab = {k: np.zeros((H, W), np.float32) for k in ("ph_front", "ph_back", "depth_front", "depth_back",
                                                       "latitude", "up_x", "up_y", "mask")}
    # both layouts: format 5 stores the integer k (HALF) and reads back k/255 in float32
    for full, exact in ((True, 5e-4), (False, 1e-7)):
        smooth = len(encode_labels({**lab, "shadow_alpha": np.round(noisy * 255) / 255}, full=full))
        exr = encode_labels({**lab, "shadow_alpha": noisy}, full=full)
        got = labels_of({"labels_exr": exr}, ["shadow_alpha"])["shadow_alpha"].astype(np.float64)
        k = np.round(got * 255)
        assert np.abs(got - k / 255).max() < exact  # multiples of 1/255 (up to half precision)
        assert np.abs(got - noisy).max() <= 0.5 / 255 + exact
        assert (got <= 1 - alpha + 1e-3).all() and (got >= 0).all()
        assert len(exr) == smooth


def test_deep_reimports_with_the_rows_up_axis(tmp_path):
    """``validate --deep`` re-imports each source through the Renderer interface with the row's
    own up axis: a Z-up render validates clean (re-imported Y-up, its normalisation differed)."""
    import trimesh

    from orgdata.meshes import Asset
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec

    assets = tmp_path / "assets"
    assets.mkdir()
    trimesh.creation.box(extents=(1.0, 0.6, 0.3)).export(assets / "slab.obj")
    out = tmp_path / "ds"
    summary = render_dataset([assets], out, load_spec("test"), seed=0, workers=1, renderer="embree",
                             progress=False, assets=[Asset("slab.obj", str(assets / "slab.obj"), "z")])
    assert summary.failed == 0
    rep = validate_dataset(out, deep=True)
    assert rep.ok, [p.message for p in rep.problems]
