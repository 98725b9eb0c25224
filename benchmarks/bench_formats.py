"""Conformance on a third party's model folder: one view of every file, per format.

Every file of a folder of real test meshes (default: assimp's `test/models`, exported from a
git snapshot) whose suffix the format registry (`orgdata.meshes.formats.SUPPORTED_SUFFIXES`)
covers is rendered with `orgdata render` (Blender, one view, a small spec, a per-object
timeout) and checked with `orgdata qc`, one dataset per suffix. Per format: files found and
left out (with the registry's reasons: sidecars, unsupported suffixes), rendered, failed as
`input` (reasons grouped), `timeout` / `crash` / `internal` failures, hangs (a render command
that outlives its whole budget is killed), the IoU of Blender's alpha against the traced mask
(the row's `alpha_iou`: off the 1-px rim), wall seconds per object (worker start-up included),
and every qc rule's drops with the files it dropped. Goal: every file renders with IoU ≥ 0.98 or
fails as `input`, nothing `internal`, no hang.

The folder is not ours: a file that fails is either a bad file (`input`, the right answer) or a
gap in an importer; the reasons say which. Rerunning resumes (each suffix's dataset is reused,
`orgdata render` skips finished objects); `--formats .obj,.ply` and `--limit N` (files per
format) make a cheap run.

    .venv/bin/python benchmarks/bench_formats.py [--folder DIR | --git-dir GIT --tree test/models]
        [--formats .obj,.glb] [--limit N] [--workers 2] [--size 128] [--timeout 60] [--work DIR]
        [--name formats_NAME]   # another folder's result file beside the default one
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import Report  # noqa: E402

from orgdata.dataset.records import FailureClass, objects_done  # noqa: E402
from orgdata.meshes import SUPPORTED_SUFFIXES  # noqa: E402
from orgdata.meshes.discovery import discover  # noqa: E402

DEFAULT_GIT = Path("/work/.mirror/assimp+assimp/repo")
DEFAULT_TREE = "test/models"
IOU_GOAL = 0.98


def export_tree(git_dir: Path, tree: str, dest: Path) -> tuple[str, list[str]]:
    """Write the files of ``tree`` at HEAD of the bare repository ``git_dir`` under ``dest``
    (their paths relative to ``tree``); ``(commit, [paths absent from the snapshot])``. Blobs a
    partial snapshot lacks are skipped and named, never guessed."""
    git = ["git", f"--git-dir={git_dir}"]
    commit = subprocess.run(git + ["rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    ls = subprocess.run(git + ["ls-tree", "-r", "-z", "HEAD", "--", tree.rstrip("/") + "/"],
                        capture_output=True, check=True).stdout
    entries = []
    for rec in ls.split(b"\0"):
        if not rec:
            continue
        meta, path = rec.split(b"\t", 1)
        mode, kind, sha = meta.decode().split()
        if kind == "blob" and mode != "120000":  # links are not copied (the symlink rule is discovery's)
            entries.append((sha, path.decode("utf-8", "surrogateescape")))
    proc = subprocess.Popen(git + ["cat-file", "--batch"], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    missing = []
    prefix = tree.rstrip("/") + "/"
    for sha, path in entries:
        proc.stdin.write(sha.encode() + b"\n")
        proc.stdin.flush()
        header = proc.stdout.readline().split()
        if len(header) < 3 or header[1] != b"blob":
            missing.append(path[len(prefix):])
            continue
        data = proc.stdout.read(int(header[2]))
        proc.stdout.read(1)  # the newline after each object
        out = dest / path[len(prefix):]
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(data)
    proc.stdin.close()
    proc.wait()
    return commit, missing


def bench_spec(size: int, samples: int, timeout_s: float) -> str:
    """A small spec as TOML: the `test` spec at ``size``², ``samples`` spp, one view, lights that
    leave a plain grey object unclipped (bench_qc's), ``timeout_s`` per object."""
    import dataclasses

    from orgdata.spec import load_spec

    base = load_spec("test")
    spec = dataclasses.replace(
        base, image=dataclasses.replace(base.image, width=size, height=size),
        render=dataclasses.replace(base.render, samples=samples),
        lights=dataclasses.replace(base.lights, energy_w=(1.0, 3.0), sun_strength=(0.2, 0.8),
                                   world_strength=(0.3, 0.5)),
        job=dataclasses.replace(base.job, views=1, timeout_s=float(timeout_s)))
    d = spec.to_dict()
    lines = [f"name = {json.dumps('formats')}"]
    for sec, kv in d.items():
        if isinstance(kv, dict):
            lines.append(f"\n[{sec}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in kv.items()]
    return "\n".join(lines) + "\n"


def run_cli(args: list[str], budget_s: float, log: Path) -> tuple[int | None, float]:
    """Run ``python -m orgdata.cli ARGS`` in its own process group, output to ``log``;
    ``(exit code or None if it outlived budget_s and was killed, wall seconds)``."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    with open(log, "a") as f:
        p = subprocess.Popen([sys.executable, "-m", "orgdata.cli", *args], stdout=f, stderr=subprocess.STDOUT,
                             env=env, start_new_session=True)
        try:
            rc = p.wait(timeout=budget_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            rc = None
    return rc, time.perf_counter() - t0


def _short(reason: str, n: int = 90) -> str:
    r = " ".join(reason.split())
    return r if len(r) <= n else r[:n - 1] + "…"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--folder", type=Path, help="a model folder on disk (instead of a git snapshot)")
    ap.add_argument("--git-dir", type=Path, default=DEFAULT_GIT, help="bare git repository to export from")
    ap.add_argument("--tree", default=DEFAULT_TREE, help="folder inside the repository")
    ap.add_argument("--formats", default="", help="comma-separated suffixes (default: every registered one)")
    ap.add_argument("--limit", type=int, default=0, help="files per format (0: all)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--size", type=int, default=128, help="image side, pixels")
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--timeout", type=float, default=60.0, help="per-object timeout, seconds")
    ap.add_argument("--name", default="formats",
                    help="result name: docs/benchmarks/NAME.json (one per model folder)")
    ap.add_argument("--work", type=Path, default=None,
                    help="working folder, kept and reused (resume); default: a temporary one, removed")
    args = ap.parse_args()

    formats = [s.strip().lower() for s in args.formats.split(",") if s.strip()] or list(SUPPORTED_SUFFIXES)
    formats = [s if s.startswith(".") else "." + s for s in formats]
    unknown = [s for s in formats if s not in SUPPORTED_SUFFIXES]
    if unknown:
        raise SystemExit(f"--formats: {', '.join(unknown)} not in the registry ({', '.join(SUPPORTED_SUFFIXES)})")
    # made first: its start time and load average are the run's
    title = "Formats: one view of every file of a third-party model folder"
    if args.name != "formats":
        title += f" ({args.folder or args.git_dir.parent.name.replace('+', '/')}{'' if args.folder else ' ' + args.tree})"
    rep = Report(args.name, title,
                 description=__doc__.split("\n\n    .venv")[0])
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-formats-"))
    work.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    missing: list[str] = []
    if args.folder is not None:
        folder, source = args.folder.resolve(), str(args.folder)
        if not folder.is_dir():
            raise SystemExit(f"--folder {folder}: not a folder")
    else:
        if not (args.git_dir / "HEAD").exists():
            print(f"bench_formats: no git snapshot at {args.git_dir} (a bare clone of assimp/assimp); "
                  "give --git-dir or --folder", file=sys.stderr)
            return 2
        folder = work / "models"
        done_marker = work / "models.json"
        if done_marker.exists():
            info = json.loads(done_marker.read_text())
            commit, missing = info["commit"], info["missing"]
        else:
            shutil.rmtree(folder, ignore_errors=True)
            commit, missing = export_tree(args.git_dir, args.tree, folder)
            done_marker.write_text(json.dumps({"commit": commit, "missing": missing}))
        source = f"{args.git_dir} {args.tree} @ {commit[:10]}"

    disc = discover([folder])
    files_by_suffix: dict[str, list[str]] = defaultdict(list)
    for a in disc.assets:
        files_by_suffix[Path(a.object_id).suffix.lower()].append(a.object_id)
    left_by_suffix: dict[str, Counter] = defaultdict(Counter)
    for x in disc.left_out:
        left_by_suffix[x.suffix][x.reason if x.kind != "sidecar" else "sidecar of a mesh"] += 1
    spec_path = work / "spec.toml"
    spec_path.write_text(bench_spec(args.size, args.samples, args.timeout))

    import pyarrow.parquet as pq

    rows, drops_rows, input_rows = [], [], []
    totals = Counter()
    ious_all = []
    for suffix in formats:
        ids = sorted(files_by_suffix.get(suffix, []))
        found = len(ids)
        chosen = ids[: args.limit] if args.limit else ids
        totals["found"] += found
        if not chosen:
            rows.append([suffix, found, sum(left_by_suffix.get(suffix, Counter()).values()), 0, 0, 0, 0, 0, 0, 0,
                         None, None, None, "-"])
            continue
        name = suffix.lstrip(".")
        ds = work / "ds" / name
        table = work / f"objects-{name}.csv"
        with open(table, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["object_id", "path"])
            for oid in chosen:
                w.writerow([oid, str(folder / oid)])
        log = work / f"render-{name}.log"
        budget = args.timeout * (len(chosen) / max(1, args.workers) + 2) + 120
        rc, wall = run_cli(["render", "--objects", str(table), "--out", str(ds), "--spec", str(spec_path),
                            "--workers", str(args.workers), "--renderer", "blender", "--quiet"], budget, log)
        hang = rc is None
        if rc not in (None, 0, 1):  # 2: a usage or setup problem (a changed spec in a reused --work)
            tail = "\n".join(log.read_text(errors="replace").splitlines()[-5:])
            raise SystemExit(f"{suffix}: orgdata render exited {rc} (log {log}):\n{tail}")
        man = json.loads((ds / "manifest.json").read_text()) if (ds / "manifest.json").exists() else {}
        failures = {f["object_id"]: f for f in man.get("failures", [])}
        done = set(objects_done(ds))
        by_class = Counter(FailureClass.of(f.get("class")).value for f in failures.values())
        reasons = Counter(_short(f["reason"]) for f in failures.values() if f.get("class") == "input")
        for f in sorted(failures.values(), key=lambda f: f["object_id"]):
            input_rows.append([suffix, f["object_id"], FailureClass.of(f.get("class")).value, _short(f["reason"], 160)])
        ious, dropped = [], defaultdict(list)
        if done:
            idx = work / f"qc-{name}.parquet"
            qrc, _ = run_cli(["qc", str(ds), "--out", str(idx)], 600, work / f"qc-{name}.log")
            shard_rows = []
            for p in sorted((ds / "shards").glob("*.parquet")):
                shard_rows += pq.read_table(p, columns=["object_id", "alpha_iou"]).to_pylist()
            ious = [r["alpha_iou"] for r in shard_rows if r["alpha_iou"] is not None and not math.isnan(r["alpha_iou"])]
            if qrc == 0 and idx.exists():
                for r in pq.read_table(idx, columns=["object_id", "failed_rules"]).to_pylist():
                    for rule in r["failed_rules"]:
                        dropped[rule].append(r["object_id"])
        ious_all += ious
        low = sum(1 for v in ious if v < IOU_GOAL)
        per_obj = wall * args.workers / len(chosen)
        left = sum(left_by_suffix.get(suffix, Counter()).values())
        rows.append([suffix, found, left, len(chosen), len(done), by_class.get("input", 0), by_class.get("timeout", 0),
                     by_class.get("crash", 0), by_class.get("internal", 0), int(hang),
                     round(sum(ious) / len(ious), 4) if ious else None, round(min(ious), 4) if ious else None,
                     round(per_obj, 2), "; ".join(f"{k} ×{v}" for k, v in reasons.most_common()) or "-"])
        for rule, objs in sorted(dropped.items()):
            drops_rows.append([suffix, rule, len(objs), ", ".join(sorted(set(objs)))])
        for k in ("input", "timeout", "crash", "internal"):
            totals[k] += by_class.get(k, 0)
        totals["chosen"] += len(chosen)
        totals["rendered"] += len(done)
        totals["hang"] += int(hang)
        totals["low_iou"] += low
        totals["unaccounted"] += len(chosen) - len(done) - len(failures)
        print(f"{suffix}: {len(done)}/{len(chosen)} rendered, {dict(by_class)}, wall {wall:.0f} s"
              + (" HANG (killed)" if hang else ""), flush=True)

    wall = time.perf_counter() - t_start
    rep.summary("files rendered or failed as `input`", "all of them, nothing internal, no hang",
                f"{totals['rendered']} rendered + {totals['input']} input of {totals['chosen']}; internal "
                f"{totals['internal']}, crash {totals['crash']}, timeout {totals['timeout']}, hang {totals['hang']}",
                met=totals["internal"] + totals["crash"] + totals["timeout"] + totals["hang"]
                + totals["unaccounted"] == 0)
    rep.summary(f"rendered views with alpha/mask IoU ≥ {IOU_GOAL}", "all of them",
                f"{len(ious_all) - totals['low_iou']} of {len(ious_all)} (min "
                f"{min(ious_all) if ious_all else float('nan'):.4f})", met=totals["low_iou"] == 0)
    rep.table("Per format", ["suffix", "files", "left out", "tried", "rendered", "input", "timeout", "crash",
                             "internal", "hang", "IoU mean", "IoU min", "s / object", "input reasons"], rows,
              note="`files`: found by discovery under the folder; `left out`: files with that suffix that "
                   "discovery leaves out; `tried`: after `--limit`; `s / object`: wall time × workers / "
                   "objects, Blender start-up included.")
    rep.table("qc drops (one view per file)", ["suffix", "rule", "views", "files"], drops_rows or [["-", "-", 0, "-"]])
    rep.table("Failures, every file", ["suffix", "file", "class", "reason"], input_rows or [["-", "-", "-", "-"]])
    left_rows = []
    for suffix in sorted(left_by_suffix):
        for reason, n in left_by_suffix[suffix].most_common():
            left_rows.append([suffix or "(none)", n, reason])
    rep.table("Left out by discovery, by suffix and reason", ["suffix", "files", "reason"], left_rows)
    scope = (f"formats {', '.join(formats)}" + (f", at most {args.limit} files each" if args.limit else ""))
    rep.text(f"Folder: {source} ({len(disc.assets)} mesh files of registered formats, {len(disc.left_out)} "
             f"other files" + (f"; {len(missing)} files absent from the snapshot: {', '.join(missing)}" if missing else "")
             + f"). Run: {scope}; {args.size}² images, {args.samples} spp, 1 view, {args.timeout:.0f} s per-object "
             f"timeout, {args.workers} workers; {totals['chosen']} files in {wall:.0f} s.")
    rep.write()
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"datasets and logs kept under {work}")
    return 0 if rep.summaries[0]["met"] else 1


if __name__ == "__main__":
    sys.exit(main())
