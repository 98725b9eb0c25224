"""The seams of a long run: setup errors are not object failures, exit codes, failure classes,
--retry-failed, identity vs execution settings, scratch folders, CLI consistency.

Each test reproduces what a user would hit on a real run (a GPU node without a GPU, a missing
bpy, a refused resume ...) with real processes, and checks the exit code and what is on disk."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from orgdata.fileio import sha256_file
from orgdata.dataset.store import DatasetStore
from orgdata.errors import SetupError
from orgdata.geometry.shapes import write_procedural_assets
from orgdata.pipeline.run import render_dataset
from orgdata.spec import load_spec
from orgdata.dataset.records import objects_done

SPEC = load_spec("test")
ONE_VIEW = SPEC.with_overrides(views=1)


def _cli(*args, env=None, cwd=None):
    """``python -m orgdata ARGS`` in a real process (the exit status a shell script sees)."""
    e = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "orgdata", *map(str, args)], capture_output=True,
                          text=True, env=e, cwd=cwd, timeout=600)


@pytest.fixture
def three(tmp_path):
    src = tmp_path / "in"
    write_procedural_assets(src, 3, seed=4)
    return src


def _manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


# --- setup errors: said once, exit 2, nothing recorded ------------------------------------------

@pytest.mark.blender
def test_gpu_requested_without_gpu_is_a_setup_error_then_cpu_resumes(tmp_path, three):
    out = tmp_path / "ds"
    hide = {"CUDA_VISIBLE_DEVICES": "", "HIP_VISIBLE_DEVICES": "", "ONEAPI_DEVICE_SELECTOR": "opencl:-1"}
    r = _cli("render", three, "--out", out, "--spec", "test", "--views", 1, "--device", "gpu", "--quiet",
             env=hide)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "--device gpu, but Cycles finds no GPU" in r.stderr
    assert "This is a setup error: nothing was recorded against any object" in r.stderr
    assert r.stderr.count("finds no GPU") == 1  # said once, not once per object
    m = _manifest(out)
    assert m["failures"] == [] and m["objects_done_count"] == 0 and not m["complete"]
    assert not list((out / "staging").glob("*.fail.json"))
    # validate does not pass the empty dataset
    v = _cli("validate", out)
    assert v.returncode == 1 and "not complete" in v.stdout
    # the device is an execution setting: the same dataset resumes on the CPU
    r = _cli("render", three, "--out", out, "--spec", "test", "--views", 1, "--device", "cpu", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "render: Cycles on the CPU (--device cpu)" in r.stderr
    m = _manifest(out)
    assert m["objects_done_count"] == 3 and m["complete"]
    t = pq.read_table(out / m["shards"][0]["file"], columns=["render_device", "blender_version",
                                                               "orgdata_version"])
    import bpy  # noqa: F401 - the version the rows must name
    import orgdata
    assert set(t.column("render_device").to_pylist()) == {"cpu"}
    assert set(t.column("blender_version").to_pylist()) == {sys.modules["bpy"].app.version_string}
    assert set(t.column("orgdata_version").to_pylist()) == {orgdata.__version__}
    assert len(m["shards"][0]["executions"]) == 1
    ex = m["executions"][m["shards"][0]["executions"][0]]
    assert ex == {"render_device": "cpu", "blender_version": sys.modules["bpy"].app.version_string,
                  "orgdata_version": orgdata.__version__}
    # auto on a machine without a GPU says it fell back
    out2 = tmp_path / "ds2"
    r = _cli("render", three, "--out", out2, "--spec", "test", "--views", 1, "--limit", 1, "--quiet",
             "--device", "auto", env=hide)
    assert r.returncode == 0 and "--device auto found no GPU" in r.stderr and "falls back to the CPU" in r.stderr


@pytest.mark.blender
def test_missing_bpy_is_a_setup_error(tmp_path, three):
    fake = tmp_path / "nobpy" / "bpy"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named bpy (simulated)')\n")
    out = tmp_path / "ds"
    env = {"PYTHONPATH": os.pathsep.join([str(fake.parent), os.environ.get("PYTHONPATH", "")])}
    r = _cli("render", three, "--out", out, "--spec", "test", "--quiet", env=env)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "cannot import bpy" in r.stderr and "--renderer embree" in r.stderr
    m = _manifest(out)
    assert m["failures"] == [] and m["objects_done_count"] == 0


@pytest.mark.blender
def test_spec_value_blender_refuses_is_a_setup_error(tmp_path, three):
    # Our own validation would refuse this value; build it past validation as a new Blender with
    # another list of transforms would see it.
    bad = dataclasses.replace(ONE_VIEW, render=dataclasses.replace(ONE_VIEW.render, view_transform="Bogus"))
    out = tmp_path / "ds"
    with pytest.raises(SetupError, match=r"view_transform.*Bogus"):
        render_dataset([three], out, bad, progress=False)
    m = _manifest(out)
    assert m["failures"] == [] and m["objects_done_count"] == 0


def test_embree_with_gpu_is_a_usage_error(tmp_path, three):
    r = _cli("render", three, "--out", tmp_path / "ds", "--renderer", "embree", "--device", "gpu")
    assert r.returncode == 2 and "embree runs on the CPU only" in r.stderr
    assert not (tmp_path / "ds").exists()
    with pytest.raises(ValueError, match="embree runs on the CPU only"):
        render_dataset([three], tmp_path / "ds", SPEC, renderer="embree", device="gpu", progress=False)


# --- exit codes ----------------------------------------------------------------------------------

def test_exit_codes(tmp_path, three):
    (three / "broken.obj").write_text("")  # an input failure
    out = tmp_path / "ds"
    r = _cli("render", three, "--out", out, "--spec", "test", "--renderer", "embree", "--quiet")
    assert r.returncode == 0, r.stderr  # done, or failed as input: the run did its job
    assert "FAILED [input] broken.obj: imports no mesh (OBJ has no vertices)" in r.stdout
    # a crash is not the asset's fault as far as anyone knows: exit 1
    out2 = tmp_path / "ds2"
    r = _cli("render", three, "--out", out2, "--spec", "test", "--renderer", "embree", "--quiet",
             env={"ORGDATA_FAULT_INJECT": "crash:shape_0001.obj"})
    assert r.returncode == 1, r.stderr
    assert "FAILED [crash] shape_0001.obj: worker process died 2 times" in r.stdout
    f = next(x for x in _manifest(out2)["failures"] if x["object_id"] == "shape_0001.obj")
    assert f["class"] == "crash" and (out2 / f["log"]).is_file()  # every failure has a log
    assert "died while rendering this object" in (out2 / f["log"]).read_text()
    # usage errors: 2, and nothing written
    for args in (["--limit", 0], ["--workers", 0], ["--views", 0], ["--spec", "nosuchspec"],
                 ["--slice-index", 0], ["--slice-index", 3, "--num-slices", 2]):
        r = _cli("render", three, "--out", tmp_path / "never", "--renderer", "embree", *args)
        assert r.returncode == 2, (args, r.stderr)
    assert not (tmp_path / "never").exists()
    # a refused resume is a usage error too, and names what differs
    r = _cli("render", three, "--out", out, "--spec", "test", "--renderer", "embree", "--seed", 3)
    assert r.returncode == 2 and "seed: 0 (this dataset) vs 3 (requested)" in r.stderr
    # the exit codes are in --help
    h = _cli("render", "--help")
    assert "Exit status:" in h.stdout and "usage or setup error" in h.stdout


def test_execution_settings_may_change_on_resume(tmp_path, three):
    """Timeouts, recycling limits and the device are not part of the dataset's identity."""
    out = tmp_path / "ds"
    render_dataset([three], out, ONE_VIEW, renderer="embree", limit=None, progress=False)
    other = dataclasses.replace(ONE_VIEW, job=dataclasses.replace(ONE_VIEW.job, timeout_s=7.0,
                                                                   worker_max_objects=2, worker_max_rss_mb=900))
    s = render_dataset([three], out, other, renderer="embree", device="cpu", progress=False)
    assert s.skipped == 3 and s.exit_code == 0


