"""The render pipeline end to end with the Blender-free renderer: plan, resume, refusal,
determinism, bad input, worker crashes, timeouts and kill -9 of the whole run."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
from _support import import_counts, imported_modules, write_spec

from orgdata.dataset.reader import Dataset
from orgdata.fileio import sha256_file
from orgdata.dataset.store import PlanMismatch
from orgdata.geometry.shapes import write_procedural_assets
from orgdata.meshes import discover_assets
from orgdata.pipeline.run import make_plan, render_dataset
from orgdata.spec import load_spec
from orgdata.dataset.records import objects_done

SPEC = load_spec("test")


def _spec(**job):
    return dataclasses.replace(SPEC, job=dataclasses.replace(SPEC.job, **job))


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("assets")
    write_procedural_assets(d / "shapes", 4, seed=3)
    return d


def _rows(root):
    ds = Dataset(root)
    return {(r["object_id"], r["view"]): r for r in ds.records()}


def test_render_writes_complete_dataset(assets, tmp_path):
    out = tmp_path / "ds"
    s = render_dataset([assets], out, SPEC, seed=0, workers=2, renderer="embree", progress=False)
    assert (s.planned, s.done, s.failed, s.views) == (4, 4, 0, 8)
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] is True and m["objects_done_count"] == 4 and m["failures"] == []
    assert sum(sh["rows"] for sh in m["shards"]) == 8
    for sh in m["shards"]:
        p = out / sh["file"]
        assert sha256_file(p) == sh["sha256"] and p.stat().st_size == sh["bytes"]
        pf = pq.ParquetFile(p)
        assert pf.metadata.num_rows == sh["rows"]
        assert max(pf.metadata.row_group(i).num_rows for i in range(pf.num_row_groups)) <= 64
    assert list((out / "staging").iterdir()) == []
    rows = _rows(out)
    assert sorted(rows) == [(f"shapes/shape_{i:04d}.obj", v) for i in range(4) for v in range(2)]
    r = rows[("shapes/shape_0001.obj", 1)]
    assert r["width"] == 64 and len(r["K"]) == 9 and len(r["object_to_world"]) == 16


def test_rerun_resumes_and_refuses_other_settings(assets, tmp_path):
    out = tmp_path / "ds"
    render_dataset([assets], out, SPEC, seed=0, workers=1, renderer="embree", progress=False)
    before = {p.name: sha256_file(p) for p in (out / "shards").iterdir()}
    s = render_dataset([assets], out, SPEC, seed=0, workers=1, renderer="embree", progress=False)
    assert (s.skipped, s.done, s.views) == (4, 0, 0)
    assert {p.name: sha256_file(p) for p in (out / "shards").iterdir()} == before
    with pytest.raises(PlanMismatch, match=r"seed: 0 \(this dataset\) vs 1 \(requested\)"):
        render_dataset([assets], out, SPEC, seed=1, renderer="embree", progress=False)
    # every differing key is named with both values
    other = dataclasses.replace(SPEC.with_overrides(views=3),
                                render=dataclasses.replace(SPEC.render, samples=7))
    with pytest.raises(PlanMismatch, match=r"differs in 2 key\(s\).*job.views: 2 \(this dataset\) vs 3 "
                                           r"\(requested\).*render.samples: 4 \(this dataset\) vs 7"):
        render_dataset([assets], out, other, seed=0, renderer="embree", progress=False)


def test_same_seed_same_labels_bit_for_bit(assets, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    render_dataset([assets], a, SPEC, seed=5, workers=2, renderer="embree", progress=False)
    render_dataset([assets], b, SPEC, seed=5, workers=1, renderer="embree", progress=False)
    ra, rb = _rows(a), _rows(b)
    assert ra.keys() == rb.keys()
    for k in ra:
        for col in ("labels_exr", "K", "R", "camera_position", "vfov_deg", "pitch_deg", "roll_deg",
                    "yaw_deg", "object_to_world", "rgb_png"):
            assert ra[k][col] == rb[k][col], (k, col)
    c = tmp_path / "c"
    render_dataset([assets], c, SPEC, seed=6, workers=1, renderer="embree", progress=False)
    rc = _rows(c)
    assert all(ra[k]["R"] != rc[k]["R"] for k in ra)


def test_bad_inputs_are_recorded_and_do_not_stop_the_run(assets, tmp_path):
    src = tmp_path / "in"
    write_procedural_assets(src, 2, seed=1)
    (src / "empty.obj").write_text("")
    (src / "nan.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    (src / "faceless.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (src / "notglb.glb").write_text("this is not a binary glTF file")
    # glTF 1.0 (assimp's test/models/glTF): objects keyed by name where 2.0 has lists
    (src / "v1.gltf").write_text('{"asset": {"version": "1.0"}, "buffers": {"b": {"byteLength": 4, "uri": "b.bin"}}}')
    out = tmp_path / "ds"
    s = render_dataset([src], out, SPEC, seed=0, workers=2, renderer="embree", progress=False)
    assert (s.done, s.failed) == (2, 5)
    m = json.loads((out / "manifest.json").read_text())
    reasons = {f["object_id"]: f["reason"] for f in m["failures"]}
    assert set(reasons) == {"empty.obj", "nan.obj", "faceless.obj", "notglb.glb", "v1.gltf"}
    assert reasons["v1.gltf"] == "unsupported glTF version 1.0 (need 2)"
    assert reasons["nan.obj"] == "NaN/inf vertex coordinates (line 2)"
    assert reasons["notglb.glb"] == "not a valid glTF file (bad magic)"
    assert all(len(r.splitlines()) == 1 and r for r in reasons.values())
    assert {f["class"] for f in m["failures"]} == {"input"}
    assert s.exit_code == 0  # input failures alone: the run did its job
    for f in m["failures"]:
        assert (out / f["log"]).exists()
    assert m["complete"] and objects_done(out) == ["shape_0000.obj", "shape_0001.obj"]


def test_worker_crash_costs_only_its_object_and_timeouts_fail(assets, tmp_path, monkeypatch):
    monkeypatch.setenv("ORGDATA_FAULT_INJECT", "crash:shapes/shape_0001.obj,hang:shapes/shape_0002.obj")
    out = tmp_path / "ds"
    s = render_dataset([assets], out, _spec(timeout_s=10.0), seed=0, workers=2, renderer="embree",
                       progress=False)
    m = json.loads((out / "manifest.json").read_text())
    reasons = {f["object_id"]: f["reason"] for f in m["failures"]}
    assert objects_done(out) == ["shapes/shape_0000.obj", "shapes/shape_0003.obj"]
    assert "died 2 times" in reasons["shapes/shape_0001.obj"]
    assert "timed out after 10.0 s" in reasons["shapes/shape_0002.obj"]
    classes = {f["object_id"]: f["class"] for f in m["failures"]}
    assert classes == {"shapes/shape_0001.obj": "crash", "shapes/shape_0002.obj": "timeout"}
    assert s.exit_code == 1
    assert s.views == 4 and m["complete"]
    assert (s.done, s.failed) == (2, 2)  # quarantined and timed-out objects are counted


def test_a_stop_leaves_no_marker_of_an_object_its_worker_had_staged(tmp_path):
    """A worker ended between staging an object and removing its run marker (after the last
    view) leaves a done object with a marker. The driver's stop clean-up removes it, as it
    removes the markers of the objects in flight (seen under load: test_signals_engines' Ray
    run), and the resumed run keeps the staged rows and finishes."""
    from orgdata.dataset.store import DatasetStore

    src, out = tmp_path / "in", tmp_path / "ds"
    write_procedural_assets(src, 2, seed=8)
    first = sorted(p.relative_to(src).as_posix() for p in src.rglob("*.obj"))[0]
    cmd = [sys.executable, "-m", "orgdata", "render", str(src), "--out", str(out), "--spec", "test",
           "--renderer", "embree", "--workers", "1", "--quiet"]
    p = subprocess.Popen(cmd, env={**os.environ, "ORGDATA_FAULT_INJECT": f"hang-staged:{first}"},
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    store, t0 = DatasetStore(out), time.monotonic()
    while not (store.is_staged(first) and store.run_marker_path(first).exists()):
        assert p.poll() is None and time.monotonic() - t0 < 120, p.communicate()
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143 and "stopped by SIGTERM" in err, err
    assert not list((out / "staging").glob("*.run.json"))
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert objects_done(out) == sorted(p.relative_to(src).as_posix() for p in src.rglob("*.obj"))


def test_a_run_whose_workers_keep_being_killed_still_finishes(assets, tmp_path, monkeypatch):
    """Each worker death ends a round of the driver. A long run whose workers are killed now and
    then (OOM killer, preemption: more rounds than any fixed bound) must not give up on the
    objects still to do while rounds make progress (bench_soak.py found this)."""
    import orgdata.pipeline.run as run
    from orgdata.pipeline.worker import render_object

    src = tmp_path / "in"
    write_procedural_assets(src, 16, seed=6)
    calls = []

    def one_then_killed(tasks, workers, on_result):  # one object finishes, then a worker dies
        calls.append(len(tasks))
        on_result(render_object(tasks[0]))
        return True

    monkeypatch.setattr(run, "_execute_loky", one_then_killed)
    s = render_dataset([src], tmp_path / "ds", SPEC.with_overrides(views=1), workers=2, renderer="embree",
                       progress=False)
    assert (s.done, s.failed, s.complete) == (16, 0, True), s.failures
    assert len(calls) == 16  # 16 rounds, each with a dead worker


def test_objects_whose_results_a_broken_pool_lost_are_counted_with_their_views(tmp_path, monkeypatch):
    """A worker that dies breaks the pool: the results of objects other workers had already
    staged never come back, but the objects are done on disk. The summary counts them, views
    included (a crash under load once reported 2 of 4 views)."""
    import orgdata.pipeline.run as run
    from orgdata.pipeline.worker import render_object

    src = tmp_path / "in"
    write_procedural_assets(src, 3, seed=7)

    def results_lost(tasks, workers, on_result):  # every object staged, one result reported
        for i, t in enumerate(tasks):
            r = render_object(t)
            if i == 0:
                on_result(r)
        return True

    monkeypatch.setattr(run, "_execute_loky", results_lost)
    s = render_dataset([src], tmp_path / "ds", SPEC.with_overrides(views=2), workers=2, renderer="embree",
                       progress=False)
    assert (s.done, s.failed, s.complete) == (3, 0, True), s.failures
    assert s.views == 6 == len(Dataset(tmp_path / "ds"))


def test_a_pool_that_breaks_while_tasks_are_submitted_loses_nothing(assets, tmp_path, monkeypatch):
    """A worker killed while a round submits its tasks makes loky refuse further submissions;
    the tasks not submitted wait for the next round (bench_soak.py found this)."""
    import orgdata.pipeline.run as run
    from loky.process_executor import TerminatedWorkerError

    real = run._loky_executor
    state = {"submits": 0}

    class Breaking:
        def __init__(self, ex):
            self.ex = ex

        def submit(self, fn, *a):
            state["submits"] += 1
            if fn is run.render_object and state["submits"] == 3:  # the probe, one task, then refused
                raise TerminatedWorkerError("a worker was killed")
            return self.ex.submit(fn, *a)

    # a pool of its own (a changed ORGDATA_* environment starts one), so later tests get a fresh one
    monkeypatch.setenv("ORGDATA_TEST_FRESH_POOL", "broken-submit")
    monkeypatch.setattr(run, "_loky_executor", lambda workers: Breaking(real(workers)))
    s = render_dataset([assets], tmp_path / "ds", SPEC, workers=2, renderer="embree", progress=False)
    assert (s.done, s.failed, s.complete) == (4, 0, True), s.failures


@pytest.mark.slow
def test_kill_9_at_any_moment_then_rerun_gives_the_same_rows(tmp_path):
    src = tmp_path / "in"
    write_procedural_assets(src, 6, seed=2)
    spec_file = tmp_path / "spec.toml"
    # small shards so that several commits happen during the run
    write_spec(spec_file, shard_max_bytes=60000)
    ref = tmp_path / "ref"
    cmd = [sys.executable, "-m", "orgdata.cli", "render", str(src), "--spec", str(spec_file),
           "--renderer", "embree", "--workers", "2", "--quiet", "--out"]
    subprocess.run(cmd + [str(ref)], check=True, capture_output=True)
    ref_rows = _rows(ref)
    assert len(ref_rows) == 12
    for delay in (0.8, 1.6, 2.4, 3.2):
        out = tmp_path / f"k{delay}"
        p = subprocess.Popen(cmd + [str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        time.sleep(delay)
        os.killpg(p.pid, signal.SIGKILL)  # the driver and its workers
        p.wait()
        # whatever is under shards/ is complete and listed, or complete and about to be listed
        for f in (out / "shards").glob("*"):
            assert f.suffix == ".parquet" and pq.ParquetFile(f).metadata.num_rows > 0
        subprocess.run(cmd + [str(out)], check=True, capture_output=True)
        rows = _rows(out)
        assert rows.keys() == ref_rows.keys()
        for k in rows:
            assert rows[k]["labels_exr"] == ref_rows[k]["labels_exr"]
            assert rows[k]["R"] == ref_rows[k]["R"]
        m = json.loads((out / "manifest.json").read_text())
        assert m["complete"] and sum(s["rows"] for s in m["shards"]) == 12


def test_discovery_ids_and_plan(tmp_path):
    (tmp_path / "a" / "sub").mkdir(parents=True)
    (tmp_path / "b").mkdir()
    for p in ("a/x.obj", "a/sub/y.GLB", "a/.hidden/z.obj", "a/readme.txt", "b/x.obj"):
        (tmp_path / p).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / p).write_text("")
    one = discover_assets([tmp_path / "a"])
    assert [a.object_id for a in one] == ["sub/y.GLB", "x.obj"]
    two = discover_assets([tmp_path / "a", tmp_path / "b"])
    assert [a.object_id for a in two] == ["a/sub/y.GLB", "a/x.obj", "b/x.obj"]
    plan = make_plan(two, _spec(shard_max_bytes=64 * 64 * 3 * 2 * 2), seed=0)
    assert plan.objects_per_shard == 2 and plan.num_shards == 2
    assert [o.shard for o in plan.objects] == [0, 0, 1]
    assert [o[2] for o in plan.to_json()["objects"]] == [0, 0, 1]  # plan.json's form
    with pytest.raises(FileNotFoundError, match="does not exist"):
        discover_assets([tmp_path / "nope"])


def test_workers_are_recycled_after_max_objects(assets, tmp_path, recwarn):
    out = tmp_path / "ds"
    # loky retires a process at the earliest after its second task (see worker._request_recycle)
    s = render_dataset([assets], out, _spec(worker_max_objects=2), seed=0, workers=1,
                       renderer="embree", progress=False)
    # intended recycling is not reported as loky's "too short timeout or memory leak"
    assert not [w for w in recwarn if "memory leak" in str(w.message)]
    pids = [r.pid for r in sorted(s.results, key=lambda r: r.object_id)]
    assert s.done == 4 and pids[0] == pids[1] != pids[2] == pids[3]
    out2 = tmp_path / "ds2"
    s2 = render_dataset([assets], out2, _spec(worker_max_objects=50), seed=0, workers=1,
                        renderer="embree", progress=False)
    assert len({r.pid for r in s2.results}) == 1  # one warm worker for all


def test_cli_render_refuses_inputs_without_meshes(tmp_path):
    from click.testing import CliRunner

    from orgdata.cli import main

    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "notes.txt").write_text("no meshes here")
    r = CliRunner().invoke(main, ["render", str(tmp_path / "in"), "--out", str(tmp_path / "o"),
                                  "--renderer", "embree"])
    from orgdata.meshes.formats import suffixes_read_by

    # a usage error naming what this run's renderer reads (embree: no FBX, USD, .blend, Alembic)
    assert r.exit_code == 2 and f"no {'/'.join(suffixes_read_by('embree'))} files under" in r.output
    assert ".fbx" not in r.output.split("files under")[0]
    assert not (tmp_path / "o").exists()


def test_import_warnings_reach_the_rows(tmp_path):
    """A reference outside the asset's folder is not followed, and the warning is kept on every
    row of the object (the one path for warnings: no staging file, no manifest list)."""
    src = tmp_path / "in" / "asset"
    write_procedural_assets(src, 1, seed=4)
    obj = src / "shape_0000.obj"
    obj.write_text("mtllib ../outside.mtl\n" + obj.read_text())
    (tmp_path / "in" / "outside.mtl").write_text("newmtl m\nKd 1 0 0\n")
    out = tmp_path / "ds"
    s = render_dataset([src], out, SPEC, seed=0, renderer="embree", progress=False)
    from orgdata.dataset.reader import Dataset

    rows = list(Dataset(out).records(columns=["object_id", "warnings"]))
    assert s.done == 1 and len(rows) == SPEC.job.views
    for r in rows:
        assert len(r["warnings"]) == 1 and r["warnings"][0] == "reference-outside: mtllib ../outside.mtl not followed (outside the asset folder)", r
    assert "warnings" not in json.loads((out / "manifest.json").read_text())
    assert list((out / "staging").iterdir()) == []


def test_missing_hdri_dir_is_a_setup_error_said_once(tmp_path):
    """``world = "hdri"`` with an ``hdri_dir`` that does not exist: exit 2 before any object,
    the folder named, nothing recorded against the objects."""
    from click.testing import CliRunner

    from orgdata.cli import main

    write_procedural_assets(tmp_path / "in", 2, seed=1)
    spec = tmp_path / "s.toml"
    write_spec(spec, world="hdri", hdri_dir="no_such_maps")
    r = CliRunner().invoke(main, ["render", str(tmp_path / "in"), "--out", str(tmp_path / "o"),
                                  "--renderer", "embree", "--spec", str(spec)])
    assert r.exit_code == 2, r.output
    assert r.output.count(f"hdri_dir = '{tmp_path / 'no_such_maps'}': no such folder") == 1, r.output
    m = tmp_path / "o" / "manifest.json"
    assert not m.exists() or not json.loads(m.read_text()).get("failures")


@pytest.mark.blender
def test_blender_rows_carry_hdri_draw_and_contact_shadow(tmp_path):
    """A Blender run with an environment map and contact shadows: every row records its map,
    rotation and strength in lights_json, carries a valid shadow_alpha channel, and validates."""
    pytest.importorskip("bpy")
    from orgdata.dataset.format import decode_labels, labels_of, record_to_row
    from orgdata.dataset.reader import Dataset
    from orgdata.tools.validate import validate_dataset

    write_procedural_assets(tmp_path / "in", 1, seed=2)
    spec = load_spec("test")
    spec = dataclasses.replace(spec, lights=dataclasses.replace(spec.lights, world="hdri"),
                               render=dataclasses.replace(spec.render, contact_shadows=True))
    s = render_dataset([tmp_path / "in"], tmp_path / "o", spec, workers=1, renderer="blender", progress=False)
    assert (s.done, s.failed, s.views) == (1, 0, 2), s.failures
    recs = list(Dataset(tmp_path / "o").records())
    for rec in recs:
        w = record_to_row(rec).lights[-1]
        assert w["hdri"].startswith("builtin/") and w["hdri"].endswith(".exr")
        assert spec.lights.hdri_strength[0] <= w["world"] <= spec.lights.hdri_strength[1]
        assert 0.0 <= w["hdri_rotation_deg"] <= 360.0
        k = decode_labels(rec["labels_exr"])["shadow_alpha_255"]  # format 5: the matte × 255, HALF
        assert k.dtype == np.float16 and k.shape == (spec.image.height, spec.image.width)
        assert np.array_equal(k, np.round(k)) and 0 <= float(k.min()) and float(k.max()) <= 255
        sa = labels_of(rec, ["shadow_alpha"])["shadow_alpha"]
        assert sa.dtype == np.float32 and np.array_equal(np.round(sa * 255), k.astype(np.float32))
        assert float(sa.max()) > 0.1  # the object stands on the ground: some shadow
    assert validate_dataset(tmp_path / "o").ok


def test_side_work_beside_a_gpu_render_and_in_turn_with_a_cpu_render(tmp_path, monkeypatch):
    """Tracing, labels and row encoding run in the calling thread when the render is on the CPU
    (no side thread competing with Cycles for the cores) and on one side thread beside a GPU
    render; either way an object's rows are the same, bit for bit."""
    import threading
    from concurrent.futures import ThreadPoolExecutor
    import orgdata.pipeline.run as run
    import orgdata.pipeline.worker as worker

    cpu, gpu = worker.side_executor("cpu"), worker.side_executor("optix:NVIDIA H100")
    assert isinstance(gpu, ThreadPoolExecutor) and not isinstance(cpu, ThreadPoolExecutor)
    me = threading.get_ident()
    f = cpu.submit(threading.get_ident)
    assert f.done() and f.result() == me  # at once, in this thread
    assert gpu.submit(threading.get_ident).result() != me
    gpu.shutdown()
    failed = cpu.submit(lambda: 1 / 0)
    assert isinstance(failed.exception(), ZeroDivisionError)  # raised where the result is asked for

    src = tmp_path / "in"
    write_procedural_assets(src, 2, seed=4)
    threads_used = []

    def in_process(tasks, workers, on_result):  # the worker's code in this process
        for t in tasks:
            on_result(worker.render_object(t))
        return False

    def spy(render_device):
        ex = ThreadPoolExecutor(1) if side == "thread" else worker.InlineExecutor()
        threads_used.append(side)
        return ex

    monkeypatch.setattr(run, "_execute_loky", in_process)
    monkeypatch.setattr(worker, "side_executor", spy)
    rows = {}
    for side in ("inline", "thread"):
        s = render_dataset([src], tmp_path / side, SPEC.with_overrides(views=2), workers=1, renderer="embree",
                           progress=False)
        assert (s.done, s.failed, s.views) == (2, 0, 4), s.failures
        rows[side] = sorted(Dataset(tmp_path / side).records(), key=lambda r: (r["object_id"], r["view"]))
    assert threads_used == ["inline"] * 2 + ["thread"] * 2
    assert len(rows["inline"]) == 4
    for a, b in zip(rows["inline"], rows["thread"]):
        assert a.keys() == b.keys()
        for k in a:  # NaN (no meters_per_unit) equals NaN here
            assert a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]), k


