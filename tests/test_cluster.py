"""Real engines on this machine: a Dask scheduler and two workers started with the `dask` CLI,
a local Ray instance, concurrent slice processes, and a killed Dask worker. Everything listens
on 127.0.0.1 only. The Blender-free ``embree`` renderer keeps it fast; its labels come from the
same tracer as Blender runs, so "identical labels whichever backend" is tested for real."""
from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh
from _support import write_spec

from orgdata.dataset.merge import merge_dataset
from orgdata.dataset.store import DatasetStore
from orgdata.meshes import discover_assets
from orgdata.pipeline.run import make_plan, render_dataset, slice_shards
from orgdata.spec import load_spec
from orgdata.dataset.records import objects_done

pytestmark = pytest.mark.cluster
pytest.importorskip("distributed", reason="needs the cluster extra")

BIN = Path(sys.executable).parent
N_OBJECTS = 12
VIEWS = 3
POISON_ID = "poison-crash.obj"
CAMERA_COLUMNS = ["vfov_deg", "pitch_deg", "roll_deg", "yaw_deg", "K", "R", "camera_position",
                  "object_to_world", "width", "height", "seed"]


def _write_spec(path: Path) -> Path:
    """The test spec at 128², 3 views, and shards of 2 objects (6 shards for 12 objects)."""
    return write_spec(path, width=128, height=128, views=VIEWS, shard_max_bytes=300000)


def _write_meshes(folder: Path, n: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        k = i % 3
        if k == 0:
            m = trimesh.creation.box(extents=[1 + 0.1 * i, 0.5, 0.8])
        elif k == 1:
            m = trimesh.creation.cylinder(radius=0.3 + 0.02 * i, height=1.0, sections=24)
        else:
            m = trimesh.creation.icosphere(subdivisions=2, radius=0.5 + 0.01 * i)
        m.export(folder / f"obj{i:03d}.obj")
    return folder


def _rows(root: Path) -> dict:
    """(object_id, view) → labels EXR bytes and camera columns, read straight from the shards."""
    out = {}
    for p in sorted((root / "shards").glob("*.parquet")):
        t = pq.read_table(p, columns=["object_id", "view", "labels_exr", *CAMERA_COLUMNS]).to_pylist()
        for r in t:
            key = (r.pop("object_id"), r.pop("view"))
            assert key not in out, f"duplicate row {key} in {p.name}"
            out[key] = r
    return out


def _assert_same_dataset(a: Path, b: Path, shard_bytes: bool = True) -> None:
    ra, rb = _rows(a), _rows(b)
    assert len(ra) == N_OBJECTS * VIEWS
    assert sorted(ra) == sorted(rb)
    for k in ra:
        assert ra[k]["labels_exr"] == rb[k]["labels_exr"], k  # bit for bit
        for c in CAMERA_COLUMNS:
            assert np.array_equal(np.asarray(ra[k][c]), np.asarray(rb[k][c])), (k, c)
    if shard_bytes:  # the driver writes shards from identical staged rows: identical files
        fa = sorted(p.name for p in (a / "shards").glob("*.parquet"))
        assert fa == sorted(p.name for p in (b / "shards").glob("*.parquet"))
        for name in fa:
            assert (a / "shards" / name).read_bytes() == (b / "shards" / name).read_bytes(), name


def _manifest_ok(root: Path) -> dict:
    m = json.loads((root / "manifest.json").read_text())
    assert m["complete"] is True
    assert sum(s["rows"] for s in m["shards"]) == N_OBJECTS * VIEWS
    assert m["objects_done_count"] == N_OBJECTS and not m["failures"]
    assert not list((root / "staging").glob("*")), "staging left behind"
    return m


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("cluster")
    return {"dir": d, "spec_path": _write_spec(d / "t128.toml"),
            "inputs": _write_meshes(d / "meshes", N_OBJECTS)}


@pytest.fixture(scope="module")
def reference(work):
    """The loky (local processes) result everything else is compared with."""
    out = work["dir"] / "ref-loky"
    s = render_dataset([work["inputs"]], out, load_spec(work["spec_path"]), workers=2,
                       renderer="embree", progress=False)
    assert s.done == N_OBJECTS and s.failed == 0
    assert make_plan(discover_assets([work["inputs"]]), load_spec(work["spec_path"]), 0,
                     "embree").num_shards == 6
    return out


def _wait_file(path: Path, timeout_s: float, procs=()) -> None:
    t0 = time.monotonic()
    while not path.exists():
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"{p.args[:2]} exited early ({p.returncode})")
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"{path} did not appear within {timeout_s} s")
        time.sleep(0.1)


