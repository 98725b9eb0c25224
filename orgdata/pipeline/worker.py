"""The unit of work: one object, all its views, committed to staging. Runs inside a worker
process (loky, Dask or Ray); the renderer (one Blender) is created once per process and reused.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import threading
import time
import traceback
import dataclasses
from dataclasses import dataclass, field

import numpy as np
from concurrent.futures import Executor, Future, ThreadPoolExecutor

from ..dataset.format import ViewRow, row_to_record
from ..fileio import atomic_write_json
from ..dataset.store import DatasetStore, answer_pandas_probe
from ..errors import InputError, SetupError
from ..signals import ignore_in_worker
from ..meshes import AUTO_UP_AXIS, Limits, resolve_up_axis
from ..sandbox.policy import denied_path, sandbox_reason, confine_from_env
from ..spec import spec_from_dict
from .environment import describe, environment_failure
from .. import __version__
from ..blender.world import hdri_names
from ..geometry.labels import view_labels
from ..geometry.sampler import sample_lights, sample_view, sample_world
from ..geometry.tracer import bounding_sphere, Tracer
from ..dataset.quality import ground_contact_fraction, object_bodies
from .renderers import get_renderer

__all__ = ["ObjectTask", "ObjectResult", "ProbeResult", "render_object", "probe_renderer", "side_executor",
           "TIMEOUT_EXIT_CODE"]

TIMEOUT_EXIT_CODE = 75

# One renderer per worker process: importing bpy and warming Cycles costs seconds, so it is
# created on first use and kept for the life of the process (the pool recycles processes).
_RENDERER: dict = {}


@dataclass(frozen=True)
class ObjectTask:
    root: str
    object_id: str
    source: str
    #: This run's spec: its identity equals the plan's, its execution keys (device, timeout,
    #: recycling) are this run's own.
    spec: dict
    seed: int
    renderer: str = "blender"
    #: Up axis of the file (plan: identity); metadata rows carry (not identity); a problem the
    #: object table had with this row (the object fails as ``input`` with it).
    up_axis: str = "y"
    meta: dict | None = None
    problem: str = ""
    #: The plan's spec hash, written on every row (the dataset's identity as first planned).
    spec_hash: str = ""


@dataclass
class ObjectResult:
    object_id: str
    status: str  # "done" | "failed" | "setup_error" (nothing was recorded for the object)
    views: int = 0
    reason: str = ""
    failure_class: str = ""  # one of orgdata.errors.FAILURE_CLASSES when failed
    seconds: float = 0.0
    load_s: float = 0.0
    render_s: float = 0.0
    label_s: float = 0.0
    pid: int = 0
    rss_mb: float = 0.0  # the worker's resident memory after the object
    cpu_s: float = 0.0  # CPU time of the worker process (all its threads) on the object
    finished: float = 0.0  # time.time() when the object was staged
    #: The object's import warnings (``kind: detail``, orgdata.errors.WARNING_KINDS),
    #: also on each of its rows.
    warnings: list = field(default_factory=list)


@dataclass
class ProbeResult:
    """What :func:`probe_renderer` found in a worker process."""

    ok: bool
    message: str = ""  # the setup error, when not ok
    device_note: str = ""  # one line for the user: what renders (and any fallback)


def init_loky_worker() -> None:
    """Initializer of the loky render workers: stop signals are the driver's to act on
    (:func:`orgdata.signals.ignore_in_worker`), and pyarrow's pandas probe is answered without
    importing pandas (:func:`orgdata.dataset.store.answer_pandas_probe`: ~0.3 CPU-s a worker)."""
    ignore_in_worker()
    answer_pandas_probe()


def _renderer(name: str, device: str):
    """This process's renderer (created once, kept); any failure to create it is a SetupError."""
    confine_from_env()  # before the renderer starts threads or opens any asset
    key = (name, device)
    if key not in _RENDERER:
        for r in _RENDERER.values():
            r.close()
        _RENDERER.clear()
        try:
            _RENDERER[key] = get_renderer(name, device)
        except SetupError:
            raise
        except Exception as e:  # an import error deep inside bpy, a driver crash report, ...
            raise SetupError(f"the {name} renderer could not start on {socket.gethostname()}: "
                             f"{type(e).__name__}: {' '.join(str(e).split())[:300]}") from None
    return _RENDERER[key]


