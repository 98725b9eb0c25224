"""One writer per dataset slice: two real `orgdata render` processes into one --out, a lock
left by a killed run, another host's lock (fresh, stale, --break-lock), a requeued Slurm job,
and slices side by side."""
from __future__ import annotations

import fcntl
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _support import write_spec

from orgdata.dataset.store import LOCK_STALE_S, DatasetLocked, DatasetStore
from orgdata.geometry.shapes import write_procedural_assets
from orgdata.meshes import discover_assets
from orgdata.pipeline.run import make_plan
from orgdata.spec import load_spec


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("lock")
    write_procedural_assets(d / "in", 4, seed=5)
    write_spec(d / "spec.toml", shard_max_bytes=30000)
    return d


def _cmd(work, out, *extra):
    return [sys.executable, "-m", "orgdata", "render", str(work / "in"), "--out", str(out), "--spec",
            str(work / "spec.toml"), "--renderer", "embree", "--quiet", *extra]


def _plan(work):
    return make_plan(discover_assets([work / "in"]), load_spec(work / "spec.toml"), 0, "embree")


def _write_lock(out: Path, name: str, **rec) -> Path:
    (out / "locks").mkdir(parents=True, exist_ok=True)
    p = out / "locks" / f"{name}.json"
    base = {"host": socket.gethostname(), "pid": 0, "process_start": None, "started": "2026-01-01T00:00:00Z",
            "heartbeat": time.time(), "slice": None, "command": "orgdata render ...", "slurm_job": ""}
    p.write_text(json.dumps({**base, **rec}))
    return p


def test_second_concurrent_run_is_refused_naming_the_holder(work, tmp_path):
    out = tmp_path / "ds"
    first = subprocess.Popen(_cmd(work, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not (out / "locks" / "all.json").exists():
            assert first.poll() is None, first.communicate()
            assert time.monotonic() - t0 < 120
            time.sleep(0.01)
        # stopped, it holds the run lock for as long as the test needs (but not the store's
        # short manifest flock, which would only make the second run wait)
        while True:
            os.kill(first.pid, signal.SIGSTOP)
            with open(out / ".lock", "a+") as f:
                try:
                    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                    fcntl.flock(f.fileno(), fcntl.LOCK_UN)
                    break
                except BlockingIOError:
                    os.kill(first.pid, signal.SIGCONT)
                    time.sleep(0.005)
        second = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=120)
    finally:
        os.kill(first.pid, signal.SIGCONT)
    assert second.returncode == 2, second.stderr
    assert f"pid {first.pid} on {socket.gethostname()}" in second.stderr and "started" in second.stderr
    assert "Traceback" not in second.stderr
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] and m["objects_done_count"] == 4
    assert not list((out / "staging").iterdir()) and not list((out / "locks").iterdir())


def test_lock_of_a_dead_process_is_taken_over(work, tmp_path):
    out = tmp_path / "ds"
    gone = subprocess.Popen(["sleep", "60"])
    gone.kill()
    gone.wait()
    _write_lock(out, "all", pid=gone.pid)
    r = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"took over the lock of a run that is gone (pid {gone.pid}" in r.stderr
    assert not list((out / "locks").iterdir())


def test_lock_of_a_zombie_driver_is_taken_over(work, tmp_path):
    """A driver killed but not yet reaped by its parent (state Z) holds no lock."""
    import psutil

    from orgdata.dataset.store import _process_start

    out = tmp_path / "ds"
    zombie = subprocess.Popen(["sleep", "60"])
    try:
        start = _process_start(zombie.pid)
        zombie.kill()
        for _ in range(100):  # not waited for: it stays a zombie until reaped
            if psutil.Process(zombie.pid).status() == psutil.STATUS_ZOMBIE:
                break
            time.sleep(0.02)
        assert psutil.Process(zombie.pid).status() == psutil.STATUS_ZOMBIE
        _write_lock(out, "all", pid=zombie.pid, process_start=start)
        r = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert f"took over the lock of a run that is gone (pid {zombie.pid}" in r.stderr
    finally:
        zombie.wait()


def test_another_hosts_lock_needs_break_lock_once_stale(work, tmp_path):
    out = tmp_path / "ds"
    fresh = _write_lock(out, "all", host="node-17", pid=4242, heartbeat=time.time() - 5)
    r = subprocess.run(_cmd(work, out, "--break-lock"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "pid 4242 on node-17" in r.stderr and "treated as alive" in r.stderr, r.stderr
    fresh.unlink()
    _write_lock(out, "all", host="node-17", pid=4242, heartbeat=time.time() - LOCK_STALE_S - 60)
    r = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--break-lock" in r.stderr, r.stderr
    assert not (out / "manifest.json").exists() or not json.loads((out / "manifest.json").read_text())["shards"]
    r = subprocess.run(_cmd(work, out, "--break-lock"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "broke the lock of pid 4242 on node-17" in r.stderr


def test_requeued_slurm_job_takes_over_its_own_lock(work, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    store = DatasetStore(out)
    plan = store.write_or_check_plan(_plan(work))
    _write_lock(out, "slice-1-of-2", host="node-3", pid=99, slice=[1, 2], slurm_job="77_1")
    monkeypatch.setenv("SLURM_ARRAY_JOB_ID", "77")
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "2")
    with pytest.raises(DatasetLocked, match="Slurm job 77_1"):  # another task of the array
        store.run_lock(plan, 1, 2)
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "1")
    with store.run_lock(plan, 1, 2) as lock:
        assert "an earlier run of this Slurm job" in lock.notes[0]
        assert json.loads(lock.path.read_text())["slurm_job"] == "77_1"
    assert not lock.path.exists()


def test_slices_lock_only_their_own_shards(work, tmp_path):
    out = tmp_path / "ds"
    store = DatasetStore(out)
    plan = store.write_or_check_plan(_plan(work))
    assert plan.num_shards >= 4
    holder = subprocess.Popen(["sleep", "60"])  # a live process on this host holds slice 0 of 2
    try:
        _write_lock(out, "slice-0-of-2", pid=holder.pid, slice=[0, 2])
        with store.run_lock(plan, 1, 2):  # the other slice runs side by side
            pass
        with store.run_lock(plan, 1, 4):  # shards 1, 5, ...: odd, no overlap
            pass
        for args in ((None, None), (0, 4), (0, 2)):  # all shards; shards 0, 4; the same slice
            with pytest.raises(DatasetLocked, match=f"pid {holder.pid} on .*slice 0 of 2"):
                store.run_lock(plan, *args)
    finally:
        holder.kill()
        holder.wait()
    with store.run_lock(plan, None, None) as lock:  # its holder is gone: taken over
        assert "a run that is gone" in lock.notes[0]