@pytest.fixture(scope="module")
def dask_cluster(work):
    """A scheduler and two single-threaded workers as separate processes (the `dask` CLI)."""
    from distributed import Client

    sched_file = work["dir"] / "scheduler.json"
    logs = work["dir"] / "dask-logs"
    logs.mkdir()
    common = ["--no-dashboard"]
    # One retry after a worker death (default 3) keeps the poison-object test short; the
    # workers segfault on POISON_ID through the pipeline's fault injection.
    env = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1",
           "ORGDATA_FAULT_INJECT": f"crash:{POISON_ID}"}
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--scheduler-file", str(sched_file), *common], env=env,
                              stdout=open(logs / "scheduler.log", "w"), stderr=subprocess.STDOUT)]
    try:
        _wait_file(sched_file, 60, procs)
        for i in range(2):
            procs.append(subprocess.Popen(
                [str(BIN / "dask"), "worker", "--scheduler-file", str(sched_file), "--host", "127.0.0.1",
                 "--nthreads", "1", "--nworkers", "1", "--name", f"w{i}", *common], env=env,
                stdout=open(logs / f"worker{i}.log", "w"), stderr=subprocess.STDOUT))
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=90)
            assert all(w["nthreads"] == 1 for w in c.scheduler_info()["workers"].values())
        yield {"address": address, "procs": procs}
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()


def _worker_pids(address: str) -> set[int]:
    from distributed import Client

    with Client(address, timeout="30s") as c:
        return set(c.run(os.getpid).values())


def test_dask_cli_cluster_matches_loky(work, reference, dask_cluster):
    out = work["dir"] / "dask"
    s = render_dataset([work["inputs"]], out, load_spec(work["spec_path"]), workers=2,
                       renderer="embree", backend="dask", address=dask_cluster["address"],
                       progress=False)
    assert (s.done, s.failed, s.views) == (N_OBJECTS, 0, N_OBJECTS * VIEWS)
    # The work ran in the Dask worker processes' confined render children (job.sandbox),
    # not in this driver.
    import psutil

    pids = {r.pid for r in s.results}
    assert {psutil.Process(p).ppid() for p in pids} <= _worker_pids(dask_cluster["address"])
    assert os.getpid() not in pids
    _manifest_ok(out)
    _assert_same_dataset(reference, out)
    # A rerun through the same cluster finds everything done.
    s2 = render_dataset([work["inputs"]], out, load_spec(work["spec_path"]), workers=2,
                        renderer="embree", backend="dask", address=dask_cluster["address"],
                        progress=False)
    assert (s2.skipped, s2.done) == (N_OBJECTS, 0)


def _kill_mid_run(run, store: DatasetStore, is_worker) -> tuple[int, str]:
    """Run ``run`` in a thread; once a first object is staged, SIGKILL the worker process of an
    object that is in progress (its pid is in the object's run marker)."""
    th = threading.Thread(target=run)
    th.start()
    killed = None
    t0 = time.monotonic()
    while killed is None and th.is_alive() and time.monotonic() - t0 < 120:
        if store.staging_dir.exists() and (list(store.staging_dir.glob("*.parquet"))
                                           or list(store.shards_dir.glob("*.parquet"))):
            for marker in store.staging_dir.glob("*.run.json"):
                try:
                    pid = int(json.loads(marker.read_text())["pid"])
                except (OSError, ValueError, KeyError):
                    continue
                if pid != os.getpid() and is_worker(pid):
                    os.kill(pid, signal.SIGKILL)
                    killed = (pid, marker.name)
                    break
        time.sleep(0.01)
    th.join(timeout=240)
    assert not th.is_alive()
    assert killed is not None, "the run ended before a worker could be killed"
    return killed


