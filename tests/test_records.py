"""The bookkeeping records (orgdata.dataset.records): one reader and one writer each, old forms
read the same everywhere, the files left out listed once beside the manifest."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from orgdata.dataset.records import (LEFT_OUT_FILE, Failure, FailureClass, Plan, PlanObject,
                                     failures_by_class, read_left_out)
from orgdata.geometry.shapes import write_procedural_assets
from orgdata.spec import load_spec

BROKEN = "zz_broken.obj"


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


def test_plan_reads_and_writes_every_form_it_was_written_in():
    spec = load_spec("test")
    new = {"spec": spec.to_dict(), "spec_hash": spec.hash, "seed": 3, "views": 2, "renderer": "embree",
           "objects_per_shard": 2, "num_shards": 2,
           "objects": [["a.obj", "/d/a.obj", 0], ["b.fbx", "/d/b.fbx", 0, "z"], ["c.obj", "/d/c.obj", 1]]}
    p = Plan.from_json(new)
    assert [o.up_axis for o in p.objects] == ["y", "z", "y"]
    assert p.objects[1] == PlanObject("b.fbx", "/d/b.fbx", 0, "z")
    assert _json_bytes(p.to_json()) == _json_bytes(new)
    # a plan made before renderers were recorded: Blender's, and written back without the key
    old = {k: v for k, v in new.items() if k != "renderer"}
    q = Plan.from_json(old)
    assert q.renderer is None and q.renderer_name == "blender"
    assert _json_bytes(q.to_json()) == _json_bytes(old)
    # keys of a newer orgdata are kept
    assert Plan.from_json({**new, "future": [1]}).to_json()["future"] == [1]


def test_failure_without_a_class_is_internal_and_written_back_as_read():
    old = {"object_id": "a", "source": "/d/a", "reason": "boom", "log": "logs/x.log", "execution": 0}
    f = Failure.from_json(old)
    assert f.failure_class is FailureClass.INTERNAL and f.cls == "internal"
    assert _json_bytes(f.to_json()) == _json_bytes(old)
    new = {**old, "class": "input", "attempts": 2, "note": "kept"}
    assert Failure.from_json(new).to_json() == new
    assert FailureClass.of("no-such-class") is FailureClass.INTERNAL
    assert failures_by_class([old, new, {"object_id": "c", "class": "timeout"}]) == {
        "input": 1, "timeout": 1, "crash": 0, "internal": 1}


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from orgdata.pipeline.run import render_dataset

    d = tmp_path_factory.mktemp("records")
    write_procedural_assets(d / "in", 2, seed=4)
    (d / "in" / BROKEN).write_text("v 0 0 0\nf 1 2 3\n")  # a face of missing vertices: input
    (d / "in" / "README.txt").write_text("not a mesh")
    (d / "in" / "notes.max").write_text("")
    out = d / "ds"
    s = render_dataset([d / "in"], out, load_spec("test").with_overrides(views=1), seed=0, workers=1,
                       renderer="embree", progress=False)
    assert s.done == 2 and [f["object_id"] for f in s.failures] == [BROKEN]
    return out, s


def test_left_out_is_listed_once_beside_the_manifest(rendered):
    out, s = rendered
    m = json.loads((out / "manifest.json").read_text())
    listed = json.loads((out / LEFT_OUT_FILE).read_text())
    assert {x["path"] for x in listed} == {"README.txt", "notes.max"}
    assert m["left_out_count"] == 2 and "left_out" not in m
    assert read_left_out(out) == listed
    assert f"left out (not objects): 2 files, listed in {LEFT_OUT_FILE}" in s.table()
    # a dataset made before the side file listed them in its manifest
    old = out.parent / "old"
    old.mkdir()
    (old / "manifest.json").write_text(json.dumps({**m, "left_out": listed}))
    assert read_left_out(old, json.loads((old / "manifest.json").read_text())) == listed


def test_repair_keeps_the_left_out_list(rendered, tmp_path):
    import shutil

    from orgdata.dataset.repair import repair_dataset

    ds = tmp_path / "ds"
    shutil.copytree(rendered[0], ds)
    before = (ds / LEFT_OUT_FILE).read_bytes()
    (ds / "manifest.json").write_text("{\"shards\": [")  # truncated
    rep = repair_dataset(ds)
    assert rep.rebuilt
    m = json.loads((ds / "manifest.json").read_text())
    assert m["left_out_count"] == 2 and (ds / LEFT_OUT_FILE).read_bytes() == before
    assert not any("left out" in x for x in rep.lost), rep.lost


def test_a_failure_without_a_class_counts_the_same_in_stats_validate_and_the_summary(rendered, tmp_path):
    """A failure record written before classes existed: ``internal`` everywhere (stats and
    validate used to say ``unclassified`` where the run summary and merge said ``internal``)."""
    import shutil

    from orgdata.pipeline.run import RenderSummary
    from orgdata.tools.stats import dataset_stats
    from orgdata.tools.validate import validate_dataset

    ds = tmp_path / "ds"
    shutil.copytree(rendered[0], ds)
    m = json.loads((ds / "manifest.json").read_text())
    assert [f.pop("class") for f in m["failures"]] == ["input"]
    (ds / "manifest.json").write_text(json.dumps(m, indent=1))
    want = {"internal": 1}
    assert dataset_stats(ds)["failures_by_class"] == want
    assert validate_dataset(ds).failures_by_class == want
    summary = RenderSummary(out=str(ds), failures=m["failures"], complete=True)
    assert {k: v for k, v in summary.failures_by_class().items() if v} == want
    assert summary.exit_code == 1  # not known to be the object's fault


def test_the_cli_builds_the_request_the_library_builds_by_default(tmp_path):
    """``orgdata render IN --out OUT`` asks for what ``render_dataset(IN, OUT, spec)`` does:
    every default (renderer, backend, workers, seed, ...) is the library's."""
    import dataclasses

    from orgdata.cli.render import render, render_request
    from orgdata.meshes import discover
    from orgdata.pipeline.run import DEFAULT_RENDERER, RenderRequest

    write_procedural_assets(tmp_path / "in", 1, seed=1)
    found = discover([tmp_path / "in"])
    ctx = render.make_context("render", [str(tmp_path / "in"), "--out", str(tmp_path / "ds")])
    spec = load_spec("preview")  # the command's default spec
    req = render_request(ctx.params, spec, None, found.assets, found.left_out)
    lib = RenderRequest(inputs=(str(tmp_path / "in"),), out=str(tmp_path / "ds"), spec=spec,
                        assets=tuple(found.assets), left_out=tuple(found.left_out))
    assert req.echo is not None  # the command's notes go to stderr
    assert dataclasses.replace(req, echo=None) == lib
    assert req.renderer == DEFAULT_RENDERER
    # and a flag reaches its field
    ctx = render.make_context("render", [str(tmp_path / "in"), "--out", "o", "--renderer", "embree",
                                         "--workers", "3", "--quiet"])
    req = render_request(ctx.params, spec, None, found.assets, found.left_out)
    assert (req.renderer, req.workers, req.progress) == ("embree", 3, False)