def probe_renderer(renderer: str, spec: dict) -> ProbeResult:
    """Start this process's renderer and check the spec's render settings on it (a tiny frame).
    Runs in a worker before any object is dispatched; the renderer stays warm for the objects."""
    try:
        s = spec_from_dict(spec, where="<plan spec>")
        r = _renderer(renderer, s.render.device)
        r.check(s)
        return ProbeResult(True, device_note=r.device_note)
    except SetupError as e:
        return ProbeResult(False, message=e.template)
    except Exception as e:  # noqa: BLE001 - anything here stops the run, so say what it was
        return ProbeResult(False, message=f"{type(e).__name__}: {e}")


def _execution(renderer) -> dict:
    return {**renderer.execution(), "orgdata_version": __version__}


def _hdri_maps(light_spec) -> list[str]:
    """The environment-map names of a ``world = "hdri"`` spec ([] for a uniform world)."""
    if light_spec.world != "hdri":
        return []

    return hdri_names(light_spec)


def _rss_mb() -> float:
    try:
        import psutil

        return psutil.Process().memory_info().rss / 2 ** 20
    except Exception:  # pragma: no cover - psutil is a dependency
        return 0.0


def _request_recycle() -> None:
    """Ask loky to replace this worker after the current task: its worker loop retires a
    process whose memory grew past ``_MAX_MEMORY_LEAK_SIZE``; a hugely negative bound makes
    that check fire at once. loky takes its reference measurement after a process's first
    task and never retires it then, so a process serves at least 2 objects. No effect under
    Dask/Ray workers."""
    try:
        from loky import process_executor as pe

        pe._MAX_MEMORY_LEAK_SIZE = -(1 << 62)
        pe._MEMORY_LEAK_CHECK_DELAY = -1.0
    except Exception:  # pragma: no cover
        pass


def _faults_for(object_id: str) -> list[str]:
    """The fault kinds ``ORGDATA_FAULT_INJECT="KIND:ID,..."`` asks for on ``object_id``, in order."""
    items = filter(None, os.environ.get("ORGDATA_FAULT_INJECT", "").split(","))
    return [kind for kind, _, oid in (item.partition(":") for item in items) if oid == object_id]


def _inject_fault(object_id: str, cap_mb: int, staged: bool = False) -> None:
    """Fault injection for tests and drills: ``ORGDATA_FAULT_INJECT="crash:ID,hang:ID,alloc:ID"``
    makes the worker segfault (SIGSEGV), hang, or allocate (and touch) 512 MB more than its
    memory cap (``cap_mb``) on that object, as a broken importer or a resource bomb would.
    ``hang-staged:ID`` hangs once the object is staged, before its run marker is removed (called
    there with ``staged=True``): a worker ended in that window leaves a done object with a marker."""
    for kind in _faults_for(object_id):
        if staged:
            kind = {"hang-staged": "hang"}.get(kind, "")
        if kind == "crash":
            os.kill(os.getpid(), signal.SIGSEGV)
        elif kind == "hang":
            while True:
                time.sleep(0.1)
        elif kind == "alloc":
            np.ones((cap_mb + 512) << 20, dtype=np.uint8)  # under the cap: a MemoryError


def _data_mb() -> float:
    """This process's data segment and private writable mappings (VmData), MB."""
    try:
        import psutil

        return psutil.Process().memory_info().data / 2 ** 20
    except Exception:  # pragma: no cover - psutil is a dependency
        return 0.0


