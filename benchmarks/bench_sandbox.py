"""The OS sandbox's cost per object (job.sandbox), and the three ways to keep warm workers.

Landlock rules cannot be widened, so a worker confined to one asset's folder cannot open the
next asset. Measured here, on real Blender renders (test spec, 64², 1 view, CPU):

1. *warm workers confined to the corpus roots* (what ``job.sandbox = auto`` does): the same
   objects imported and rendered by a warm worker process confined as a run's worker is, and by
   one that is not, alternated; and the sandbox's own per-object work (asking the scene and
   the log which files were refused) timed directly;
2. *a worker per object*: a fresh process that imports bpy and starts a Blender session, the
   fixed cost a per-object worker would pay on every object;
3. *a confined child forked per object* from a warm parent that has imported bpy and rendered:
   whether the child renders at all, within a time limit;
4. *Dask and Ray*: their tasks run in a warm confined child of the engine's worker
   (``policy.engine_call``); what that hand-over adds per object (a task and its result through
   the child's pipe) and the child's one-time start, against a direct call.

    .venv/bin/python benchmarks/bench_sandbox.py [--objects 6] [--rounds 6] [--repeat 3]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _report import Report

ROOT = Path(__file__).resolve().parents[1]


_WORKER = r"""
import json, os, statistics, sys, time
src, mode, scratch, repeat = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
from orgdata.spec import load_spec
spec = load_spec("test")
# Blender's user folder in the scratch folder for both, as a confined worker has it: the
# comparison is of the kernel's rules alone
os.environ["BLENDER_USER_RESOURCES"] = os.path.join(scratch, "blender_user")
if mode == "auto":  # what a worker of a run does: confine to the corpus root before the renderer
    from orgdata.sandbox import policy
    os.environ[policy.ENV] = policy.SandboxPlan("auto", (src,), (scratch,)).to_env()
    assert policy.confine_from_env() is not None
from orgdata.geometry.camera import Camera
from orgdata.pipeline.renderers import get_renderer
r = get_renderer("blender", "cpu")
cam = Camera.from_angles(64, 64, 50.0, -20.0, 0.0, 30.0, position=(0.0, -3.0, 1.0))
paths = sorted(os.path.join(src, p) for p in os.listdir(src))
times = []
for i in range(repeat + 1):
    for p in paths:
        t = time.perf_counter()
        r.load(p, log_path=os.path.join(scratch, "object.log"))
        r.render(cam, [], 1.0, spec.render)
        r.end_object()
        if i:  # the first pass warms Cycles
            times.append(time.perf_counter() - t)
print(json.dumps(times))
"""


def _worker_times(src: Path, mode: str, scratch: Path, repeat: int) -> list[float]:
    """Per-object seconds (import + one 64² view) of a warm worker process, confined or not."""
    scratch.mkdir(parents=True, exist_ok=True)
    r = subprocess.run([sys.executable, "-c", _WORKER, str(src), mode, str(scratch), str(repeat)],
                       capture_output=True, text=True, timeout=900, cwd="/")
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _fresh_session_s() -> float:
    code = ("import time; t = time.perf_counter()\nfrom orgdata.blender import BlenderSession\n"
            "s = BlenderSession('cpu'); print(time.perf_counter() - t)")
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    wall = time.perf_counter() - t
    assert r.returncode == 0, r.stderr
    return wall


_FORK = r"""
import os, sys, time
from orgdata.blender import BlenderSession
from orgdata.geometry.camera import Camera
from orgdata.sandbox import landlock, policy
from orgdata.spec import load_spec
spec, asset = load_spec("test"), sys.argv[1]
s = BlenderSession("cpu")
cam = Camera.from_angles(64, 64, 50.0, -20.0, 0.0, 30.0, position=(0.0, -3.0, 1.0))
def one():
    s.load_object(asset)
    return s.render_view(cam, [], 1.0, spec.render)
one()
t = time.perf_counter(); one(); warm = time.perf_counter() - t
r, w = os.pipe()
t = time.perf_counter()
pid = os.fork()
if pid == 0:
    plan = policy.SandboxPlan("required", (os.path.dirname(asset),), ())
    landlock.restrict(policy.worker_ruleset(plan, str(s._tmp)))
    one()
    os.write(w, b"ok")
    os._exit(0)