FBX_Z = Path(__file__).parent / "assets" / "fbx" / "box_embedded_ascii.fbx"  # ASCII FBX, Z-up


def _axis_folder(tmp_path: Path) -> Path:
    import shutil

    src = tmp_path / "in"
    src.mkdir()
    shutil.copy(FBX_Z, src / "box.fbx")
    write_procedural_assets(src, 1, seed=2)  # shape_0000.obj: an OBJ states no axis
    return src


def test_planning_leaves_a_header_axis_to_the_worker(tmp_path):
    """``orgdata plan`` under ``--up-axis auto`` opens no mesh file: the FBX's axis is ``auto``
    in the plan (the worker reads its header; the row carries the axis it read), an explicit
    axis is planned as asked, and an OBJ keeps the plan form older orgdata wrote."""
    from click.testing import CliRunner

    from orgdata.cli import main

    src = _axis_folder(tmp_path)
    objs = {}
    for extra in ([], ["--up-axis", "z"]):
        out = tmp_path / f"p{len(objs)}"
        r = CliRunner().invoke(main, ["plan", str(src), "--out", str(out), "--spec", "test",
                                      "--renderer", "blender", *extra])
        assert r.exit_code == 0, r.output
        objs[tuple(extra)] = {o[0]: o[3:] for o in json.loads((out / "plan.json").read_text())["objects"]}
    assert objs[()] == {"box.fbx": ["auto"], "shape_0000.obj": []}
    assert objs[("--up-axis", "z")] == {"box.fbx": ["z"], "shape_0000.obj": ["z"]}


