"""SIGTERM to `orgdata render --backend dask|ray` (a local cluster the driver started): every
process of the engine ends with the driver, exit 143 with the one line, and the resumed run
completes. One object hangs its worker (the fault drill), so the signal always finds the run
busy; the embree renderer keeps it fast (tests/test_signals.py signals real Blender runs)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from orgdata.geometry.shapes import write_procedural_assets

pytestmark = pytest.mark.cluster


def _gone(p) -> bool:
    try:
        return not p.is_running() or p.status() == psutil.STATUS_ZOMBIE
    except psutil.Error:
        return True


@pytest.mark.parametrize("backend", ["dask", "ray"])
def test_sigterm_ends_a_local_engine_with_the_driver(tmp_path, backend):
    pytest.importorskip({"dask": "distributed", "ray": "ray"}[backend])
    write_procedural_assets(tmp_path / "in", 4, seed=12)
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "orgdata", "render", str(tmp_path / "in"), "--out", str(out), "--spec", "test",
           "--renderer", "embree", "--workers", "2", "--quiet", "--backend", backend]
    env = {**os.environ, "ORGDATA_FAULT_INJECT": "hang:shape_0001.obj"}
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    driver = psutil.Process(p.pid)
    seen = {}
    marker = None
    t0 = time.monotonic()
    while marker is None:  # the hanging object is in flight on a worker of the engine
        assert p.poll() is None, p.communicate()
        assert time.monotonic() - t0 < 240
        for c in driver.children(recursive=True):
            seen.setdefault(c.pid, c)
        runs = list((out / "staging").glob("*.run.json")) if (out / "staging").is_dir() else []
        marker = next((r for r in runs if json.loads(r.read_text() or "{}").get("object_id") == "shape_0001.obj"), None)
        time.sleep(0.05)
    for c in driver.children(recursive=True):
        seen.setdefault(c.pid, c)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143, err
    assert "render: stopped by SIGTERM" in err and "Traceback" not in err, err
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not all(_gone(c) for c in seen.values()):
        time.sleep(0.1)
    alive = [(c.pid, " ".join(c.cmdline())[:100]) for c in seen.values() if not _gone(c)]
    assert not alive, alive
    assert not list((out / "staging").glob("*.run.json")) and not list((out / "locks").iterdir())
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)  # without the fault
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] and m["objects_done_count"] == 4 and not m["failures"]


_STOP_SCRIPT = """
import sys, time
from orgdata.pipeline.backends import _dask_client
from orgdata.pipeline.interrupt import descendants, end_run_processes, _trackers

client, _ = _dask_client(2, None)
client.wait_for_workers(2, timeout=120)
end_run_processes("dask")
time.sleep(4)  # a nanny restarts a killed worker within about a second
trackers = {pid for _, pid in _trackers()}
print("LEFT", sorted(p.pid for p in descendants() if p.pid not in trackers), flush=True)
"""


def test_a_stopped_local_dask_run_gets_no_replacement_workers(tmp_path):
    """A local cluster's nannies live in the driver: when a stop kills their workers, a nanny
    must not spawn a replacement, which would outlive the stop (its own parent gone, it
    printed a multiprocessing traceback into the driver's stderr after "stopped by SIGTERM")."""
    pytest.importorskip("distributed")
    r = subprocess.run([sys.executable, "-c", _STOP_SCRIPT], capture_output=True, text=True, timeout=300,
                       cwd=tmp_path, env={**os.environ, "TMPDIR": str(tmp_path)})
    assert r.returncode == 0, r.stderr[-3000:]
    assert "LEFT []" in r.stdout, r.stdout + r.stderr[-3000:]
    assert "Restarting worker" not in r.stderr and "Traceback" not in r.stderr, r.stderr[-3000:]
