"""The render driver: plan → schedule objects on workers → commit shards → manifest.

All progress lives on disk (see :mod:`orgdata.dataset.store`), so the driver can be killed at
any moment and rerun; backends that only return lists (Ray's joblib backend) lose nothing.
"""
from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass, field

from ..dataset.store import DatasetStore
from ..spec import RenderSpec
from .assets import Asset, discover_assets
from .worker import ObjectResult, ObjectTask, render_object

__all__ = ["make_plan", "render_dataset", "RenderSummary", "BACKENDS", "slice_shards"]

BACKENDS = ("loky", "dask", "ray")
#: Bytes per pixel of a stored view (PNG + EXR), to size shards before anything is rendered.
_EST_BYTES_PER_PIXEL = 3.0
#: A worker crash is retried in isolation; an object that crashes its worker this often is quarantined.
MAX_CRASHES = 2


def make_plan(assets: list[Asset], spec: RenderSpec, seed: int, renderer: str = "blender") -> dict:
    """Deterministic plan: objects sorted by id, consecutive runs of them per shard, the shard
    size derived from the spec only (so every machine computes the same plan)."""
    assets = sorted(assets, key=lambda a: a.object_id)
    view_bytes = spec.image.width * spec.image.height * _EST_BYTES_PER_PIXEL
    per_shard = max(1, int(spec.job.shard_max_bytes // (view_bytes * spec.job.views)))
    objects = [[a.object_id, a.source, i // per_shard] for i, a in enumerate(assets)]
    num_shards = (len(assets) + per_shard - 1) // per_shard
    return {"spec": spec.to_dict(), "spec_hash": spec.hash, "seed": int(seed),
            "views": spec.job.views, "renderer": renderer, "objects_per_shard": per_shard,
            "num_shards": num_shards, "objects": objects}


def slice_shards(num_shards: int, shard_index: int | None, num_slices: int | None) -> list[int]:
    """The shard indices of one slice: ``i % num_slices == shard_index`` (all when not sliced)."""
    if num_slices is None:
        return list(range(num_shards))
    if not 0 <= shard_index < num_slices:
        raise ValueError(f"--shard-index {shard_index} must be in [0, {num_slices})")
    return [i for i in range(num_shards) if i % num_slices == shard_index]


@dataclass
class RenderSummary:
    out: str
    planned: int = 0
    skipped: int = 0
    done: int = 0
    failed: int = 0
    views: int = 0
    wall_s: float = 0.0
    worker_s: float = 0.0
    render_s: float = 0.0
    failures: list = field(default_factory=list)
    results: list = field(default_factory=list)

    @property
    def images_per_min(self) -> float:
        return 60.0 * self.views / self.wall_s if self.wall_s > 0 else 0.0

    def table(self) -> str:
        rows = [("objects planned", self.planned), ("already done (skipped)", self.skipped),
                ("rendered now", self.done), ("failed", self.failed), ("views written", self.views),
                ("wall time", f"{self.wall_s:.1f} s"), ("images / minute", f"{self.images_per_min:.1f}"),
                ("share of worker time in render calls",
                 f"{100 * self.render_s / self.worker_s:.0f} %" if self.worker_s else "-")]
        w = max(len(r[0]) for r in rows)
        lines = [f"  {k:<{w}}  {v}" for k, v in rows]
        for f in self.failures[:20]:
            lines.append(f"  FAILED {f['object_id']}: {f['reason']}  (log: {f.get('log')})")
        if len(self.failures) > 20:
            lines.append(f"  ... {len(self.failures) - 20} more failures in manifest.json")
        return "\n".join(lines)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _execute_loky(tasks, workers, on_result) -> bool:
    """Run tasks on loky's reusable pool; returns True if a worker died (pool broken)."""
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    from joblib.executor import get_memmapping_executor
    from joblib.externals.loky.process_executor import TerminatedWorkerError

    # Forward ORGDATA_* settings (a changed env makes loky start fresh workers). joblib's
    # own factory, so that joblib.Parallel keeps working in this process afterwards.
    env = {k: v for k, v in os.environ.items() if k.startswith("ORGDATA_")}
    ex = get_memmapping_executor(workers, timeout=120, env=env or None)
    futs = [ex.submit(render_object, t) for t in tasks]
    broken = False
    for fut in as_completed(futs):
        try:
            r = fut.result()
        except (TerminatedWorkerError, BrokenProcessPool):
            broken = True
            continue
        on_result(r)
    return broken


def _execute_joblib(tasks, workers, on_result, backend: str, address: str | None) -> bool:
    """Dask / Ray through joblib's ``parallel_config``; bpy only ever runs in their workers."""
    from .backends import execute_joblib

    return execute_joblib(tasks, workers, on_result, backend, address)


def render_dataset(inputs, out, spec: RenderSpec, seed: int = 0, workers: int = 1,
                   limit: int | None = None, device: str = "cpu", renderer: str = "blender",
                   backend: str = "loky", address: str | None = None,
                   shard_index: int | None = None, num_shards: int | None = None,
                   progress: bool = True, assets: list[Asset] | None = None) -> RenderSummary:
    """Render every object under ``inputs`` into dataset ``out``; resumes what is there."""
    t_start = time.perf_counter()
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r} (choose from {', '.join(BACKENDS)})")
    assets = discover_assets(inputs) if assets is None else assets
    if limit is not None:
        assets = assets[:limit]
    store = DatasetStore(out)
    plan = store.write_or_check_plan(make_plan(assets, spec, seed, renderer))
    store.ensure_manifest(plan)
    my_shards = set(slice_shards(plan["num_shards"], shard_index, num_shards))
    entries = [e for e in store.entries(plan) if e.shard in my_shards]
    summary = RenderSummary(out=str(out), planned=len(entries))
    committed = store.committed_shards()
    shard_of = {e.object_id: e.shard for e in entries}
    # Commit shards that were fully staged when a previous run died.
    for s in sorted(my_shards - committed):
        store.finalize_shard(plan, s, spec.job.row_group_rows)
    committed = store.committed_shards()
    todo = [e for e in entries if e.shard not in committed and not store.is_staged(e.object_id)]
    summary.skipped = len(entries) - len(todo)
    todo_ids = {e.object_id for e in todo}

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(entries), initial=summary.skipped, unit="obj", desc="render",
                   dynamic_ncols=True)

    def on_result(r: ObjectResult):
        summary.results.append(r)
        summary.worker_s += r.seconds
        summary.render_s += r.render_s
        if r.status == "done":
            summary.done += 1
            summary.views += r.views
        else:
            summary.failed += 1
        store.finalize_shard(plan, shard_of[r.object_id], spec.job.row_group_rows)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(views=summary.views, failed=summary.failed, refresh=False)

    def task(e):
        return ObjectTask(str(store.root), e.object_id, e.source, plan["spec"], plan["seed"],
                          renderer, device)

    isolate: set[str] = set()
    pending = list(todo)
    for _round in range(4 * MAX_CRASHES + 4):
        if not pending:
            break
        groups = [([e for e in pending if e.object_id not in isolate], workers)]
        groups += [([e], 1) for e in pending if e.object_id in isolate]
        for group, n in groups:
            if not group:
                continue
            tasks = [task(e) for e in group]
            if backend == "loky":
                broken = _execute_loky(tasks, n, on_result)
            else:
                broken = _execute_joblib(tasks, n, on_result, backend, address)
            if broken:
                _attribute_crashes(store, group, n == 1, isolate)
        committed = store.committed_shards()  # one manifest read per round, not per object
        pending = [e for e in pending if not store.is_staged(e.object_id)
                   and e.shard not in committed]
    for e in pending:  # still unfinished after all rounds: record, never loop forever
        store.stage_failure(e.object_id, e.source, "worker kept dying; gave up", None)
    for s in sorted(my_shards):
        store.finalize_shard(plan, s, spec.job.row_group_rows)
    if bar is not None:
        bar.close()
    manifest = store.read_manifest()
    mine = {e.object_id for e in entries}
    summary.failures = [f for f in manifest.get("failures", []) if f["object_id"] in mine]
    # Count from the committed state: quarantined objects and objects whose results came back
    # only on disk (a broken Ray/Dask batch) are included.
    summary.failed = sum(f["object_id"] in todo_ids for f in summary.failures)
    summary.done = len(todo_ids & set(manifest.get("objects_done", [])))
    summary.wall_s = time.perf_counter() - t_start
    return summary


def _attribute_crashes(store: DatasetStore, group, isolated: bool, isolate: set[str]) -> None:
    """After a worker died, decide what each unfinished object of the group gets blamed for.

    Objects that timed out fail at once. In a shared pool the culprit is unknown, so every
    object that was running goes to isolation (alone, one worker); in isolation a crash counts,
    and ``MAX_CRASHES`` of them quarantine the object as a failure."""
    from ..dataset.store import atomic_write_json

    for e in group:
        if store.is_staged(e.object_id):
            continue
        marker = store.run_marker_path(e.object_id)
        if not marker.exists():
            continue  # never started
        try:
            info = json.loads(marker.read_text())
        except Exception:
            info = {}
        # A pid means something only on the machine that wrote the marker.
        same_host = info.get("host", socket.gethostname()) == socket.gethostname()
        if info.get("pid") and same_host and _pid_alive(int(info["pid"])):
            continue
        timed_out = info.get("timed_out") or (
            time.time() - float(info.get("started", time.time())) >= float(info.get("timeout_s", 1e18)))
        if timed_out:
            store.stage_failure(e.object_id, e.source,
                                f"timed out after {info.get('timeout_s')} s",
                                str(store.log_path(e.object_id).relative_to(store.root)))
            continue
        if not isolated:
            isolate.add(e.object_id)
            continue
        crashes = int(info.get("crashes", 0)) + 1
        if crashes >= MAX_CRASHES:
            log = store.log_path(e.object_id)
            store.stage_failure(e.object_id, e.source,
                                f"worker process died {crashes} times on this object (crash in importer or renderer)",
                                str(log.relative_to(store.root)) if log.exists() else None)
        else:
            atomic_write_json(marker, {**info, "crashes": crashes, "pid": 0}, store.tmp_dir)