def test_a_plan_that_resolved_the_axis_at_plan_time_still_resumes(tmp_path):
    from orgdata.dataset.store import DatasetStore, PlanMismatch
    from orgdata.meshes import discover
    from orgdata.pipeline.run import make_plan

    src = _axis_folder(tmp_path)
    spec = load_spec("test")
    store = DatasetStore(tmp_path / "ds")
    # as orgdata before this change planned it: the header read at plan time
    old = store.write_or_check_plan(make_plan(discover([src]).assets, spec, 0))
    assert {o.object_id: o.up_axis for o in old.objects} == {"box.fbx": "z", "shape_0000.obj": "y"}
    new = make_plan(discover([src], read_headers=False).assets, spec, 0)
    assert {o.object_id: o.up_axis for o in new.objects}["box.fbx"] == "auto"
    assert store.write_or_check_plan(new) == old  # the stored plan stays in force
    with pytest.raises(PlanMismatch, match=r"up axis of 1 object\(s\) differs \(box.fbx: z in this dataset, y"):
        store.write_or_check_plan(make_plan(discover([src], up_axis="y").assets, spec, 0))


def test_the_manifest_reads_and_writes_back_byte_identical_and_lists_no_object(rendered):
    """The manifest is rewritten at every commit: it counts the objects done (10⁷ ids would be
    rewritten each time), per shard and in all, and its one reader and writer keep its bytes."""
    from orgdata.dataset.records import Manifest, objects_done

    out, _ = rendered
    raw = (out / "manifest.json").read_bytes()
    m = Manifest.read(out / "manifest.json")
    assert _json_bytes(m.to_json()) == raw
    d = json.loads(raw)
    assert "objects_done" not in d and all("objects" not in sh and "object_execution" not in sh
                                           for sh in d["shards"])
    plan = Plan.read(out / "plan.json")
    done = sorted(o.object_id for o in plan.objects if o.object_id != BROKEN)
    assert objects_done(out) == done and d["objects_done_count"] == len(done) == 2
    assert sum(sh["object_count"] for sh in d["shards"]) == 2
    assert all(0 <= i < len(d["executions"]) for sh in d["shards"] for i in sh["executions"])


def _old_form(out: Path) -> dict:
    """The manifest as orgdata wrote it before it counted: every object listed."""
    d = json.loads((out / "manifest.json").read_text())
    plan = Plan.read(out / "plan.json")
    failed = {f["object_id"] for f in d["failures"]}
    d.pop("objects_done_count")
    for sh in d["shards"]:
        sh["objects"] = [o.object_id for o in plan.objects if o.shard == sh["index"] and o.object_id not in failed]
        sh["object_execution"] = [sh["executions"][0]] * len(sh["objects"])
        del sh["object_count"], sh["executions"]
    d["objects_done"] = sorted(o for sh in d["shards"] for o in sh["objects"])
    return d


def test_an_old_manifest_that_lists_every_object_still_reads_validates_and_merges(rendered, tmp_path):
    import shutil

    from orgdata.dataset.merge import merge_dataset
    from orgdata.dataset.records import Manifest, objects_done
    from orgdata.tools.validate import validate_dataset

    ds = tmp_path / "ds"
    shutil.copytree(rendered[0], ds)
    old = _old_form(ds)
    (ds / "manifest.json").write_text(json.dumps(old, indent=1))
    m = Manifest.from_json(old)
    assert m.objects_done_count == len(old["objects_done"]) == 2
    assert objects_done(ds) == old["objects_done"]
    assert [sh.executions for sh in m.shards] == [[sh["object_execution"][0]] for sh in old["shards"]]
    assert validate_dataset(ds).problems == []
    rep = merge_dataset(ds, verify_sha256=True)
    assert rep.complete and not rep.problems and rep.objects_done == 2
    new = json.loads((ds / "manifest.json").read_text())  # written back in this version's form
    assert "objects_done" not in new and objects_done(ds) == old["objects_done"]
    # and a damaged old list is still reported
    bad = {**old, "objects_done": old["objects_done"][1:]}
    (ds / "manifest.json").write_text(json.dumps(bad))
    assert any("neither done nor" in p.message for p in validate_dataset(ds).problems)


def test_one_failure_class_table():
    from orgdata.errors import FAILURE_CLASSES

    assert tuple(c.value for c in FailureClass) == FAILURE_CLASSES
    assert FailureClass.default() is FailureClass.of(None) is Failure("x").failure_class
