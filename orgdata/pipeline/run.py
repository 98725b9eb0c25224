"""The render driver: plan → schedule objects on workers → commit shards → manifest.

All progress lives on disk (see :mod:`orgdata.dataset.store`), so the driver can be killed at
any moment and rerun; a result an engine never returns (a lost worker) costs only a redo.
"""
from __future__ import annotations

import dataclasses
import json
import os
import socket
import time
import warnings
from concurrent.futures import CancelledError, as_completed
from dataclasses import dataclass, field
from typing import Callable
import contextlib
from concurrent.futures.process import BrokenProcessPool

from ..bulk import gc_paused
from ..pools import last_reusable_executor, reusable_executor
from ..dataset.records import LEFT_OUT_FILE, Failure, FailureClass, Plan, PlanObject, failures_by_class
from ..dataset.staged import RemoteUnavailable, StagedStore, open_store
from ..dataset.store import DatasetLocked, DatasetStore, slice_shards
from ..errors import FAILURE_CLASSES, SetupError, in_words
from ..meshes import Asset, discover, left_out_lines
from ..signals import catch as catch_signals
from ..spec import RenderSpec
from ..sandbox.policy import arrange, withdraw
from ..tempdirs import pid_alive, sweep_stale
from .environment import (EnvironmentProblem, describe, environment_errno, free_bytes, human_bytes,
                          probe_writable, temp_folder)
from .interrupt import RunInterrupted, StopRequest, end_run_processes
from .renderer import check_device
from .worker import ObjectResult, ObjectTask, ProbeResult, init_loky_worker, probe_renderer, render_object
from ..dataset.format import warning_counts
from ..fileio import atomic_write_json

__all__ = ["make_plan", "render_dataset", "render", "RenderRequest", "RenderSummary", "BACKENDS",
           "DEFAULT_RENDERER", "slice_shards"]

BACKENDS = ("loky", "dask", "ray")
#: The renderer of a run that names none (``orgdata render`` without ``--renderer``).
DEFAULT_RENDERER = "blender"
#: Bytes per pixel of a stored view (PNG + EXR), to size shards before anything is rendered.
_EST_BYTES_PER_PIXEL = 3.0
#: A worker crash is retried in isolation; an object that crashes its worker this often is quarantined.
MAX_CRASHES = 2
#: Thread-pool sizes set to 1 in loky render workers (unless set in the driver's environment).
_THREAD_CAPS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: Scratch-folder prefixes of the renderers' worker processes (swept at the start of a run).
_TMP_PREFIXES = ("orgdata_blender_", "orgdata_embree_", "orgdata_run_")


