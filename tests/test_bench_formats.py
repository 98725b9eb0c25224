"""benchmarks/bench_formats.py on a tiny third-party-style folder in a git snapshot: files
exported from the bare repository, one rendered, one bad file failed as `input` with its reason,
an unknown suffix left out with the registry's reason, qc drops and the IoU reported."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from orgdata.geometry.shapes import simple_shape, write_obj

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.blender
def test_bench_formats_reports_each_file(tmp_path):
    pytest.importorskip("bpy")
    src = tmp_path / "src"
    models = src / "models"
    write_obj(simple_shape(np.random.default_rng(0)), models / "good" / "shape.obj")
    (models / "bad").mkdir()
    (models / "bad" / "empty_faces.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    (models / "other.xyz").write_text("not a mesh\n")
    git = ["git", "-C", str(src), "-c", "user.email=t@t", "-c", "user.name=t"]
    subprocess.run(["git", "init", "-q", str(src)], check=True)
    subprocess.run(git + ["add", "-A"], check=True)
    subprocess.run(git + ["commit", "-qm", "models"], check=True)
    bare = tmp_path / "bare.git"
    subprocess.run(["git", "clone", "-q", "--bare", str(src), str(bare)], check=True)
    # a checkout of the benchmarks only, so the result goes to its docs/, not the repository's
    root = tmp_path / "checkout"
    shutil.copytree(ROOT / "benchmarks", root / "benchmarks", ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, str(root / "benchmarks" / "bench_formats.py"), "--git-dir", str(bare),
                        "--tree", "models", "--formats", ".obj", "--size", "48", "--samples", "2",
                        "--workers", "1", "--work", str(tmp_path / "w")], cwd=root, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    r = json.loads((root / "docs" / "benchmarks" / "formats.json").read_text())
    tables = {t["title"]: t for t in r["tables"]}
    row = tables["Per format"]["rows"][0]
    cols = tables["Per format"]["columns"]
    got = dict(zip(cols, row))
    assert (got["suffix"], got["files"], got["tried"], got["rendered"], got["input"], got["internal"],
            got["hang"]) == (".obj", 2, 2, 1, 1, 0, 0), got
    assert got["IoU min"] >= 0.98 and got["s / object"] > 0
    fails = tables["Failures, every file"]["rows"]
    assert [(f[1], f[2]) for f in fails] == [("bad/empty_faces.obj", "input")], fails
    assert fails[0][3] in got["input reasons"]  # the reason, grouped per format
    left = tables["Left out by discovery, by suffix and reason"]["rows"]
    assert [".xyz", 1, "unsupported suffix .xyz"] in left, left
    assert r["summary"][0]["met"] is True and "1 rendered + 1 input of 2" in r["summary"][0]["measured"]