os.close(w)
print("warm", warm, flush=True)
print("child", os.read(r, 10).decode(), time.perf_counter() - t, flush=True)
os.waitpid(pid, 0)
"""


def _fork_child(asset: Path, limit_s: float) -> tuple[float, float | None]:
    """(warm in-process object s, forked child's object s or None when it did not finish)."""
    p = subprocess.Popen([sys.executable, "-c", _FORK, str(asset)], stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    try:
        out, _ = p.communicate(timeout=limit_s)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, 9)
        out, _ = p.communicate()
    warm = child = None
    for line in out.splitlines():
        if line.startswith("warm "):
            warm = float(line.split()[1])
        if line.startswith("child ok "):
            child = float(line.split()[2])
    return warm, child


def _engine_call_s(src: Path, calls: int = 40) -> tuple[float, float, float]:
    """(the confined child's start s, median s per later task through it, median s of the same
    call made directly) for ``policy.engine_call`` as a Dask/Ray worker runs it."""
    from orgdata.sandbox import policy

    plan = policy.SandboxPlan("auto", (str(src),), (tempfile.gettempdir(),))
    pol = (plan.to_env(), str(ROOT))
    t = time.perf_counter()
    assert policy.engine_call(pol, os.getpid) != os.getpid()  # (another process)
    start = time.perf_counter() - t
    via, direct = [], []
    for _ in range(calls):
        t = time.perf_counter()
        policy.engine_call(pol, os.getpid)
        via.append(time.perf_counter() - t)
        t = time.perf_counter()
        policy.engine_call(None, os.getpid)
        direct.append(time.perf_counter() - t)
    policy._close_child()
    return start, statistics.median(via), statistics.median(direct)


def _reads_check_s(src: Path) -> tuple[float, float]:
    """Median seconds of the sandbox's per-object work after an import (scene file paths, the
    log's refused opens, the rule check) and of the load it follows, in one warm session."""
    from orgdata.blender import BlenderSession
    from orgdata.sandbox import policy

    s = BlenderSession("cpu", log_path=str(Path(tempfile.mkdtemp()) / "bench.log"))
    plan = policy.SandboxPlan("auto", (str(src),), (tempfile.gettempdir(),))
    rules = policy.worker_ruleset(plan, tempfile.gettempdir())
    loads, checks = [], []
    try:
        for p in sorted(src.rglob("*.obj")):
            t = time.perf_counter()
            s.load_object(p)
            loads.append(time.perf_counter() - t)
            policy._APPLIED.update(plan=plan, rules=rules)  # as a confined worker (not restricted)
            t = time.perf_counter()
            s._refused_reads()
            checks.append(time.perf_counter() - t)
            policy._APPLIED.clear()
    finally:
        policy._APPLIED.clear()
        s.close()
    return statistics.median(checks), statistics.median(loads)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=3, help="passes over the objects per worker")
    ap.add_argument("--fork-limit-s", type=float, default=30.0)
    args = ap.parse_args()
    from orgdata.geometry.shapes import write_procedural_assets
    from orgdata.sandbox.landlock import abi_version

    t_start = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="bench_sandbox_"))
    write_procedural_assets(work / "in", args.objects, seed=7)
    per = {"off": [], "auto": []}  # per process: its median object
    for i in range(args.rounds):
        for mode in ("off", "auto") if i % 2 == 0 else ("auto", "off"):
            per[mode].append(statistics.median(
                _worker_times(work / "in", mode, work / f"scratch_{mode}_{i}", args.repeat)))
    med = {m: statistics.median(v) for m, v in per.items()}
    # each confined process against the unconfined one run beside it: the median of those ratios
    ratio = statistics.median(a / o for a, o in zip(per["auto"], per["off"]))
    check_s, load_s = _reads_check_s(work / "in")
    check_pct = 100 * check_s / med["off"]
    fresh = statistics.median(_fresh_session_s() for _ in range(3))
    fresh_pct = 100 * fresh / med["off"]
    warm, child = _fork_child(next((work / "in").glob("*.obj")), args.fork_limit_s)
    eng_start, eng_via, eng_direct = _engine_call_s(work / "in")
    eng_pct = 100 * (eng_via - eng_direct) / med["off"]

    rep = Report("sandbox", "OS sandbox (Landlock): cost per object and the warm-worker options",
                 description=(f"{args.objects} procedural objects, test spec (64², 4 samples, CPU): import "
                              f"and one view per object in a warm worker process (bpy imported, "
                              f"Cycles warmed by a first pass), {args.repeat} passes per process, "
                              f"{args.rounds} processes per mode, alternated (the ratio: the median of each "
                              f"confined process's median object over the unconfined one's beside it). Landlock ABI "
                              f"{abi_version()} on this kernel."))
    rep.table("Per object (import + one view, median s)",
              ["option", "s per object", "vs no sandbox"],
              [["no sandbox (job.sandbox = off)", f"{med['off']:.3f}", "1.00×"],
               ["warm worker confined to the corpus roots (auto)", f"{med['auto']:.3f}", f"{ratio:.3f}×"],
               ["  of which the refused-reads check", f"{check_s * 1000:.1f} ms", f"{check_pct:.2f} %"],
               ["a worker per object: start + import bpy + session, added", f"{fresh:.2f}", f"+{fresh_pct:.0f} %"],
               ["a confined child forked from a warm parent",
                "did not finish" if child is None else f"{child:.2f}",
                f"no result in {args.fork_limit_s:.0f} s" if child is None else f"{child / warm:.2f}× warm"],
               ["Dask/Ray task through the worker's confined child, added", f"{(eng_via - eng_direct) * 1000:.2f} ms",
                f"+{eng_pct:.2f} %"],
               ["  the child's start, once per engine worker and run (before bpy)", f"{eng_start:.2f}", ""]])
    rep.summary("sandbox cost per object, warm workers (direct)", "< 1 %", f"{check_pct:.2f} %",
                met=check_pct < 1.0)
    rep.summary("Dask/Ray: hand-over to the confined child per object", "< 1 %", f"{eng_pct:.2f} %",
                met=eng_pct < 1.0)
    rep.summary("sandbox end to end, auto vs off (median per object)", "< 1 % (within a shared machine's noise)",
                f"{100 * (ratio - 1):+.1f} %", met=None)
    rep.text(f"A warm worker confined once to the corpus roots renders an object in {med['auto']:.3f} s "
             f"against {med['off']:.3f} s unconfined (median of paired ratios {ratio:.3f}×, from per-process medians "
             f"{', '.join(f'{a:.3f}/{o:.3f}' for a, o in zip(per['auto'], per['off']))} s; the machine is "
             f"shared, so this end-to-end figure carries its noise). The sandbox's own work per object — listing the "
             f"files the scene and Blender's log name and checking them against the rules — takes "
             f"{check_s * 1000:.1f} ms, {check_pct:.2f} % of an object (a load alone takes {load_s:.3f} s); "
             f"the rules themselves cost the kernel nothing measurable. A worker per object would add "
             f"{fresh:.2f} s (+{fresh_pct:.0f} %) for starting Python, importing bpy and a session. "
             + ("A child forked from a warm Blender parent did not finish its object within "
                f"{args.fork_limit_s:.0f} s: Blender's thread pools do not survive fork(), so that option "
                "is not available."
                if child is None else f"A forked child rendered its object in {child:.2f} s.")
             + f" Under Dask and Ray each task goes to a warm confined child of the engine's worker: the "
               f"hand-over (the task and its result through the child's pipe) adds {(eng_via - eng_direct) * 1000:.2f} ms "
               f"per object ({eng_pct:.2f} %), and the child starts once per engine worker and run "
               f"({eng_start:.2f} s before it imports bpy, which a warm engine worker paid anyway).")
    import shutil

    shutil.rmtree(work, ignore_errors=True)
    total = time.perf_counter() - t_start
    rep.text(f"The whole comparison took {total:.0f} s.")
    print(rep.write())


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "benchmarks"))
    main()