@gc_paused()  # one PlanObject per object (orgdata.bulk)
def make_plan(assets: list[Asset], spec: RenderSpec, seed: int, renderer: str = DEFAULT_RENDERER) -> Plan:
    """Deterministic plan: objects sorted by id, consecutive runs of them per shard, the shard
    size derived from the spec only (so every machine computes the same plan)."""
    assets = sorted(assets, key=lambda a: a.object_id)
    view_bytes = spec.image.width * spec.image.height * _EST_BYTES_PER_PIXEL
    per_shard = max(1, int(spec.job.shard_max_bytes // (view_bytes * spec.job.views)))
    objects = [PlanObject(a.object_id, a.source, i // per_shard, a.up_axis) for i, a in enumerate(assets)]
    num_shards = (len(assets) + per_shard - 1) // per_shard
    return Plan(spec=spec.to_dict(), spec_hash=spec.hash, seed=int(seed), views=spec.job.views,
                renderer=renderer, objects_per_shard=per_shard, num_shards=num_shards, objects=objects)


@dataclass
class RenderSummary:
    out: str
    planned: int = 0
    skipped: int = 0
    done: int = 0
    failed: int = 0
    retried: int = 0
    views: int = 0
    wall_s: float = 0.0
    worker_s: float = 0.0
    render_s: float = 0.0
    #: This slice's objects are all accounted for (done or failed) and its shards committed.
    complete: bool = False
    device_note: str = ""
    #: this slice's failure records as the manifest holds them (:class:`~orgdata.dataset.records.Failure`'s JSON)
    failures: list = field(default_factory=list)
    results: list = field(default_factory=list)
    #: Files under the inputs that are not objects (:class:`orgdata.meshes.LeftOut`).
    left_out: list = field(default_factory=list)

    @property
    def images_per_min(self) -> float:
        return 60.0 * self.views / self.wall_s if self.wall_s > 0 else 0.0

    def failure_records(self) -> list[Failure]:
        """:attr:`failures` (the manifest's records of this slice) as typed records."""
        return [Failure.from_json(f) for f in self.failures]

    def failures_by_class(self) -> dict[str, int]:
        return failures_by_class(self.failures)

    def warnings_by_kind(self) -> dict[str, int]:
        """``{kind: objects}`` over the objects rendered now (orgdata.errors.WARNING_KINDS)."""
        return warning_counts(r.warnings for r in self.results if r.status == "done")

    @property
    def exit_code(self) -> int:
        """0: every planned object of this run is done or failed as ``input``; 1: some failed
        otherwise (timeout, crash, internal) or the run is incomplete. (2, usage and setup
        errors, never reaches a summary.)"""
        if not self.complete:
            return 1
        return 0 if all(f.failure_class is FailureClass.INPUT for f in self.failure_records()) else 1

    def table(self, name_of=None) -> str:
        """The summary as text; ``name_of`` says the parameters it names (their Python names by
        default, :func:`orgdata.errors.in_words`)."""
        by = self.failures_by_class()
        rows = [("objects planned", self.planned), ("already done (skipped)", self.skipped),
                ("rendered now", self.done), ("failed (all, this slice)", len(self.failures)),
                ("  by class", ", ".join(f"{k} {v}" for k, v in by.items())),
                ("views written", self.views),
                ("objects with warnings", ", ".join(f"{k} {v}" for k, v in self.warnings_by_kind().items())
                 or "none"),
                ("wall time", f"{self.wall_s:.1f} s"), ("images / minute", f"{self.images_per_min:.1f}"),
                ("share of worker time in render calls",
                 f"{100 * self.render_s / self.worker_s:.0f} %" if self.worker_s else "-"),
                ("complete", "yes" if self.complete else "no")]
        if self.retried:
            rows.insert(3, ("retried ($retry_failed)", self.retried))
        if self.device_note:
            rows.append(("renderer", self.device_note))
        rows = [(in_words(k, name_of), in_words(str(v), name_of)) for k, v in rows]
        w = max(len(r[0]) for r in rows)
        lines = [f"  {k:<{w}}  {v}" for k, v in rows]
        for f in self.failure_records()[:20]:
            lines.append(f"  FAILED [{f.cls}] {f.object_id}: {f.reason}  (log: {f.log})")
        if len(self.failures) > 20:
            lines.append(f"  ... {len(self.failures) - 20} more failures in manifest.json")
        if self.left_out:
            lines.append(f"  left out (not objects): {len(self.left_out)} files, listed in {LEFT_OUT_FILE}")
            lines += [f"    {line}" for line in left_out_lines(self.left_out)]
        return "\n".join(lines)


def _loky_executor(workers: int):
    # loky itself, not joblib's copy: importing joblib costs each worker and each resource
    # tracker ~0.15 CPU-s more, and this pool never needs joblib's memory-mapped arguments
    # Forward ORGDATA_* settings (a changed env makes loky start fresh workers).
    env = {k: v for k, v in os.environ.items() if k.startswith("ORGDATA_")}
    # One BLAS/OpenMP thread per worker unless the user says otherwise: Cycles already uses every
    # core, and numpy's threads in the label side thread fought it (loky rendered 2x slower than
    # Dask, whose nanny sets the same; docs/benchmarks.md#cluster).
    for k in _THREAD_CAPS:
        env[k] = os.environ.get(k, "1")
    # pyarrow 25's default pool (mimalloc) reserves arenas that RLIMIT_DATA counts, so a worker
    # under job.worker_max_rss_mb refused small objects after a large one (tests/test_memcap.py);
    # the system allocator keeps the cap about the object. A user's own choice stays.
    env["ARROW_DEFAULT_MEMORY_POOL"] = os.environ.get("ARROW_DEFAULT_MEMORY_POOL", "system")
    # loky says "A worker stopped (3.7: was restarted) ... memory leak" whenever a process retires
    # with tasks queued: that is our own recycling (worker_max_objects / worker_max_rss_mb) or its
    # idle timeout, never a lost task (a real death raises TerminatedWorkerError), so it would only
    # alarm users.
    warnings.filterwarnings("ignore", message="A worker (stopped|was restarted) while some jobs were given",
                            category=UserWarning)
    # Workers ignore stop signals (Ctrl-C reaches the whole process group, Slurm signals every
    # process of the step): the driver stops them itself once it has decided (pipeline/interrupt).
    return reusable_executor(workers, timeout=120, env=env, initializer=init_loky_worker)


def _execute_loky(tasks, workers, on_result) -> bool:
    """Run tasks on loky's reusable pool; returns True if a worker died (pool broken). Stops
    submitting at the first ``setup_error`` result (``on_result`` returns False)."""
    from loky.process_executor import TerminatedWorkerError  # lazy: loky

    ex = _loky_executor(workers)
    futs, broken = [], False
    try:
        for t in tasks:
            futs.append(ex.submit(render_object, t))
    except (TerminatedWorkerError, BrokenProcessPool):
        # a worker died while tasks were being submitted (the pool refuses more): the tasks not
        # submitted never started and wait for the next round's fresh pool (found by bench_soak)
        broken = True
    for fut in as_completed(futs):
        try:
            r = fut.result()
        except (TerminatedWorkerError, BrokenProcessPool):
            broken = True
            continue
        except CancelledError:
            continue
        except OSError as e:  # the task's own bookkeeping could not be written (a full disk)
            if environment_errno(e) is None:
                raise
            r = ObjectResult(getattr(e, "object_id", ""), "setup_error", reason=describe(e, tasks[0].root))
        if on_result(r) is False:
            for f in futs:
                f.cancel()
    return broken


def _execute_on_engine(tasks, workers, on_result, backend: str, address: str | None) -> bool:
    """Dask / Ray; bpy only ever runs in their workers."""
    from .backends import execute_on_engine  # lazy: the backends load the engines; make_plan needs none

    return execute_on_engine(tasks, workers, on_result, backend, address)


def _probe(renderer: str, spec_dict: dict, workers: int, backend: str, address: str | None) -> ProbeResult:
    """Start a renderer in a worker of ``backend`` and check the spec on it (once per run)."""
    if backend == "loky":
        from loky.process_executor import TerminatedWorkerError  # lazy: loky

        for attempt in range(2):  # a pool broken by a worker killed since the last run: a fresh one
            try:
                return _loky_executor(workers).submit(probe_renderer, renderer, spec_dict).result()
            except (TerminatedWorkerError, BrokenProcessPool) as e:
                err = e
        return ProbeResult(False, message=f"the worker process died while starting the {renderer} "
                                          f"renderer ({err})")
    from .backends import probe  # lazy: the backends load the engines; make_plan needs none

    return probe(renderer, spec_dict, workers, backend, address)


@dataclass(frozen=True)
class RenderRequest:
    """Everything one render run is asked to do; built once (by ``orgdata render``, or by
    :func:`render_dataset` from its keywords) and read by every step of the run.

    ``out`` is a folder or an ``s3://bucket/prefix``; the latter is rendered through the local
    staging folder ``stage`` (default: :func:`orgdata.dataset.staged.default_stage_dir`).
    ``device`` overrides the spec's ``render.device`` (an execution setting: it never changes
    the dataset's identity). ``retry_failed``: failure classes to attempt again (see
    :class:`orgdata.dataset.records.FailureClass`). ``echo`` receives one-line notes (the
    device, a lock taken over, shards found damaged, too little free space; None: Python
    warnings); a note names parameters as ``$name`` (:func:`orgdata.errors.in_words` says it). ``assets``/``left_out``: the objects and the files discovery left out (found
    under ``inputs`` when ``assets`` is None), the latter listed in the summary and in
    ``left_out.json``. ``verify``: also check the sha256 of every committed shard of this
    slice (its size is always checked). ``break_lock``: break another host's lock whose
    heartbeat is older than :data:`~orgdata.dataset.store.LOCK_STALE_S`."""

    inputs: tuple = ()
    out: str = ""
    spec: RenderSpec | None = None
    seed: int = 0
    workers: int = 1
    limit: int | None = None
    device: str | None = None
    renderer: str = DEFAULT_RENDERER
    backend: str = "loky"
    address: str | None = None
    slice_index: int | None = None
    num_slices: int | None = None
    progress: bool = True
    assets: tuple | None = None
    retry_failed: tuple[str, ...] | None = None
    echo: Callable[[str], None] | None = None
    left_out: tuple | None = None
    verify: bool = False
    break_lock: bool = False
    stage: str | None = None

    def run_spec(self) -> RenderSpec:
        """The spec with this run's ``device`` applied."""
        return self.spec if self.device is None else self.spec.with_overrides(device=self.device)

    def check(self) -> None:
        """``ValueError`` naming the first bad argument (before anything is written)."""
        if self.spec is None:
            raise ValueError("a render request needs a spec")
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown backend {self.backend!r} (choose from {', '.join(BACKENDS)})")
        check_device(self.renderer, self.run_spec().render.device)
        if self.workers < 1:
            raise ValueError(f"workers must be ≥ 1, got {self.workers}")
        if self.limit is not None and self.limit < 1:
            raise ValueError(f"limit must be ≥ 1, got {self.limit}")
        unknown = set(self.retry_failed or ()) - set(FAILURE_CLASSES)
        if unknown:
            raise ValueError(f"unknown failure classes {sorted(unknown)} (choose from {', '.join(FAILURE_CLASSES)})")


def render_dataset(inputs, out, spec: RenderSpec, **options) -> RenderSummary:
    """Render every object under ``inputs`` into dataset ``out``; resumes what is there.
    ``options`` are the other fields of :class:`RenderRequest` (``seed``, ``workers``,
    ``renderer``, ...), at its defaults when not given; see :func:`render`."""
    inputs = (inputs,) if isinstance(inputs, (str, os.PathLike)) else tuple(inputs)
    return render(RenderRequest(inputs=inputs, out=out, spec=spec, **options))


def render(req: RenderRequest) -> RenderSummary:
    """Run the render ``req`` asks for; resumes what is in ``req.out``.

    Raises :class:`~orgdata.errors.SetupError` (nothing recorded against any object) when the
    renderer cannot start or refuses the spec, or the output or temp folder cannot be written
    (:class:`~orgdata.pipeline.environment.EnvironmentProblem`), or object storage fails
    (:class:`~orgdata.dataset.staged.RemoteUnavailable`);
    :class:`~orgdata.dataset.store.PlanMismatch` when ``out`` holds another dataset;
    :class:`~orgdata.dataset.store.DatasetLocked` when another run renders these shards;
    :class:`~orgdata.dataset.store.ManifestDamaged`; ``ValueError`` for bad arguments; and
    :class:`~orgdata.pipeline.interrupt.RunInterrupted` after a stop signal (SIGTERM, SIGINT,
    SIGHUP), once every worker is ended and what was complete is committed."""
    stop = StopRequest()
    with catch_signals(stop):
        return _render(req, stop)


def _render(req: RenderRequest, stop: StopRequest) -> RenderSummary:
    t_start = time.perf_counter()
    say = req.echo if req.echo is not None else (lambda m: warnings.warn(in_words(m), stacklevel=3))
    req.check()
    spec = req.run_spec()
    assets, left_out = req.assets, req.left_out
    if assets is None:
        found = discover(req.inputs, renderer=req.renderer, read_headers=False)
        assets, left_out = found.assets, found.left_out
    assets = list(assets)
    if req.limit is not None:
        assets = assets[:req.limit]
    store = open_store(req.out, req.stage)
    try:
        plan = store.write_or_check_plan(make_plan(assets, spec, req.seed, req.renderer))
        my_shards = set(slice_shards(plan.num_shards, req.slice_index, req.num_slices))
        lock = store.run_lock(plan, req.slice_index, req.num_slices, break_lock=req.break_lock)
    except OSError as e:
        _raise_if_environment(e, store)
        raise
    ctx = _RunState(store=store, plan=plan, my_shards=my_shards, backend=req.backend, spec=spec)
    try:
        for note in lock.notes:
            say(f"render: {note}")
        return _render_locked(ctx, req, assets, list(left_out or []), say, stop, t_start)
    except RunInterrupted as e:
        raise _abort(ctx, e.signum) from None
    except (RemoteUnavailable, DatasetLocked):
        # object storage went away, or another run broke the bucket's lock: end the workers,
        # keep what is staged
        _abort(ctx, None)
        raise
    except OSError as e:
        code = environment_errno(e)
        if code is None:
            raise
        _abort(ctx, None)
        raise EnvironmentProblem(describe(e, store.root, code)) from None
    finally:
        if ctx.bar is not None:
            ctx.bar.close()
        withdraw()  # the workers have their policy; nothing started later inherits it
        lock.release()


@dataclass
class _RunState:
    """What the abort path needs to end a run cleanly (see :func:`_abort`)."""

    store: DatasetStore
    plan: Plan
    my_shards: set
    backend: str
    spec: RenderSpec
    bar: object = None
    started_pool: bool = False


def _raise_if_environment(e: OSError, store: DatasetStore) -> None:
    code = environment_errno(e)
    if code is not None:
        raise EnvironmentProblem(describe(e, store.root, code)) from None


def _abort(ctx: _RunState, signum: int | None) -> RunInterrupted | None:
    """End every process of the run, forget the objects they were rendering (they are redone by
    the next run, not counted as crashes), and commit the shards whose objects are all staged.
    Returns the :class:`RunInterrupted` to raise (with the counts) for a signal."""
    store, plan = ctx.store, ctx.plan
    if ctx.bar is not None:
        ctx.bar.close()
        ctx.bar = None
    killed = set(end_run_processes(ctx.backend)) if ctx.started_pool else set()

    with contextlib.suppress(OSError):
        for e in (x for s in sorted(ctx.my_shards) for x in store.shard_members(plan, s)):
            marker = store.run_marker_path(e.object_id)
            if not marker.exists():
                continue
            if store.is_staged(e.object_id):  # done: its worker ended before letting go of it
                marker.unlink(missing_ok=True)
                continue
            try:
                info = json.loads(marker.read_text())
            except (OSError, ValueError):
                info = {}
            if info.get("host", socket.gethostname()) != socket.gethostname():
                continue  # a remote engine's worker: it is not ours to end
            if int(info.get("crashes", 0)):
                atomic_write_json(marker, {**info, "pid": 0}, store.tmp_dir)  # keep the crash count
            else:
                marker.unlink(missing_ok=True)
        # the half-written files of the workers it killed
        store.drop_partial_writes(lambda pid: pid in killed or not pid_alive(pid))
    done = committed = 0
    with contextlib.suppress(OSError, RemoteUnavailable, DatasetLocked):  # (a staged store publishes here)
        for s in sorted(ctx.my_shards):
            store.finalize_shard(plan, s, ctx.spec.job.row_group_rows)
    with contextlib.suppress(OSError, ValueError, RuntimeError):
        m = store.read_manifest()
        if m is not None:
            mine = {e.object_id for s in ctx.my_shards for e in store.shard_members(plan, s)}
            done = sum(sh.object_count for sh in m.shards if sh.index in ctx.my_shards) + sum(
                f.object_id in mine for f in m.failures)
            committed = len(ctx.my_shards & m.committed_shards())
    if signum is None:
        return None
    planned = sum(len(store.shard_members(plan, s)) for s in ctx.my_shards)
    return RunInterrupted(signum, done=done, planned=planned, shards=committed)


def _render_locked(ctx: _RunState, req: RenderRequest, assets: list[Asset], left_out: list, say,
                   stop: StopRequest, t_start: float) -> RenderSummary:
    store, plan, my_shards, spec = ctx.store, ctx.plan, ctx.my_shards, ctx.spec
    workers, renderer, backend, address = req.workers, req.renderer, req.backend, req.address
    retry_classes = set(req.retry_failed or ())
    store.ensure_manifest(plan, left_out=left_out)
    entries = [e for e in store.entries(plan) if e.shard in my_shards]
    summary = RenderSummary(out=store.location, planned=len(entries), left_out=left_out)
    for prefix in _TMP_PREFIXES:  # scratch folders of workers that died on this host
        sweep_stale(prefix)
    # Completeness is checked, not remembered: a committed shard that is gone or damaged is
    # rendered again (identical rows); shards of other slices are only reported.
    for problem in store.check_committed(plan, my_shards, verify=req.verify):
        say(f"render: {problem}: its objects are rendered again")
    _report_other_slices(store, plan, my_shards, say)
    if retry_classes:
        summary.retried = len(store.reopen_failures(plan, my_shards, retry_classes))
    shard_of = {e.object_id: e.shard for e in entries}
    # Commit shards that were fully staged when a previous run died (a committed shard only
    # when it holds objects reopened by --retry-failed).
    manifest = store.read_manifest()
    committed, retrying = store.committed_shards(manifest), store.retrying(manifest)
    reopened = {shard_of[o] for o in retrying if o in shard_of}
    for s in sorted(s for s in my_shards if s not in committed or s in reopened):
        with stop.deferred():
            store.finalize_shard(plan, s, spec.job.row_group_rows)
    manifest = store.read_manifest()
    committed, retrying = store.committed_shards(manifest), store.retrying(manifest)

    def unfinished(e) -> bool:
        if store.is_staged(e.object_id):
            return False
        return e.shard not in committed or e.object_id in retrying

    todo = [e for e in entries if unfinished(e)]
    summary.skipped = len(entries) - len(todo)
    todo_ids = {e.object_id for e in todo}
    # This run's spec: the plan's identity with this run's execution settings.
    task_spec = spec.to_dict()
    if todo:
        _warn_free_space(store, spec, len(todo), say)

    if backend == "loky" and todo and last_reusable_executor() is None:
        # This process's first pool starts no more workers than there are objects to render (a
        # resume with a few objects left on a many-core machine); a pool already running is
        # reused as it is (resizing it between runs would restart workers and their renderers).
        workers = min(workers, len(todo))
    setup_error: list[str] = []
    if todo:  # the workers' containment (docs/render.md), decided before any worker starts
        arrange(spec.job.sandbox, backend, [e.source for e in todo], [store.root],
                [spec.lights.hdri_dir] if spec.lights.hdri_dir else [], say=say)
    if todo:
        ctx.started_pool = True
        probe_result = _probe(renderer, task_spec, workers, backend, address)
        if not probe_result.ok:
            full = probe_writable([store.tmp_dir, temp_folder()])
            if full is not None:  # Blender's own writes carry no errno: name the folder, not the symptom
                code, folder = full
                raise EnvironmentProblem(describe(OSError(code, os.strerror(code), folder), store.root, code))
            raise SetupError(probe_result.message)
        summary.device_note = probe_result.device_note
        if req.echo is not None:
            req.echo(f"render: {probe_result.device_note}")

    if req.progress and todo:
        from tqdm.auto import tqdm  # lazy: 0.1 s, for a shown progress bar only

        ctx.bar = tqdm(total=len(entries), initial=summary.skipped, unit="obj", desc="render",
                       dynamic_ncols=True)

    def on_result(r: ObjectResult):
        if r.status == "setup_error":  # not the object's fault: nothing recorded, the run stops
            setup_error.append(r.reason)
            return False
        with stop.deferred():  # a signal waits for this object's commit
            summary.results.append(r)
            summary.worker_s += r.seconds
            summary.render_s += r.render_s
            if r.status == "done":
                summary.done += 1
                summary.views += r.views
            else:
                summary.failed += 1
            store.finalize_shard(plan, shard_of[r.object_id], spec.job.row_group_rows)
            if ctx.bar is not None:
                ctx.bar.update(1)
                ctx.bar.set_postfix(views=summary.views, failed=summary.failed, refresh=False)
        return True

    asset_of = {a.object_id: a for a in assets}

    def task(e):
        a = asset_of.get(e.object_id)
        meta = dataclasses.asdict(a.meta) if a is not None else None
        return ObjectTask(str(store.root), e.object_id, e.source, task_spec, plan.seed, renderer,
                          up_axis=e.up_axis, meta=meta, problem=a.problem if a is not None else "",
                          spec_hash=plan.spec_hash)

    isolate: set[str] = set()
    pending = list(todo)
    # A round ends when a worker dies. Rounds continue as long as they make progress (an object
    # finishes, or a crash is counted against one): a long run whose workers are killed now and
    # then (OOM killer, preemption) must not give up on the objects still to do. Rounds without
    # progress are bounded, so a pool that cannot start at all still ends.
    stalled = 0
    state = (len(pending), _crash_counts(store, pending), len(isolate))
    while pending and not setup_error and stalled <= 2 * MAX_CRASHES + 2:
        groups = [([e for e in pending if e.object_id not in isolate], workers)]
        groups += [([e], 1) for e in pending if e.object_id in isolate]
        for group, n in groups:
            if not group or setup_error:
                continue
            tasks = [task(e) for e in group]
            if backend == "loky":
                broken = _execute_loky(tasks, n, on_result)
            else:
                broken = _execute_on_engine(tasks, n, on_result, backend, address)
            stop.check()  # (an engine that swallowed the interruption)
            if broken and not setup_error:
                with stop.deferred():
                    _attribute_crashes(store, group, n == 1, isolate)
        manifest = store.read_manifest()  # one manifest read per round, not per object
        committed, retrying = store.committed_shards(manifest), store.retrying(manifest)
        pending = [e for e in pending if unfinished(e)]
        new_state = (len(pending), _crash_counts(store, pending), len(isolate))
        stalled = 0 if new_state != state else stalled + 1
        state = new_state
    if ctx.bar is not None:
        ctx.bar.close()
        ctx.bar = None
    if setup_error:
        for e in pending:  # started objects that never got going leave no trace
            store.run_marker_path(e.object_id).unlink(missing_ok=True)
        kind = EnvironmentProblem if any(_is_env_reason(r) for r in setup_error) else SetupError
        raise kind(setup_error[0])
    with stop.deferred():
        for e in pending:  # still unfinished after all rounds: record, never loop forever
            log = store.log_path(e.object_id)
            with open(log, "a") as f:
                f.write("\n--- orgdata: workers kept dying before this object finished; gave up after "
                        f"{stalled} rounds without progress ---\n")
            store.stage_failure(e.object_id, e.source, "worker kept dying; gave up",
                                str(log.relative_to(store.root)), "crash")
        for s in sorted(my_shards):
            store.finalize_shard(plan, s, spec.job.row_group_rows)
    for prefix in _TMP_PREFIXES:  # and of those killed during this run
        sweep_stale(prefix)
    manifest = store.read_manifest()
    mine = {e.object_id for e in entries}
    summary.failures = [f.to_json() for f in manifest.failures if f.object_id in mine]
    # Count from the committed state: quarantined objects and objects whose results came back
    # only on disk (a broken Ray/Dask batch) are included.
    summary.failed = sum(f["object_id"] in todo_ids for f in summary.failures)
    done_ids = set(manifest.done_ids(plan))
    summary.done = len(todo_ids & done_ids)
    # A done object holds all its views; those whose results a broken pool lost count as well.
    reported = {r.object_id for r in summary.results if r.status == "done"}
    summary.views += spec.job.views * len((todo_ids & done_ids) - reported)
    accounted = done_ids | {f["object_id"] for f in summary.failures}
    summary.complete = (my_shards <= store.committed_shards(manifest)
                        and not (store.retrying(manifest) & mine) and mine <= accounted)
    summary.wall_s = time.perf_counter() - t_start
    return summary


def _is_env_reason(reason: str) -> bool:
    return "This is the machine, not an object" in reason


def _report_other_slices(store: DatasetStore, plan: Plan, my_shards: set, say) -> None:
    """Committed shards of other slices whose file is gone: said, not touched (their slice's own
    run renders them again)."""
    manifest = store.read_manifest()
    lost = [sh.index for sh in (manifest.shards if manifest is not None else [])
            if sh.index not in my_shards and store.committed_size(sh) is None]
    if lost:
        say(f"render: {len(lost)} committed shard(s) of other slices are missing ({lost[:8]}"
            f"{' ...' if len(lost) > 8 else ''}); this slice does not render them: run their slices "
            "again (or an unsliced run)")


def _warn_free_space(store: DatasetStore, spec: RenderSpec, objects: int, say) -> None:
    """Warn when the output folder has less free space than the objects still to render need
    (views × bytes per view of the spec, as estimated for the shard size). A staging folder
    holds the open shards' objects and a shard waiting for its upload, not the dataset."""
    if isinstance(store, StagedStore):
        plan = store.read_plan()
        objects = min(objects, 2 * (plan.objects_per_shard if plan is not None else objects))
    need = objects * spec.job.views * spec.image.width * spec.image.height * _EST_BYTES_PER_PIXEL
    free = free_bytes(store.root)
    if free is not None and free < need:
        say(f"render: warning: {store.root} has {human_bytes(free)} free; the {objects} objects still "
            f"to render need about {human_bytes(need)} ({objects} × {spec.job.views} views × "
            f"{human_bytes(spec.image.width * spec.image.height * _EST_BYTES_PER_PIXEL)} per view). "
            "The run stops cleanly (exit 2) if the disk fills up; free space and rerun to go on")


def _crash_counts(store: DatasetStore, entries) -> int:
    """Sum of the crash counts in the run markers of ``entries`` (progress of crash attribution)."""
    n = 0
    for e in entries:
        p = store.run_marker_path(e.object_id)
        if p.exists():
            try:
                n += int(json.loads(p.read_text()).get("crashes", 0))
            except (OSError, ValueError):
                pass
    return n


def _attribute_crashes(store: DatasetStore, group, isolated: bool, isolate: set[str]) -> None:
    """After a worker died, decide what each unfinished object of the group gets blamed for.

    Objects that timed out fail at once (``timeout``). In a shared pool the culprit is unknown,
    so every object that was running goes to isolation (alone, one worker); in isolation a crash
    counts, and ``MAX_CRASHES`` of them quarantine the object as a ``crash`` failure."""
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
        if info.get("pid") and same_host and pid_alive(int(info["pid"])):
            continue
        log = store.log_path(e.object_id)
        log_ref = str(log.relative_to(store.root))
        timed_out = info.get("timed_out") or (
            time.time() - float(info.get("started", time.time())) >= float(info.get("timeout_s", 1e18)))
        if timed_out:
            store.stage_timeout(e.object_id, e.source, info,
                                f" (worker {info.get('pid')} ended by its watchdog)")
            continue
        if not isolated:
            isolate.add(e.object_id)
            continue
        crashes = int(info.get("crashes", 0)) + 1
        # Whatever Blender printed before dying is in the log already; say what we know.
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a") as f:
            f.write(f"\n--- orgdata: worker process {info.get('pid')} on {info.get('host')} died while "
                    f"rendering this object (crash {crashes} of {MAX_CRASHES} allowed; "
                    f"{'alone in its pool' if isolated else 'in a shared pool'}) ---\n")
        if crashes >= MAX_CRASHES:
            store.stage_failure(e.object_id, e.source,
                                f"worker process died {crashes} times on this object (crash in importer or renderer)",
                                log_ref, "crash", info.get("execution"))
        else:
            atomic_write_json(marker, {**info, "crashes": crashes, "pid": 0}, store.tmp_dir)