# --- retry ---------------------------------------------------------------------------------------

def test_retry_failed_rewrites_the_shard_like_a_clean_run(tmp_path, three, monkeypatch):
    (three / "broken.obj").write_text("")
    clean = tmp_path / "clean"
    render_dataset([three], clean, ONE_VIEW, renderer="embree", progress=False)
    out = tmp_path / "ds"
    monkeypatch.setenv("ORGDATA_FAULT_INJECT", "crash:shape_0002.obj")
    s = render_dataset([three], out, ONE_VIEW, renderer="embree", progress=False)
    assert {f["object_id"]: f["class"] for f in s.failures} == {"broken.obj": "input", "shape_0002.obj": "crash"}
    assert s.exit_code == 1
    monkeypatch.delenv("ORGDATA_FAULT_INJECT")
    # a plain rerun does not retry: failures are final until asked
    s = render_dataset([three], out, ONE_VIEW, renderer="embree", progress=False)
    assert s.done == 0 and s.skipped == 4
    r = _cli("render", three, "--out", out, "--spec", "test", "--views", 1, "--renderer", "embree",
             "--quiet", "--retry-failed")
    assert r.returncode == 0, r.stdout + r.stderr
    m = _manifest(out)
    assert [f["object_id"] for f in m["failures"]] == ["broken.obj"]  # input is not retried by default
    assert m["complete"] and m["retrying"] == {} and "shape_0002.obj" in objects_done(out)
    # the rewritten shard is byte-identical to the one a run without the crash wrote
    mc = _manifest(clean)
    assert [(sh["file"], sh["sha256"]) for sh in m["shards"]] == [(sh["file"], sh["sha256"]) for sh in mc["shards"]]
    assert sha256_file(out / m["shards"][0]["file"]) == m["shards"][0]["sha256"]
    assert _cli("validate", out).returncode == 0
    # an input failure is retried when named (the file was fixed meanwhile)
    write_procedural_assets(tmp_path / "fix", 1, seed=9)
    (three / "broken.obj").write_bytes((tmp_path / "fix" / "shape_0000.obj").read_bytes())
    r = _cli("render", three, "--out", out, "--spec", "test", "--views", 1, "--renderer", "embree",
             "--quiet", "--retry-failed", "--class", "input")
    assert r.returncode == 0, r.stderr
    m = _manifest(out)
    assert m["failures"] == [] and m["objects_done_count"] == 4 and m["complete"]
    assert _cli("validate", out).returncode == 0
    bad = _cli("render", three, "--out", out, "--renderer", "embree", "--retry-failed", "--class", "bogus")
    assert bad.returncode == 2 and "unknown failure classes" in bad.stderr


