"""Object tables in (CSV / JSONL / Parquet, Objaverse 1.0 and XL layouts), licences normalised
and filtered, metadata and the up axis on every row; rendered with the Blender-free renderer."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from orgdata.cli import main
from orgdata.dataset.licenses import license_matches, needs_attribution, normalize_license
from orgdata.dataset.reader import Dataset
from orgdata.dataset.store import PlanMismatch
from orgdata.geometry.shapes import write_procedural_assets
from orgdata.pipeline.objects import TableError, read_object_table
from orgdata.pipeline.run import render_dataset
from orgdata.spec import load_spec

SPEC = load_spec("test").with_overrides(views=1)


@pytest.mark.parametrize("raw,want", [
    ("by", "cc-by-4.0"), ("by-nc-sa", "cc-by-nc-sa-4.0"), ("cc0", "cc0-1.0"), ("CC-BY 4.0", "cc-by-4.0"),
    ("Creative Commons - Attribution - Non-Commercial", "cc-by-nc-4.0"),
    ("https://creativecommons.org/licenses/by-sa/3.0/", "cc-by-sa-3.0"),
    ("Attribution-NonCommercial-NoDerivatives 4.0 International", "cc-by-nc-nd-4.0"),
    ("MIT License", "mit"), ("Apache License 2.0", "apache-2.0"), ("GNU GPL v3", "gpl-3.0"),
    ("", "unknown"), (None, "unknown"), ("My Own Terms", "my-own-terms"),
])
def test_license_ids(raw, want):
    assert normalize_license(raw) == want
    assert normalize_license(want) == want  # ids are fixed points


def test_license_filter_and_attribution_rules():
    assert license_matches("cc-by-4.0", ["CC-BY 4.0"]) and not license_matches("cc-by-nc-4.0", ["cc-by-4.0"])
    assert license_matches("cc-by-nc-4.0", ["cc-by-*"]) and license_matches("cc0-1.0", ["cc0-*"])
    assert needs_attribution("cc-by-sa-4.0") and not needs_attribution("cc0-1.0")


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("meshes")
    write_procedural_assets(d / "m", 4, seed=5)
    return d


def _write_csv(path: Path, rows: list[dict]):
    cols = sorted({k for r in rows for k in r})
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)


def test_csv_table_metadata_reach_every_row_and_missing_file_is_input_failure(meshes, tmp_path):
    table = meshes / "objects.csv"  # paths relative to the table's folder
    _write_csv(table, [
        {"object_id": "a", "path": "m/shape_0000.obj", "license": "by", "attribution": "Chair by Ann",
         "source_url": "https://example.org/a", "tags": "chair,wood", "polycount": "1200"},
        {"object_id": "b", "path": "m/shape_0001.obj", "license": "CC0", "up_axis": "z"},
        {"object_id": "gone", "path": "m/not_downloaded_yet.obj", "license": "by-nc"},
        {"object_id": "skipped", "path": "", "license": "by"},
    ])
    t = read_object_table(table)
    assert [a.object_id for a in t.assets] == ["a", "b", "gone"] and t.no_path == 1
    assert t.assets[0].source == str((meshes / "m" / "shape_0000.obj").resolve())
    out = tmp_path / "ds"
    r = CliRunner().invoke(main, ["render", "--objects", str(table), "--out", str(out), "--spec", "test",
                                  "--views", "1", "--renderer", "embree", "--quiet"])
    assert r.exit_code == 0, r.output  # a missing file is the object's input failure, not the run's
    m = json.loads((out / "manifest.json").read_text())
    assert [(f["object_id"], f["class"], f["reason"]) for f in m["failures"]] == [("gone", "input", "no such file")]
    rows = {rec["object_id"]: rec for rec in Dataset(out).records()}
    a, b = rows["a"], rows["b"]
    assert (a["license"], a["attribution"], a["source_url"]) == ("cc-by-4.0", "Chair by Ann", "https://example.org/a")
    assert json.loads(a["meta_json"]) == {"polycount": "1200", "tags": ["chair", "wood"], "license_raw": "by"}
    assert (b["license"], b["up_axis"], a["up_axis"]) == ("cc0-1.0", "z", "y")
    # z-up: the file's z is world z, so the object's height is the file's z extent
    v = np.array([[float(x) for x in ln.split()[1:4]] for ln in (meshes / "m" / "shape_0001.obj").read_text().splitlines()
                  if ln.startswith("v ")])
    ext = np.ptp(v, axis=0)
    M = np.asarray(b["object_to_world"]).reshape(4, 4)
    assert np.isclose(M[2, 2] * ext[2], ext[2] / ext.max(), rtol=1e-9)


def test_jsonl_objaverse_1_layout_with_id_from_stem_and_license_filter(meshes, tmp_path):
    glbs = tmp_path / "glbs" / "000-023"
    glbs.mkdir(parents=True)
    import trimesh

    uids = ["8476c4170df24cf5bbe6967222d1a42d", "a1b2c3d4e5f60718293a4b5c6d7e8f90", "ffffeeee000011112222333344445555"]
    for u in uids:
        trimesh.creation.box().export(glbs / f"{u}.glb")
    table = tmp_path / "annotations.jsonl"
    lic = {uids[0]: "by", uids[1]: "by-nc", uids[2]: "cc0"}
    with open(table, "w") as f:
        for u in uids:  # the Objaverse 1.0 annotation fields users keep
            f.write(json.dumps({"path": f"glbs/000-023/{u}.glb", "name": f"Thing {u[:4]}", "license": lic[u],
                                "user": {"username": "ann3d", "displayName": "Ann"},
                                "viewerUrl": f"https://sketchfab.com/3d-models/{u}"}) + "\n")
    t = read_object_table(table, id_from="stem", licenses=["cc-by-4.0", "cc0-1.0"])
    assert [a.object_id for a in t.assets] == [uids[0], uids[2]]
    assert t.excluded_by_license == {"cc-by-nc-4.0": 1}
    a0 = t.assets[0].meta
    assert a0.attribution == f'"Thing {uids[0][:4]}" by Ann'
    assert a0.source_url == f"https://sketchfab.com/3d-models/{uids[0]}"
    # the CLI: the same filter, and nothing written for a filter that keeps nothing
    r = CliRunner().invoke(main, ["render", "--objects", str(table), "--id-from", "stem", "--license", "mit",
                                  "--out", str(tmp_path / "none"), "--renderer", "embree", "--quiet"])
    assert r.exit_code == 2 and "no objects to render" in r.output and not (tmp_path / "none").exists()


def test_objaverse_xl_parquet_annotations_with_a_path_column(meshes, tmp_path):
    src = [str((meshes / "m" / f"shape_000{i}.obj").resolve()) for i in range(3)]
    t = pa.table({
        "fileIdentifier": ["https://github.com/u/r/blob/abc/a.obj", "https://www.thingiverse.com/thing:1",
                           "https://github.com/u/r/blob/abc/a_copy.obj"],
        "source": ["github", "thingiverse", "github"],
        "license": ["MIT License", "Creative Commons - Attribution", "MIT License"],
        "fileType": ["obj", "obj", "obj"],
        "sha256": ["aa" * 32, "bb" * 32, "aa" * 32],  # the third is a duplicate of the first
        "metadata": ['{"repo": "u/r"}', "{}", '{"repo": "u/r"}'],
        "path": [src[0], src[1], src[0]],
    })
    p = tmp_path / "xl.parquet"
    pq.write_table(t, p)
    tab = read_object_table(p)
    assert tab.id_column == "sha256" and [a.object_id for a in tab.assets] == ["aa" * 32, "bb" * 32]
    assert tab.duplicates == 1
    a, b = tab.assets
    assert (a.meta.license, b.meta.license) == ("mit", "cc-by-4.0")
    assert a.meta.source_url == "https://github.com/u/r/blob/abc/a.obj"
    meta = json.loads(a.meta.meta_json)
    assert meta["metadata"] == {"repo": "u/r"} and meta["source"] == "github" and meta["fileType"] == "obj"


def test_table_errors_name_the_file_and_row_problems_fail_only_their_object(meshes, tmp_path):
    bad = tmp_path / "nopath.csv"
    _write_csv(bad, [{"object_id": "a", "file": "x.obj"}])
    with pytest.raises(TableError, match=r"nopath.csv: no 'path' column"):
        read_object_table(bad)
    clash = tmp_path / "clash.csv"
    _write_csv(clash, [{"object_id": "a", "path": str(meshes / "m" / "shape_0000.obj")},
                       {"object_id": "a", "path": str(meshes / "m" / "shape_0001.obj")}])
    with pytest.raises(TableError, match=r"clash.csv: rows 2 and 3 give the same object id 'a'"):
        read_object_table(clash)
    broken = tmp_path / "broken.jsonl"
    broken.write_text('{"path": "a.obj"}\n{not json\n')
    with pytest.raises(TableError, match=r"broken.jsonl: line 2: not valid JSON"):
        read_object_table(broken)
    with pytest.raises(TableError, match="not an object table"):
        read_object_table(bad.rename(tmp_path / "objects.xlsx"))
    axis = tmp_path / "axis.csv"
    _write_csv(axis, [{"object_id": "ok", "path": str(meshes / "m" / "shape_0000.obj")},
                      {"object_id": "tilted", "path": str(meshes / "m" / "shape_0001.obj"), "up_axis": "w"}])
    s = render_dataset([], tmp_path / "ds", SPEC, renderer="embree", progress=False,
                       assets=read_object_table(axis).assets)
    assert (s.done, s.failed, s.exit_code) == (1, 1, 0)
    assert s.failures[0]["class"] == "input" and "bad up_axis 'w'" in s.failures[0]["reason"]
    assert "row 3 of axis.csv" in s.failures[0]["reason"]


def test_up_axis_is_identity_and_metadata_is_not(meshes, tmp_path):
    rows = [{"object_id": "a", "path": "m/shape_0000.obj", "license": "by"},
            {"object_id": "b", "path": "m/shape_0001.obj", "license": "by"}]
    table = meshes / "t2.csv"
    _write_csv(table, rows)
    out = tmp_path / "ds"
    render_dataset([], out, SPEC, renderer="embree", progress=False, assets=read_object_table(table).assets)
    # a corrected licence column resumes (nothing to redo) ...
    _write_csv(table, [dict(r, license="cc0") for r in rows])
    s = render_dataset([], out, SPEC, renderer="embree", progress=False, assets=read_object_table(table).assets)
    assert s.skipped == 2 and s.exit_code == 0
    # ... another up axis changes the rows: refused, naming it
    with pytest.raises(PlanMismatch, match=r"up axis of 2 object\(s\) differs \(a: y in this dataset, z requested\)"):
        render_dataset([], out, SPEC, renderer="embree", progress=False,
                       assets=read_object_table(table, up_axis="z").assets)
    r = CliRunner().invoke(main, ["render", str(meshes / "m"), "--objects", str(table), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "not both" in r.output


def test_triangle_budget_is_an_input_failure_and_plan_takes_the_table(meshes, tmp_path):
    import dataclasses

    import trimesh

    box = tmp_path / "in" / "box.ply"
    box.parent.mkdir()
    m = trimesh.creation.box()
    cols = np.tile([[200, 30, 30, 255]], (len(m.vertices), 1))
    cols[m.vertices[:, 0] > 0] = [30, 30, 200, 255]
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=cols)
    m.export(box)
    small = dataclasses.replace(SPEC, job=dataclasses.replace(SPEC.job, max_triangles=10))
    s = render_dataset([box.parent], tmp_path / "ds", small, renderer="embree", progress=False)
    assert s.exit_code == 0 and [(f["class"], f["reason"]) for f in s.failures] == [
        ("input", "12 triangles exceed the triangle budget job.max_triangles = 10")]
    # within the budget, the Blender-free renderer shades with the vertex colours
    s = render_dataset([box.parent], tmp_path / "ds2", SPEC, renderer="embree", progress=False)
    rec = next(Dataset(tmp_path / "ds2").records())
    from orgdata.dataset.format import decode_png, rgb_png_of

    rgb = decode_png(rgb_png_of(rec))[..., :3].reshape(-1, 3).astype(int)
    obj = rgb[rgb.sum(1) > 0]
    assert (obj[:, 0] > 2 * obj[:, 1]).any() and (obj[:, 2] > 2 * obj[:, 1]).any()  # red and blue faces
    assert rec["untextured"] is False and rec["triangles"] == 12
    # `orgdata plan` reads the same table and prints slice commands that carry it
    table = meshes / "plan.csv"
    _write_csv(table, [{"object_id": "a", "path": "m/shape_0000.obj", "license": "cc0"}])
    r = CliRunner().invoke(main, ["plan", "--objects", str(table), "--license", "cc0-1.0", "--out",
                                  str(tmp_path / "planned"), "--renderer", "embree", "--up-axis", "z"])
    assert r.exit_code == 0, r.output
    assert f"--objects {table} --license cc0-1.0 --up-axis z" in r.output
    plan = json.loads((tmp_path / "planned" / "plan.json").read_text())
    assert plan["objects"] == [["a", str((meshes / "m" / "shape_0000.obj").resolve()), 0, "z"]]


def test_cli_usage_errors_of_the_table_options(meshes, tmp_path):
    run = CliRunner().invoke
    r = run(main, ["render", str(meshes / "m"), "--license", "cc0-1.0", "--out", str(tmp_path / "a"),
                   "--renderer", "embree"])
    assert r.exit_code == 2 and "--license needs --objects TABLE" in r.output
    r = run(main, ["render", str(meshes / "m"), "--id-from", "stem", "--out", str(tmp_path / "b"),
                   "--renderer", "embree"])
    assert r.exit_code == 2 and "--id-from goes with --objects" in r.output
    r = run(main, ["render", "--out", str(tmp_path / "c"), "--renderer", "embree"])
    assert r.exit_code == 2 and "nothing to render" in r.output
    r = run(main, ["render", "--objects", str(tmp_path / "none.csv"), "--out", str(tmp_path / "d")])
    assert r.exit_code == 2 and "none.csv: no such object table" in r.output
    assert not any((tmp_path / x).exists() for x in "abcd")
    r = run(main, ["qc", "--show-rules"])
    assert r.exit_code == 0 and "[rules.too_small]" in r.output and "below = 0.02" in r.output
    r = run(main, ["qc", str(tmp_path), "--out", str(tmp_path / "i.parquet"), "--no-default-rules"])
    assert r.exit_code == 2 and "--no-default-rules needs --rules" in r.output


def test_untextured_flag_agrees_between_renderers():
    """The Blender-free renderer flags the same shipped meshes as untextured as Blender does
    (tests/test_blender_objects.py): glTF base-colour textures and MTL images count."""
    from orgdata.pipeline.renderers import EmbreeRenderer

    assets = Path(__file__).parent / "assets"
    r = EmbreeRenderer()
    flags = {n: r.load(str(assets / n)).untextured for n in ("BoxTextured.glb", "Fox.glb", "spot.obj", "penguin.obj")}
    assert flags == {"BoxTextured.glb": False, "Fox.glb": False, "spot.obj": False, "penguin.obj": True}