@contextlib.contextmanager
def memory_cap(limit_mb: int):
    """Run the block with this process's data limit (``RLIMIT_DATA``: heap and private
    writable mappings, what an allocation takes) at ``limit_mb`` MB, restored afterwards.
    Not the address space (``RLIMIT_AS``): bpy maps ~1.8 GB of it idle and a GPU driver
    reserves far more without using it; a Blender worker's data is ~0.5 GB (docs/render.md).
    An allocation past the limit fails (MemoryError in Python, NULL in C) instead of growing
    the worker until the machine's OOM killer picks a process. No-op where there is no
    ``resource`` module (Windows)."""
    try:
        import resource
    except ImportError:  # pragma: no cover
        yield
        return
    old = resource.getrlimit(resource.RLIMIT_DATA)
    want = int(limit_mb) << 20
    if old[1] != resource.RLIM_INFINITY:
        want = min(want, old[1])
    resource.setrlimit(resource.RLIMIT_DATA, (want, old[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_DATA, old)


def failure_reason(e: BaseException) -> str:
    """One line for an exception that is not an InputError: ``Type: its last line (at
    file.py:LINE)``, the innermost frame it was raised in."""
    lines = [x.strip() for x in str(e).strip().splitlines() if x.strip()]
    text = f"{type(e).__name__}: {lines[-1]}" if lines else type(e).__name__
    tb = traceback.extract_tb(e.__traceback__)
    if tb:
        text += f" (at {os.path.basename(tb[-1].filename)}:{tb[-1].lineno})"
    return " ".join(text.split())[:400]


def _memory_error(e: BaseException) -> BaseException | None:
    """The MemoryError that ``e`` is or was raised from (renderers wrap importer errors in an
    InputError ``from None``, which keeps the original as ``__context__``)."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, MemoryError):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _ensure_room(nbytes: int, what: str) -> None:
    """Raise MemoryError unless this process can still map ``nbytes`` under its data limit:
    for native code that crashes instead of failing cleanly when an allocation is refused
    (Embree). The probe is mapped and unmapped, never touched."""
    try:
        probe = np.empty(max(0, int(nbytes)), dtype=np.uint8)
    except MemoryError:
        raise MemoryError(f"{what} needs about {int(nbytes) >> 20} MB more") from None
    del probe


#: Data a Tracer takes, measured (its arrays and Embree's scene, built at its first query):
#: ~130 B per triangle when made, ~150–250 B with the scene; the first Tracer of a process
#: also starts Embree's device (~128 MB of thread stacks and pools).
_TRACER_BYTES_PER_TRIANGLE = 256
_TRACER_BYTES_FIXED = 160 << 20


def memory_reason(limit_mb: int, e: BaseException) -> str:
    """The ``input`` reason of an object that ran into the worker's memory cap."""
    detail = " ".join(str(e).split())
    return (f"needs more than {limit_mb} MB (job.worker_max_rss_mb = {limit_mb})"
            + (f": {detail[:200]}" if detail else ""))


def render_object(task: ObjectTask) -> ObjectResult:
    """Render, trace and stage every view of one object. Never raises for bad input: the
    failure is staged with its class and a one-line reason (and Blender's log kept). A renderer
    that cannot start is not the object's fault: nothing is staged and the result says
    ``setup_error``."""
    t0, c0 = time.perf_counter(), time.process_time()
    store = DatasetStore(task.root)
    spec = spec_from_dict(task.spec, where="<plan spec>")
    res = ObjectResult(task.object_id, "failed", pid=os.getpid())
    try:
        renderer = _renderer(task.renderer, spec.render.device)
    except SetupError as e:
        res.status, res.reason = "setup_error", e.template
        return res
    execution = _execution(renderer)
    marker = store.run_marker_path(task.object_id)
    prev = {}
    if marker.exists():
        try:
            prev = json.loads(marker.read_text())
        except Exception:
            prev = {}
    info = {"object_id": task.object_id, "pid": os.getpid(), "host": socket.gethostname(),
            "started": time.time(), "crashes": int(prev.get("crashes", 0)),
            "timeout_s": spec.job.timeout_s, "execution": execution}
    try:
        atomic_write_json(marker, info, store.tmp_dir)
    except OSError as e:  # nothing can be written: the machine's problem, not the object's
        code = environment_failure(e, store.root)
        if code is None:
            raise
        res.status, res.reason = "setup_error", describe(e, store.root, code)
        return res

    def on_timeout():
        atomic_write_json(marker, {**info, "timed_out": True}, store.tmp_dir)
        os._exit(TIMEOUT_EXIT_CODE)

    watchdog = threading.Timer(spec.job.timeout_s, on_timeout)
    watchdog.daemon = True
    watchdog.start()
    # A render holding the GIL would starve the timer thread: SIGALRM's default action ends
    # the process regardless (main thread only; Dask runs tasks in threads and skips this).
    use_alarm = threading.current_thread() is threading.main_thread() and hasattr(signal, "SIGALRM")
    if use_alarm:
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.setitimer(signal.ITIMER_REAL, spec.job.timeout_s + 5.0)
    log_path = store.log_path(task.object_id)
    cap_mb = spec.job.worker_max_rss_mb
    over_cap = False
    cap = contextlib.ExitStack()  # closed before a failure is recorded (that bookkeeping allocates)
    try:
        cap.enter_context(memory_cap(cap_mb))
        _inject_fault(task.object_id, cap_mb)
        if task.problem:
            raise InputError(task.problem)
        if task.up_axis == AUTO_UP_AXIS:  # the plan left the file's header to this worker
            task = dataclasses.replace(task, up_axis=resolve_up_axis(task.source, AUTO_UP_AXIS)[0])
        tl = time.perf_counter()
        mesh = renderer.load(task.source, log_path=str(log_path), up_axis=task.up_axis,
                             limits=Limits.from_job(spec.job))
        res.load_s = time.perf_counter() - tl
        center, radius = bounding_sphere(mesh.triangles)
        W, H = spec.image.width, spec.image.height
        # Tracing, encoding and the tracer's Embree scene: beside a GPU render on a side
        # thread, in turn with a CPU render (side_executor).
        shift_px = _misalign_px(task.object_id)
        side = side_executor(execution["render_device"])
        tracer_job = side.submit(_tracer_and_facts, task, mesh)
        renderer.share_tracer(lambda: tracer_job.result()[0])  # rim alpha, traced shadow: same triangles

        def label_job(cam, v):
            ts = time.perf_counter()
            tracer = tracer_job.result()[0]
            trace = tracer.trace(cam)
            if trace.invalid_feet:
                raise RuntimeError(f"view {v}: {trace.invalid_feet} foot points behind the camera")
            labels = view_labels(trace, cam)
            if shift_px:  # fault drill: a label that does not match its image
                labels = {k: np.roll(a, shift_px, axis=(0, 1)) for k, a in labels.items()}
            # (the EXR is encoded with the row, once the optional shadow channel is known)
            return trace, labels, time.perf_counter() - ts

        maps = _hdri_maps(spec.lights)
        pending = []
        with side:
            for v in range(spec.job.views):
                sv = sample_view(spec.camera, W, H, task.seed, task.object_id, v, center, radius)
                lights, world = sample_lights(spec.lights, task.seed, task.object_id, v, center, radius)
                world_rec, hdri = {"world": world}, None
                if maps:
                    ws = sample_world(spec.lights, task.seed, task.object_id, v, maps)
                    world, world_rec = ws.strength, ws.record()
                    hdri = (ws.hdri, ws.rotation_deg, spec.lights.hdri_dir)
                cam = sv.camera
                fut = side.submit(label_job, cam, v)
                # the Blender-free renderer shades the traced hits, so it must wait for them
                trace = fut.result()[0] if renderer.needs_trace else None
                tr = time.perf_counter()
                out = renderer.render(cam, lights, world, spec.render, trace=trace, hdri=hdri,
                                      exposure=spec.exposure)
                rgba = out.rgba
                res.render_s += time.perf_counter() - tr
                trace, labels, dt = fut.result()
                res.label_s += dt
                if out.shadow_alpha is not None:  # an optional channel, stored with the labels
                    labels = {**labels, "shadow_alpha": out.shadow_alpha}
                facts = tracer_job.result()[1]
                row = ViewRow(
                    object_id=task.object_id, view=v, source=task.source, seed=task.seed,
                    width=W, height=H, vfov_deg=sv.vfov_deg, pitch_deg=cam.pitch_deg,
                    roll_deg=cam.roll_deg, yaw_deg=cam.yaw_deg, K=cam.K, R=cam.R,
                    camera_position=cam.position, object_to_world=mesh.object_to_world,
                    rgba=rgba, labels=labels, elevation_deg=sv.elevation_deg, fill=sv.fill,
                    attempts=sv.attempts, lights=[l.__dict__ for l in lights] + [world_rec],
                    spec_hash=task.spec_hash or spec.hash, **execution, **facts, exposure_scale=out.exposure_scale,
                    light_level=out.light_level, warnings=mesh.warnings)
                pending.append(side.submit(row_to_record, row))  # PNG, EXR during the next render
            records = [f.result() for f in pending]
        store.stage_rows(task.object_id, records)
        _inject_fault(task.object_id, cap_mb, staged=True)
        res.status, res.views, res.warnings = "done", len(records), list(mesh.warnings)
        res.finished = time.time()
        log_path.unlink(missing_ok=True)  # logs are kept for failures only
    except Exception as e:  # bad input or a bug: this object fails, the run goes on
        cap.close()
        mem = _memory_error(e)
        denied = denied_path(e)
        code = (None if isinstance(e, InputError) or mem is not None or denied
                else environment_failure(e, store.root))
        if code is not None:  # a full disk, a quota, a read-only folder: not the object's fault
            res.status, res.reason = "setup_error", describe(e, store.root, code)
            log_path.unlink(missing_ok=True)  # logs are kept for failures, and this is none
        else:
            if mem is not None:  # the object needs more than the cap (any allocation, any wrapper)
                over_cap = True
                res.failure_class, reason = "input", memory_reason(cap_mb, mem)
            elif denied:  # the sandbox refused a read: the asset names a file outside its folder
                res.failure_class, reason = "input", sandbox_reason(denied)
            elif isinstance(e, InputError):
                res.failure_class = "input"
                reason = " ".join(str(e).split()) or type(e).__name__
            else:  # not the asset's fault: name the exception and where, so the bug can be found
                res.failure_class, reason = "internal", failure_reason(e)
            try:
                with open(log_path, "a") as f:
                    f.write("\n--- orgdata traceback ---\n" + traceback.format_exc())
                store.stage_failure(task.object_id, task.source, reason,
                                    str(log_path.relative_to(store.root)), res.failure_class, execution)
                res.reason = reason
            except OSError as e2:  # the failure itself cannot be written: the disk, again
                code = environment_failure(e2, store.root)
                if code is None:
                    raise
                res.status, res.reason = "setup_error", describe(e2, store.root, code)
    finally:
        cap.close()
        watchdog.cancel()
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, 0)
        renderer.end_object()
    marker.unlink(missing_ok=True)
    res.seconds = time.perf_counter() - t0
    res.cpu_s = time.process_time() - c0
    res.finished = res.finished or time.time()
    res.rss_mb = _rss_mb()
    # A worker that hit its cap is replaced (Blender's C side may keep what it allocated), and so
    # is one that keeps more than half the cap mapped after an object (allocators seldom give
    # memory back): every object starts with at least half the cap to itself.
    if (over_cap or renderer.objects_loaded >= spec.job.worker_max_objects
            or res.rss_mb > spec.job.worker_max_rss_mb or _data_mb() > cap_mb / 2):
        _request_recycle()
    return res


class InlineExecutor(Executor):
    """An executor that runs each task at once in the calling thread (the returned future is
    already done, holding the result or the exception)."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        f = Future()
        try:
            f.set_result(fn(*args, **kwargs))
        except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
            f.set_exception(e)
        return f


def side_executor(render_device: str) -> Executor:
    """Where a worker runs an object's tracing, labels and row encoding: on one side thread
    while the render runs elsewhere (``render_device`` a GPU, e.g. ``optix:NVIDIA H100``: the
    CPU is free during the render, so they cost no wall time), or in turn with the render when
    it runs on the CPU (``cpu``). Cycles' CPU render already keeps every core busy; a side
    thread beside it only competes for the cores, and cost 0.33 CPU s more per paper view
    (5.18 against 4.84, bench_paper_speed's objects on the 2-core machine, issue 27)."""
    return InlineExecutor() if render_device == "cpu" else ThreadPoolExecutor(1)


def _tracer_and_facts(task: ObjectTask, mesh):
    """The object's tracer and :func:`_object_facts` (run on the side thread)."""
    n = len(mesh.triangles)
    _ensure_room(_TRACER_BYTES_FIXED + _TRACER_BYTES_PER_TRIANGLE * n, f"the tracer's scene of {n} triangles")
    tracer = Tracer(mesh.triangles)
    return tracer, _object_facts(task, mesh, tracer)


def _object_facts(task: ObjectTask, mesh, tracer) -> dict:
    """The ViewRow fields that are the same for every view of the object: its metadata from
    the object table and its per-object quality facts."""
    meta = task.meta or {}
    mpu = mesh.meters_per_unit  # pre-flight read it: the file is not opened again
    return {"license": meta.get("license") or "unknown", "attribution": meta.get("attribution") or "",
            "source_url": meta.get("source_url") or "", "meta_json": meta.get("meta_json") or "{}",
            "up_axis": task.up_axis, "meters_per_unit": float("nan") if mpu is None else mpu,
            "ground_contact_fraction": ground_contact_fraction(tracer),
            "untextured": bool(mesh.untextured), "triangles": int(len(mesh.triangles)),
            "bodies": object_bodies(mesh.triangles)}


def _misalign_px(object_id: str) -> int:
    """Fault drill ``ORGDATA_FAULT_INJECT="misalign:ID"``: shift that object's labels by 4 px
    against its image (an annotation corruption ``orgdata qc`` must catch)."""
    return 4 if "misalign" in _faults_for(object_id) else 0