def test_retry_survives_a_kill_between_reopening_and_rendering(tmp_path, three, monkeypatch):
    out = tmp_path / "ds"
    monkeypatch.setenv("ORGDATA_FAULT_INJECT", "crash:shape_0001.obj")
    render_dataset([three], out, ONE_VIEW, renderer="embree", progress=False)
    monkeypatch.delenv("ORGDATA_FAULT_INJECT")
    store = DatasetStore(out)
    plan = store.read_plan()
    # the retry reopened the failure, then the process died before rendering it
    assert store.reopen_failures(plan, {0}, {"crash"}) == ["shape_0001.obj"]
    m = _manifest(out)
    assert not m["complete"] and "shape_0001.obj" in m["retrying"]
    v = _cli("validate", out)
    assert v.returncode == 1 and "not complete" in v.stdout
    # a plain rerun (no --retry-failed) finishes what was reopened
    s = render_dataset([three], out, ONE_VIEW, renderer="embree", progress=False)
    assert s.done == 1 and s.exit_code == 0
    m = _manifest(out)
    assert m["complete"] and m["failures"] == [] and m["retrying"] == {}
    assert sum(sh["rows"] for sh in m["shards"]) == 3


# --- scratch folders -----------------------------------------------------------------------------

def test_stale_scratch_folders_are_swept(tmp_path, three):
    from orgdata.tempdirs import _host

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()  # a pid that no longer exists
    tmp = Path(tempfile.gettempdir())
    stale = [tmp / f"orgdata_blender_{_host()}_{p.pid}_x", tmp / f"orgdata_embree_{_host()}_{p.pid}_y"]
    other_host = tmp / f"orgdata_blender_someotherhost_{p.pid}_z"
    for d in stale + [other_host]:
        (d / "sub").mkdir(parents=True, exist_ok=True)
    try:
        render_dataset([three], tmp_path / "ds", ONE_VIEW, renderer="embree", progress=False, workers=2)
        assert not any(d.exists() for d in stale)
        assert other_host.exists()  # another host's folder on a shared /tmp is not ours to remove
    finally:
        import shutil
        shutil.rmtree(other_host, ignore_errors=True)


# --- CLI consistency -------------------------------------------------------------------------------

def test_slice_options_one_name_with_hidden_alias(tmp_path, three):
    h = _cli("render", "--help").stdout
    assert "--num-slices" in h and "--slice-index" in h and "--num-shards" not in h and "--shard-index" not in h
    # the old names still work
    r = _cli("render", three, "--out", tmp_path / "a", "--renderer", "embree", "--spec", "test", "--quiet",
             "--shard-index", 0, "--num-shards", 1)
    assert r.returncode == 0, r.stderr
    p = _cli("plan", three, "--out", tmp_path / "b", "--spec", "test", "--renderer", "embree", "--num-slices", 2)
    assert p.returncode == 0 and "--slice-index 1 --num-slices 2" in p.stdout


