"""Benchmark planning and committing on a synthetic corpus of small files, this tree vs a baseline.

    .venv/bin/python benchmarks/bench_records.py [--objects 500000] [--commits 20]
        [--baseline 5a8440d] [--work /tmp/orgdata-bench-records]

The corpus: ``--objects`` tiny OBJ files, each with a PNG sidecar (so half the files are left
out as sidecars), 1,000 per folder: ``2 × --objects`` files. Each code version (the baseline
commit's ``orgdata/``, extracted with ``git archive``, and this tree's) runs in its own process:

- plan: discovery + plan + ``plan.json`` + the empty manifest (what ``orgdata render`` does
  before its first object), wall time and peak RSS;
- commit: ``--commits`` shard commits (every object of a shard staged as an ``input`` failure,
  then ``finalize_shard``: the manifest read-modify-write under the lock), mean time per commit,
  manifest bytes afterwards, peak RSS.

Writes docs/benchmarks/records.json.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import ROOT, Report  # noqa: E402

OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
PNG = b"\x89PNG\r\n\x1a\n" + b"\0" * 24


def make_corpus(root: Path, n: int) -> None:
    done = root / ".complete"
    if done.exists() and done.read_text() == str(n):
        return
    for i in range(n):
        d = root / f"d{i // 1000:04d}"
        if i % 1000 == 0:
            d.mkdir(parents=True, exist_ok=True)
        (d / f"o{i:07d}.obj").write_bytes(OBJ)
        (d / f"o{i:07d}.png").write_bytes(PNG)
    done.write_text(str(n))


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _spec():
    import dataclasses

    from orgdata.spec import load_spec

    # 1,000 objects per shard: the test spec (64², 2 views) with shards sized for it
    spec = load_spec("test").with_overrides(views=2)
    per_object = spec.image.width * spec.image.height * 3.0 * spec.job.views
    return dataclasses.replace(spec, job=dataclasses.replace(spec.job, shard_max_bytes=int(1000 * per_object)))


def _listed(corpus: Path, n: int):
    """What discovery finds in the corpus, listed without walking it (``--no-discover``)."""
    from orgdata.meshes import Asset, LeftOut, Discovery

    assets = [Asset(f"d{i // 1000:04d}/o{i:07d}.obj", str(corpus / f"d{i // 1000:04d}" / f"o{i:07d}.obj"))
              for i in range(n)]
    left = [LeftOut(f"d{i // 1000:04d}/o{i:07d}.png", "sidecar", f"sidecar of d{i // 1000:04d}/o{i:07d}.obj")
            for i in range(n)]
    return Discovery(assets, left)


def phase_plan(corpus: Path, out: Path, listed: int = 0) -> dict:
    from orgdata.meshes import discover
    from orgdata.pipeline.run import make_plan
    from orgdata.dataset.store import DatasetStore

    spec = _spec()
    t0, c0 = time.perf_counter(), time.process_time()
    found = _listed(corpus, listed) if listed else discover([corpus], renderer="embree")
    t_discover, c_discover = time.perf_counter() - t0, time.process_time() - c0
    plan = make_plan(found.assets, spec, 0, "embree")
    store = DatasetStore(out)
    plan = store.write_or_check_plan(plan)
    try:  # this tree: the list goes to left_out.json once
        store.ensure_manifest(plan, left_out=found.left_out)
    except TypeError:  # the baseline: inline in the manifest
        store.ensure_manifest({**plan, "left_out": [x.record() for x in found.left_out]})
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"objects": len(found.assets), "left_out": len(found.left_out), "discover_s": t_discover,
            "discover_cpu_s": c_discover, "plan_s": wall, "plan_cpu_s": cpu, "plan_bytes": store.plan_path.stat().st_size,
            "manifest_bytes": store.manifest_path.stat().st_size, "peak_mb": _peak_mb()}


def _prefill(store, plan, first: int) -> None:
    """Record shards ``first..`` as committed with every object done, in the manifest's own form
    (the baseline lists each object, this tree counts them): the state late in a large run, whose
    commits rewrite the manifest with every object done so far."""
    d = json.loads(store.manifest_path.read_text())
    objects = plan["objects"] if isinstance(plan, dict) else [[o.object_id, o.source, o.shard] for o in plan.objects]
    by: dict[int, list[str]] = {}
    for o in objects:
        if int(o[2]) >= first:
            by.setdefault(int(o[2]), []).append(o[0])
    d.setdefault("executions", []).append({"render_device": "cpu", "blender_version": "", "orgdata_version": "x"})
    listing = "objects_done" in d
    for i, ids in sorted(by.items()):
        sh = {"index": i, "file": f"shards/shard-{i:05d}.parquet", "rows": 2 * len(ids), "bytes": 1,
              "sha256": "0" * 64}
        d["shards"].append({**sh, "objects": ids, "object_execution": [0] * len(ids)} if listing
                           else {**sh, "object_count": len(ids), "executions": [0]})
        if listing:
            d["objects_done"] += ids
    if not listing:
        d["objects_done_count"] = sum(len(v) for v in by.values())
    store.manifest_path.write_text(json.dumps(d, indent=1) + "\n")


def phase_commit(out: Path, commits: int) -> dict:
    from orgdata.dataset.store import DatasetStore

    try:
        from orgdata.fileio import atomic_write_json as write_json
    except ImportError:  # the baseline
        from orgdata.dataset.store import atomic_write_json as write_json

    store = DatasetStore(out)
    plan = store.read_plan()
    num_shards = plan["num_shards"] if isinstance(plan, dict) else plan.num_shards
    _prefill(store, plan, min(commits, num_shards))
    prefilled_bytes = store.manifest_path.stat().st_size
    times, cpus = [], []
    for s in range(min(commits, num_shards)):
        for e in store.shard_members(plan, s):
            store.stage_failure(e.object_id, e.source, "bench", None, "input")
        t0, c0 = time.perf_counter(), time.process_time()
        assert store.finalize_shard(plan, s, 16)
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    # the manifest's own share of a commit: one read-modify-write as finalize_shard does it
    t0 = time.perf_counter()
    m = store.read_manifest()
    if isinstance(m, dict):  # a baseline that edits the manifest's JSON
        m["updated"] = "bench"
        write_json(store.manifest_path, m, store.tmp_dir)
    else:  # the typed manifest (records.Manifest)
        m.stamp("updated")
        store.write_manifest(m)
    t_manifest = time.perf_counter() - t0
    return {"commits": len(times), "commit_s_mean": sum(times) / len(times), "commit_s_last": times[-1],
            "commit_cpu_s_mean": sum(cpus) / len(cpus),
            "manifest_rw_s": t_manifest, "prefilled_bytes": prefilled_bytes,
            "manifest_bytes": store.manifest_path.stat().st_size, "peak_mb": _peak_mb()}


def _child(src: Path, *args: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src)}
    r = subprocess.run([sys.executable, __file__, "--child", str(src), *args], capture_output=True,
                       text=True, env=env)
    if r.returncode != 0:
        raise SystemExit(f"bench child {args} on {src} failed:\n{r.stderr[-4000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=500_000)
    ap.add_argument("--commits", type=int, default=20)
    ap.add_argument("--baseline", default="5a8440d")
    ap.add_argument("--work", default="/tmp/orgdata-bench-records")
    ap.add_argument("--no-discover", action="store_true",
                    help="list the corpus's objects and sidecars without walking it (discovery is not timed)")
    ap.add_argument("--listed", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--phase", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--corpus", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        sys.path.insert(0, a.child)
        import orgdata

        assert Path(orgdata.__file__).resolve().is_relative_to(Path(a.child).resolve()), orgdata.__file__
        res = phase_plan(Path(a.corpus), Path(a.out), a.listed) if a.phase == "plan" else phase_commit(Path(a.out), a.commits)
        print(json.dumps(res))
        return

    import shutil

    work = Path(a.work)
    corpus = work / f"corpus-{a.objects}"
    t0 = time.perf_counter()
    if not a.no_discover:
        make_corpus(corpus, a.objects)
    t_corpus = time.perf_counter() - t0
    base = work / f"base-{a.baseline}"
    if not (base / "orgdata" / "__init__.py").exists():
        base.mkdir(parents=True, exist_ok=True)
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", a.baseline, "orgdata", "render_specs"],
                             capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(base)], input=tar, check=True)
        os.replace(base / "render_specs", base / "orgdata" / "specs")  # as pyproject installs it
    versions = [(f"baseline {a.baseline}", base), ("this tree", ROOT)]
    rep = Report("records", f"Planning and committing with {2 * a.objects:,} input files "
                 f"({a.objects:,} objects + as many sidecars)", description=(
        f"A synthetic corpus of {a.objects:,} four-line OBJ files, each with a 32-byte PNG sidecar "
        f"(left out as `sidecar of ...`), 1,000 per folder: {2 * a.objects:,} files. Each code version "
        "runs in its own process (the baseline's `orgdata/` extracted with `git archive`). *plan*: "
        "discovery, the plan, `plan.json` and the empty manifest — what `orgdata render` does before "
        f"its first object. *commit*: the state late in the run (every other shard committed, all "
        f"their objects done, recorded in each version's own manifest form), then {a.commits} shard "
        "commits of 1,000 objects each (every object staged as an `input` failure, then `finalize_shard`, "
        "the manifest's read-modify-write under its lock). "
        "Peak RSS is the process's `ru_maxrss`."))
    rows, res = [], {}
    for name, src in versions:
        out = work / f"ds-{name.split()[0]}"
        shutil.rmtree(out, ignore_errors=True)
        p = _child(src, "--phase", "plan", "--corpus", str(corpus), "--out", str(out),
                   *(["--listed", str(a.objects)] if a.no_discover else []))
        c = _child(src, "--phase", "commit", "--out", str(out), "--commits", str(a.commits))
        res[name] = (p, c)
        rows.append([name, f"{p['discover_s']:.1f} ({p['discover_cpu_s']:.1f})",
                     f"{p['plan_s']:.1f} ({p['plan_cpu_s']:.1f})", f"{p['peak_mb']:.0f}",
                     f"{p['plan_bytes'] / 1e6:.1f}", f"{p['manifest_bytes'] / 1e6:.2f}",
                     f"{c['prefilled_bytes'] / 1e6:.2f}",
                     f"{1000 * c['commit_s_mean']:.0f} ({1000 * c['commit_cpu_s_mean']:.0f})",
                     f"{1000 * c['manifest_rw_s']:.0f}",
                     f"{c['manifest_bytes'] / 1e6:.2f}", f"{c['peak_mb']:.0f}"])
        shutil.rmtree(out, ignore_errors=True)
    rep.table("Plan and commit, side by side",
              ["code", "discover s (CPU s)", "plan s, all (CPU s)", "plan peak MB", "plan.json MB",
               "new manifest MB", "manifest MB late in the run", "ms / commit (CPU ms)", "of which manifest read+write ms", f"manifest MB after {a.commits} commits",
               "commit peak MB"], rows,
              note=f"Corpus written in {t_corpus:.0f} s (reused when it exists). A commit also removes "
                   "each object's staging files (the same in both versions); the manifest column is one "
                   "read-modify-write of the manifest after the last commit. Wall times on a shared "
                   "2-core machine; the CPU times (this process) are the load-independent cost."
                   + (" Run with --no-discover: the objects and sidecars are listed, not found by walking "
                      "the corpus (discovery is the same code in both versions), so the discover column "
                      "is that listing and the plan columns are the plan, plan.json and the manifest."
                      if a.no_discover else ""))
    (bp, bc), (np_, nc) = res[versions[0][0]], res[versions[1][0]]
    ratio = bc["commit_s_mean"] / nc["commit_s_mean"]
    mratio = bc["manifest_rw_s"] / nc["manifest_rw_s"]
    rep.summary(f"commit a shard late in a run of {np_['objects']:,} objects ({np_['left_out']:,} files left out)",
                "manifest holds counts, not the lists",
                f"{1000 * nc['commit_s_mean']:.0f} ms vs {1000 * bc['commit_s_mean']:.0f} ms per commit "
                f"({ratio:.2f}×); manifest read+write {1000 * nc['manifest_rw_s']:.0f} ms vs "
                f"{1000 * bc['manifest_rw_s']:.0f} ms ({mratio:.1f}×), "
                f"{nc['manifest_bytes'] / 1e6:.2f} MB vs {bc['manifest_bytes'] / 1e6:.2f} MB",
                met=nc["manifest_bytes"] < bc["manifest_bytes"])
    rep.text(f"Late in a run of {np_['objects']:,} objects the baseline's manifest lists every object done "
             f"(`objects_done`, each shard's `objects` and `object_execution`; {bc['prefilled_bytes'] / 1e6:.1f} MB) "
             f"and rewrites the lists at each commit ({1000 * bc['commit_s_mean']:.0f} ms per commit); this tree "
             f"counts them ({nc['prefilled_bytes'] / 1e6:.1f} MB; {1000 * nc['commit_s_mean']:.0f} ms per commit). "
             f"After {bc['commits']} commits: {bc['manifest_bytes'] / 1e6:.2f} MB vs {nc['manifest_bytes'] / 1e6:.2f} MB "
             "(both include the failure records of the committed objects). Planning (an OBJ corpus: no header to read in either "
             f"version): {bp['plan_cpu_s']:.1f} CPU s and {bp['peak_mb']:.0f} MB peak (baseline) vs "
             f"{np_['plan_cpu_s']:.1f} CPU s and {np_['peak_mb']:.0f} MB (this tree).")
    rep.write()


if __name__ == "__main__":
    main()
