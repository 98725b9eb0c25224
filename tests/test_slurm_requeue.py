"""docs/recipes/slurm_array.sbatch when Slurm signals the batch shell (`--signal=B:TERM@120`):
the script hands SIGTERM to orgdata, which commits and exits 143, then requeues its own array
task; the requeued task, on another node, takes over the lock and finishes the slice. Slurm
itself is not needed: the script only reads SLURM_* variables and calls `scontrol`, which a
stand-in on PATH records."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from _support import write_spec

from orgdata.geometry.shapes import write_procedural_assets

SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "recipes" / "slurm_array.sbatch"


def test_signalled_array_task_requeues_itself_and_the_requeued_task_finishes(tmp_path):
    write_procedural_assets(tmp_path / "in", 12, seed=9)
    spec = tmp_path / "spec.toml"
    write_spec(spec, shard_max_bytes=30000)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    calls = tmp_path / "scontrol.calls"
    (bin_dir / "scontrol").write_text(f'#!/bin/sh\necho "$@" >> {calls}\n')
    (bin_dir / "scontrol").chmod(0o755)
    (bin_dir / "orgdata").write_text(f'#!/bin/sh\nexec {sys.executable} -m orgdata "$@"\n')
    (bin_dir / "orgdata").chmod(0o755)
    out = tmp_path / "ds"
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "INPUT": str(tmp_path / "in"),
           "OUT": str(out), "SPEC": str(spec), "RENDERER": "embree", "DEVICE": "cpu", "WORKERS": "1",
           "SLURM_JOB_ID": "501", "SLURM_ARRAY_JOB_ID": "500", "SLURM_ARRAY_TASK_ID": "0",
           "SLURM_ARRAY_TASK_COUNT": "1"}
    p = subprocess.Popen(["bash", str(SCRIPT)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    t0 = time.monotonic()
    while not (out / "locks").is_dir() or not any((out / "locks").iterdir()):
        assert p.poll() is None, p.communicate()
        assert time.monotonic() - t0 < 120
        time.sleep(0.01)
    p.send_signal(signal.SIGTERM)  # --signal=B:TERM: the batch shell only
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143, err
    assert "render: stopped by SIGTERM" in err and "requeueing 500_0" in err, err
    assert calls.read_text().split() == ["requeue", "500_0"]
    # the lock of a run killed before it could release it, as after Slurm's SIGKILL at KillWait
    (out / "locks" / "slice-0-of-1.json").write_text(json.dumps(
        {"host": "node-that-is-gone", "pid": 1234, "started": "2026-01-01T00:00:00Z",
         "heartbeat": time.time(), "slice": [0, 1], "slurm_job": "500_0"}))
    r = subprocess.run(["bash", str(SCRIPT)], env={**env, "SLURM_JOB_ID": "502"}, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "an earlier run of this Slurm job" in r.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] and m["objects_done_count"] == 12
    assert calls.read_text().split() == ["requeue", "500_0"]  # not requeued again
