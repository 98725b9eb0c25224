"""Combine the slices of a plan (Slurm array tasks, Kubernetes indexed jobs, ...) into one dataset.

Slices already share one directory and one manifest (written under the store's ``fcntl``
lock), so merging is bookkeeping: commit every shard whose objects are all staged (a slice
that died between its last object and its commit), check that every planned shard is
committed and consistent, and say exactly what is missing otherwise.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq

from ..fileio import sha256_file
from .store import DatasetStore

__all__ = ["MergeReport", "merge_dataset"]


@dataclass
class MergeReport:
    root: str
    num_shards: int = 0
    objects_planned: int = 0
    views: int = 0
    committed_now: list[int] = field(default_factory=list)  # shards this merge committed
    missing: dict[int, list[str]] = field(default_factory=dict)  # shard → objects not staged yet
    problems: list[str] = field(default_factory=list)  # inconsistencies in committed shards
    rows: int = 0
    objects_done: int = 0
    failures: int = 0
    failures_by_class: dict = field(default_factory=dict)
    cleaned: int = 0  # stale staging files removed

    @property
    def complete(self) -> bool:
        return not self.missing and not self.problems

    def text(self) -> str:
        lines = [f"  shards planned       {self.num_shards}",
                 f"  shards committed     {self.num_shards - len(self.missing)}"
                 + (f" ({len(self.committed_now)} by this merge)" if self.committed_now else ""),
                 f"  objects planned      {self.objects_planned}",
                 f"  objects done         {self.objects_done}",
                 f"  objects failed       {self.failures}"
                 + (" (" + ", ".join(f"{k} {v}" for k, v in sorted(self.failures_by_class.items())) + ")"
                    if self.failures else ""),
                 f"  rows                 {self.rows}"]
        for s, objs in sorted(self.missing.items())[:20]:
            more = f" (+{len(objs) - 3} more)" if len(objs) > 3 else ""
            lines.append(f"  MISSING shard {s}: {len(objs)} objects not rendered, e.g. "
                         + ", ".join(objs[:3]) + more)
        if len(self.missing) > 20:
            lines.append(f"  ... {len(self.missing) - 20} more incomplete shards")
        lines += [f"  PROBLEM {p}" for p in self.problems]
        lines.append("  dataset complete" if self.complete else "  dataset NOT complete")
        return "\n".join(lines)


def merge_dataset(root: str | Path, verify_sha256: bool = False) -> MergeReport:
    """Commit fully staged shards, verify every planned shard, mark the manifest complete.

    Checks per committed shard: the file exists, its size and row count match the manifest,
    rows = views × objects done in it, optionally its sha256. Across shards: no
    ``(object_id, view)`` twice, and every planned object is either done or a failure.
    Safe to run while slices are still rendering (it then reports what is missing)."""
    store = DatasetStore(root)
    plan = store.read_plan()
    if plan is None:
        raise FileNotFoundError(f"{store.plan_path}: no plan here (run `orgdata plan` or `orgdata render` first)")
    store.ensure_manifest(plan)
    rep = MergeReport(str(root), num_shards=plan.num_shards, objects_planned=len(plan.objects),
                      views=plan.views)
    row_group_rows = plan.spec["job"]["row_group_rows"]
    entries = store.entries(plan)
    m0 = store.read_manifest()
    committed0, retrying0 = store.committed_shards(m0), store.retrying(m0)
    for s in range(plan.num_shards):
        reopened = [e.object_id for e in entries if e.shard == s and e.object_id in retrying0]
        if s not in committed0 or reopened:
            if store.finalize_shard(plan, s, row_group_rows):
                if s not in committed0:
                    rep.committed_now.append(s)
            else:
                rep.missing[s] = [e.object_id for e in entries
                                  if e.shard == s and not store.is_staged(e.object_id)
                                  and (s not in committed0 or e.object_id in retrying0)]

    with store.lock():
        m = store.read_manifest()
        planned = {e.object_id: e.shard for e in entries}
        failed = m.failed_ids()
        keys: Counter = Counter()
        seen_objects: set[str] = set()
        by_shard = m.object_ids_by_shard(plan)  # one pass over the plan for every shard
        for sh in m.shards:
            path = store.root / sh.file
            if not path.exists():
                rep.problems.append(f"shard {sh.index}: {sh.file} is in the manifest but missing")
                continue
            if path.stat().st_size != sh.bytes:
                rep.problems.append(f"shard {sh.index}: {path.stat().st_size} bytes on disk, "
                                    f"{sh.bytes} in the manifest")
            if verify_sha256 and sha256_file(path) != sh.sha256:
                rep.problems.append(f"shard {sh.index}: sha256 differs from the manifest")
            t = pq.read_table(path, columns=["object_id", "view"])
            if t.num_rows != sh.rows or t.num_rows != plan.views * sh.object_count:
                rep.problems.append(f"shard {sh.index}: {t.num_rows} rows, manifest says "
                                    f"{sh.rows} ({sh.object_count} objects × {plan.views} views)")
            held = set(t.column("object_id").to_pylist())
            wrong = [o for o in held if planned.get(o) != sh.index]
            if wrong:
                rep.problems.append(f"shard {sh.index}: holds objects planned elsewhere, e.g. {wrong[0]}")
            listed = set(by_shard.get(sh.index, ()))
            if held != listed:
                rep.problems.append(f"shard {sh.index}: its rows are of {len(held)} objects, the manifest "
                                    f"counts {len(listed)} done (e.g. {sorted(held ^ listed)[0]})")
            keys.update(zip(t.column("object_id").to_pylist(), t.column("view").to_pylist()))
            seen_objects |= held & listed
            rep.rows += t.num_rows
        dups = [k for k, n in keys.items() if n > 1]
        if dups:
            rep.problems.append(f"{len(dups)} (object_id, view) keys appear twice, e.g. {dups[0]}")
        committed = store.committed_shards(m)
        unaccounted = [o for o, s in planned.items()
                       if s in committed and o not in seen_objects and o not in failed
                       and o not in store.retrying(m)]
        if unaccounted:
            rep.problems.append(f"{len(unaccounted)} objects of committed shards are neither done "
                                f"nor failed, e.g. {unaccounted[0]}")
        rep.objects_done = len(seen_objects)
        rep.failures = len(failed & set(planned))
        for f in m.failures:
            if f.object_id in planned:
                rep.failures_by_class[f.cls] = rep.failures_by_class.get(f.cls, 0) + 1
        # Leftovers of a duplicate run (an engine retried an object whose shard was already
        # committed): never read again, safe to remove.
        retrying = store.retrying(m)
        for o, s in planned.items():
            if s in committed and o not in retrying:
                for p in (store.staged_rows_path(o), store.staged_fail_path(o), store.run_marker_path(o)):
                    if p.exists():
                        p.unlink(missing_ok=True)
                        rep.cleaned += 1
        m.complete = rep.complete and len(committed) == plan.num_shards and not retrying
        m.stamp("merged")
        store.write_manifest(m)
    return rep