def test_stats_and_validate_refuse_what_is_not_a_dataset(tmp_path):
    (tmp_path / "notads").mkdir()
    r = _cli("stats", tmp_path / "notads")
    assert r.returncode == 2 and "not an orgdata dataset" in r.stderr


def test_validate_counts_failures_by_class_and_max_fraction(tmp_path, three):
    (three / "broken.obj").write_text("")
    out = tmp_path / "ds"
    render_dataset([three], out, ONE_VIEW, renderer="embree", progress=False)
    r = _cli("validate", out)
    assert r.returncode == 0 and "1 recorded failures (input 1)" in r.stdout
    r = _cli("validate", out, "--max-failed-fraction", 0.2)  # 1 of 4 failed
    assert r.returncode == 1 and "25.0% of the planned objects failed" in r.stdout
    assert _cli("validate", out, "--max-failed-fraction", 0.25).returncode == 0
    # every object failed: no rows, not a dataset that passes
    only_bad = tmp_path / "bad"
    only_bad.mkdir()
    (only_bad / "a.obj").write_text("")
    out2 = tmp_path / "ds2"
    render_dataset([only_bad], out2, ONE_VIEW, renderer="embree", progress=False)
    r = _cli("validate", out2)
    assert r.returncode == 1 and "the dataset has no rows" in r.stdout
    s = _cli("stats", out2, "--no-plots", "--out-dir", tmp_path / "st")
    assert s.returncode == 0 and (tmp_path / "st" / "stats.json").is_file()  # --no-plots keeps stats.json
    assert json.loads((tmp_path / "st" / "stats.json").read_text())["failures_by_class"] == {"input": 1}


def test_dataset_planned_before_new_spec_keys_still_resumes(tmp_path, three, monkeypatch):
    """A dataset planned by an orgdata whose spec had fewer keys: the absent keys take their
    defaults (what that orgdata did), so the same settings resume; real differences are named."""
    out = tmp_path / "ds"
    monkeypatch.setenv("ORGDATA_FAULT_INJECT", "crash:shape_0001.obj")
    render_dataset([three], out, ONE_VIEW, renderer="embree", limit=2, progress=False)
    monkeypatch.delenv("ORGDATA_FAULT_INJECT")
    plan = json.loads((out / "plan.json").read_text())
    # as an older orgdata wrote it: no world/contact-shadow keys, another hash definition
    for sec, key in (("lights", "world"), ("render", "contact_shadows"), ("render", "light_tree")):
        plan["spec"][sec].pop(key)
    plan["spec_hash"] = "0" * 64
    (out / "plan.json").write_text(json.dumps(plan))
    s = render_dataset([three], out, ONE_VIEW, renderer="embree", limit=2, progress=False,
                       retry_failed=("crash",))
    assert s.done == 1 and s.exit_code == 0
    # rows rendered now carry the dataset's own spec hash, like the rows before them
    t = pq.read_table(out / _manifest(out)["shards"][0]["file"], columns=["object_id", "spec_hash"])
    hashes = dict(zip(t.column("object_id").to_pylist(), t.column("spec_hash").to_pylist()))
    assert hashes["shape_0001.obj"] == "0" * 64 and hashes["shape_0000.obj"] == ONE_VIEW.hash
    other = dataclasses.replace(ONE_VIEW, render=dataclasses.replace(ONE_VIEW.render, samples=9))
    from orgdata.dataset.store import PlanMismatch
    with pytest.raises(PlanMismatch) as e:
        render_dataset([three], out, other, renderer="embree", limit=2, progress=False)
    assert "differs in 1 key(s)" in str(e.value) and "render.samples: 4 (this dataset) vs 9" in str(e.value)


@pytest.mark.blender
def test_warm_workers_serve_a_second_dataset_after_the_first_is_deleted(tmp_path, three):
    """Loky (and Dask/Ray) workers outlive a run: the next run in the same process, into another
    directory after the first was removed, must not trip over the first run's log paths."""
    import shutil

    a, b = tmp_path / "a", tmp_path / "b"
    s = render_dataset([three], a, ONE_VIEW, limit=1, progress=False)
    assert s.exit_code == 0
    shutil.rmtree(a)
    s = render_dataset([three], b, ONE_VIEW, limit=1, progress=False)
    assert s.exit_code == 0 and s.done == 1
    assert not a.exists()  # nothing written back into the removed dataset
