"""On-disk dataset state: plan, per-object staging, atomic shards and the manifest.

Layout of ``DATASET_DIR``::

    plan.json                 objects (sorted ids) → shard index, spec, seed (written once)
    manifest.json             what is done: shards with sha256/rows/bytes, objects done, failures
    left_out.json             the files under the inputs that are not objects (written once)
    shards/shard-00000.parquet  complete shards only (written under .tmp/, then renamed)
    staging/<key>.parquet     one finished object's rows, waiting for its shard to complete
    staging/<key>.fail.json   one failed object's reason
    staging/<key>.run.json    object in progress (pid, attempt); crash bookkeeping
    staging/<key>.retry       object reopened by --retry-failed (its shard is rewritten when it is staged)
    logs/<key>.log            Blender's log of a failed object
    locks/<slice>.json        the run rendering that slice (host, pid, start, heartbeat)
    damaged/                  committed shard files found damaged, moved aside before re-rendering
    .tmp/  .lock

Every write is temp-file + ``os.replace``; the manifest is read-modified-written under an
``fcntl`` lock, so several processes (workers, Slurm array slices) can commit at once.
A kill at any moment leaves either the old or the new state, never a partial file under
``shards/``: the worst case is redoing one object.
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import socket
import sys
import threading

from ..errors import NamesParameters, ParameterError, FAILURE_CLASSES
from ..fileio import atomic_path, atomic_write_bytes, atomic_write_json, sha256_file
from .format import FORMAT_VERSION, SCHEMA, conform
from .records import (LEFT_OUT_FILE, Failure, FailureClass, LeftOutList, Manifest, Plan, PlanObject, ShardRecord,
                      read_left_out, write_left_out)
from ..spec import SpecError, spec_from_dict, spec_diff
from .. import __version__
from ..tempdirs import pid_alive

#: The row columns that say what rendered an object (its record in the manifest's ``executions``).
EXECUTION_KEYS = ("render_device", "blender_version", "orgdata_version")

__all__ = ["DatasetStore", "PlanMismatch", "ManifestDamaged", "DatasetLocked", "RunLock",
           "object_key", "write_shard",
           "ObjectEntry", "slice_shards", "LOCK_HEARTBEAT_S", "LOCK_STALE_S"]

#: A run's lock file is rewritten this often (seconds): its heartbeat.
LOCK_HEARTBEAT_S = 30.0
#: A lock of another host whose heartbeat is older than this (seconds) may be broken with
#: ``--break-lock`` (its holder stopped beating: a node that died or lost the filesystem).
LOCK_STALE_S = 600.0


class PlanMismatch(NamesParameters, RuntimeError):
    """The directory holds a dataset made with another spec, seed or object set."""


class ManifestDamaged(RuntimeError):
    """``manifest.json`` is unreadable, or missing while shards exist; the message names the file
    and the command that rebuilds it (``orgdata repair``)."""


class DatasetLocked(NamesParameters, RuntimeError):
    """Another run holds (part of) this dataset; the message names it (host, pid, start)."""


def slice_shards(num_shards: int, slice_index: int | None, num_slices: int | None) -> list[int]:
    """The shard indices of one slice: ``i % num_slices == slice_index`` (all when not sliced)."""
    if num_slices is None and slice_index is None:
        return list(range(num_shards))
    if num_slices is None or slice_index is None:
        raise ParameterError("$slice_index and $num_slices go together")
    if num_slices < 1 or not 0 <= slice_index < num_slices:
        raise ParameterError(f"$slice_index {slice_index} must be in [0, {num_slices}) and $num_slices ≥ 1")
    return [i for i in range(num_shards) if i % num_slices == slice_index]


def object_key(object_id: str) -> str:
    """A file-name-safe key for an object id (stable across machines)."""
    return hashlib.blake2b(object_id.encode("utf-8"), digest_size=10).hexdigest()


def write_shard(table: pa.Table, final: Path, tmp_dir: Path | None, row_group_rows: int) -> None:
    """Write a shard file atomically, the one way every shard is written (render, migrate)."""
    with atomic_path(final, tmp_dir) as tmp:
        pq.write_table(table, tmp, row_group_size=row_group_rows, compression="zstd",
                       write_page_checksum=True,
                       # payload columns are already compressed (PNG, EXR)
                       use_dictionary=["object_id", "source", "spec_hash", "render_device",
                                       "blender_version", "orgdata_version"])


def _normalised(spec: dict) -> dict:
    """A plan's spec dict with the keys it lacks at their defaults (a dataset planned by an
    orgdata without those keys), or as it is if this orgdata cannot parse it."""
    try:
        return spec_from_dict(spec, where="plan.json").to_dict()
    except SpecError:
        return spec


#: One planned object (its id, source, shard and up axis): :class:`~orgdata.dataset.records.PlanObject`.
ObjectEntry = PlanObject


class _RefusePandas:
    """A meta-path finder under which ``import pandas`` raises ImportError."""

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "pandas":
            raise ImportError("pandas is not for this process's pyarrow probe")
        return None


def answer_pandas_probe() -> None:
    """Tell pyarrow, in a process of orgdata's own, that pandas is not there.

    The first time pyarrow converts Python objects (``Table.from_pylist`` in :meth:`DatasetStore.
    stage_rows`) it imports pandas, if installed, only to ask whether the objects are pandas
    objects: ~0.3 CPU-s in every render worker process, for rows that never are. This makes that
    one probe fail, so pyarrow records "no pandas" for its optional checks; a conversion that
    needs pandas (``to_pandas``) still imports it, as pyarrow retries there. Only for processes
    that run no user code (the loky render workers): a user's own process keeps pyarrow's
    pandas handling as it is. Nothing happens where pandas is already imported."""
    if "pandas" in sys.modules:
        return
    finder = _RefusePandas()
    sys.meta_path.insert(0, finder)
    try:
        pa.array([0])
    finally:
        sys.meta_path.remove(finder)


class DatasetStore:
    """All reads and writes of a dataset directory's bookkeeping."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.shards_dir = self.root / "shards"
        self.staging_dir = self.root / "staging"
        self.logs_dir = self.root / "logs"
        self.tmp_dir = self.root / ".tmp"
        self.plan_path = self.root / "plan.json"
        self.manifest_path = self.root / "manifest.json"
        self._by_shard: tuple[dict, dict[int, list[ObjectEntry]]] | None = None

    @property
    def location(self) -> str:
        """Where the dataset is, as the user named it (its folder here; a URI for a staged store)."""
        return str(self.root)

    # --- setup ---------------------------------------------------------------------------
    def ensure_dirs(self) -> None:
        for d in (self.shards_dir, self.staging_dir, self.logs_dir, self.tmp_dir):
            d.mkdir(parents=True, exist_ok=True)

    @contextlib.contextmanager
    def lock(self):
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / ".lock", "a+") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    # --- plan ------------------------------------------------------------------------------
    def read_plan(self) -> Plan | None:
        return Plan.read(self.plan_path)

    def write_or_check_plan(self, plan: Plan) -> Plan:
        """Write ``plan`` if none exists; otherwise refuse unless the spec's identity, the seed,
        the renderer and the objects match. Returns the plan in force (the stored one: its
        ``spec_hash`` is what rows carry, also when a newer orgdata computes hashes over more keys)."""
        self.ensure_dirs()
        with self.lock():
            old = self.read_plan()
            if old is None:
                plan.write(self.plan_path, self.tmp_dir)
                return plan
            problems = []
            diff = []
            if old.spec_hash != plan.spec_hash:
                # absent keys take their defaults: a key added to the schema later defaults to
                # what older orgdata did, so such a dataset still resumes
                diff = spec_diff(_normalised(old.spec), _normalised(plan.spec))
            if diff:
                shown = "; ".join(f"{k}: {a!r} (this dataset) vs {b!r} (requested)" for k, a, b in diff[:12])
                if len(diff) > 12:
                    shown += f"; ... {len(diff) - 12} more"
                problems.append(f"the spec differs in {len(diff)} key(s) that change the rows: {shown}")
            if old.seed != plan.seed:
                problems.append(f"seed: {old.seed} (this dataset) vs {plan.seed} (requested)")
            if old.renderer_name != plan.renderer_name:
                problems.append(f"renderer: {old.renderer_name} (this dataset) vs "
                                f"{plan.renderer_name} (requested)")
            if not problems and (len(old.objects) != len(plan.objects)
                                 or not all(n.resumes(o) for o, n in zip(old.objects, plan.objects))):
                a = {o.object_id for o in old.objects}
                b = {o.object_id for o in plan.objects}
                moved = [(o, n) for o, n in zip(old.objects, plan.objects) if o.source != n.source]
                axis = {e.object_id: e.up_axis for e in old.objects}
                turned = [(e.object_id, axis.get(e.object_id), e.up_axis) for e in plan.objects
                          if e.object_id in axis and not e.resumes(PlanObject(e.object_id, e.source, e.shard,
                                                                               axis[e.object_id]))]
                if a == b and not moved and turned:
                    oid, was, now = turned[0]
                    problems.append(f"the up axis of {len(turned)} object(s) differs ({oid}: {was} in "
                                    f"this dataset, {now} requested); the up axis changes the rows")
                elif a == b and moved:  # e.g. a cluster node that mounts the inputs elsewhere
                    problems.append(f"the input files are at other paths ({moved[0][1].source} was planned "
                                    f"as {moved[0][0].source}; {len(moved)} differ): every slice must see "
                                    "the inputs under the same absolute paths")
                else:
                    problems.append(f"the object set changed ({len(b - a)} new, {len(a - b)} missing, "
                                    f"{len(old.objects)} planned before)")
            if problems:
                raise PlanMismatch(f"{self.root} already holds a dataset made differently: "
                                   + "; ".join(problems) + ". Use another $out directory "
                                   "(or the original settings to resume). Execution settings "
                                   "(device, workers, backend, timeouts, recycling) may change freely.")
            return old

    @staticmethod
    def entries(plan: Plan) -> list[ObjectEntry]:
        return list(plan.objects)

    def shard_members(self, plan: Plan, index: int) -> list[ObjectEntry]:
        """The entries of shard ``index``, grouped once per plan: :meth:`finalize_shard` runs
        after every object, and walking the whole plan each time is O(plan) per object."""
        if self._by_shard is None or self._by_shard[0] is not plan:
            by: dict[int, list[ObjectEntry]] = {}
            for e in self.entries(plan):
                by.setdefault(e.shard, []).append(e)
            self._by_shard = (plan, by)  # holds the plan: an identity check stays valid
        return self._by_shard[1].get(index, [])

    # --- manifest ---------------------------------------------------------------------------
    def read_manifest(self) -> Manifest | None:
        """The manifest (None when there is none yet). Raises :class:`ManifestDamaged` naming the
        file and the repair command when it is not a manifest's JSON (a truncated copy, a disk
        that filled up under another tool)."""
        try:
            return Manifest.read(self.manifest_path)
        except json.JSONDecodeError as e:
            raise ManifestDamaged(
                f"{self.manifest_path} is damaged: not valid JSON ({e}; the file has "
                f"{self.manifest_path.stat().st_size} bytes). Rebuild it from the shards with: "
                f"orgdata repair {self.root}") from None
        except (ValueError, TypeError, KeyError, AttributeError) as e:  # UnicodeDecodeError too
            raise ManifestDamaged(f"{self.manifest_path} is damaged: not a manifest ({type(e).__name__}: "
                                  f"{e}). Rebuild it from the shards with: orgdata repair {self.root}") from None

    def write_manifest(self, m: Manifest) -> None:
        """Replace ``manifest.json`` with ``m`` (atomically; callers hold :meth:`lock`)."""
        m.write(self.manifest_path, self.tmp_dir)

    @property
    def left_out_path(self) -> Path:
        return self.root / LEFT_OUT_FILE

    def _new_manifest(self, plan: Plan) -> Manifest:
        """An empty manifest for ``plan``; the files left out are counted from
        :data:`~orgdata.dataset.records.LEFT_OUT_FILE` (listed there, not here)."""
        count = len(read_left_out(self.root)) if self.left_out_path.is_file() else 0
        return Manifest.new(plan, __version__, FORMAT_VERSION, left_out_count=count)

    # --- staging ------------------------------------------------------------------------------
    def staged_rows_path(self, object_id: str) -> Path:
        return self.staging_dir / f"{object_key(object_id)}.parquet"

    def staged_fail_path(self, object_id: str) -> Path:
        return self.staging_dir / f"{object_key(object_id)}.fail.json"

    def run_marker_path(self, object_id: str) -> Path:
        return self.staging_dir / f"{object_key(object_id)}.run.json"

    def retry_marker_path(self, object_id: str) -> Path:
        return self.staging_dir / f"{object_key(object_id)}.retry"

    def log_path(self, object_id: str) -> Path:
        return self.logs_dir / f"{object_key(object_id)}.log"

    def stage_rows(self, object_id: str, records: list[dict]) -> None:
        table = pa.Table.from_pylist(records, schema=SCHEMA)  # (render workers: see answer_pandas_probe)
        with atomic_path(self.staged_rows_path(object_id), self.tmp_dir) as tmp:
            pq.write_table(table, tmp, compression="zstd")

    def stage_timeout(self, object_id: str, source: str, info: dict, note: str) -> str:
        """Stage the ``timeout`` failure of an object whose run marker says ``info``; ``note``
        ends the line appended to its log (who noticed, and what happens now). Returns the reason."""
        reason = f"timed out after {info.get('timeout_s')} s"
        log = self.log_path(object_id)
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a") as f:
            f.write(f"\n--- orgdata: the object ran past job.timeout_s = {info.get('timeout_s')} s on "
                    f"{info.get('host')}{note} ---\n")
        self.stage_failure(object_id, source, reason, str(log.relative_to(self.root)), "timeout",
                           info.get("execution"))
        return reason

    def stage_failure(self, object_id: str, source: str, reason: str, log: str | None,
                      failure_class: str, execution: dict | None = None) -> None:
        """Stage one object's failure: ``failure_class`` is one of
        :data:`orgdata.errors.FAILURE_CLASSES`; ``execution`` what ran it (device, versions)."""
        if failure_class not in FAILURE_CLASSES:
            raise ValueError(f"failure class {failure_class!r} is not one of {FAILURE_CLASSES}")
        atomic_write_json(self.staged_fail_path(object_id),
                          Failure(object_id, source, reason, FailureClass(failure_class), log,
                                  execution).to_json(), self.tmp_dir)

    def drop_partial_writes(self, dead) -> int:
        """Remove the temporary files :func:`atomic_path` left under ``.tmp/`` for writers whose
        pid ``dead(pid)`` says are gone (killed mid-write); returns how many."""
        n = 0
        for part in self.tmp_dir.glob(".*.part"):
            bits = part.name.rsplit(".", 3)  # .<name>.<pid>.<ns>.part
            if len(bits) == 4 and bits[1].isdigit() and dead(int(bits[1])):
                part.unlink(missing_ok=True)
                n += 1
        return n

    def is_staged(self, object_id: str) -> bool:
        return self.staged_rows_path(object_id).exists() or self.staged_fail_path(object_id).exists()

    # --- shards -------------------------------------------------------------------------------
    @staticmethod
    def shard_name(index: int) -> str:
        return f"shard-{index:05d}.parquet"

    def committed_shards(self, manifest: Manifest | None = None) -> set[int]:
        m = self.read_manifest() if manifest is None else manifest
        return set() if m is None else m.committed_shards()

    @staticmethod
    def retrying(manifest: Manifest | None) -> set[str]:
        """Objects reopened by ``--retry-failed`` whose new attempt is not committed yet."""
        return set() if manifest is None else set(manifest.retrying)

    def reopen_failures(self, plan: Plan, shards: set[int], classes: set[str]) -> list[str]:
        """Move the failures of ``classes`` in ``shards`` to ``retrying`` so they are rendered
        again; their shard is rewritten (whole, atomically) once the new attempts are staged.
        Returns the reopened object ids. Survives a kill: ``retrying`` is in the manifest."""
        shard_of = {e.object_id: e.shard for e in self.entries(plan)}
        with self.lock():
            m = self.read_manifest() or self._new_manifest(plan)
            keep, opened = [], []
            for f in m.failures:
                if f.cls in classes and shard_of.get(f.object_id) in shards:
                    m.retrying[f.object_id] = f
                    opened.append(f.object_id)
                else:
                    keep.append(f)
            if opened:
                m.failures = keep
                m.complete = False
                for oid in opened:
                    for p in (self.staged_rows_path(oid), self.staged_fail_path(oid),
                              self.run_marker_path(oid)):
                        p.unlink(missing_ok=True)
                    atomic_write_bytes(self.retry_marker_path(oid), b"", self.tmp_dir)
                self.write_manifest(m)
            return opened

    def _read_staged(self, object_id: str):
        return self._read_rows(self.staged_rows_path(object_id)).sort_by("view")

    @staticmethod
    def _read_rows(path: Path) -> pa.Table:
        """The rows of a staged or committed file in this version's :data:`SCHEMA` (rows an older
        orgdata wrote are converted: :func:`~orgdata.dataset.format.conform`), so a shard
        rewritten from old and new rows has one schema."""
        # ParquetFile, not read_table: read_table goes through pyarrow.dataset, whose import
        # imports pandas (~0.3 CPU-s in every process that commits a shard).
        with pq.ParquetFile(path) as f:
            return conform(f.read(), SCHEMA, str(path))

    def finalize_shard(self, plan: Plan, index: int, row_group_rows: int) -> bool:
        """Assemble shard ``index`` from staging if all its objects are staged. Returns True
        if the shard is committed after the call, False if there was nothing to commit yet (or
        nothing staged: a committed shard called again answers False). Safe to call from several
        processes.

        A committed shard with objects reopened by ``--retry-failed`` is rewritten whole (under
        ``.tmp/``, then renamed over the old file) once those objects are staged again."""
        members = self.shard_members(plan, index)
        # Cheap check first (no lock, no manifest read): called after every object.
        staged = [self.is_staged(e.object_id) for e in members]
        if not all(staged):
            marked = [st for e, st in zip(members, staged) if self.retry_marker_path(e.object_id).exists()]
            if not marked or not all(marked):
                return False
        with self.lock():
            manifest = self.read_manifest() or self._new_manifest(plan)
            retrying = manifest.retrying
            committed = index in manifest.committed_shards()
            reopened = [e for e in members if e.object_id in retrying]
            if committed and not reopened:
                return True
            waiting = reopened if committed else members
            if not all(self.is_staged(e.object_id) for e in waiting):
                return False
            old = manifest.shard(index)
            tables: dict[str, pa.Table] = {}
            if old is not None:  # rows already committed stay as they are
                t_old = self.read_committed(old)
                oids = t_old.column("object_id").to_pylist()
                for oid in manifest.shard_object_ids(plan, index):
                    idx = [i for i, o in enumerate(oids) if o == oid]
                    tables[oid] = t_old.take(pa.array(idx, pa.int64()))
            failures = []
            for e in waiting:
                if self.staged_rows_path(e.object_id).exists():
                    tables[e.object_id] = self._read_staged(e.object_id)
                else:
                    f = Failure.from_json(json.loads(self.staged_fail_path(e.object_id).read_text()))
                    f.execution = manifest.execution_index(f.execution)
                    prev = retrying.get(e.object_id)
                    f.attempts = (prev.attempts or 1) + 1 if prev else 1
                    failures.append(f)
            done = [e.object_id for e in members if e.object_id in tables]
            for e in waiting:
                retrying.pop(e.object_id, None)
            if done:
                table = pa.concat_tables([tables[o] for o in done])
                name = self.shard_name(index)
                final = self.shards_dir / name
                write_shard(table, final, self.tmp_dir, row_group_rows)
                manifest.put_shard(ShardRecord(
                    index=index, file=f"shards/{name}", rows=table.num_rows, bytes=final.stat().st_size,
                    sha256=sha256_file(final), object_count=len(done),
                    executions=self.execution_indices(manifest, table)))
            else:
                manifest.mark_empty(index)
            manifest.add_failures(failures)
            manifest.complete = len(manifest.committed_shards()) == plan.num_shards and not retrying
            manifest.stamp("updated")
            self.write_manifest(manifest)
            for e in waiting:
                for p in (self.staged_rows_path(e.object_id), self.staged_fail_path(e.object_id),
                          self.run_marker_path(e.object_id), self.retry_marker_path(e.object_id)):
                    p.unlink(missing_ok=True)
            return True

    @staticmethod
    def execution_indices(manifest: Manifest, table: pa.Table) -> list[int]:
        """The indices (into ``manifest``'s table, appended when new) of the distinct execution
        records of a shard's rows: its render device and Blender and orgdata versions."""
        keys = [k for k in EXECUTION_KEYS if k in table.column_names]
        # distinct in order of first appearance, in Python: Table.group_by imports pyarrow's
        # Acero and dataset modules, and pandas with them (~0.3 CPU-s per committing process)
        rows = dict.fromkeys(zip(*(table.column(k).to_pylist() for k in keys))) if keys else {}
        seen = [dict(zip(keys, r)) for r in rows]
        return sorted({manifest.execution_index({k: r.get(k) or "" for k in EXECUTION_KEYS}) for r in seen})

    def shard_files(self) -> list[Path]:
        """The ``shard-*.parquet`` files under ``shards/`` (committed or left by a lost manifest)."""
        return sorted(self.shards_dir.glob("shard-*.parquet")) if self.shards_dir.is_dir() else []

    def ensure_manifest(self, plan: Plan, left_out=None) -> Manifest:
        """The manifest, created empty for a new dataset. A missing manifest next to shard files
        is a lost one (they would be rendered again): :class:`ManifestDamaged`. ``left_out``
        (:class:`orgdata.meshes.LeftOut` values): written to ``left_out.json`` with the new
        manifest (once; a resume keeps the list the dataset was made with)."""
        with self.lock():
            m = self.read_manifest()
            if m is None and self.shard_files():
                raise ManifestDamaged(
                    f"{self.manifest_path} is missing but {self.shards_dir} holds "
                    f"{len(self.shard_files())} shard files. Rebuild it from the shards with: "
                    f"orgdata repair {self.root}")
            if m is None:
                if left_out is not None:
                    write_left_out(self.root, LeftOutList.of(left_out), self.tmp_dir)
                m = self._new_manifest(plan)
                self.write_manifest(m)
            return m

    # --- completeness -------------------------------------------------------------------------
    # Where committed shard files live: under ``shards/`` here; a store staged for object
    # storage (orgdata.dataset.staged) answers these from the bucket.
    def committed_size(self, sh: ShardRecord) -> int | None:
        """Bytes of the committed shard ``sh`` (a manifest entry), None when its file is missing."""
        path = self.root / sh.file
        return path.stat().st_size if path.is_file() else None

    def committed_sha256(self, sh: ShardRecord) -> str:
        return sha256_file(self.root / sh.file)

    def read_committed(self, sh: ShardRecord) -> pa.Table:
        return self._read_rows(self.root / sh.file)

    def set_aside(self, sh: ShardRecord) -> None:
        """Move a committed shard file found damaged to ``damaged/`` (before it is rendered again)."""
        path = self.root / sh.file
        if path.exists():
            (self.root / "damaged").mkdir(exist_ok=True)
            os.replace(path, self.root / "damaged" / f"{path.name}.{int(time.time())}")

    def check_committed(self, plan: Plan, shards: set[int], verify: bool = False) -> list[str]:
        """Check that each committed shard of ``shards`` exists with its recorded size (and its
        recorded sha256 when ``verify``). A shard that does not is taken out of the manifest so
        its objects are rendered again (identical rows): its file, if any, moves to ``damaged/``,
        its recorded failures are staged again (they stay failures, not re-rendered) and its
        objects leave ``objects_done``. Returns one line per shard found missing or damaged."""
        manifest = self.read_manifest()
        bad: dict[int, str] = {}
        for sh in manifest.shards if manifest is not None else []:
            if sh.index not in shards:
                continue
            size = self.committed_size(sh)
            if size is None:
                bad[sh.index] = f"shard {sh.index} ({sh.file}) is missing"
                continue
            if sh.bytes is not None and size != sh.bytes:
                bad[sh.index] = f"shard {sh.index} ({sh.file}) has {size} bytes, {sh.bytes} were committed"
            elif verify and sh.sha256 and self.committed_sha256(sh) != sh.sha256:
                bad[sh.index] = f"shard {sh.index} ({sh.file}) does not match its recorded sha256"
        if not bad:
            return []
        with self.lock():
            m = self.read_manifest()
            drop = [sh for sh in m.shards if sh.index in bad]
            gone = {o for sh in drop for o in m.shard_object_ids(plan, sh.index)}
            failed = {f.object_id: f for f in m.failures}
            for sh in drop:
                self.set_aside(sh)
                for e in self.shard_members(plan, sh.index):
                    f = failed.get(e.object_id)
                    if f is not None and not self.is_staged(e.object_id):
                        ex = f.execution
                        ex = m.executions[ex] if isinstance(ex, int) and ex < len(m.executions) else ex
                        self.stage_failure(f.object_id, f.source or e.source, f.reason, f.log, f.cls, ex)
            m.shards = [sh for sh in m.shards if sh.index not in bad]
            if m.warnings is not None:
                m.warnings = [w for w in m.warnings if w.get("object_id") not in gone]
            m.complete = False
            self.write_manifest(m)
        return [bad[i] for i in sorted(bad)]

    # --- one writer per slice -----------------------------------------------------------------
    @property
    def locks_dir(self) -> Path:
        return self.root / "locks"

    def run_lock(self, plan: Plan, slice_index: int | None = None, num_slices: int | None = None,
                 break_lock: bool = False) -> "RunLock":
        """Take the lock of this run's shards (its slice, or all of them); see :class:`RunLock`.
        Raises :class:`DatasetLocked` naming the holder when a live run holds any of them."""
        return RunLock(self, plan, slice_index, num_slices, break_lock)


