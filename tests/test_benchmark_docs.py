"""Benchmark results are data: every ``benchmarks/bench_*.py`` records through ``benchmarks/_report.py``,
every ``docs/benchmarks/*.json`` is a complete result, docs/benchmarks.md is rendered from them,
and the page in the checkout is exactly what the generator writes from the JSON files there
(:func:`test_benchmarks_page_is_generated_from_the_results`)."""
from __future__ import annotations

import ast
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
RESULTS = ROOT / "docs" / "benchmarks"
SCRIPTS = sorted(BENCH.glob("bench_*.py"))
JSONS = sorted(RESULTS.glob("*.json"))
#: Converted to _report on another helper's branch: strict xfail, so that the merge that
#: converts them turns these into failures until this set is emptied.
NOT_YET_CONVERTED: set[str] = set()
#: Benchmarks that need a shipped mesh, and one mesh each of them needs.
NEEDS_ASSET = {"bench_tracer.py": "sword.obj", "bench_blender.py": "spot.obj", "bench_shadow.py": "Fox.glb"}


@pytest.fixture(scope="module")
def collect_docs():
    sys.path.insert(0, str(BENCH))
    try:
        import collect_docs
        yield collect_docs
    finally:
        sys.path.remove(str(BENCH))


def test_there_are_benchmarks_and_results():
    assert len(SCRIPTS) >= 7, SCRIPTS
    assert len(JSONS) >= 7, JSONS


@pytest.mark.parametrize("script", [
    pytest.param(p, marks=pytest.mark.xfail(strict=True, reason="converted on the model helper's branch"))
    if p.name in NOT_YET_CONVERTED else p for p in SCRIPTS], ids=lambda p: p.name)
def test_every_benchmark_records_through_report(script):
    src = script.read_text()
    tree = ast.parse(src)
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert "_report" in imported, f"{script.name} does not import benchmarks/_report.py"
    builds = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
              and n.func.id == "Report"]
    assert builds, f"{script.name} builds no Report"
    # the names a Report is bound to: directly, or through a function that returns one
    makers = {f.name for f in ast.walk(tree) if isinstance(f, ast.FunctionDef)
              and any(isinstance(r, ast.Return) and r.value in builds for r in ast.walk(f))}
    reports = {t.id for n in ast.walk(tree) if isinstance(n, ast.Assign) and isinstance(n.value, ast.Call)
               and isinstance(n.value.func, ast.Name) and n.value.func.id in {"Report"} | makers
               for t in n.targets if isinstance(t, ast.Name)}
    writes = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
              and n.func.attr == "write" and isinstance(n.func.value, ast.Name) and n.func.value.id in reports]
    assert writes, f"{script.name} never calls .write() on its Report"
    # Meshes come from tests/assets (asset_path) or are procedural; never the shared folder.
    assert not re.search(r"""\.\./shared|/shared/|["']shared["']""", src), \
        f"{script.name} refers to the shared asset folder beside the checkout"


@pytest.mark.parametrize("path", JSONS, ids=lambda p: p.name)
def test_every_result_file_is_complete(path):
    r = json.loads(path.read_text())
    for key in ("name", "title", "command", "summary", "tables"):
        assert key in r, f"{path.name} lacks {key!r}"
    assert r["name"] == path.stem
    assert r["title"].strip() and r["command"].startswith(".venv/bin/python benchmarks/bench_")
    assert (ROOT / r["command"].split()[1]).exists(), f"{path.name}: {r['command']} names no script"
    assert isinstance(r["summary"], list) and isinstance(r["tables"], list)
    for s in r["summary"]:
        assert set(s) >= {"what", "goal", "measured", "met"} and s["met"] in (True, False, None), s
    for t in r["tables"]:
        assert t["rows"] and all(len(row) == len(t["columns"]) for row in t["rows"]), (path.name, t["title"])
    for im in r.get("images", []):
        assert (ROOT / "docs" / im["path"]).exists(), f"{path.name}: image {im['path']} is missing"


def test_page_is_rendered_from_the_result_files(tmp_path, collect_docs):
    d = tmp_path / "results"
    d.mkdir()
    for p in JSONS:
        shutil.copy(p, d / p.name)
    results = collect_docs.load_results(d)
    assert sorted(r["name"] for r in results) == sorted(p.stem for p in JSONS)
    page = collect_docs.render(results)
    assert page == collect_docs.render(collect_docs.load_results(d)), "rendering is not deterministic"
    for r in results:
        assert f"## {r['title']}" in page
        assert r["command"] in page
        for s in r["summary"]:
            assert f"| {s['measured']} |" in page, (r["name"], s["measured"])
        for t in r["tables"]:
            assert "| " + " | ".join("" if c is None else str(c) for c in t["rows"][0]) + " |" in page
    # A changed number in a result file changes the page: nothing on it is typed by hand.
    first = json.loads((d / JSONS[0].name).read_text())
    first["summary"].append({"what": "probe", "goal": "—", "measured": "123.456 probe units", "met": None})
    (d / JSONS[0].name).write_text(json.dumps(first))
    assert "123.456 probe units" in collect_docs.render(collect_docs.load_results(d))


@pytest.mark.parametrize("script", sorted(NEEDS_ASSET), ids=str)
def test_missing_mesh_fails_with_its_name_and_writes_nothing(script, tmp_path):
    """A checkout without a shipped mesh: the benchmark stops with a message naming the file,
    exit status non-zero, before any work, and leaves the results folder untouched."""
    root = tmp_path / "checkout"
    shutil.copytree(BENCH, root / "benchmarks", ignore=shutil.ignore_patterns("__pycache__"))
    assets = root / "tests" / "assets"
    shutil.copytree(ROOT / "tests" / "assets", assets)
    missing = NEEDS_ASSET[script]
    (assets / missing).unlink()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, str(root / "benchmarks" / script)], cwd=root, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode != 0
    assert str(assets / missing) in p.stderr + p.stdout, p.stderr[-2000:]
    assert "Traceback" not in p.stderr, p.stderr[-2000:]
    assert not (root / "docs").exists(), "a result was written although the run could not start"


def test_benchmarks_page_is_generated_from_the_results():
    """docs/benchmarks.md is exactly what collect_docs renders from docs/benchmarks/*.json (run
    `.venv/bin/python benchmarks/collect_docs.py` after a benchmark)."""
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "collect_docs.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