def test_dask_worker_killed_mid_run(work, reference, dask_cluster):
    """SIGKILL the worker that is rendering an object: Dask reschedules it, nothing is lost or
    duplicated, and the rows equal the undisturbed loky run."""
    out = work["dir"] / "dask-kill"
    store = DatasetStore(out)
    pids = _worker_pids(dask_cluster["address"])
    result = {}

    def run():
        result["summary"] = render_dataset(
            [work["inputs"]], out, load_spec(work["spec_path"]), workers=2, renderer="embree",
            backend="dask", address=dask_cluster["address"], progress=False)

    import psutil

    def rendering_on_a_worker(pid: int) -> bool:  # a worker's confined render child (job.sandbox)
        try:
            return psutil.Process(pid).ppid() in pids
        except psutil.NoSuchProcess:
            return False

    killed = _kill_mid_run(run, store, rendering_on_a_worker)
    s = result["summary"]
    # Dask rescheduled the killed worker's object itself: one run, every object reported once.
    assert (s.done, s.failed, s.views) == (N_OBJECTS, 0, N_OBJECTS * VIEWS)
    assert sorted(r.object_id for r in s.results) == sorted(o.object_id for o in store.read_plan().objects)
    # the worker whose render child was killed ended with it, and the nanny started a new one
    assert len(pids - _worker_pids(dask_cluster["address"])) == 1
    # A result the dead worker held but had not sent yet is recomputed by Dask: its object is
    # staged again after its shard was committed; merge removes such leftovers.
    merge_dataset(out)
    m = _manifest_ok(out)
    keys = Counter((o, v) for o, v in _rows(out))
    assert len(keys) == N_OBJECTS * VIEWS and max(keys.values()) == 1
    assert m["objects_done_count"] == len(set(objects_done(out))) == N_OBJECTS
    _assert_same_dataset(reference, out)
    rep = merge_dataset(out, verify_sha256=True)
    assert rep.complete and rep.rows == N_OBJECTS * VIEWS


def test_dask_object_that_keeps_killing_workers_is_quarantined(work, dask_cluster):
    """An object that segfaults every worker it runs on: Dask gives up on it (KilledWorker),
    the driver isolates it, counts its crashes and quarantines it; the other objects are done."""
    inputs = work["dir"] / "poison-in"
    _write_meshes(inputs, 2)
    trimesh.creation.box().export(inputs / POISON_ID)
    out = work["dir"] / "dask-poison"
    s = render_dataset([inputs], out, load_spec(work["spec_path"]), workers=2, renderer="embree",
                       backend="dask", address=dask_cluster["address"], progress=False)
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] and objects_done(out) == ["obj000.obj", "obj001.obj"]
    assert [f["object_id"] for f in m["failures"]] == [POISON_ID]
    assert "worker process died 2 times" in m["failures"][0]["reason"]
    assert [f["object_id"] for f in s.failures] == [POISON_ID]
    assert sum(sh["rows"] for sh in m["shards"]) == 2 * VIEWS
    with __import__("distributed").Client(dask_cluster["address"], timeout="30s") as c:
        c.wait_for_workers(2, timeout=60)  # the nannies brought every worker back


def test_dask_timeout_is_recorded_once_not_retried(work, dask_cluster):
    """An object whose watchdog fires ends its Dask worker; Dask reschedules the task, and the
    retried task records the timeout from the run marker instead of timing out again."""
    spec_path = work["dir"] / "timeout.toml"
    spec_path.write_text(work["spec_path"].read_text().replace("timeout_s = 120", "timeout_s = 0.001"))
    out = work["dir"] / "dask-timeout"
    s = render_dataset([work["inputs"]], out, load_spec(spec_path), renderer="embree", limit=1,
                       backend="dask", address=dask_cluster["address"], progress=False)
    m = json.loads((out / "manifest.json").read_text())
    assert s.failed == 1 and m["complete"] and m["empty_shards"] == [0]
    assert [f["object_id"] for f in m["failures"]] == ["obj000.obj"]
    assert m["failures"][0]["reason"].startswith("timed out after 0.001 s")