def test_render_processes_never_import_pandas_or_joblib(assets, tmp_path):
    """pyarrow imports pandas (~0.3 CPU-s a process) to ask whether what it converts is pandas'.
    Neither the driver nor a loky render worker loads it: Python's own import log of a real
    two-worker run (driver and workers share its stderr) names pandas nowhere, nor joblib (~0.2
    CPU-s, which orgdata never needs). (Blender workers:
    tests/test_sandbox.py's plain run checks pandas and scipy.ndimage; trimesh, which the
    Embree renderer loads meshes with, imports scipy.ndimage itself.)"""
    env = {**os.environ, "PYTHONPROFILEIMPORTTIME": "1"}
    r = subprocess.run([sys.executable, "-m", "orgdata", "render", str(assets), "--out", str(tmp_path / "ds"),
                        "--spec", "test", "--renderer", "embree", "--workers", "2", "--quiet"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert objects_done(tmp_path / "ds") == sorted(a.object_id for a in discover_assets([assets]))
    imported = imported_modules(r.stderr)
    assert "orgdata.pipeline.worker" in imported and "pyarrow" in imported  # the log is the run's
    # (a worker's refused probe logs a bare "pandas" of a few µs; pandas' own modules never load)
    assert not [m for m in imported if m.startswith("pandas.")] and "pyarrow.dataset" not in imported
    assert "joblib" not in imported  # (the local pool is loky's own, orgdata/pools.py)


def test_a_run_starts_no_more_workers_than_objects_to_render(tmp_path):
    """`--workers 3` for one object left to render (a resume on a many-core machine) starts one
    render worker, not three idle ones that each import numpy and pyarrow. Counted in Python's
    import log: each process of the run imports orgdata.pipeline.worker once, the driver too."""
    src = tmp_path / "in"
    write_procedural_assets(src, 1, seed=9)
    r = subprocess.run([sys.executable, "-m", "orgdata", "render", str(src), "--out", str(tmp_path / "ds"),
                        "--spec", "test", "--renderer", "embree", "--workers", "3", "--quiet"],
                       env={**os.environ, "PYTHONPROFILEIMPORTTIME": "1"}, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert import_counts(r.stderr)["orgdata.pipeline.worker"] == 2  # the driver and one worker


def test_pools_start_lokys_own_workers_after_joblib_is_imported(assets, tmp_path):
    """joblib's copy of loky registers the same start method name; imported after loky (by a
    user's code or one of their libraries), it would make a default loky pool start joblib's worker
    processes, which import all of joblib. The render and validate pools are loky's own."""
    code = f"""
import loky, psutil
import joblib  # after loky, as a user's library may: the table's "loky" is joblib's now
from orgdata.pipeline.run import render_dataset
from orgdata.pools import last_reusable_executor
from orgdata.spec import load_spec
from orgdata.tools.validate import validate_dataset

def workers():
    return sorted(" ".join(psutil.Process(p).cmdline()[1:3]) for p in last_reusable_executor()._processes)

s = render_dataset([{str(assets)!r}], {str(tmp_path / "ds")!r}, load_spec("test"), seed=0, workers=2,
                   renderer="embree", progress=False)
print(s.exit_code, workers())
rep = validate_dataset({str(tmp_path / "ds")!r}, jobs=2)
print(rep.ok, workers())
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.splitlines()
    own = str(["-m loky.backend.popen_loky_posix"] * 2)
    assert lines == [f"0 {own}", f"True {own}"], r.stdout + r.stderr[-2000:]


def test_the_pandas_probe_answer_keeps_to_pandas_working():
    """After the workers' answer (orgdata.dataset.store.answer_pandas_probe) rows convert
    without pandas, and a conversion that needs pandas still gets it."""
    code = ("import sys\nfrom orgdata.dataset.store import answer_pandas_probe\nanswer_pandas_probe()\n"
            "import pyarrow as pa\nt = pa.Table.from_pylist([{'a': 1, 'b': 'x'}])\n"
            "before = 'pandas' in sys.modules\ndf = t.to_pandas()\n"
            "print(before, type(df).__module__.split('.')[0], df.to_dict('records'))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.split(None, 2) == ["False", "pandas", "[{'a': 1, 'b': 'x'}]\n"], r.stdout + r.stderr
