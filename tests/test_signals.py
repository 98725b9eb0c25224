"""Stop signals during a real Blender run (`orgdata render` as a subprocess): SIGINT while the
renderer probe starts, SIGTERM in the middle of an object, SIGHUP between two shard commits.

Each time: the exit status is 128 + the signal, stderr holds one line with the count and the
resume command and no traceback, no process the run started is left running, nothing in the
dataset changes after the exit, and the resumed run gives the rows of an uninterrupted run."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from _shards import shard_rows
from _support import write_spec

from orgdata.geometry.shapes import write_procedural_assets

pytestmark = pytest.mark.blender
pytest.importorskip("bpy")

N_OBJECTS = 6


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("signals")
    write_procedural_assets(d / "in", N_OBJECTS, seed=4)
    # the test spec with small shards: several commits per run
    write_spec(d / "spec.toml", shard_max_bytes=60000)
    return d


def _cmd(work: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "orgdata", "render", str(work / "in"), "--out", str(out), "--spec",
            str(work / "spec.toml"), "--workers", "2", "--quiet"]


@pytest.fixture(scope="module")
def reference(work):
    out = work / "ref"
    r = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = shard_rows(out)
    assert len(rows) == 2 * N_OBJECTS
    return rows


def _committed(out: Path) -> int:
    try:
        return len(json.loads((out / "manifest.json").read_text()).get("shards", []))
    except (OSError, ValueError):
        return 0


MOMENTS = {
    # the lock is taken right before the renderer probe starts in a worker (see the test)
    "probe": lambda out: (out / "locks").is_dir() and any((out / "locks").iterdir()),
    "mid-object": lambda out: any((out / "staging").glob("*.run.json")) if (out / "staging").is_dir() else False,
    "between-commits": lambda out: _committed(out) >= 1,
}


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*") if p.is_file()}


def _gone(p: psutil.Process) -> bool:
    """Exited (a zombie has exited too: it only waits for its parent to collect its status)."""
    try:
        return not p.is_running() or p.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


@pytest.mark.parametrize("moment,sig", [("probe", signal.SIGINT), ("mid-object", signal.SIGTERM),
                                        ("between-commits", signal.SIGHUP)])
def test_signal_stops_cleanly_and_the_resume_is_identical(work, reference, tmp_path, moment, sig):
    out = tmp_path / "ds"
    proc = subprocess.Popen(_cmd(work, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    driver = psutil.Process(proc.pid)
    seen: dict[int, psutil.Process] = {}
    t0 = time.monotonic()
    while not MOMENTS[moment](out):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < 300, f"{moment} never came"
        try:
            for c in driver.children(recursive=True):
                seen.setdefault(c.pid, c)
        except psutil.NoSuchProcess:
            pass
        time.sleep(0.02)
    if moment == "mid-object":
        time.sleep(0.3)  # well inside Blender's render of the object
    while moment == "probe" and not driver.children():  # the probe's worker is starting Blender
        time.sleep(0.01)
    for c in driver.children(recursive=True):
        seen.setdefault(c.pid, c)
    assert seen, "the run started no worker process"
    t_sig = time.monotonic()
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    exit_s = time.monotonic() - t_sig
    assert proc.returncode == 128 + sig, (proc.returncode, stderr)
    # well inside Slurm's default KillWait of 30 s (bench_signals.py measures it)
    assert exit_s < 20, exit_s
    assert "Traceback" not in stderr and "Error" not in stderr, stderr
    stopped = [ln for ln in stderr.splitlines() if "stopped by" in ln]
    assert len(stopped) == 1 and signal.Signals(sig).name in stopped[0], stderr
    assert f"of {N_OBJECTS} objects done" in stopped[0] and "resume with: orgdata render" in stopped[0]
    # every process of the run has exited (resource trackers follow their parent within moments)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not all(_gone(p) for p in seen.values()):
        time.sleep(0.05)
    alive = [(p.pid, " ".join(p.cmdline())[:120]) for p in seen.values() if not _gone(p)]
    assert not alive, alive
    # nothing is written after the exit; no lock, run marker or half-written file is left
    before = _snapshot(out)
    time.sleep(1.5)
    assert _snapshot(out) == before
    assert not [k for k in before if k.startswith(("locks/", ".tmp/")) or k.endswith(".run.json")], before
    done = int(stopped[0].split("stopped by")[1].split(":")[1].split("of")[0])
    m = json.loads((out / "manifest.json").read_text()) if (out / "manifest.json").exists() else {}
    assert done == m.get("objects_done_count", 0) + len(m.get("failures", []))
    # the resume command it printed gives exactly the uninterrupted run's rows
    r = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = shard_rows(out)
    assert rows.keys() == reference.keys()
    for k, row in rows.items():
        ref = reference[k]
        for c in ("labels_exr", "K", "R", "camera_position", "rgb_png"):
            assert row[c] == ref[c], (k, c)
    assert not json.loads((out / "manifest.json").read_text())["failures"]