@pytest.mark.blender
@pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs bpy")
def test_blender_through_local_dask_cluster_matches_loky(work):
    """Real Cycles in a Dask worker process (a LocalCluster, one thread): same labels as loky."""
    from orgdata.pipeline import backends

    spec = load_spec("test")
    outs = {}
    try:
        for b in ("loky", "dask"):
            outs[b] = work["dir"] / f"blender-{b}"
            s = render_dataset([work["inputs"]], outs[b], spec, workers=1, renderer="blender",
                               limit=2, backend=b, progress=False)
            assert (s.done, s.failed) == (2, 0), (b, s.failures)
    finally:
        backends.shutdown()
    ra, rb = _rows(outs["loky"]), _rows(outs["dask"])
    assert len(ra) == 2 * spec.job.views and sorted(ra) == sorted(rb)
    for k in ra:
        assert ra[k]["labels_exr"] == rb[k]["labels_exr"], k
        for c in CAMERA_COLUMNS:
            assert np.array_equal(np.asarray(ra[k][c]), np.asarray(rb[k][c])), (k, c)


def test_ray_local_matches_loky_and_survives_a_killed_worker(work, reference):
    ray = pytest.importorskip("ray")
    out = work["dir"] / "ray"
    spec = load_spec(work["spec_path"])
    try:
        s = render_dataset([work["inputs"]], out, spec, workers=2, renderer="embree",
                           backend="ray", progress=False)
        assert (s.done, s.failed, s.views) == (N_OBJECTS, 0, N_OBJECTS * VIEWS)
        assert os.getpid() not in {r.pid for r in s.results}
        _manifest_ok(out)
        _assert_same_dataset(reference, out)
        # Kill the worker rendering an object: its task fails (WorkerCrashedError), the driver
        # retries what is not staged, and the rows equal the undisturbed run.
        out_k = work["dir"] / "ray-kill"
        result = {}

        def run():
            result["summary"] = render_dataset([work["inputs"]], out_k, spec, workers=2,
                                               renderer="embree", backend="ray", progress=False)
        _kill_mid_run(run, DatasetStore(out_k), lambda pid: True)
    finally:
        ray.shutdown()
    assert result["summary"].failed == 0
    _manifest_ok(out_k)
    _assert_same_dataset(reference, out_k)


def _cli(*args) -> list[str]:
    return [str(BIN / "orgdata"), *map(str, args)]