def _slurm_job() -> str:
    """This process's Slurm job (array task) identity, '' outside Slurm. A requeued job keeps
    it, and Slurm runs one incarnation at a time: a lock left by the same job is its own."""
    job = os.environ.get("SLURM_JOB_ID", "")
    if os.environ.get("SLURM_ARRAY_JOB_ID") and os.environ.get("SLURM_ARRAY_TASK_ID"):
        job = f"{os.environ['SLURM_ARRAY_JOB_ID']}_{os.environ['SLURM_ARRAY_TASK_ID']}"
    return job


def _process_start(pid: int) -> float | None:
    try:
        import psutil

        return psutil.Process(pid).create_time()
    except Exception:  # noqa: BLE001 - gone, or psutil cannot see it
        return None


class RunLock:
    """One writer per slice: ``locks/<slice>.json`` names the run that renders a set of shards
    (host, pid, process start, start time, heartbeat, command, Slurm job).

    Taking it (under the store's ``fcntl`` lock) looks at every other lock file whose shards
    overlap this run's (an unsliced run overlaps every slice; slices of different ``N`` may
    overlap too):

    - a holder on this host whose process is gone (or whose pid now belongs to a younger
      process) is dead: its lock is taken over;
    - a holder with this process's Slurm job id is a previous incarnation of a requeued job
      (Slurm never runs two): taken over;
    - a holder on another host is alive while its heartbeat (rewritten every
      :data:`LOCK_HEARTBEAT_S` s) is fresh; with ``break_lock`` a lock whose heartbeat is older
      than :data:`LOCK_STALE_S` s is broken;
    - anything else refuses with :class:`DatasetLocked` naming the holder.

    Use as a context manager; :meth:`release` removes the file (a killed run leaves it behind,
    which the next run on the same host takes over)."""

    def __init__(self, store: DatasetStore, plan: Plan, slice_index, num_slices, break_lock: bool):
        self.store = store
        self.store_name = str(store.root)  # how messages name the dataset
        self.name = "all" if num_slices is None else f"slice-{slice_index}-of-{num_slices}"
        self.path = store.locks_dir / f"{self.name}.json"
        self.shards = set(slice_shards(plan.num_shards, slice_index, num_slices))
        now = time.time()
        self.record = {"host": socket.gethostname(), "pid": os.getpid(),
                       "process_start": _process_start(os.getpid()),
                       "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(now)),
                       "heartbeat": now, "slice": None if num_slices is None else [slice_index, num_slices],
                       "command": " ".join(["orgdata", *sys.argv[1:]]) if sys.argv else "",
                       "slurm_job": _slurm_job()}
        self.notes: list[str] = []  # locks taken over or broken, for the user
        self._stop = threading.Event()
        self._thread = None
        self._acquire(plan, break_lock)

    def _holder_text(self, h: dict) -> str:
        sl = h.get("slice")
        what = f"slice {sl[0]} of {sl[1]}" if sl else "all shards"
        return (f"pid {h.get('pid')} on {h.get('host')}, started {h.get('started')} ({what}"
                + (f", Slurm job {h['slurm_job']}" if h.get("slurm_job") else "") + ")")

    def judge(self, h: dict, where: str, plan: Plan, break_lock: bool) -> str | None:
        """What to do about the lock record ``h`` (found at ``where``) of another run: None when
        its shards do not overlap this run's, a note when it may be taken over or broken (see the
        class docstring); raises :class:`DatasetLocked` naming its holder otherwise."""
        sl = h.get("slice")
        theirs = set(slice_shards(plan.num_shards, sl[0] if sl else None, sl[1] if sl else None))
        if not theirs & self.shards:
            return None
        who = self._holder_text(h)
        if h.get("host") == socket.gethostname():
            pid = int(h.get("pid", 0))
            start = _process_start(pid) if pid else None
            same = (pid_alive(pid) and pid != os.getpid()
                    and (h.get("process_start") is None or start is None
                         or abs(start - float(h["process_start"])) < 1.0))
            if not same:
                return f"took over the lock of a run that is gone ({who})"
        elif h.get("slurm_job") and h.get("slurm_job") == self.record["slurm_job"]:
            return f"took over the lock of an earlier run of this Slurm job ({who})"
        else:
            age = time.time() - float(h.get("heartbeat", 0))
            if break_lock and age > LOCK_STALE_S:
                return f"broke the lock of {who}: no heartbeat for {age:.0f} s"
            raise DatasetLocked(
                f"{self.store_name} is being rendered by another run: {who}; last heartbeat "
                f"{age:.0f} s ago (lock file {where}). Wait for it to finish, or render another "
                f"slice. If that run is gone (its node died), $break_lock breaks a lock "
                f"whose heartbeat is older than {LOCK_STALE_S:.0f} s"
                + ("." if age > LOCK_STALE_S or not break_lock else
                   f"; this one beat {age:.0f} s ago, so it is treated as alive."))
        raise DatasetLocked(
            f"{self.store_name} is being rendered by another run: {who} (lock file {where}). Wait "
            "for it to finish, or render another slice; two runs of the same shards would "
            "render every object twice.")

    def _acquire(self, plan: Plan, break_lock: bool) -> None:
        store = self.store
        store.locks_dir.mkdir(parents=True, exist_ok=True)
        with store.lock():
            for p in sorted(store.locks_dir.glob("*.json")):
                try:
                    h = json.loads(p.read_text())
                    note = self.judge(h, str(p), plan, break_lock)
                except (OSError, ValueError, TypeError, IndexError):
                    p.unlink(missing_ok=True)  # an unreadable lock protects nothing
                    continue
                if note is not None:
                    self.notes.append(note)
                    p.unlink(missing_ok=True)
            atomic_write_json(self.path, self.record, store.tmp_dir)

        self._thread = threading.Thread(target=self._beat, name="orgdata-lock-heartbeat", daemon=True)
        self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(LOCK_HEARTBEAT_S):
            self.beat()

    def beat(self) -> None:
        """Rewrite the lock file with a fresh heartbeat."""
        try:
            atomic_write_json(self.path, {**self.record, "heartbeat": time.time()}, self.store.tmp_dir)
        except OSError:  # a full disk: the run stops on its own writes, not here
            pass

    def release(self) -> None:
        """Stop the heartbeat and remove the lock file if it is still this run's."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        try:
            h = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return
        if h.get("pid") == self.record["pid"] and h.get("host") == self.record["host"]:
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
