"""Textures that fail are visible: never magenta, the material's base colour instead, a
``kind: detail`` warning on every row of the object, counted by kind in the run summary, in
``validate`` (not a problem), in ``stats``, and a ``qc`` rule that can drop such objects.
Older datasets without the ``warnings`` column stay valid."""
from __future__ import annotations

import base64
import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _shards import as_version

from orgdata.dataset.format import WARNING_KINDS, warning_counts, warning_kind
from orgdata.spec import load_spec

SPEC = load_spec("test")
ONE_VIEW = SPEC.with_overrides(views=1)
TRI_OBJ = ("v -0.5 0 -0.5\nv 0.5 0 -0.5\nv 0.5 0 0.5\nv -0.5 0 0.5\nv 0 1 0\n"
           "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\n"
           "usemtl m\nf 1/1 2/2 5/5\nf 2/2 3/3 5/5\nf 3/3 4/4 5/5\nf 4/4 1/1 5/5\nf 4/4 3/3 2/2 1/1\n")
KD = (0.1, 0.3, 0.9)  # the OBJ's Kd: blue


def _obj_with_texture(folder: Path, name: str, texture: bytes | None) -> Path:
    """A pyramid OBJ whose MTL has Kd blue and ``map_Kd NAME.png`` (``texture`` its bytes)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.mtl").write_text(f"newmtl m\nKd {KD[0]} {KD[1]} {KD[2]}\nmap_Kd {name}.png\n")
    if texture is not None:
        (folder / f"{name}.png").write_bytes(texture)
    p = folder / f"{name}.obj"
    p.write_text(f"mtllib {name}.mtl\n" + TRI_OBJ)
    return p


def _gltf_with_image(folder: Path, name: str, image: dict, factor=(0.9, 0.15, 0.1, 1.0)) -> Path:
    """A textured glTF triangle pair; ``image`` is its one image entry."""
    import trimesh
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.8))
    uv = np.random.default_rng(0).random((len(box.vertices), 2))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.new("RGB", (4, 4), (255, 255, 255)))
    tmp = folder / f"_{name}_src.gltf"
    box.export(tmp)
    gj = json.loads(tmp.read_text())
    for b in gj["buffers"]:  # inline the buffers so the file stands alone
        data = (folder / b["uri"]).read_bytes()
        (folder / b["uri"]).unlink()
        b["uri"] = "data:application/octet-stream;base64," + base64.b64encode(data).decode()
    tmp.unlink()
    gj["images"] = [image]
    gj["materials"][0]["pbrMetallicRoughness"]["baseColorFactor"] = list(factor)
    p = folder / f"{name}.gltf"
    p.write_text(json.dumps(gj))
    return p


def _magenta(rgba: np.ndarray) -> int:
    px = rgba[rgba[..., 3] > 0].astype(int)
    return int(((px[:, 0] > 180) & (px[:, 1] < 80) & (px[:, 2] > 180)).sum())


def test_warning_kinds_are_counted():
    assert warning_kind("texture-missing: a.png (not found)") == "texture-missing"
    assert warning_kind("something else: x") == "other"
    rows = [["texture-missing: a", "texture-missing: b"], None, [], ["reference-outside: c", "texture-missing: a"]]
    assert warning_counts(rows) == {"texture-missing": 2, "reference-outside": 1}
    assert set(WARNING_KINDS) >= {"texture-missing", "texture-undecodable", "texture-too-large",
                                  "reference-outside", "vertex-colors"}


# --- Blender: what the importer could not load ------------------------------------------------

@pytest.fixture
def session(blender_session):
    return blender_session


def _render(session, lo):
    from orgdata.geometry.camera import Camera

    cam = Camera.look_at(64, 64, 40.0, (1.6, -1.9, 1.4), (0.0, 0.0, 0.4))
    return session.render_view(cam, [], 1.0, dataclasses.replace(SPEC.render, samples=4)).rgba


@pytest.mark.blender
def test_corrupt_obj_texture_renders_base_colour_with_a_warning(session, tmp_path):
    p = _obj_with_texture(tmp_path, "corrupt", b"\x89PNG\r\n\x1a\n" + os.urandom(300))
    lo = session.load_object(p)
    assert [warning_kind(w) for w in lo.warnings] == ["texture-undecodable"], lo.warnings
    assert "corrupt.png" in lo.warnings[0]
    assert lo.untextured  # nothing of the texture reached the render
    rgba = _render(session, lo)
    assert _magenta(rgba) == 0
    px = rgba[rgba[..., 3] == 255][:, :3].astype(float)
    assert len(px) > 100 and np.median(px[:, 2]) > 1.5 * np.median(px[:, 0])  # Kd's blue


@pytest.mark.blender
def test_garbage_data_uri_texture_keeps_the_gltf_base_colour(session, tmp_path):
    garbage = "data:image/png;base64," + base64.b64encode(b"\x89PNG\r\n\x1a\nGARBAGE" * 8).decode()
    p = _gltf_with_image(tmp_path, "datauri", {"uri": garbage})
    lo = session.load_object(p)
    assert [warning_kind(w) for w in lo.warnings] == ["texture-undecodable"], lo.warnings
    rgba = _render(session, lo)
    assert _magenta(rgba) == 0
    px = rgba[rgba[..., 3] == 255][:, :3].astype(float)
    # baseColorFactor (0.9, 0.15, 0.1) alone: red, not the factor times a grey default
    assert np.median(px[:, 0]) > 2 * np.median(px[:, 1]) and np.median(px[:, 0]) > 120


@pytest.mark.blender
def test_missing_gltf_texture_is_one_warning(session, tmp_path):
    p = _gltf_with_image(tmp_path, "missing", {"uri": "nothere.png"})
    lo = session.load_object(p)
    assert len(lo.warnings) == 1 and "nothere.png" in lo.warnings[0], lo.warnings
    assert _magenta(_render(session, lo)) == 0


@pytest.mark.blender
def test_a_good_texture_gives_no_warning(session, tmp_path):
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (200, 60, 30)).save(buf, format="PNG")
    lo = session.load_object(_obj_with_texture(tmp_path, "good", buf.getvalue()))
    assert lo.warnings == [] and not lo.untextured


# --- the pipeline: rows, summary, validate, stats, qc -----------------------------------------

@pytest.mark.blender
def test_warnings_reach_rows_summary_validate_stats_and_qc(tmp_path):
    from orgdata.pipeline.run import render_dataset
    from orgdata.tools.qc import load_rules, run_qc
    from orgdata.tools.stats import dataset_stats, stats_table
    from orgdata.tools.validate import validate_dataset

    src = tmp_path / "in"
    _obj_with_texture(src, "corrupt", b"\x89PNG\r\n\x1a\n" + os.urandom(300))
    from PIL import Image
    Image.new("RGB", (8, 8), (200, 60, 30)).save(src / "good.png")
    _obj_with_texture(src, "good", None)
    out = tmp_path / "ds"
    s = render_dataset([src], out, SPEC, renderer="blender", device="cpu", progress=False)
    assert s.done == 2 and not s.failures
    assert s.warnings_by_kind() == {"texture-undecodable": 1}
    assert "objects with warnings" in s.table() and "texture-undecodable 1" in s.table()
    rows = {(r["object_id"], r["view"]): r for r in pq.read_table(out / "shards").select(
        ["object_id", "view", "warnings", "untextured"]).to_pylist()}
    assert len(rows) == 2 * SPEC.job.views
    for (oid, _), r in rows.items():
        if oid == "corrupt.obj":
            assert [warning_kind(w) for w in r["warnings"]] == ["texture-undecodable"] and r["untextured"]
        else:
            assert r["warnings"] == [] and not r["untextured"]
    rep = validate_dataset(out)
    assert rep.ok, rep.details()
    assert rep.views_with_warnings == SPEC.job.views
    assert rep.warnings_by_kind == {"texture-undecodable": SPEC.job.views}
    assert f"{SPEC.job.views} views with warnings (not problems: texture-undecodable {SPEC.job.views})" \
        in rep.summary_table()
    st = dataset_stats(out)
    assert (st["views_with_warnings"], st["objects_with_warnings"]) == (SPEC.job.views, 1)
    assert st["warnings_by_kind"] == {"texture-undecodable": SPEC.job.views}
    assert "views with warnings" in stats_table(st)
    # qc: kept by default, dropped by the texture_failed rule when switched on
    run_qc(out, tmp_path / "index.parquet")
    idx = pq.read_table(tmp_path / "index.parquet").to_pylist()
    assert not any("texture_failed" in r["failed_rules"] for r in idx)
    rules = tmp_path / "rules.toml"
    rules.write_text("[rules.texture_failed]\nenabled = true\n")
    rep = run_qc(out, tmp_path / "index2.parquet", load_rules(rules))
    assert rep.by_rule["texture_failed"] == (SPEC.job.views, 1)
    idx = pq.read_table(tmp_path / "index2.parquet").to_pylist()
    assert {r["object_id"] for r in idx if "texture_failed" in r["failed_rules"]} == {"corrupt.obj"}
    assert not any(r["keep"] for r in idx if r["object_id"] == "corrupt.obj")


def test_datasets_without_the_warnings_column_stay_valid(embree_dataset_copy):
    """A format-3 dataset (no ``warnings`` column): validate is clean, stats and qc read it."""
    from orgdata.fileio import sha256_file
    from orgdata.tools.qc import run_qc
    from orgdata.tools.stats import dataset_stats
    from orgdata.tools.validate import validate_dataset

    root = embree_dataset_copy
    m = json.loads((root / "manifest.json").read_text())
    for sh in m["shards"]:
        p = root / sh["file"]
        t = pq.read_table(p)
        t = as_version(t.drop_columns(["warnings"]), 3)
        pq.write_table(t, p, row_group_size=16, compression="zstd")
        sh["bytes"], sh["sha256"] = p.stat().st_size, sha256_file(p)
        assert "warnings" not in pq.ParquetFile(p).schema_arrow.names
    (root / "manifest.json").write_text(json.dumps(m))
    rep = validate_dataset(root)
    assert rep.ok and rep.views_with_warnings == 0, rep.details()
    assert dataset_stats(root)["views_with_warnings"] == 0
    assert run_qc(root, root.parent / "i.parquet").views == rep.rows