def test_three_concurrent_slices_merge_to_the_single_run(work, reference):
    out = work["dir"] / "slices"
    spec, inputs = work["spec_path"], work["inputs"]
    p = subprocess.run(_cli("plan", inputs, "--out", out, "--spec", spec, "--renderer", "embree",
                            "--num-slices", 3), capture_output=True, text=True, check=True)
    assert "objects 12, views/object 3, rows 36" in p.stdout and "shards 6" in p.stdout
    assert "--slice-index 2 --num-slices 3" in p.stdout
    procs = [subprocess.Popen(_cli("render", inputs, "--out", out, "--spec", spec, "--renderer", "embree",
                                   "--workers", 1, "--quiet", "--slice-index", i, "--num-slices", 3),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(3)]
    outs = [pr.communicate(timeout=240)[0] for pr in procs]
    assert [pr.returncode for pr in procs] == [0, 0, 0], outs
    m = json.loads((out / "manifest.json").read_text())
    assert sorted(s["index"] for s in m["shards"]) == list(range(6))
    # every shard was committed by the slice that owns it: its objects are exactly the planned ones
    plan = json.loads((out / "plan.json").read_text())
    for sh in m["shards"]:
        want = [o[0] for o in plan["objects"] if o[2] == sh["index"]]
        rows = pq.read_table(out / sh["file"], columns=["object_id"]).column(0).to_pylist()
        assert sh["object_count"] == len(want) and sorted(set(rows)) == sorted(want)
    r = subprocess.run(_cli("merge", out, "--verify-sha256"), capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "dataset complete" in r.stdout and "rows                 36" in r.stdout
    _manifest_ok(out)
    _assert_same_dataset(reference, out)


def test_slice_renders_only_its_own_shards_and_merge_reports_the_rest(work, reference):
    out = work["dir"] / "partial"
    spec = load_spec(work["spec_path"])
    s = render_dataset([work["inputs"]], out, spec, workers=1, renderer="embree",
                       slice_index=1, num_slices=3, progress=False)
    assert slice_shards(6, 1, 3) == [1, 4]
    assert s.planned == 4 and s.done == 4  # 2 shards × 2 objects
    store = DatasetStore(out)
    assert store.committed_shards() == {1, 4}
    assert sorted(p.name for p in store.shards_dir.iterdir()) == ["shard-00001.parquet", "shard-00004.parquet"]
    rep = merge_dataset(out)
    assert not rep.complete and sorted(rep.missing) == [0, 2, 3, 5]
    assert rep.missing[0] == ["obj000.obj", "obj001.obj"]
    assert json.loads(store.manifest_path.read_text())["complete"] is False
    r = subprocess.run(_cli("merge", out), capture_output=True, text=True)
    assert r.returncode == 1 and "MISSING shard 0: 2 objects" in r.stdout
    # A slice that staged shard 0's objects and died before committing: merge commits it.
    subprocess.run([sys.executable, "-c", _STAGE_ONLY, str(out), "0"], check=True, timeout=120)
    assert store.committed_shards() == {1, 4}
    rep = merge_dataset(out)
    assert rep.committed_now == [0] and sorted(rep.missing) == [2, 3, 5]
    for i in (0, 2):
        render_dataset([work["inputs"]], out, spec, workers=1, renderer="embree",
                       slice_index=i, num_slices=3, progress=False)
    rep = merge_dataset(out, verify_sha256=True)
    assert rep.complete and rep.rows == N_OBJECTS * VIEWS and rep.objects_done == N_OBJECTS
    _manifest_ok(out)
    _assert_same_dataset(reference, out)


_STAGE_ONLY = r"""
import sys
from orgdata.dataset.store import DatasetStore
from orgdata.pipeline.worker import ObjectTask, render_object
root, shard = sys.argv[1], int(sys.argv[2])
plan = DatasetStore(root).read_plan()
for o in plan.objects:
    if o.shard == shard:
        assert render_object(ObjectTask(root, o.object_id, o.source, plan.spec, plan.seed, "embree")).status == "done"
"""

_LOCK_WORKER = r"""
import sys
from orgdata.dataset.store import DatasetStore
root, start, stop = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
store = DatasetStore(root)
plan = store.read_plan()
for s in range(start, stop):
    oid = plan.objects[s].object_id
    store.stage_failure(oid, plan.objects[s].source, f"reason {s}", None, "input")
    assert store.finalize_shard(plan, s, 16)
"""


def test_manifest_lock_under_concurrent_processes(tmp_path):
    """Four processes commit 160 one-object shards into one manifest at the same time: every
    read-modify-write is serialised by the lock, so no update is lost."""
    from orgdata.dataset.records import PlanObject
    from orgdata.meshes import Asset

    n = 160
    spec = load_spec("test")
    assets = [Asset(f"o{i:04d}", f"/nowhere/o{i:04d}.obj") for i in range(n)]
    plan = make_plan(assets, spec, 0, "embree")
    plan.objects = [PlanObject(a.object_id, a.source, i) for i, a in enumerate(assets)]
    plan.num_shards = n
    store = DatasetStore(tmp_path)
    store.write_or_check_plan(plan)
    store.ensure_manifest(plan)
    procs = [subprocess.Popen([sys.executable, "-c", _LOCK_WORKER, str(tmp_path), str(k * 40), str(k * 40 + 40)])
             for k in range(4)]
    assert [p.wait(timeout=120) for p in procs] == [0, 0, 0, 0]
    m = store.read_manifest()
    assert m.empty_shards == list(range(n))
    assert [f.object_id for f in m.failures] == [a.object_id for a in assets]
    assert m.complete is True


def test_slice_with_inputs_at_other_paths_is_refused_clearly(tmp_path):
    """A node that mounts the inputs elsewhere must not mix source paths into one dataset."""
    from orgdata.dataset.store import PlanMismatch
    from orgdata.meshes import Asset

    spec = load_spec("test")
    store = DatasetStore(tmp_path / "ds")
    store.write_or_check_plan(make_plan([Asset("a.obj", "/mnt/x/a.obj"), Asset("b.obj", "/mnt/x/b.obj")], spec, 0))
    with pytest.raises(PlanMismatch, match=r"other paths \(/data/b.obj was planned as /mnt/x/b.obj; 1 differ\)"):
        store.write_or_check_plan(make_plan([Asset("a.obj", "/mnt/x/a.obj"), Asset("b.obj", "/data/b.obj")], spec, 0))
    with pytest.raises(PlanMismatch, match=r"object set changed \(1 new, 1 missing"):
        store.write_or_check_plan(make_plan([Asset("a.obj", "/mnt/x/a.obj"), Asset("c.obj", "/mnt/x/c.obj")], spec, 0))


def test_slurm_array_recipe_as_written(work, reference, tmp_path):
    """docs/recipes/slurm_array.sbatch itself, run as each array task would run it (no Slurm
    needed: the script only reads SLURM_* variables), then merge and validate as the docs say:
    the same shards as one single run."""
    script = Path(__file__).resolve().parents[1] / "docs" / "recipes" / "slurm_array.sbatch"
    out = tmp_path / "ds"
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}", "INPUT": str(work["inputs"]),
           "OUT": str(out), "SPEC": str(work["spec_path"]), "RENDERER": "embree", "DEVICE": "cpu",
           "SLURM_ARRAY_TASK_COUNT": "3", "SLURM_CPUS_PER_TASK": "1"}
    p = subprocess.run([str(BIN / "orgdata"), "plan", str(work["inputs"]), "--out", str(out), "--spec",
                        str(work["spec_path"]), "--renderer", "embree", "--num-slices", "3"],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    for i in range(3):
        r = subprocess.run(["bash", str(script)], env={**env, "SLURM_ARRAY_TASK_ID": str(i)},
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, (i, r.stdout, r.stderr)
    m = subprocess.run([str(BIN / "orgdata"), "merge", str(out)], capture_output=True, text=True, env=env)
    assert m.returncode == 0 and "dataset complete" in m.stdout, m.stdout
    v = subprocess.run([str(BIN / "orgdata"), "validate", str(out)], capture_output=True, text=True, env=env)
    assert v.returncode == 0, v.stdout
    _assert_same_dataset(reference, out)


def test_a_local_dask_run_leaves_nothing_in_tmpdir(tmp_path):
    """Dask's own ``dask-scratch-space`` (worker folders, spill, locks) of the driver's local
    cluster lives in a folder named for the driver: the folder of a driver killed with SIGKILL
    is removed by the next run, and that run, finished, leaves TMPDIR empty (its own folder
    gone too: one finished run shows both)."""
    inputs = _write_meshes(tmp_path / "in", 2)
    spec = _write_spec(tmp_path / "t.toml")
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    env = {**os.environ, "TMPDIR": str(tmpdir)}

    def cmd(out: str) -> list[str]:
        return [sys.executable, "-m", "orgdata", "render", str(inputs), "--out", str(tmp_path / out),
                "--spec", str(spec), "--renderer", "embree", "--backend", "dask", "--workers", "1", "--quiet"]

    # a driver killed mid-run leaves its Dask folder; the next run removes it
    env["ORGDATA_FAULT_INJECT"] = "hang:obj000.obj"  # (the run is in flight when it is killed)
    p = subprocess.Popen(cmd("ds_killed"), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    t0 = time.monotonic()
    while not any(any(d.iterdir()) for d in tmpdir.glob("orgdata_dask_*")) and time.monotonic() - t0 < 120:
        time.sleep(0.2)
    assert list(tmpdir.glob("orgdata_dask_*")), "the Dask scratch folder was never made in TMPDIR"
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(timeout=60)
    time.sleep(1)  # the killed group's processes are reaped by init
    del env["ORGDATA_FAULT_INJECT"]
    r = subprocess.run(cmd("ds2"), env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert objects_done(tmp_path / "ds2") == ["obj000.obj", "obj001.obj"]
    assert sorted(p.name for p in tmpdir.iterdir()) == []
