"""``orgdata repair``: rebuild a lost or damaged ``manifest.json`` from the shards and the plan.

What the shards hold is recovered exactly: each readable shard whose rows match the plan (its
objects, the plan's spec hash, every view of each object present) is listed again with its
rows, bytes, sha256, objects and execution records. What only the manifest held cannot be:
the failure records (an object of a committed shard without rows is reopened, so the next
``orgdata render`` renders it again and rewrites its shard, as ``--retry-failed`` would), the
import warnings, and shards whose objects all failed (no file: rendered again). A manifest that
is readable is checked instead (each committed shard present with its size, and sha256 under
``verify``), as every run does.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq

from ..fileio import atomic_write_bytes, sha256_file
from .records import Failure, FailureClass, Plan, ShardRecord
from .store import EXECUTION_KEYS, DatasetStore, ManifestDamaged

__all__ = ["repair_dataset", "RepairReport"]



@dataclass
class RepairReport:
    root: str
    rebuilt: bool = False  # False: the manifest was readable and only checked
    shards: int = 0  # shards listed in the manifest afterwards
    objects_done: int = 0
    rows: int = 0
    complete: bool = False
    fixed: list[str] = field(default_factory=list)  # what was changed
    lost: list[str] = field(default_factory=list)  # what could not be recovered

    def text(self) -> str:
        head = ("rebuilt manifest.json from the shards" if self.rebuilt
                else "manifest.json is readable; checked every committed shard")
        lines = [f"{head}: {self.shards} shards, {self.objects_done} objects done, {self.rows} rows"]
        lines += [f"  fixed: {x}" for x in self.fixed]
        lines += [f"  not recoverable: {x}" for x in self.lost]
        if self.complete:
            lines.append("  the dataset is complete")
        else:
            lines.append(f"  next: rerun the orgdata render command of this dataset (it renders what is "
                         f"missing), then orgdata validate {self.root}")
        return "\n".join(lines)


def _shard_index(path: Path) -> int | None:
    stem = path.name[len("shard-"):-len(".parquet")]
    return int(stem) if stem.isdigit() else None


def _move_aside(store: DatasetStore, path: Path) -> Path:
    d = store.root / "damaged"
    d.mkdir(exist_ok=True)
    dst = d / f"{path.name}.{int(time.time())}"
    os.replace(path, dst)
    return dst


def _read_shard(path: Path, verify: bool):
    """The shard's object_id/view/spec_hash/execution columns; under ``verify`` every page is
    read and its checksum checked."""
    cols = ["object_id", "view", "spec_hash", *EXECUTION_KEYS]
    if verify:
        return pq.read_table(path, page_checksum_verification=True).select(cols)
    return pq.read_table(path, columns=cols)


def repair_dataset(root: str | Path, verify: bool = False) -> RepairReport:
    """Rebuild ``root/manifest.json`` when it is missing or unreadable, else check it (module
    docstring). Holds the dataset's run lock: refused (:class:`~orgdata.dataset.store.DatasetLocked`)
    while a render runs. Raises FileNotFoundError when there is no plan to rebuild from."""
    store = DatasetStore(root)
    plan = store.read_plan() if store.plan_path.exists() else None
    if plan is None:
        raise FileNotFoundError(f"{store.plan_path}: no plan here, nothing to rebuild the manifest "
                                "from (is this an orgdata dataset directory?)")
    rep = RepairReport(str(store.root))
    store.ensure_dirs()
    with store.run_lock(plan):
        try:
            manifest = store.read_manifest()
            damaged = False
        except ManifestDamaged:
            manifest, damaged = None, True
        if manifest is not None:
            for problem in store.check_committed(plan, set(range(plan.num_shards)), verify=verify):
                rep.fixed.append(f"{problem}: taken out of the manifest, its objects are rendered again")
        else:
            _rebuild(store, plan, verify, damaged, rep)
        m = store.read_manifest()
    rep.shards = len(m.shards)
    rep.objects_done = m.objects_done_count
    rep.rows = sum(s.rows for s in m.shards)
    rep.complete = m.complete
    return rep


def _rebuild(store: DatasetStore, plan: Plan, verify: bool, damaged: bool, rep: RepairReport) -> None:
    rep.rebuilt = True
    if damaged:
        kept = _move_aside(store, store.manifest_path)
        rep.fixed.append(f"the damaged manifest.json was moved to {kept.relative_to(store.root)}")
    m = store._new_manifest(plan)
    views = plan.views
    for path in store.shard_files():
        index = _shard_index(path)
        members = store.shard_members(plan, index) if index is not None else []
        if not members:
            kept = _move_aside(store, path)
            rep.fixed.append(f"{path.name} is not a shard of this plan: moved to {kept.relative_to(store.root)}")
            continue
        try:
            t = _read_shard(path, verify)
        except Exception as e:  # noqa: BLE001 - a truncated or corrupt file: say why, move it aside
            kept = _move_aside(store, path)
            rep.fixed.append(f"{path.name} is unreadable ({type(e).__name__}: {str(e).splitlines()[0][:120]}): "
                             f"moved to {kept.relative_to(store.root)}, its objects are rendered again")
            continue
        ids = t.column("object_id").to_pylist()
        vs = t.column("view").to_pylist()
        hashes = set(t.column("spec_hash").to_pylist())
        member_ids = [e.object_id for e in members]
        have: dict[str, set[int]] = {}
        for o, v in zip(ids, vs):
            have.setdefault(o, set()).add(int(v))
        wrong = (hashes - {plan.spec_hash} or set(have) - set(member_ids)
                 or any(v != set(range(views)) for v in have.values()) or len(ids) != views * len(have))
        if wrong:
            kept = _move_aside(store, path)
            rep.fixed.append(f"{path.name} does not hold whole objects of this plan's shard {index}: moved to "
                             f"{kept.relative_to(store.root)}, its objects are rendered again")
            continue
        done = [o for o in member_ids if o in have]
        for oid in (o for o in member_ids if o not in have):  # a failure the lost manifest recorded
            if store.is_staged(oid):
                continue
            m.retrying[oid] = Failure(oid, reason="failure record lost with manifest.json",
                                      failure_class=FailureClass.default(), attempts=0)
            atomic_write_bytes(store.retry_marker_path(oid), b"", store.tmp_dir)
        m.put_shard(ShardRecord(index=index, file=f"shards/{path.name}", rows=t.num_rows,
                                bytes=path.stat().st_size, sha256=sha256_file(path), object_count=len(done),
                                executions=store.execution_indices(m, t)))
    committed = {s.index for s in m.shards}
    absent = [i for i in range(plan.num_shards) if i not in committed]
    reopened = sorted(m.retrying)
    if reopened:
        rep.lost.append(f"the failure records of {len(reopened)} objects of committed shards (e.g. "
                        f"{reopened[0]}): the next render tries them again and rewrites their shards")
    if absent:
        rep.lost.append(f"{len(absent)} planned shard(s) have no file ({absent[:8]}"
                        f"{' ...' if len(absent) > 8 else ''}): not rendered yet, or every object failed; "
                        "the next render renders their objects")
    rep.lost.append("the import warnings (missing textures, references not followed) of committed "
                    "objects, and the manifest's creation time")
    if not store.left_out_path.is_file():  # (the side file, when there is one, is kept as it is)
        rep.lost.append("the list of files left out (an older dataset kept it in manifest.json only)")
    m.complete = not absent and not m.retrying
    m.stamp("repaired")
    store.write_manifest(m)
